"""Multiple-choice scoring variants on a trained model, chosen on ``val`` and reported on ``test``:
each choice's log-likelihood summed and divided by its length to the power alpha (``evaluate``
uses the mean, alpha = 1), and the LLM's mean log-likelihood plus w times the graph path's own vote
(the projector's text-space vector against each choice's text embedding, over stage 1's
temperature). Prints multiple-choice accuracy per type and writes it as JSON to ``--out``.

Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/choice_scoring.py [--model artifacts/model] [--out benchmarks/results/choice_scoring.json]
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch
import torch.nn.functional as F

from dygenc.data.batch import Collator
from dygenc.data.datamodule import batches
from dygenc.data.embeddings import LabelTable
from dygenc.data.prompts import PromptBuilder
from dygenc.data.shards import QuestionStream
from dygenc.io import write_json
from dygenc.model.checkpoint import load_model
from dygenc.model.llm import continuation_logprobs
from dygenc.params import load_params
from dygenc.precision import inference_autocast

ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5)
WEIGHTS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)


def split_scores(model, collate, shards: str, split: str, temperature: float, autocast) -> dict[str, dict]:
    """Per variant, per question type (and ``all``), the share of questions whose best choice is the answer."""
    hits: dict[str, dict[str, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for batch in batches(list(QuestionStream(f"{shards}/{split}")), collate, 32):
        with torch.no_grad(), autocast():
            pooled = model.graph_path(batch.graphs, batch.question_emb).tokens
            vote = F.normalize(model.projector.inner(pooled).float().mean(1), dim=-1)  # [B, D]
            logp = continuation_logprobs(model._base, model.prefill(batch), batch.choice_tokens).float()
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
            for name, score in variants.items():
                correct = int(score.argmax()) == int(batch.choice_target[q])
                hits[name][kind].append(correct)
                hits[name]["all"].append(correct)
    return {name: {k: sum(v) / len(v) for k, v in sorted(by.items())} for name, by in hits.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")
    parser.add_argument("--out", default="benchmarks/results/choice_scoring.json")
    args = parser.parse_args()
    params = load_params(args.params)
    model, tokenizer, _ = load_model(args.model, params.runtime.attn_implementation, params.runtime.merge_lora)
    autocast = inference_autocast(model, params.runtime.precision)
    prompts = PromptBuilder(tokenizer, model.config.system_prompt)
    collate = Collator(
        LabelTable.load(args.embeddings), model.config, params.runtime.max_graphs, prompts, ("prompt", "choices")
    )
    result = {
        split: split_scores(model, collate, args.shards, split, params.align.temperature, autocast)
        for split in ("val", "test")
    }
    best = {
        kind: max((n for n in result["val"] if n.startswith(kind)), key=lambda n: result["val"][n]["all"])
        for kind in ("length", "mean +")
    }
    print(f"{'variant':<20} {'val':>6} {'test':>6}")
    for name in result["val"]:
        print(f"{name:<20} {result['val'][name]['all']:>6.3f} {result['test'][name]['all']:>6.3f}")
    print("best on val: " + ", ".join(f"{n} (test {result['test'][n]['all']:.3f})" for n in best.values()))
    write_json(args.out, {"model": args.model, "splits": result, "best_on_val": list(best.values())})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
