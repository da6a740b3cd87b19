"""Benchmark of the data pipeline: throughput and footprint of the ``prepare`` and ``embed`` stages.

``--dataset star`` (the default): two STAR-format samples are written with
:func:`dygenc.sample.star.write_sample` (same seed): the size in params.yaml
(``sample.train_questions`` / ``sample.val_questions``) and one ``--scale`` times larger. For each
it measures, by wall clock (``time.perf_counter``), in this process:

- questions/s and episodes/s through ``prepare`` alone, ``embed`` alone on a cold (empty) cache,
  the two back to back, and ``embed`` re-run on the now warm cache (the cache doing its job);
  the counts are those of the prepare stats, summed over splits;
- the text-encoder work against the label occurrences it serves (embed's stats), and the ratio
  label_occurrences / texts_encoded;
- shard bytes (the ``*.tar`` files) per question and per episode, beside the raw ``STAR_*.json``
  bytes per question.

It also times, once, loading the text encoder (the first load includes importing
sentence-transformers); every cold embed pays a load too.

``--dataset agqa``: AGQA 2.0-format data written by :mod:`dygenc.sample.agqa` at each of
``--agqa-sizes`` (questions in all, split between train and test as AGQA 2.0 splits them;
``full`` is AGQA 2.0's own 1,600,872 + 669,195). Each step runs as the DVC stages run it, in its
own ``dygenc`` process under ``/usr/bin/time -v``: ``sample --format agqa``, ``prepare`` (train,
val carved from train, test) and, up to ``--embed-up-to`` questions, ``embed`` on a cold cache. For
each it reports wall seconds, questions/s, CPU seconds (user + system of the process and its
children), the peak RSS that ``/usr/bin/time`` reports (the largest single process) and the peak
of the summed RSS of the whole process tree, sampled every 0.2 s. Sizes run smallest first.

Everything runs in a temporary folder (or ``--work``), ``DYGENC_CACHE_DIR`` included, so no user
cache is touched. The figures are printed as a table and written as JSON, with the machine facts
and the command, to ``--out``. The full AGQA size writes ~2 GB of raw files and ~1 GB of shards;
run it niced on a shared machine (``nice -n 19``: the processes it starts inherit the niceness).

Run from the repository root:

    .venv/bin/python benchmarks/bench_data.py [--scale 10] [--out benchmarks/results/data.json] \
        [--params params.yaml]
    nice -n 19 .venv/bin/python benchmarks/bench_data.py --dataset agqa \
        [--agqa-sizes 24000 240000 full] [--embed-up-to 240000] [--out benchmarks/results/data_agqa.json]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import psutil
import torch

from dygenc.commands.sample import split_sizes
from dygenc.data.embeddings import TextEncoder
from dygenc.io import write_json
from dygenc.params import Params, load_params
from dygenc.sample.agqa import AGQA_SIZES, split_videos
from dygenc.sample.star import write_sample
from dygenc.stages.embed import run as embed
from dygenc.stages.prepare import run as prepare

STAGES = ("prepare", "embed_cold", "embed_warm", "prepare_embed")
ENCODER_STATS = (
    "label_occurrences",
    "distinct_labels",
    "distinct_texts",
    "encoder_calls",
    "texts_encoded",
    "cache_hits",
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", choices=("star", "agqa"), default="star", help="which benchmark (see above)")
    parser.add_argument("--scale", type=int, default=10, help="star: size of the larger sample, in sample sizes")
    parser.add_argument(
        "--agqa-sizes",
        nargs="+",
        default=["24000", "240000", "full"],
        help="agqa: questions in all per size, or 'full' (AGQA 2.0's 2,270,067)",
    )
    parser.add_argument(
        "--embed-up-to", type=int, default=240_000, help="agqa: embed the sizes up to this many questions"
    )
    parser.add_argument("--work", type=Path, help="agqa: folder for the data (default: a temporary folder, removed)")
    parser.add_argument(
        "--out",
        type=Path,
        help="JSON results file (default: benchmarks/results/data.json for star, data_agqa.json for agqa)",
    )
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file (sample, prepare, embed)")
    args = parser.parse_args(argv)
    if args.scale < 1:
        parser.error("--scale must be at least 1")
    try:
        args.agqa_sizes = sorted(agqa_size(size) for size in args.agqa_sizes)
    except ValueError as err:
        parser.error(str(err))
    args.out = args.out or Path("benchmarks/results") / ("data.json" if args.dataset == "star" else "data_agqa.json")
    return args


def agqa_size(size: str) -> int:
    if size == "full":
        return sum(questions for questions, _ in AGQA_SIZES.values())
    if not size.isdigit() or int(size) < 2:
        raise ValueError(f"--agqa-sizes takes question counts (at least 2) or 'full', not {size!r}")
    return int(size)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine_facts() -> dict[str, Any]:
    return {
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def timed(fn: Callable, *args: Any) -> tuple[Any, float]:
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def total_bytes(folder: Path, pattern: str) -> int:
    return sum(p.stat().st_size for p in folder.rglob(pattern))


def quiet(_: str) -> None:
    """A stage log that keeps the benchmark's output to its table."""


