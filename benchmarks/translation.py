"""Translation into the training vocabulary beside grounding, on one trained model: open-ended
and multiple-choice accuracy on the open-vocabulary splits for each setting of ``translation`` and
``grounding``, answered as ``evaluate`` answers (:func:`~dygenc.evaluation.passes.predictions`),
without the shuffled counterfactual. (The in-vocabulary splits have nothing to translate:
``metrics/eval.json`` reports them, as generated and as grounded.) Rows:

- ``as generated``: neither (the paper);
- ``pointer + action``: grounding as the demo grounds (``grounding.actions``, the pointer), no
  translation;
- ``translation``: both translations, answers as generated;
- ``objects`` / ``actions`` ``+ pointer + action``: one translation, with grounding;
- ``translation + pointer + action``: both, with grounding (the demo's params.yaml);
- ``translation by cosine + pointer + action``: both, the training label chosen by the text
  encoder's cosine alone (``translation.context_weight`` 0);
- ``... absent labels by similarity``: the demo's settings but ``grounding.absent_labels`` off (an
  answer naming a training label its episode lacks is grounded only above ``min_similarity``);
- ``... copy w``: the demo's settings with a copy of the episode's labels in decoding at
  ``grounding.copy_weight`` w (:class:`~dygenc.model.llm.CopyPrior`).

A split that mixes STAR's forms and AGQA's families (``test_novel_rooms``) also reports each half's
accuracy (``star_accuracy``, ``agqa_accuracy``).

Also times the translation itself (the demo's settings, every question of a split one by one, after
the rows have warmed the embedding cache): what it adds to answering a question. Prints a table and
writes it as JSON to ``--out``. Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/translation.py [--model artifacts/model] [--out benchmarks/results/translation.json]
    .venv/bin/python benchmarks/translation.py --splits test_novel_rooms --rows 'as generated' ...   # a part
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from dygenc.answering import Answerer, AnswerSettings
from dygenc.data.embeddings import LabelTable
from dygenc.data.shards import QuestionStream
from dygenc.evaluation.metrics import accuracy_by_type, metric_means
from dygenc.evaluation.passes import predictions
from dygenc.io import write_json
from dygenc.params import load_params
from dygenc.translation import Translator

SPLITS = ("test_novel_rooms", "test_novel_objects", "test_novel_verbs", "val_novel_objects", "val_novel_verbs")
BOTH = {"objects": True, "actions": True}
ROWS = {
    "as generated": ({"enabled": False}, {"objects": False, "actions": False}),
    "pointer + action": ({}, {"objects": False, "actions": False}),
    "translation": ({"enabled": False}, BOTH),
    "objects + pointer + action": ({}, {"objects": True, "actions": False}),
    "actions + pointer + action": ({}, {"objects": False, "actions": True}),
    "translation + pointer + action": ({}, BOTH),
    "translation by cosine + pointer + action": ({}, {**BOTH, "context_weight": 0.0}),
    "translation + pointer + action, absent labels by similarity": ({"absent_labels": False}, BOTH),
    "translation + pointer + action, copy 0.3": ({"copy_weight": 0.3}, BOTH),
    "translation + pointer + action, copy 0.6": ({"copy_weight": 0.6}, BOTH),
    "translation + pointer + action, copy 0.9": ({"copy_weight": 0.9}, BOTH),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")
    parser.add_argument("--out", default="benchmarks/results/translation.json")
    parser.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS))
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    args = parser.parse_args()
    splits = args.splits
    params = load_params(args.params)
    settings = AnswerSettings.from_params(params)
    answerer = Answerer(args.model, settings)
    table = LabelTable.load(args.embeddings)
    samples = {s: list(QuestionStream(f"{args.shards}/{s}")) for s in splits}
    result: dict[str, dict] = {}
    for name in args.rows:
        grounding, translation = ROWS[name]
        answerer.configure(
            replace(
                settings,
                grounding=replace(params.grounding, **grounding),
                translation=replace(params.translation, **translation),
            )
        )
        result[name] = {}
        for split, questions in samples.items():
            records = predictions(answerer, questions, table, params)
            means = metric_means(records)
            result[name][split] = {
                "accuracy": means["accuracy"],
                "multiple_choice_accuracy": means["multiple_choice_accuracy"],
                "translated": sum(r["translated"] for r in records) / len(records),
            }
            by_type = accuracy_by_type(records)
            if "agqa" in by_type:  # a split of both families: each half's own table
                star, agqa = by_type["star"]["Average"], by_type["agqa"]["all"]
                result[name][split] |= {"star_accuracy": star, "agqa_accuracy": agqa}
        print(f"{name:<60}" + "".join(f"{result[name][s]['accuracy']:>20.3f}" for s in splits), flush=True)
    print(f"{'(multiple choice)':<60}" + "".join(f"{s:>20}" for s in splits))
    for name, by_split in result.items():
        print(f"{name:<60}" + "".join(f"{by_split[s]['multiple_choice_accuracy']:>20.3f}" for s in splits))
    translator = Translator.for_model(answerer.embedder, params.translation, answerer.config)
    milliseconds = {}
    for split, questions in samples.items():
        start = time.perf_counter()
        for question in questions:
            translator([question])
        milliseconds[split] = 1000 * (time.perf_counter() - start) / len(questions)
    print("translation, ms a question: " + ", ".join(f"{s} {ms:.2f}" for s, ms in milliseconds.items()))
    write_json(
        args.out,
        {"model": args.model, "splits": splits, "rows": result, "translation_ms_per_question": milliseconds},
    )
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
