"""The metrics of an answer, their tables as the papers report them, and the open-answer text metrics.

A prediction record is a dict with at least ``answer``, ``prediction`` and ``type``, ``choices``,
for AGQA ``categories`` (``global``, ``semantic``, ``structural``, ``ans_type``, ``novel_comp``), and where the data has
choices ``mc_choice`` (the choice the model scores highest). A question counts in every category it
lists. Per record (:func:`mark`):

- ``correct`` (accuracy, the benchmarks' open-ended rule): the normalized answer occurs in the
  normalized prediction as whole words. The paper words it the other way round ("the ground-truth
  answer contains the response"); taken literally that rewards a response of one common word that
  many answers contain ("person", "put"), while this direction rewards listing several candidates,
  which ``hedged`` measures and ``exact`` rules out;
- ``exact`` (exact match): the normalized prediction equals the normalized answer;
- ``hedged``: the prediction names two or more of the question's choices;
- ``mc_correct`` (multiple-choice accuracy, STAR's protocol): the highest-scoring choice is the answer.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

from dygenc.data.graphs import answer_matches, normalize_answer

STAR_TYPES = ("Interaction", "Sequence", "Prediction", "Feasibility")
AGQA_REASONING = (
    "obj-rel",
    "rel-act",
    "obj-act",
    "superlative",
    "sequencing",
    "exists",
    "duration-comparison",
    "action-recognition",
)
AGQA_GROUPS = ("global", "semantic", "structural", "ans_type", "novel_comp")
METRICS_DIR = Path(__file__).resolve().parent / "metrics"
# STAR's question ids name their template: Sequence_T3_2101 -> Sequence_T3
STAR_TEMPLATE = re.compile(rf"^((?:{'|'.join(STAR_TYPES)})_T\d+)_")


# metric -> the record field it averages
METRICS = {"accuracy": "correct", "exact_match": "exact", "multiple_choice_accuracy": "mc_correct", "hedged": "hedged"}


def names_choice(prediction: str, choice: str) -> bool:
    return f" {normalize_answer(choice)} " in f" {normalize_answer(prediction)} "


def mark(records: Iterable[dict]) -> list[dict]:
    """Adds ``correct``, ``exact``, ``hedged`` and, where a choice was scored, ``mc_correct``."""
    out = []
    for r in records:
        marked = {**r, "correct": answer_matches(r["prediction"], r["answer"])}
        marked["exact"] = bool(r["answer"]) and normalize_answer(r["prediction"]) == normalize_answer(r["answer"])
        marked["hedged"] = sum(names_choice(r["prediction"], c) for c in r.get("choices") or []) >= 2
        if r.get("mc_choice") is not None:
            marked["mc_correct"] = r["mc_choice"] == r["answer"]
        out.append(marked)
    return out


def _mean(values: list) -> float:
    return sum(values) / len(values) if values else float("nan")


def mean_of(records: list[dict], key: str = "correct") -> float:
    """The mean of a record field over the records that have it."""
    return _mean([r[key] for r in records if key in r])


def accuracy(records: list[dict]) -> float:
    return mean_of(records, "correct")


def accuracy_by(records: list[dict], group, key: str = "correct") -> dict[str, float]:
    """``key``'s mean per group; ``group(record)`` returns the record's group names (a question may be
    in several)."""
    groups: dict[str, list] = defaultdict(list)
    for r in records:
        if key in r:
            for name in group(r):
                groups[name].append(r[key])
    return {name: _mean(hits) for name, hits in sorted(groups.items())}


def star_table(records: list[dict], key: str = "correct") -> dict[str, float]:
    """Interaction, Sequence, Prediction, Feasibility and their question-weighted Average."""
    by_type = accuracy_by(records, lambda r: [r.get("type")] if r.get("type") else [], key)
    table = {t: by_type[t] for t in STAR_TYPES if t in by_type}
    table.update({t: v for t, v in by_type.items() if t not in table})
    table["Average"] = mean_of(records, key)
    return table


def agqa_table(records: list[dict], key: str = "correct") -> dict[str, dict[str, float] | float]:
    """Paper Table V: per reasoning category, semantic, structural, binary / open, and all; and
    AGQA's novel compositions beside the seen ones."""
    table: dict = {}
    for group in AGQA_GROUPS:
        values = accuracy_by(records, lambda r, g=group: (r.get("categories") or {}).get(g, []), key)
        if group == "global":
            values = {c: values[c] for c in AGQA_REASONING if c in values} | values
        table[group] = values
    table["all"] = mean_of(records, key)
    return table


def is_agqa(records: list[dict]) -> bool:
    return any((r.get("categories") or {}).get("global") for r in records)


def accuracy_by_type(records: list[dict], key: str = "correct") -> dict:
    """The dataset's own table of one metric: STAR types, or AGQA categories; a split that mixes
    the two (a validation split of several datasets) has both tables and the mean over all."""
    agqa = [r for r in records if (r.get("categories") or {}).get("global")]
    if not agqa:
        return star_table(records, key)
    if len(agqa) == len(records):
        return agqa_table(records, key)
    star = [r for r in records if not (r.get("categories") or {}).get("global")]
    return {"star": star_table(star, key), "agqa": agqa_table(agqa, key), "all": mean_of(records, key)}


def metric_means(records: list[dict]) -> dict[str, float]:
    """Every metric over all records (multiple-choice accuracy where the data has choices), and the
    mean answer length in generated tokens."""
    out = {name: mean_of(records, key) for name, key in METRICS.items() if any(key in r for r in records)}
    out["answer_tokens"] = mean_of(records, "answer_tokens")
    return out


def tables(records: list[dict]) -> dict[str, dict]:
    """Each metric per question type (or AGQA category)."""
    return {name: accuracy_by_type(records, key) for name, key in METRICS.items() if any(key in r for r in records)}


def _template(record: dict) -> list[str]:
    found = STAR_TEMPLATE.match(record.get("question_id", ""))
    return [found[1]] if found else []


def template_tables(records: list[dict]) -> dict[str, dict[str, float]]:
    """Accuracy and multiple-choice accuracy per STAR question template ({} for data without them):
    a type mixes templates of very different difficulty (Sequence's *Which object did the person
    hold after ...?* names the answer's verb, *What happened after ...?* does not)."""
    if not any(_template(r) for r in records):
        return {}
    return {
        name: accuracy_by(records, _template, METRICS[name])
        for name in ("accuracy", "multiple_choice_accuracy")
        if any(METRICS[name] in r for r in records)
    }


def text_metrics(predictions: list[str], references: list[str], bertscore_model: str) -> dict[str, float]:
    """Corpus BLEU, mean METEOR and mean BERTScore F1 through the local `evaluate` modules."""
    import evaluate

    bleu = evaluate.load(str(METRICS_DIR / "bleu"))
    meteor = evaluate.load(str(METRICS_DIR / "meteor"))
    bertscore = evaluate.load(str(METRICS_DIR / "bertscore"))
    return {
        "bleu": bleu.compute(predictions=predictions, references=references)["bleu"],
        "meteor": meteor.compute(predictions=predictions, references=references)["meteor"],
        "bertscore": bertscore.compute(predictions=predictions, references=references, model=bertscore_model)["f1"],
    }
