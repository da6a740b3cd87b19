"""Benchmark of answering: latency per question at batch 1 (p50 / p95) and batched throughput,
through the Python API and through the served model, for the reference decoding path (the adapter
beside the LLM, Hugging Face ``generate``), each lever of the fast path alone and the fast path
itself (LoRA merged at load, a plain greedy loop over the KV cache that verifies a trie of drafts:
the episode's labels and the phrases of the training answers), all in one run so that their
ratios hold on a shared, noisy machine. The levers are arguments of
:class:`~dygenc.answering.Answerer`; answering always takes the fast path.

It answers questions of a split of the shards with a trained model folder (default
``artifacts/model``, written by ``make demo``), through the same path as ``dygenc answer`` (label
embedding through the cache, Laplacian PE, greedy decoding). The served rows start ``dygenc serve``
(``mlflow models serve``) on a pyfunc model folder written from the same model and time sequential
HTTP requests to it, warm. Figures are printed and written as JSON to ``--out``.

Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/bench_answer.py [--questions 40] [--batch 32] [--out benchmarks/results/answer.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from provenance import provenance

from dygenc.answering import Answerer, AnswerSettings
from dygenc.data.episodes import episode_record
from dygenc.data.shards import iter_episodes
from dygenc.io import write_json
from dygenc.params import load_params
from dygenc.registry import save_pyfunc

# (name, merge_lora, greedy_loop, drafts, attention, phrases): the reference, each lever alone,
# the drafts without the phrases of the training answers, and the fast path
PATHS = [
    ("reference", False, False, False, "eager", True),
    ("merged LoRA", True, False, False, "eager", True),
    ("greedy loop", False, True, False, "eager", True),
    ("merged + loop", True, True, False, "eager", True),
    ("merged + loop + label drafts", True, True, True, "eager", False),
    ("merged + loop + drafts", True, True, True, "eager", True),
    ("merged + loop + drafts, sdpa", True, True, True, "sdpa", True),
]


def questions(shards: Path, split: str, limit: int) -> list[tuple[dict, str]]:
    """(episode object, question) pairs in the robot's episode format."""
    pairs = []
    for episode, _ in iter_episodes(shards / split):
        record = episode_record(episode)
        for qa in record["qa"]:
            pairs.append((record, qa["question"]))
            if len(pairs) == limit:
                return pairs
    return pairs


def by_episode(pairs, batch: int) -> list[tuple[dict, list[str]]]:
    """Questions about one episode in chunks of at most ``batch``: what goes through the model together."""
    grouped: dict[str, tuple[dict, list[str]]] = {}
    for episode, question in pairs:
        grouped.setdefault(episode["episode_id"], (episode, []))[1].append(question)
    return [(e, asked[i : i + batch]) for e, asked in grouped.values() for i in range(0, len(asked), batch)]


