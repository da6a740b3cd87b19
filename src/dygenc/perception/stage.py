"""``dygenc perceive``: recordings -> one episode each (episode JSONL) + a provenance file.

Each input (a video, a frame folder or a captions JSONL file) becomes one episode whose frames are
the key frames with at least one kept triplet, at their times in seconds. Frames without triplets
are not written (prepare and ``dygenc answer`` would drop them anyway); with
``perceive.keep_changed_only`` neither is a frame whose graph equals the previous written one, which
shortens the file but changes nothing the model sees, since prepare and ``dygenc answer`` drop
consecutive duplicates themselves (keeping the first frame's time). The provenance file tells, per
key frame, the caption, the raw model output, the triplets kept and dropped and why, and what was
mapped to the vocabulary.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from dygenc.data.embeddings import Embedder
from dygenc.data.episodes import iter_episode_records, parse_episode
from dygenc.errors import DataError
from dygenc.io import atomic_file, default_cache_dir, write_json
from dygenc.params import Params
from dygenc.perception.client import ResponseCache, ServerError
from dygenc.perception.methods import FrameResult, Perceiver
from dygenc.perception.sources import input_kind, read_keyframes
from dygenc.perception.triplets import frame_graph, remap
from dygenc.perception.vocabulary import Vocabulary

STATUSES = ("ok", "no_triplets", "invalid_output", "request_failed")


def episode_id_for(path: Path) -> str:
    """``kitchen.mp4`` -> ``kitchen``; ``kitchen.captions.jsonl`` -> ``kitchen``; a folder: its name."""
    name = path.name if path.is_dir() else path.stem
    return name.removesuffix(".captions")


def read_questions(path: Path, episode_ids: list[str]) -> dict[str, list[dict]]:
    """Questions per episode from a JSONL file: ``{"question": ..., "answer": ..., "type": ...,
    "choices": [...], "episode_id": ...}`` per line; a line without ``episode_id`` is asked of every
    episode (the paper's template questions)."""
    out: dict[str, list[dict]] = {e: [] for e in episode_ids}
    for obj, where in iter_episode_records(path):
        if not isinstance(obj, dict) or not isinstance(obj.get("question"), str):
            raise DataError(f"{where}: each line needs a 'question' string")
        target = obj.pop("episode_id", None)
        if target is not None and str(target) not in out:
            raise DataError(f"{where}: episode_id {target!r} is none of the inputs' episodes ({', '.join(out)})")
        for episode_id in [str(target)] if target is not None else episode_ids:
            out[episode_id].append(obj)
    return out


def _map_vocabulary(
    results: list[FrameResult], vocabulary: Vocabulary, embedder: Embedder, min_similarity: float
) -> dict:
    """Maps every kept label of one recording in place; returns the mapping for the provenance."""
    objects = list(dict.fromkeys(t.target for r in results for t in r.triplets.kept))
    relations = list(dict.fromkeys(t.relation for r in results for t in r.triplets.kept))
    mapped = {
        "objects": vocabulary.map_all("objects", objects, embedder, min_similarity),
        "relations": vocabulary.map_all("relations", relations, embedder, min_similarity),
    }
    for r in results:
        remap(r.triplets, lambda o: mapped["objects"][o].to, lambda rel: mapped["relations"][rel].to)
    return {kind: {label: m.to_json() for label, m in table.items()} for kind, table in mapped.items()}


def _run_frames(perceiver: Perceiver, frames: list, concurrency: int) -> list[FrameResult]:
    """Every key frame through the method, ``concurrency`` at a time, in time order; a
    :class:`ServerError` cancels the frames not started yet."""
    with ThreadPoolExecutor(max_workers=concurrency) as pool:
        futures = [pool.submit(perceiver.frame, f) for f in frames]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _episode_frames(results: list[FrameResult], keep_changed_only: bool) -> tuple[list[dict], list[str | None]]:
    """The frames to write, and per result why it is not written (None: written)."""
    frames, why, previous = [], [], None
    for r in results:
        graph = frame_graph(r.triplets.kept)
        if not graph["nodes"]:
            why.append("no triplet kept")
        elif keep_changed_only and graph == previous:
            why.append("graph unchanged (perceive.keep_changed_only)")
        else:
            frames.append({"frame_id": r.frame.frame_id, "t": r.frame.t, **graph})
            why.append(None)
            previous = graph
    return frames, why


def episode_ids(inputs: list[Path], episode_id: str | None) -> list[str]:
    """One distinct episode id per input: ``episode_id`` for a single one, else each file's stem."""
    if not inputs:
        raise DataError("perceive: no input given")
    if episode_id is not None and len(inputs) > 1:
        raise DataError("--episode-id names one episode, but several inputs were given")
    ids = [episode_id] if episode_id is not None else [episode_id_for(p) for p in inputs]
    if len(set(ids)) != len(ids):
        raise DataError(f"two inputs give the same episode id: {ids}")
    return ids


@dataclasses.dataclass
class Recording:
    """One input perceived: its provenance record and, where a frame kept a triplet, its episode."""

    record: dict
    episode: dict | None
    every_request_failed: str | None  # why, where no request went through


def perceive_recording(
    path: Path,
    kind: str,
    episode_id: str,
    perceiver: Perceiver,
    params: Params,
    mapper: Callable[[list[FrameResult]], dict] | None,
    log: Callable[[str], None],
) -> Recording:
    """Key frames -> the method's triplets -> (mapped to the vocabulary) -> the episode's frames."""
    cfg = params.perceive
    keyframes = read_keyframes(path, cfg.interval_s, cfg.image_max_side, cfg.frame_rate)
    log(f"perceive: {path} ({kind}): {len(keyframes)} key frames, method {cfg.method}")
    results = _run_frames(perceiver, keyframes, cfg.concurrency)
    counts = {s: sum(r.status == s for r in results) for s in STATUSES}
    failed = (
        f"{path}: every request failed; the first: {results[0].error}"
        if counts["request_failed"] == len(results)
        else None
    )
    mapping = mapper(results) if mapper else None
    frames, why = _episode_frames(results, cfg.keep_changed_only)
    record = {
        "episode_id": episode_id,
        "source": str(path),
        "kind": kind,
        "key_frames": len(results),
        "frames_written": len(frames),
        "status_counts": counts,
        **({"vocabulary_mapping": mapping} if mapping is not None else {}),
        "frames": [
            {**r.provenance(), "written": w is None, **({"not_written": w} if w else {})} for r, w in zip(results, why)
        ],
    }
    if frames:
        log(
            f"perceive: {episode_id}: {len(frames)} frames written; " + ", ".join(f"{k} {v}" for k, v in counts.items())
        )
    return Recording(record, {"episode_id": episode_id, "frames": frames} if frames else None, failed)


def _totals(records: list[dict], perceiver: Perceiver, episodes: int, seconds: float) -> dict:
    clients = perceiver.clients.items()
    return {
        "episodes": episodes,
        "key_frames": sum(r["key_frames"] for r in records),
        "frames_written": sum(r["frames_written"] for r in records),
        **{s: sum(r["status_counts"][s] for r in records) for s in STATUSES},
        "triplets_kept": sum(len(f["kept"]) for r in records for f in r["frames"]),
        "triplets_dropped": sum(len(f["dropped"]) for r in records for f in r["frames"]),
        "invalid_output_retries": perceiver.invalid_retries,
        "requests": {n: c.requests for n, c in clients},
        "request_retries": {n: c.retries for n, c in clients},
        "cache_hits": {n: c.cache_hits for n, c in clients},
        "seconds": round(seconds, 2),
    }


def perceive(
    inputs: list[Path],
    out: Path,
    params: Params,
    provenance: Path | None = None,
    questions: Path | None = None,
    episode_id: str | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Writes one episode per input to ``out`` (JSONL) and the provenance JSON; returns the totals.

    Raises :class:`DataError` for bad inputs and for a recording of which no key frame gave a triplet
    (the provenance file is written first, to show why), :class:`ServerError` when the model server
    cannot be used at all.
    """
    cfg = params.perceive
    started = time.perf_counter()
    ids = episode_ids(inputs, episode_id)
    kinds = [input_kind(p) for p in inputs]
    if cfg.method == "vlm" and "captions" in kinds:
        path = inputs[kinds.index("captions")]
        raise DataError(
            f"{path}: perceive.method=vlm reads images, a captions file has none; use caption_llm "
            "or caption_factual for captions"
        )
    asked = read_questions(questions, ids) if questions is not None else {}
    mapper = None
    if cfg.vocabulary:
        vocabulary = Vocabulary.load(cfg.vocabulary)
        embedder = Embedder(params.embed.encoder, params.embed.dtype, params.embed.cache_dir)
        mapper = functools.partial(
            _map_vocabulary, vocabulary=vocabulary, embedder=embedder, min_similarity=cfg.min_similarity
        )
    cache = ResponseCache(Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir() / "perception")
    perceiver = Perceiver(cfg, cache, images=any(k != "captions" for k in kinds))
    provenance = provenance or out.with_name(out.name.removesuffix(".jsonl") + ".provenance.json")
    recordings = [perceive_recording(p, k, e, perceiver, params, mapper, log) for p, k, e in zip(inputs, kinds, ids)]
    episodes = []
    for recording in recordings:
        if recording.episode is not None:
            eid = recording.episode["episode_id"]
            episode = {**recording.episode, **({"qa": asked[eid]} if asked.get(eid) else {})}
            parse_episode(episode, f"{out}: episode {eid}")  # what `dygenc answer` and prepare will accept
            episodes.append(episode)
    records = [r.record for r in recordings]
    totals = _totals(records, perceiver, len(episodes), time.perf_counter() - started)
    formats = {n: {"used": c.response_format, "refused": c.format_refusals} for n, c in perceiver.clients.items()}
    write_json(
        provenance,
        {
            "method": cfg.method,
            "params": dataclasses.asdict(cfg),
            "structured_output": formats,
            "totals": totals,
            "episodes": records,
        },
    )
    failed = [r.every_request_failed for r in recordings if r.every_request_failed]
    if failed:
        raise ServerError("; ".join(failed) + f" (provenance in {provenance})")
    empty = [r.record["source"] for r in recordings if r.episode is None]
    if empty:
        raise DataError(
            f"no key frame of {', '.join(empty)} gave a triplet; see {provenance} for each frame's "
            "model output and why its triplets were dropped"
        )
    with atomic_file(out) as handle:
        for episode in episodes:
            handle.write(json.dumps(episode) + "\n")
    log(
        f"perceive: wrote {len(episodes)} episodes to {out} and the provenance to {provenance}; requests "
        f"{sum(totals['requests'].values())}, cache hits {sum(totals['cache_hits'].values())}"
    )
    return totals
