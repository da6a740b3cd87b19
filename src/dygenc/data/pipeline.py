"""The ``prepare`` and ``embed`` stages: raw files -> deduplicated shards -> cached embeddings."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import torch

from dygenc.data.agqa import read_agqa
from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.episodes import read_episodes
from dygenc.data.graphs import DropCounts, Episode
from dygenc.data.shards import INDEX_FILE, iter_episodes, write_split
from dygenc.data.star import read_star
from dygenc.io import atomic_dir, write_json
from dygenc.params import EmbedParams, PrepareParams

Reader = Callable[[Path, str, DropCounts, "int | None"], Iterator[Episode]]
READERS: dict[str, Reader] = {"star": read_star, "agqa": read_agqa, "episodes": read_episodes}


def reader_for(dataset: str) -> Reader:
    if dataset not in READERS:
        raise ValueError(f"unknown dataset {dataset!r}; choose one of: {', '.join(READERS)}")
    return READERS[dataset]


def prepare(raw: str | Path, out: str | Path, params: PrepareParams, log: Callable[[str], None] = print) -> dict:
    """Reads every split, applies the preprocessing rules and writes one shard folder per split.

    Returns the statistics (also written to ``out/stats.json``): per split what was kept and what
    was dropped. ``out`` appears only when every split is complete.
    """
    read = reader_for(params.dataset)
    torch.manual_seed(params.seed)  # Laplacian PE signs are drawn at random
    stats: dict[str, dict] = {}
    with atomic_dir(out) as tmp:
        for split in params.splits:
            counts = DropCounts()
            cap = params.max_graphs if split in params.capped_splits else None
            index = write_split(
                read(Path(raw), split, counts, cap), tmp / split, split, params.lap_pe_k, params.episodes_per_shard
            )
            lengths = sorted(index.pop("question_graphs"))
            stats[split] = {
                "episodes": index["episodes"],
                "questions": index["questions"],
                "graphs": index["graphs"],
                "max_graphs_cap": cap,
                "graphs_per_question_median": lengths[len(lengths) // 2] if lengths else 0,
                **counts.to_json(),
            }
            log(
                f"prepare {split}: {index['episodes']} episodes, {index['questions']} questions, "
                f"{index['graphs']} graphs kept; dropped {counts.empty_frames} empty and "
                f"{counts.duplicate_frames} duplicate frames of {counts.frames_seen} question frames, "
                f"{counts.questions_over_cap} questions over the cap of {cap}, "
                f"{counts.questions_without_frames} without frames, {counts.records_skipped} records skipped"
            )
        write_json(tmp / "stats.json", stats)
    return stats


def split_dirs(shards: str | Path) -> list[Path]:
    shards = Path(shards)
    if (shards / INDEX_FILE).is_file():
        return [shards]
    dirs = sorted(p for p in shards.iterdir() if (p / INDEX_FILE).is_file()) if shards.is_dir() else []
    if not dirs:
        raise FileNotFoundError(f"{shards} holds no prepared split (a folder with {INDEX_FILE}); run `dygenc prepare`")
    return dirs


def episode_texts(episode: Episode) -> tuple[list[str], list[str]]:
    """(label occurrences, question-side strings) of an episode: node and edge labels, and the
    questions, answers and choices."""
    labels = [label for f in episode.frames for label in f.graph.nodes]
    labels += [label for f in episode.frames for _, _, label in f.graph.edges]
    questions = []
    for q in episode.questions:
        questions.append(q.question)
        questions += [q.answer] if q.answer else []
        questions += q.choices
    return labels, questions


def embed(shards: str | Path, out: str | Path, params: EmbedParams, log: Callable[[str], None] = print) -> dict:
    """Embeds every distinct label, question, answer and choice of every split once (through the
    cache) and writes the :class:`LabelTable` the model reads."""
    occurrences = 0
    labels_seen: set[str] = set()
    texts: dict[str, None] = {}
    for split_dir in split_dirs(shards):
        for episode, _ in iter_episodes(split_dir):
            labels, questions = episode_texts(episode)
            occurrences += len(labels)
            labels_seen.update(labels)
            texts.update(dict.fromkeys(labels))
            texts.update(dict.fromkeys(questions))
    ordered = sorted(texts)
    embedder = Embedder(params.encoder, params.cache_dir, params.batch_size)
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
    }
    LabelTable(params.encoder, ordered, vectors).save(out)
    log(
        f"embed: {len(labels_seen)} distinct labels for {occurrences} label occurrences, "
        f"{stats['distinct_texts']} distinct strings with questions and answers; "
        f"encoded {stats['texts_encoded']} in {stats['encoder_calls']} encoder calls, {stats['cache_hits']} from the cache"
    )
    return stats
