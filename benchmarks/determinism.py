"""Whether stage 1 repeats bit for bit, with PyTorch's deterministic kernels (`runtime.deterministic`)
and without: per setting, one `dygenc align` run on a quiet machine and one while a busy loop runs
on every core, and how far their weights end apart.

The threads' timing is what a nondeterministic kernel's result follows (the CPU's default backward
of ``x[index]`` adds with atomics), and a busy machine is where that timing varies most; the quiet
runs' times compare the two settings' speed. Stage 1 stands for both stages: stage 2's graph path
has the same gather. Run from the repository root after the demo's `prepare` and `embed` (about 6
minutes on 2 cores at one epoch):

    .venv/bin/python benchmarks/determinism.py [--epochs 1] [--work /tmp/determinism]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shlex
import subprocess
import sys
from pathlib import Path

from bench_data import machine_facts
from safetensors.torch import load_file

from dygenc.io import write_json

SETTINGS = ("warn", "false")  # runtime.deterministic
WEIGHTS = "graph_path.safetensors"


def busy() -> None:
    while True:
        pass


def align(args: argparse.Namespace, setting: str, name: str, loaded: bool) -> dict:
    """One stage-1 run in ``work/name`` (with a busy loop on every core when ``loaded``): its record."""
    out = args.work / name
    command = [
        sys.executable, "-m", "dygenc.cli", "--params", args.params, "align",
        "--shards", args.shards, "--embeddings", args.embeddings, "--out", str(out),
        "-S", f"align.epochs={args.epochs}", "-S", f"runtime.deterministic={setting}",
        "-S", f"mlflow.tracking_uri=sqlite:///{(args.work / 'mlflow.db').resolve()}",
    ]  # fmt: skip
    load = [multiprocessing.Process(target=busy, daemon=True) for _ in range(os.cpu_count() if loaded else 0)]
    for process in load:
        process.start()
    try:
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    finally:
        for process in load:
            process.terminate()
    return json.loads((out / "align.json").read_text())


def difference(first: Path, second: Path) -> dict:
    """How many weight tensors of two stage-1 outputs differ, and the largest absolute difference."""
    one, two = load_file(str(first / WEIGHTS)), load_file(str(second / WEIGHTS))
    gaps = [float((one[k].float() - two[k].float()).abs().max()) for k in one]
    return {"tensors": len(gaps), "tensors_differing": sum(g > 0 for g in gaps), "max_abs_difference": max(gaps)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--work", type=Path, default=Path("/tmp/determinism"))
    parser.add_argument("--out", default="benchmarks/results/determinism.json")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    settings = {}
    for setting in SETTINGS:
        quiet = align(args, setting, f"{setting}-quiet", loaded=False)
        loaded = align(args, setting, f"{setting}-loaded", loaded=True)
        gap = difference(args.work / f"{setting}-quiet", args.work / f"{setting}-loaded")
        settings[setting] = {
            "seconds_quiet": quiet["seconds"],
            "seconds_loaded": loaded["seconds"],
            "val_accuracy_quiet": quiet["val_accuracy"],
            "val_accuracy_loaded": loaded["val_accuracy"],
            **gap,
        }
        print(
            f"runtime.deterministic={setting}: {gap['tensors_differing']} of {gap['tensors']} weight tensors "
            f"differ between the quiet and the loaded run (at most {gap['max_abs_difference']:.2g}); "
            f"{quiet['seconds']} s quiet, {loaded['seconds']} s loaded",
            flush=True,
        )
    result = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "machine": machine_facts(),
        "epochs": args.epochs,
        "settings": settings,
    }
    write_json(args.out, result)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
