"""Multiple-choice scoring variants on a trained model, chosen on ``val`` and reported on ``test``:
each choice's log-likelihood summed and divided by its length to the power alpha (``evaluate``
uses the mean, alpha = 1), the LLM's mean log-likelihood plus w times the graph path's own vote
(the projector's text-space vector against each choice's text embedding, over stage 1's
temperature), and the mean plus w times the graph path's pointer (the share of the question's node
attention on the episode label the choice names: ``evaluate.choice_pointer_weight``; w 0 is STAR's
protocol). Variants are chosen on ``val`` (and ``val_novel_objects``) and reported on ``test`` (and
the open-vocabulary test splits). Prints multiple-choice accuracy per type and writes it as JSON to
``--out``.

Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/choice_scoring.py [--model artifacts/model] [--out benchmarks/results/choice_scoring.json]
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch
import torch.nn.functional as F
from trained_model import add_arguments, graph_vote, load

from dygenc.data.graphs import episode_labels
from dygenc.data.shards import QuestionStream
from dygenc.grounding import named_label, node_attention_shares
from dygenc.io import write_json
from dygenc.model.llm import continuation_logprobs

ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5)
WEIGHTS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)
POINTER_WEIGHTS = (0.0, 4.0, 8.0, 16.0, 32.0, 100.0)
SPLITS = ("val", "test", "val_novel_objects", "test_novel_objects", "val_novel_verbs", "test_novel_verbs")


def split_scores(model, collate, shards: str, split: str, temperature: float, autocast) -> dict[str, dict]:
    """Per variant, per question type (and ``all``), the share of questions whose best choice is the answer."""
    hits: dict[str, dict[str, list[bool]]] = defaultdict(lambda: defaultdict(list))
    samples = list(QuestionStream(f"{shards}/{split}"))
    for start in range(0, len(samples), 32):
        part = samples[start : start + 32]
        batch = collate(part)
        with torch.no_grad(), autocast():
            vote = graph_vote(model, batch)  # [B, D]
            logp = continuation_logprobs(model._base, model.prefill(batch), batch.choice_tokens).float()
            shares = node_attention_shares(model, batch, part)
        length = batch.choice_tokens.attention_mask.sum(1).float()
        cosine = vote @ F.normalize(batch.candidate_emb.float(), dim=-1).T / temperature  # [B, C]
        rows = defaultdict(list)
        for row, question in enumerate(batch.choice_tokens.question_of.tolist()):
            rows[question].append(row)
        for q, record in enumerate(batch.records):
            kind = record["question_id"].split("_", 1)[0]
            choices = batch.choice_index[q][batch.choice_index[q] >= 0]
            mean = logp[rows[q]].sum(1) / length[rows[q]]
            variants = {f"length^{a}": logp[rows[q]].sum(1) / length[rows[q]] ** a for a in ALPHAS}
            variants |= {f"mean + {w} graph": mean + w * cosine[q, choices] for w in WEIGHTS}
            labels = episode_labels(part[q].frames)
            pointed = torch.tensor([shares[q].share(named_label(c, labels)) for c in record["choices"]])
            variants |= {f"mean + {w} pointer": mean + w * pointed for w in POINTER_WEIGHTS}
            for name, score in variants.items():
                correct = int(score.argmax()) == int(batch.choice_target[q])
                hits[name][kind].append(correct)
                hits[name]["all"].append(correct)
    return {name: {k: sum(v) / len(v) for k, v in sorted(by.items())} for name, by in hits.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--out", default="benchmarks/results/choice_scoring.json")
    args = parser.parse_args()
    trained = load(args, ("prompt", "choices"))
    temperature = trained.params.align.temperature
    result = {
        split: split_scores(trained.model, trained.collate, args.shards, split, temperature, trained.autocast)
        for split in SPLITS
    }
    families = {"length": "length^", "graph": " graph", "pointer": " pointer"}
    best = {
        family: max((n for n in result["val"] if mark in n), key=lambda n: result["val"][n]["all"])
        for family, mark in families.items()
    }
    print(f"{'variant':<22}" + "".join(f"{s:>20}" for s in SPLITS))
    for name in result["val"]:
        print(f"{name:<22}" + "".join(f"{result[s][name]['all']:>20.3f}" for s in SPLITS))
    print("best on val: " + ", ".join(f"{n} (test {result['test'][n]['all']:.3f})" for n in best.values()))
    write_json(args.out, {"model": args.model, "splits": result, "best_on_val": list(best.values())})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
