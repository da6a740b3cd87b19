"""Benchmark of multiple-choice scoring: seconds per batch of questions for the choices' two
placements after the prompts' cache, in one run so that their ratio holds on a shared, noisy
machine: a row per question, its choices one after another (what an attention that takes custom
masks gets: evaluation on a CPU), and a row per choice, padded to the longest (what an attention
without custom masks gets), with the positions each feeds the LLM and the largest difference
between their log-probabilities. Figures are printed and written as JSON to ``--out``.

Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/bench_choices.py [--split test] [--batches 6] [--out benchmarks/results/choices.json]
"""

from __future__ import annotations

import argparse
import os
import time
from unittest import mock

import torch
from provenance import provenance
from trained_model import add_arguments, load

from dygenc.data.shards import QuestionStream
from dygenc.io import write_json
from dygenc.model import llm
from dygenc.precision import resolve_precision

PLACEMENTS = {"a row per question": True, "a row per choice": False}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--split", default="test")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--out", default="benchmarks/results/choices.json")
    args = parser.parse_args()
    trained = load(args, ("prompt", "choices"))
    model = trained.model
    samples = [s for s in QuestionStream(f"{args.shards}/{args.split}") if s.question.choices]
    starts = range(0, min(len(samples), args.batch * args.batches), args.batch)
    batches = [trained.collate(samples[start : start + args.batch]) for start in starts]
    load_start = os.getloadavg()[0]
    seconds = {name: 0.0 for name in PLACEMENTS}
    positions = {name: 0 for name in PLACEMENTS}
    difference = 0.0
    fed: list[int] = []  # the positions of each forward of the LLM, padding included

    def count(_, args, kwargs) -> None:
        ids = kwargs.get("input_ids")
        fed.append((kwargs["inputs_embeds"] if ids is None else ids).shape[:2].numel())

    model._base.get_decoder().register_forward_pre_hook(count, with_kwargs=True)
    with torch.no_grad(), trained.autocast():
        for batch in batches:
            prefix = model.prefill(batch)
            scores = {}
            for name, packed in PLACEMENTS.items():  # alternated batch by batch: both see the same load
                with mock.patch.object(llm, "takes_custom_masks", lambda _, packed=packed: packed):
                    start = time.perf_counter()
                    scores[name] = llm.continuation_logprobs(model._base, prefix, batch.choice_tokens)
                    seconds[name] += time.perf_counter() - start
                positions[name] += fed[-1]
            difference = max(difference, float((scores["a row per question"] - scores["a row per choice"]).abs().max()))
    rows = [
        {
            "placement": name,
            "seconds_per_batch": seconds[name] / len(batches),
            "positions_per_batch": positions[name] / len(batches),
        }
        for name in PLACEMENTS
    ]
    packed, padded = rows
    report = {
        **provenance(load_start),
        "model": args.model,
        "split": args.split,
        "batches": len(batches),
        "questions_per_batch": args.batch,
        "precision": resolve_precision(trained.params.runtime.precision),
        "rows": rows,
        "speedup": padded["seconds_per_batch"] / packed["seconds_per_batch"],
        "max_logprob_difference": difference,
    }
    for row in rows:
        print(
            f"{row['placement']:<20} {row['seconds_per_batch']:.3f} s a batch, "
            f"{row['positions_per_batch']:.0f} positions a batch"
        )
    print(f"a row per question: {report['speedup']:.2f}x; largest log-probability difference {difference:.2e}")
    write_json(args.out, report)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
