"""The headline's spread over training seeds: stage 2 (`dygenc train`) at the demo's size once per
seed, each model evaluated on the headline splits, and per split the mean and the sample standard
deviation of accuracy (and of multiple-choice accuracy where the split has choices).

Stage 1 and the data are the demo's (`artifacts/align`, `artifacts/shards`, `artifacts/embeddings`):
only `train.seed` changes, which draws the data order, dropout, the Laplacian-PE sign flips and the
fresh weights (LoRA, special tokens). A run on one machine repeats bit for bit (README, *Runs
repeat*), so the spread is the seeds' alone. With `--reuse-demo` the params' own seed is not trained
again: its figures are read from `metrics/eval.json`, the demo's evaluation of that same run.

Each run logs to its own MLflow store under the work folder (`--work`), never the project's
registry; a seed whose model is already there is evaluated without training it again (remove its
folder to retrain). The
figures are printed and written as JSON to `--out`. A seed takes as long as the demo's stage 2 and
its evaluation of the chosen splits (14 to 50 minutes on 2 cores, by the machine); run from the repository root:

    .venv/bin/python benchmarks/seed_spread.py [--seeds 0 1 2] [--reuse-demo] [--work /tmp/seed-spread]
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import yaml
from bench_data import machine_facts

from dygenc.io import write_json

SPLITS = ("test", "test_agqa", "test_episodes", "test_novel_rooms")
FIGURES = ("accuracy", "multiple_choice_accuracy")


def dygenc(params: str, *args: str) -> list[str]:
    """A dygenc command in this interpreter's environment."""
    return [sys.executable, "-m", "dygenc.cli", "--params", params, *args]


def run_seed(seed: int, args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """Trains stage 2 with ``seed`` and evaluates it: per split, the figures of :data:`FIGURES` it has."""
    work = args.work / f"seed-{seed}"
    work.mkdir(parents=True, exist_ok=True)
    overrides = ["-S", f"mlflow.tracking_uri=sqlite:///{(work / 'mlflow.db').resolve()}"]
    overrides += [arg for item in args.set for arg in ("-S", item)]
    model = work / "model"
    if not (model / "config.json").exists():
        subprocess.run(
            dygenc(
                args.params,
                "train",
                "--shards", args.shards, "--embeddings", args.embeddings, "--align", args.align,
                "--out", str(model), "--checkpoints", str(work / "checkpoints"), "--metrics", str(work / "train.json"),
                "-S", f"train.seed={seed}", *overrides,
            ),
            check=True,
        )  # fmt: skip
    subprocess.run(
        dygenc(
            args.params,
            "evaluate",
            "--model", str(model), "--shards", args.shards, "--embeddings", args.embeddings,
            "--out", str(work / "eval"), "--metrics", str(work / "eval.json"),
            "--summary", str(work / "summary.json"), "--plots", str(work / "plots"),
            "-S", f"evaluate.splits=[{','.join(args.splits)}]",
            "-S", "evaluate.compare_retrieval=false", "-S", "evaluate.text_metrics=false", *overrides,
        ),
        check=True,
    )  # fmt: skip
    return split_figures(json.loads((work / "eval.json").read_text()), args.splits)


def split_figures(metrics: dict, splits: list[str]) -> dict[str, dict[str, float]]:
    """Per split of an evaluation's metrics, the figures of :data:`FIGURES` it holds."""
    out = {}
    for split in splits:
        if split not in metrics:
            raise SystemExit(f"the evaluation has no split {split!r} (it has {', '.join(metrics['splits'])})")
        out[split] = {k: metrics[split]["metrics"][k] for k in FIGURES if k in metrics[split]["metrics"]}
    return out


def spread(runs: dict[int, dict[str, dict[str, float]]], splits: list[str]) -> dict[str, dict[str, dict]]:
    """Per split and figure: the seeds' values, their mean and sample standard deviation."""
    table: dict[str, dict[str, dict]] = {}
    for split in splits:
        for figure in FIGURES:
            values = [runs[s][split][figure] for s in sorted(runs) if figure in runs[s][split]]
            if values:
                sd = statistics.stdev(values) if len(values) > 1 else 0.0
                table.setdefault(split, {})[figure] = {
                    "values": [round(v, 4) for v in values],
                    "mean": round(statistics.fmean(values), 4),
                    "sd": round(sd, 4),
                }
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")
    parser.add_argument("--align", default="artifacts/align")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--splits", nargs="+", default=list(SPLITS))
    parser.add_argument("--reuse-demo", action="store_true", help="the params' own seed from metrics/eval.json")
    parser.add_argument("--demo-metrics", default="metrics/eval.json")
    parser.add_argument("--work", type=Path, default=Path("/tmp/seed-spread"))
    parser.add_argument("--out", default="benchmarks/results/seed_spread.json")
    parser.add_argument(
        "-S", "--set", action="append", default=[], metavar="KEY=VALUE", help="a params override for every run"
    )
    args = parser.parse_args()
    if args.reuse_demo and args.set:
        raise SystemExit("--reuse-demo compares with the demo's own run: it takes no -S overrides")
    if len(set(args.seeds)) < 2:
        raise SystemExit(f"--seeds: a spread needs at least two distinct seeds, got {args.seeds}")
    own_seed = yaml.safe_load(Path(args.params).read_text())["train"]["seed"]
    runs, seconds = {}, {}
    for seed in args.seeds:
        start = time.perf_counter()
        if args.reuse_demo and seed == own_seed:
            runs[seed] = split_figures(json.loads(Path(args.demo_metrics).read_text()), args.splits)
        else:
            runs[seed] = run_seed(seed, args)
        seconds[seed] = round(time.perf_counter() - start, 1)
        print(f"seed {seed}: " + ", ".join(f"{s} {runs[seed][s]['accuracy']:.3f}" for s in args.splits), flush=True)
    table = spread(runs, args.splits)
    for split, figures in table.items():
        print(split, "  ".join(f"{k} {v['mean']:.3f} ± {v['sd']:.3f}" for k, v in figures.items()))
    result = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "machine": machine_facts(),
        "seeds": args.seeds,
        "reused_demo_seed": own_seed if args.reuse_demo and own_seed in args.seeds else None,
        "seconds": seconds,
        "spread": table,
    }
    write_json(args.out, result)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
