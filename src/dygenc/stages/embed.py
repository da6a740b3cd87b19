"""The ``embed`` stage: every distinct label, question, answer and choice of every split embedded
once, through an SQLite cache keyed by (encoder, text) that later runs and other datasets reuse."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.renaming import draw_rename_words
from dygenc.data.shards import episode_texts, iter_episodes, split_dirs, train_split
from dygenc.io import write_json
from dygenc.params import EmbedParams, Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--metrics", type=Path)


def main(args: argparse.Namespace, params: Params) -> None:
    stats = run(args.shards, args.out, params.embed)
    if args.metrics:
        write_json(args.metrics, stats)


def run(shards: str | Path, out: str | Path, params: EmbedParams, log: Callable[[str], None] = print) -> dict:
    """Embeds every distinct label, question, answer and choice of every split once (through the
    cache), and ``embed.rename_words`` words for label renaming that the training split never uses,
    and writes the :class:`LabelTable` the model reads."""
    occurrences = 0
    labels_seen: set[str] = set()
    texts: dict[str, None] = {}
    training_texts: dict[str, None] = {}
    for split_dir in split_dirs(shards):
        for episode, _ in iter_episodes(split_dir):
            labels, questions = episode_texts(episode)
            occurrences += len(labels)
            labels_seen.update(labels)
            texts.update(dict.fromkeys(labels))
            texts.update(dict.fromkeys(questions))
            if split_dir == Path(train_split(shards)):
                training_texts.update(dict.fromkeys(labels + questions))
    embedder = Embedder(params.encoder, params.dtype, params.cache_dir, params.batch_size)
    rename_words = (
        draw_rename_words(embedder.encoder.model.tokenizer.get_vocab(), training_texts, params.rename_words)
        if params.rename_words
        else []
    )
    ordered = sorted(texts.keys() | set(rename_words))
    vectors = embedder.embed(ordered)
    stats = {
        "encoder": params.encoder,
        "distinct_texts": len(ordered),
        "label_occurrences": occurrences,
        "distinct_labels": len(labels_seen),
        "encoder_calls": embedder.encoder_calls,
        "texts_encoded": embedder.texts_encoded,
        "cache_hits": len(ordered) - embedder.texts_encoded,
        "dim": int(vectors.shape[1]) if len(ordered) else 0,
        **({"rename_words": len(rename_words)} if params.rename_words else {}),
    }
    LabelTable(params.encoder, ordered, vectors, params.dtype, rename_words).save(out)
    log(
        f"embed: {len(labels_seen)} distinct labels for {occurrences} label occurrences, "
        f"{stats['distinct_texts']} distinct strings with questions and answers; "
        f"encoded {stats['texts_encoded']} in {stats['encoder_calls']} encoder calls, {stats['cache_hits']} from the cache"
    )
    return stats
