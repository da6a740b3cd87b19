"""The ``prepare`` stage: raw STAR / AGQA / episode files -> deduplicated WebDataset shards, one
folder per split, and statistics of what preprocessing dropped.

``--raw`` holds one dataset (``prepare.dataset``, ``prepare.splits``) and may hold more in folders of
its own (``prepare.also``); a split fed by several datasets takes their episodes in turn, so every
part of it mixes them."""

from __future__ import annotations

import argparse
import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch

from dygenc.data.graphs import DropCounts, Episode
from dygenc.data.readers import READERS
from dygenc.data.shards import SplitWriter
from dygenc.errors import ParamsError
from dygenc.io import atomic_dir, write_json
from dygenc.params import Params, PrepareParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", type=Path, required=True, help="raw data folder (or one episodes .jsonl file)")
    parser.add_argument("--out", type=Path, required=True, help="shard folder to write (one sub-folder per split)")
    parser.add_argument("--metrics", type=Path, help="also write the statistics to this JSON file")


def main(args: argparse.Namespace, params: Params) -> None:
    stats = run(args.raw, args.out, params.prepare)
    if args.metrics:
        write_json(args.metrics, stats)


def video_share(episode_id: str, seed: int) -> float:
    """A number in [0, 1) fixed by the episode's video (STAR names a video's further episodes
    ``video#n``) and the seed: the same video always falls on the same side of a split."""
    video = episode_id.split("#", 1)[0]
    return int(hashlib.sha256(f"{seed}/{video}".encode()).hexdigest()[:12], 16) / 16**12


def sources(splits: dict[str, str], params: PrepareParams, where: str = "prepare.splits") -> dict[str, list[str]]:
    """Raw split -> the output splits it feeds. Two outputs may share one raw split only as ``train``
    and ``val``: ``val`` then takes a video-level share (``val_fraction``) of it."""
    by_raw: dict[str, list[str]] = {}
    for output, raw in splits.items():
        by_raw.setdefault(raw, []).append(output)
    for raw, outputs in by_raw.items():
        if len(outputs) > 1 and sorted(outputs) != ["train", "val"]:
            raise ParamsError(f"{where}: {outputs} all read raw split {raw!r}; only train and val may share one")
        if len(outputs) > 1 and not 0 < params.val_fraction < 1:
            raise ParamsError(f"prepare.val_fraction={params.val_fraction} must be in (0, 1) to split {raw!r}")
        caps = {params.max_graphs if o in params.capped_splits else None for o in outputs}
        if len(caps) > 1:
            raise ParamsError(f"prepare.capped_splits: {outputs} read one raw split, so all or none of them are capped")
    return by_raw


@dataclass
class Stream:
    """One raw split of one dataset, being read, and the output splits it feeds."""

    name: str  # "train" for --raw's own dataset, "agqa/train" for one in a folder
    dataset: str
    outputs: list[str]
    cap: int | None
    episodes: Iterator[Episode]
    counts: DropCounts = field(default_factory=DropCounts)


def streams(raw: Path, params: PrepareParams) -> list[Stream]:
    """Every raw split to read: ``--raw``'s own dataset's, then each of ``prepare.also`` (a folder
    under ``--raw``)."""
    datasets = {"": (raw, params.dataset, params.splits, "prepare")}
    for folder, extra in params.also.items():
        datasets[folder] = (raw / folder, extra.dataset, extra.splits, f"prepare.also.{folder}")
    out = []
    for folder, (path, dataset, splits, key) in datasets.items():
        if dataset not in READERS:
            raise ParamsError(f"{key}.dataset={dataset!r} is not valid; choose one of: {', '.join(READERS)}")
        if folder and not path.is_dir():
            raise FileNotFoundError(f"{key}: no folder {path} for dataset {folder!r}")
        for raw_split, outputs in sources(splits, params, f"{key}.splits").items():
            cap = params.max_graphs if outputs[0] in params.capped_splits else None
            counts = DropCounts()
            name = f"{folder}/{raw_split}" if folder else raw_split
            out.append(Stream(name, dataset, outputs, cap, READERS[dataset](path, raw_split, counts, cap), counts))
    return out


def interleaved(live: list[Stream]) -> Iterator[tuple[Stream, Episode]]:
    """One episode of each stream in turn until all are read."""
    live = list(live)
    while live:
        for stream in list(live):
            episode = next(stream.episodes, None)
            if episode is None:
                live.remove(stream)
            else:
                yield stream, episode


def run(raw: str | Path, out: str | Path, params: PrepareParams, log: Callable[[str], None] = print) -> dict:
    """Reads every raw split once, applies the preprocessing rules and writes one shard folder per
    output split (``prepare.splits`` and each ``prepare.also`` dataset's: output -> raw split).

    Returns the statistics (also written to ``out/stats.json``): per output split what was kept, and
    what preprocessing dropped from the raw splits it came from. ``out`` appears only when every split
    is complete.
    """
    torch.manual_seed(params.seed)  # Laplacian PE signs are drawn at random
    reading = streams(Path(raw), params)
    feeds: dict[str, list[Stream]] = {}
    for stream in reading:
        for output in stream.outputs:
            feeds.setdefault(output, []).append(stream)
    for output, fed in feeds.items():
        if len({s.cap for s in fed}) > 1:
            raise ParamsError(f"prepare.capped_splits: {output} is fed by {[s.name for s in fed]}, capped and not")
    stats: dict[str, dict] = {}
    with atomic_dir(out) as tmp:
        writers = {
            output: SplitWriter(
                tmp / output,
                output,
                params.lap_pe_k,
                params.episodes_per_shard,
                "+".join(dict.fromkeys(s.dataset for s in fed)),
            )
            for output, fed in feeds.items()
        }
        seen: dict[str, dict[str, str]] = {output: {} for output in feeds}
        for stream, episode in interleaved(reading):
            outputs = stream.outputs
            held_out = len(outputs) > 1 and video_share(episode.episode_id, params.seed) < params.val_fraction
            output = "val" if held_out else outputs[0] if len(outputs) == 1 else "train"
            first = seen[output].setdefault(episode.episode_id, stream.name)
            if first != stream.name:
                raise ValueError(f"prepare: episode {episode.episode_id!r} of {stream.name} is also in {first}")
            writers[output].add(episode)
        for output, writer in writers.items():
            index = writer.close()
            counts = DropCounts()
            for stream in feeds[output]:
                counts.add(stream.counts)
            lengths = sorted(index.pop("question_graphs"))
            stats[output] = {
                "source": " + ".join(s.name for s in feeds[output]),
                "episodes": index["episodes"],
                "questions": index["questions"],
                "graphs": index["graphs"],
                "max_graphs_cap": feeds[output][0].cap,
                "graphs_per_question_median": lengths[len(lengths) // 2] if lengths else 0,
                **counts.to_json(),
            }
            log(
                f"prepare {output} (from {stats[output]['source']}): {index['episodes']} episodes, "
                f"{index['questions']} questions, {index['graphs']} graphs kept"
            )
        for stream in reading:
            c = stream.counts
            log(
                f"prepare {stream.name}: dropped {c.empty_frames} empty and {c.duplicate_frames} duplicate frames of "
                f"{c.frames_seen} question frames, {c.questions_over_cap} questions over the cap of {stream.cap}, "
                f"{c.questions_without_frames} without frames, {c.records_skipped} records skipped"
            )
        write_json(tmp / "stats.json", stats)
    return stats
