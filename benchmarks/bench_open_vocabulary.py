"""Benchmark of the open-vocabulary mechanisms' data-side cost: embedding the rename word list once,
and collating training batches with and without label renaming (whose renamed questions, answers and
choices are embedded on the fly) and with the retrieved subgraph as text (one PCST per question).

It reads prepared shards and their embeddings (default ``artifacts/``, written by ``make demo``) and
an empty embedding cache of its own, so the encoder's work is counted cold. Figures are printed and
written as JSON to ``--out``.

Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/bench_open_vocabulary.py [--words 5000] [--batches 10] [--out benchmarks/results/open_vocabulary.json]
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from dygenc.data.batch import Collator
from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.prompts import PromptBuilder
from dygenc.data.renaming import LabelRenamer, draw_rename_words
from dygenc.data.shards import QuestionStream
from dygenc.io import write_json
from dygenc.model.llm import load_llm
from dygenc.params import load_params


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")
    parser.add_argument("--words", type=int, default=5000, help="rename words to embed (embed.rename_words)")
    parser.add_argument("--batches", type=int, default=10, help="training batches to collate per setting")
    parser.add_argument("--out", default="benchmarks/results/open_vocabulary.json")
    args = parser.parse_args()
    params = load_params(args.params)
    table = LabelTable.load(args.embeddings)
    batch_size = params.train.micro_batch_size
    samples = list(itertools.islice(QuestionStream(f"{args.shards}/train"), args.batches * batch_size))
    _, tokenizer = load_llm(params.model.llm, "auto")
    prompts = PromptBuilder(tokenizer, params.model.system_prompt)

    with tempfile.TemporaryDirectory() as cache:
        embedder = Embedder(table.encoder, table.dtype, cache, params.embed.batch_size)
        words = draw_rename_words(embedder.encoder.model.tokenizer.get_vocab(), table.texts, args.words)
        start = time.perf_counter()
        vectors = embedder.embed(words)
        embed_seconds = time.perf_counter() - start
        texts, matrix = [*table.texts, *words], np.concatenate([table.vectors.numpy(), vectors])
        table = LabelTable(table.encoder, texts, matrix, table.dtype, words)

        hybrid = replace(params.model, subgraph_text=replace(params.model.subgraph_text, enabled=True))
        settings = {
            "paper": Collator(table, params.model, params.runtime.max_graphs, prompts, ("answer",)),
            "renaming 0.5": Collator(
                table,
                params.model,
                params.runtime.max_graphs,
                prompts,
                ("answer",),
                rename=LabelRenamer(words, 0.5),
                embedder=embedder,
            ),
            "subgraph text": Collator(table, hybrid, params.runtime.max_graphs, prompts, ("answer",)),
        }
        results = []
        for name, collate in settings.items():
            np.random.seed(0)
            encoded = embedder.texts_encoded
            start = time.perf_counter()
            for i in range(0, len(samples), batch_size):
                collate(samples[i : i + batch_size])
            seconds = time.perf_counter() - start
            n = -(-len(samples) // batch_size)
            results.append(
                {
                    "setting": name,
                    "batches": n,
                    "ms_per_batch": seconds / n * 1000,
                    "strings_encoded": embedder.texts_encoded - encoded,
                }
            )
    report = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()},
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "encoder": table.encoder,
        "dtype": table.dtype,
        "rename_words": len(words),
        "rename_words_embed_s": embed_seconds,
        "batch_size": batch_size,
        "collate": results,
    }
    print(f"embedding {len(words)} rename words (cold cache): {embed_seconds:.1f} s")
    print(f"{'setting':<16} {'ms / batch':>10} {'strings encoded':>16}")
    for r in results:
        print(f"{r['setting']:<16} {r['ms_per_batch']:>10.0f} {r['strings_encoded']:>16}")
    write_json(args.out, report)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