def timed(call, pairs, batch: int, forwards=None) -> tuple[dict, list[list[str]]]:
    """Latency of ``call(episode, questions)`` at batch 1 and throughput batched, and the answers;
    with ``forwards`` (a list the LLM's decoder appends to on each forward), the forwards per answer."""
    call(pairs[0][0], [pairs[0][1]])  # warm-up
    latencies, answers, counts = [], [], []
    for episode, question in pairs:
        before = len(forwards) if forwards is not None else 0
        start = time.perf_counter()
        answers.append(call(episode, [question]))
        latencies.append(time.perf_counter() - start)
        counts.append(len(forwards) - before if forwards is not None else 0)
    start = time.perf_counter()
    answered = sum(len(call(episode, asked)) for episode, asked in by_episode(pairs, batch))
    return {
        "latency_p50_ms": float(np.percentile(latencies, 50) * 1000),
        "latency_p95_ms": float(np.percentile(latencies, 95) * 1000),
        "batch1_questions_per_s": len(latencies) / sum(latencies),
        "batched_questions_per_s": answered / (time.perf_counter() - start),
        "questions": len(pairs),
        **({"llm_forwards": dict(sorted(Counter(counts).items()))} if forwards is not None else {}),
    }, [[a["answer"] for a in row] for row in answers]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def served(model_dir: str, params: str, settings: AnswerSettings, workers: int, pairs, batch: int):
    """Serves the model with ``settings`` through ``dygenc serve`` and times sequential requests."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "pyfunc"
        save_pyfunc(folder, model_dir, settings)
        port = free_port()
        command = [Path(sys.executable).parent / "dygenc", "--params", params, "serve", "--model", str(folder)]
        command += ["--port", str(port), "--workers", str(workers)]
        server = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            url = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + 300
            while True:
                try:
                    urllib.request.urlopen(url + "/ping", timeout=5)
                    break
                except OSError:
                    if server.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(f"`{' '.join(map(str, command))}` did not start serving") from None
                    time.sleep(1)

            def call(episode: dict, asked: list[str]) -> list[dict]:
                body = json.dumps({"dataframe_records": [{"episode": episode, "question": q} for q in asked]})
                request = urllib.request.Request(
                    url + "/invocations", body.encode(), {"Content-Type": "application/json"}
                )
                with urllib.request.urlopen(request, timeout=60) as response:
                    return json.load(response)["predictions"]

            return timed(call, pairs, batch)
        finally:
            server.terminate()
            server.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml", help="the settings evaluation answers with")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--split", default="val")
    parser.add_argument("--questions", type=int, default=40)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()], help="torch threads")
    parser.add_argument("--serve-workers", type=int, nargs="+", default=[1], help="workers of the served fast path")
    parser.add_argument("--out", default="benchmarks/results/answer.json")
    args = parser.parse_args()
    params = load_params(args.params)
    base = AnswerSettings.from_params(params)
    pairs = questions(Path(args.shards), args.split, args.questions)
    load = os.getloadavg()[0]
    rows, reference = [], None
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name, merge, loop, drafts, attention, phrases in PATHS:
            settings = dataclasses.replace(base, attn_implementation=attention)
            answerer = Answerer(args.model, settings, merge_lora=merge, greedy_loop=loop, drafts=drafts)
            if drafts and not phrases:  # the labels and choices alone
                answerer.draft_phrases = []
            answer = functools.partial(answerer.answer_episode, retrieval=False)
            forwards: list[int] = []
            llm = answerer.model.llm
            llm = llm.get_base_model() if hasattr(llm, "get_base_model") else llm  # the adapter's model
            llm.get_decoder().register_forward_hook(lambda *_, seen=forwards: seen.append(1))
            if reference is None:  # fill the embedding cache first: every path then reads the same vectors
                for episode, question in pairs:
                    answer(episode, [question])
            figures, answers = timed(answer, pairs, args.batch, forwards)
            reference = answers if reference is None else reference
            print(f"api {name}, {threads} threads: p50 {figures['latency_p50_ms']:.0f} ms", flush=True)
            rows.append(
                {"via": "api", "path": name, "threads": threads, **figures, "same_answers": answers == reference}
            )
    torch.set_num_threads(args.threads[0])
    for workers in args.serve_workers:  # what serving answers with: the fast path
        figures, answers = served(args.model, args.params, base, workers, pairs, args.batch)
        print(f"serve, {workers} workers: p50 {figures['latency_p50_ms']:.0f} ms", flush=True)
        path = "merged + loop + drafts (what serving runs)"
        rows.append({"via": "serve", "path": path, "workers": workers, **figures, "same_answers": answers == reference})
    ref = next(r for r in rows if r["via"] == "api" and r["path"] == "reference")
    for row in rows:  # against the reference path through the API, in the same run
        row["p50_speedup"] = ref["latency_p50_ms"] / row["latency_p50_ms"]
    report = {
        **provenance(load),
        "model": args.model,
        "llm": params.model.llm,
        "rows": rows,
    }
    print(
        f"{'via':<6} {'path':<38} {'thr/w':>5} {'p50 ms':>7} {'p95 ms':>7} {'q/s b1':>7} {'q/s bat':>8} {'x p50':>6} same  LLM forwards: answers"
    )
    for r in rows:
        print(
            f"{r['via']:<6} {r['path']:<38} {r.get('threads', r.get('workers')):>5} {r['latency_p50_ms']:>7.0f} "
            f"{r['latency_p95_ms']:>7.0f} {r['batch1_questions_per_s']:>7.2f} {r['batched_questions_per_s']:>8.2f} "
            f"{r['p50_speedup']:>6.2f} {r['same_answers']!s:<5} {r.get('llm_forwards', '')}"
        )
    print(f"load average (1 min): {load:.1f} at the start, {report['load_average_1min']['end']:.1f} at the end")
    write_json(args.out, report)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