def encoder_load_seconds(params: Params) -> float:
    _, seconds = timed(TextEncoder, params.embed.encoder, params.embed.batch_size, params.embed.dtype)
    return seconds


def bench_size(work: Path, seed: int, split_sizes: dict[str, int], params: Params) -> dict[str, Any]:
    """Writes one sample into ``work``, runs prepare, a cold and a warm embed on it, and measures them."""
    raw, shards, labels = work / "raw", work / "shards", work / "labels"
    _, sample_s = timed(write_sample, raw, seed, split_sizes)
    star = dataclasses.replace(params.prepare, also={})  # the STAR-format sample alone
    prepare_stats, prepare_s = timed(prepare, raw, shards, star, quiet)
    embed_params = dataclasses.replace(params.embed, cache_dir=str(work / "cache"))  # fresh: cold
    cold, cold_s = timed(embed, shards, labels, embed_params, quiet)
    warm, warm_s = timed(embed, shards, labels, embed_params, quiet)

    questions = sum(s["questions"] for s in prepare_stats.values())
    episodes = sum(s["episodes"] for s in prepare_stats.values())
    seconds = {"prepare": prepare_s, "embed_cold": cold_s, "embed_warm": warm_s, "prepare_embed": prepare_s + cold_s}
    shard_bytes, raw_bytes = total_bytes(shards, "*.tar"), total_bytes(raw, "STAR_*.json")
    return {
        "split_sizes": split_sizes,
        "questions": questions,
        "episodes": episodes,
        "write_sample_s": sample_s,
        "seconds": seconds,
        "questions_per_s": {stage: questions / s for stage, s in seconds.items()},
        "episodes_per_s": {stage: episodes / s for stage, s in seconds.items()},
        "encoder": {
            run: {
                **{key: stats[key] for key in ENCODER_STATS},
                "label_occurrences_per_text_encoded": (
                    stats["label_occurrences"] / stats["texts_encoded"] if stats["texts_encoded"] else None
                ),
            }
            for run, stats in (("cold", cold), ("warm", warm))
        },
        "bytes": {
            "shards": shard_bytes,
            "raw_json": raw_bytes,
            "shard_per_question": shard_bytes / questions,
            "shard_per_episode": shard_bytes / episodes,
            "raw_json_per_question": raw_bytes / questions,
        },
        "prepare_stats": prepare_stats,
    }


def table_rows(report: dict[str, Any]) -> list[tuple[str, list[Any]]]:
    """(label, one value per size) rows of the printed table."""
    runs = report["sizes"]

    def row(label: str, get: Callable[[dict], Any]) -> tuple[str, list[Any]]:
        return label, [get(r) for r in runs]

    rows = [
        row("requested train/val/test questions", lambda r: "/".join(map(str, r["split_sizes"].values()))),
        row("questions", lambda r: r["questions"]),
        row("episodes", lambda r: r["episodes"]),
        row("write_sample s", lambda r: r["write_sample_s"]),
    ]
    for stage in STAGES:
        rows += [
            row(f"{stage} s", lambda r, s=stage: r["seconds"][s]),
            row(f"{stage} questions/s", lambda r, s=stage: r["questions_per_s"][s]),
            row(f"{stage} episodes/s", lambda r, s=stage: r["episodes_per_s"][s]),
        ]
    for run in ("cold", "warm"):
        rows += [row(f"embed {run}: {key}", lambda r, k=key, c=run: r["encoder"][c][k]) for key in ENCODER_STATS]
        rows.append(
            row(
                f"embed {run}: label occ. / texts encoded",
                lambda r, c=run: r["encoder"][c]["label_occurrences_per_text_encoded"],
            )
        )
    rows += [row(key.replace("_", " "), lambda r, k=key: r["bytes"][k]) for key in runs[0]["bytes"]]
    return rows


def cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:,.3f}" if value < 10 else f"{value:,.1f}" if value < 1000 else f"{value:,.0f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def print_table(report: dict[str, Any]) -> None:
    rows = [(label, [cell(v) for v in values]) for label, values in table_rows(report)]
    width = max(len(label) for label, _ in rows)
    columns = [max(len(values[i]) for _, values in rows) for i in range(len(report["sizes"]))]
    m = report["machine"]
    print(
        f"data pipeline benchmark, {m['cpu_model']} ({m['cpu_count']} CPUs, {m['torch_threads']} torch threads), "
        f"torch {m['torch']}, {m['date']}"
    )
    print(f"encoder {report['params']['embed']['encoder']}: first load {report['encoder_load_s']:.3f} s (incl. import)")
    for label, values in rows:
        print(f"{label:<{width}}  " + "  ".join(f"{v:>{w}}" for v, w in zip(values, columns)))


# ---------------------------------------------------------------------------------------------
# AGQA at 24K / 240K / full size: each stage in its own process, as DVC runs it

TIME_FIELDS = {
    "wall_s": "Elapsed (wall clock) time (h:mm:ss or m:ss)",
    "user_s": "User time (seconds)",
    "system_s": "System time (seconds)",
    "max_rss_kib": "Maximum resident set size (kbytes)",
    "exit_status": "Exit status",
}


def parse_time_report(text: str) -> dict[str, float]:
    """The figures of a ``/usr/bin/time -v`` report."""
    values = {}
    for line in text.splitlines():
        key, _, value = line.strip().rpartition(": ")
        values[key] = value
    out = {}
    for name, key in TIME_FIELDS.items():
        value = values[key]
        if name == "wall_s":
            parts = [float(p) for p in value.split(":")]
            out[name] = sum(p * 60**i for i, p in enumerate(reversed(parts)))
        else:
            out[name] = float(value)
    return out


def measured(command: list[str], log: Path) -> dict[str, Any]:
    """Runs ``command`` under ``/usr/bin/time -v`` and samples the summed RSS of its process tree.

    Returns the time report's figures, ``cpu_s`` (user + system, children included) and
    ``peak_tree_rss_mib``; the command's output goes to ``log``.
    """
    report = log.with_suffix(".time")
    with open(log, "w", encoding="utf-8") as out:
        proc = subprocess.Popen(
            ["/usr/bin/time", "-v", "-o", str(report), *command], stdout=out, stderr=subprocess.STDOUT
        )
        root, peak = psutil.Process(proc.pid), 0
        while proc.poll() is None:
            total = 0
            try:
                tree = [root, *root.children(recursive=True)]
            except psutil.NoSuchProcess:
                break
            for process in tree:
                try:
                    total += process.memory_info().rss
                except psutil.NoSuchProcess:
                    pass
            peak = max(peak, total)
            time.sleep(0.2)
    if proc.returncode != 0:
        raise RuntimeError(f"{shlex.join(command)} failed (exit {proc.returncode}); see {log}")
    figures = parse_time_report(report.read_text(encoding="utf-8"))
    return {
        **figures,
        "cpu_s": figures["user_s"] + figures["system_s"],
        "peak_tree_rss_mib": peak / 2**20,
        "max_rss_mib": figures["max_rss_kib"] / 1024,
    }


def agqa_split_sizes(total: int) -> dict[str, int]:
    """``total`` questions split between train and test as in AGQA 2.0."""
    train_share = AGQA_SIZES["train"][0] / sum(questions for questions, _ in AGQA_SIZES.values())
    train = round(total * train_share)
    return {"train": train, "test": total - train}


def bench_agqa_size(work: Path, total: int, params_path: Path, seed: int, embed_too: bool) -> dict[str, Any]:
    """Generates, prepares and (optionally) embeds one AGQA size in ``work``."""
    dygenc = [sys.executable, "-m", "dygenc.cli", "--params", str(params_path)]
    sizes = agqa_split_sizes(total)
    raw, shards, labels = work / "raw", work / "shards", work / "labels"
    result: dict[str, Any] = {
        "questions": sizes,
        "videos": {split: split_videos(split, n) for split, n in sizes.items()},
    }
    result["sample"] = measured(
        [
            *dygenc,
            "sample",
            str(raw),
            "--format",
            "agqa",
            "-S",
            f"sample.seed={seed}",
            "--train-questions",
            str(sizes["train"]),
            "--test-questions",
            str(sizes["test"]),
        ],
        work / "sample.log",
    )
    result["raw_bytes"] = {p.name: p.stat().st_size for p in sorted(raw.rglob("*")) if p.is_file()}
    result["prepare"] = measured(
        [
            *dygenc,
            "prepare",
            "-S",
            "prepare.dataset=agqa",
            "-S",
            "prepare.splits={train: train, val: train, test: test}",
            "-S",
            "prepare.also={}",
            "--raw",
            str(raw),
            "--out",
            str(shards),
            "--metrics",
            str(work / "prepare.json"),
        ],
        work / "prepare.log",
    )
    result["prepare_stats"] = json.loads((work / "prepare.json").read_text(encoding="utf-8"))
    result["shard_bytes"] = total_bytes(shards, "*.tar")
    if embed_too:
        result["embed"] = measured(
            [
                *dygenc,
                "embed",
                "--shards",
                str(shards),
                "--out",
                str(labels),
                "--cache-dir",
                str(work / "cache"),
                "--metrics",
                str(work / "embed.json"),
            ],
            work / "embed.log",
        )
        result["embed_stats"] = json.loads((work / "embed.json").read_text(encoding="utf-8"))
    kept = sum(s["questions"] for s in result["prepare_stats"].values())
    for stage in ("sample", "prepare", "embed"):
        if stage in result:
            result[stage]["questions_per_s"] = (total if stage == "sample" else kept) / result[stage]["wall_s"]
    return result


def run_agqa(args: argparse.Namespace, params: Params) -> dict[str, Any]:
    place = (
        contextlib.nullcontext(str(args.work)) if args.work else tempfile.TemporaryDirectory(prefix="bench-data-agqa-")
    )
    with place as folder:
        work = Path(folder)
        os.environ["DYGENC_CACHE_DIR"] = str(work / "cache")
        runs, load_before = [], os.getloadavg()
        for total in args.agqa_sizes:
            size_dir = work / f"agqa-{total}"
            if size_dir.exists():
                raise SystemExit(f"{size_dir} exists: give --work an empty folder")
            size_dir.mkdir(parents=True)
            embed_too = total <= args.embed_up_to
            runs.append(
                {
                    "total_questions": total,
                    **bench_agqa_size(size_dir, total, args.params, params.sample.seed, embed_too),
                }
            )
            print(f"agqa {total:,} questions: prepare {runs[-1]['prepare']['wall_s']:.1f} s", flush=True)
    return {
        "command": shlex.join([sys.executable, *sys.argv]),
        "cwd": os.getcwd(),
        # the machine is shared: its load (1, 5, 15 min averages) before and after says how much
        "machine": {
            **machine_facts(),
            "niceness": os.nice(0),
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
        },
        "params": {name: dataclasses.asdict(getattr(params, name)) for name in ("prepare", "embed")},
        "sizes": runs,
    }


def print_agqa_table(report: dict[str, Any]) -> None:
    m = report["machine"]
    print(f"AGQA data benchmark, {m['cpu_model']} ({m['cpu_count']} CPUs), niceness {m['niceness']}, {m['date']}")
    rows: list[tuple[str, Callable[[dict], Any]]] = [
        ("questions (train + test)", lambda r: r["total_questions"]),
        ("videos (train + test)", lambda r: sum(r["videos"].values())),
        ("raw bytes", lambda r: sum(r["raw_bytes"].values())),
        ("questions kept", lambda r: sum(s["questions"] for s in r["prepare_stats"].values())),
        ("shard bytes", lambda r: r["shard_bytes"]),
    ]
    for stage in ("sample", "prepare", "embed"):
        rows += [
            (f"{stage} wall s", lambda r, s=stage: r[s]["wall_s"] if s in r else None),
            (f"{stage} questions/s", lambda r, s=stage: r[s]["questions_per_s"] if s in r else None),
            (f"{stage} CPU s (all processes)", lambda r, s=stage: r[s]["cpu_s"] if s in r else None),
            (f"{stage} peak RSS MiB, largest process", lambda r, s=stage: r[s]["max_rss_mib"] if s in r else None),
            (f"{stage} peak RSS MiB, process tree", lambda r, s=stage: r[s]["peak_tree_rss_mib"] if s in r else None),
        ]
    rows.append(("embed distinct texts", lambda r: r["embed_stats"]["distinct_texts"] if "embed_stats" in r else None))
    table = [(label, [cell(get(r)) for r in report["sizes"]]) for label, get in rows]
    width = max(len(label) for label, _ in table)
    columns = [max(len(values[i]) for _, values in table) for i in range(len(report["sizes"]))]
    for label, values in table:
        print(f"{label:<{width}}  " + "  ".join(f"{v:>{w}}" for v, w in zip(values, columns)))


def run_star(args: argparse.Namespace, params: Params) -> dict[str, Any]:
    base = split_sizes(params.sample, "star")
    scales = sorted({1, args.scale})
    with tempfile.TemporaryDirectory(prefix="bench-data-") as tmp:
        os.environ["DYGENC_CACHE_DIR"] = str(Path(tmp) / "cache")
        return {
            "command": shlex.join([sys.executable, *sys.argv]),
            "cwd": os.getcwd(),
            "machine": machine_facts(),
            "params": {name: dataclasses.asdict(getattr(params, name)) for name in ("sample", "prepare", "embed")},
            "encoder_load_s": encoder_load_seconds(params),
            "sizes": [
                bench_size(
                    Path(tmp) / f"x{scale}", params.sample.seed, {split: n * scale for split, n in base.items()}, params
                )
                for scale in scales
            ],
        }


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    params = load_params(args.params)
    if args.dataset == "star":
        report = run_star(args, params)
        write_json(args.out, report)  # a temporary file renamed over --out: never half written
        print_table(report)
    else:
        report = run_agqa(args, params)
        write_json(args.out, report)
        print_agqa_table(report)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
