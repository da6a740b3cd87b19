"""The episode JSONL format, the robot's own and what ``dygenc answer`` reads: its reader and writer.

One JSON object per line::

    {"episode_id": "...",
     "frames": [{"t": 0.0, "nodes": [{"id": "p", "label": "person"}, ...],
                 "edges": [{"source": "p", "target": "f", "label": "open"}, ...]}, ...],
     "qa": [{"question": "...", "answer": "...", "type": "...", "choices": [...],
             "categories": {"semantic": ["object"], ...}}]}

``t`` is any increasing number; ``qa`` may be absent and ``answer``/``type``/``choices`` are optional,
as are ``categories`` (group -> names, e.g. AGQA's reasoning categories: evaluation reports each).
A frame may carry its own ``frame_id``; otherwise its position in the file is used.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

from dygenc.data.graphs import (
    DropCounts,
    Episode,
    Frame,
    GraphBuilder,
    Question,
    assemble_episode,
    normalize_answer,
    normalize_times,
)
from dygenc.errors import DataError
from dygenc.io import load_json


def parse_episode(obj: object, where: str) -> tuple[str, list[Frame], list[Question]]:
    """Validates one episode object; every error names ``where``, the frame / node / edge / qa index
    and the offending field. Ids, labels and texts must be JSON strings: nothing is coerced."""
    if not isinstance(obj, dict):
        raise DataError(f"{where}: an episode must be a JSON object")
    for name in ("episode_id", "frames"):
        if name not in obj:
            raise DataError(f"{where}: missing field {name!r}")
    episode_id = _string(obj, "episode_id", where)
    raw_frames = obj["frames"]
    if not isinstance(raw_frames, list) or not raw_frames:
        raise DataError(f"{where}: episode {episode_id} has no frames")
    frames = []
    previous_t = None
    for i, raw in enumerate(raw_frames):
        fwhere = f"{where}: episode {episode_id} frame {i}"
        if not isinstance(raw, dict):
            raise DataError(f"{fwhere}: a frame must be a JSON object")
        t = raw.get("t")
        if isinstance(t, bool) or not isinstance(t, (int, float)):
            raise DataError(f"{fwhere}: field 't' must be a number, got {t!r}")
        if previous_t is not None and t <= previous_t:
            raise DataError(f"{fwhere}: 't' must increase (got {t} after {previous_t})")
        previous_t = t
        builder = GraphBuilder()
        for j, node in enumerate(_list(raw, "nodes", fwhere)):
            nwhere = f"{fwhere} node {j}"
            if not isinstance(node, dict) or "id" not in node or "label" not in node:
                raise DataError(f"{nwhere}: every node needs 'id' and 'label', got {node!r}")
            builder.add_node(_string(node, "id", nwhere), _string(node, "label", nwhere))
        for j, edge in enumerate(_list(raw, "edges", fwhere)):
            ewhere = f"{fwhere} edge {j}"
            if not isinstance(edge, dict) or not {"source", "target", "label"} <= edge.keys():
                raise DataError(f"{ewhere}: every edge needs 'source', 'target' and 'label', got {edge!r}")
            source, target, label = (_string(edge, name, ewhere) for name in ("source", "target", "label"))
            try:
                builder.add_edge(source, target, label)
            except DataError as err:
                raise DataError(f"{ewhere}: {err}") from None
        frame_id = _string(raw, "frame_id", fwhere) if "frame_id" in raw else str(i)
        frames.append(Frame(frame_id, float(t), builder.build()))
    questions = []
    qa = obj.get("qa") or []
    if not isinstance(qa, list):
        raise DataError(f"{where}: episode {episode_id} field 'qa' must be a list")
    for j, item in enumerate(qa):
        qwhere = f"{where}: episode {episode_id} qa {j}"
        if not isinstance(item, dict) or "question" not in item:
            raise DataError(f"{qwhere}: missing field 'question'")
        choices = _list(item, "choices", qwhere)
        answer = _string(item, "answer", qwhere, optional=True)
        questions.append(
            Question(
                question_id=_string(item, "question_id", qwhere, optional=True) or f"{episode_id}/{j}",
                question=_string(item, "question", qwhere),
                answer=normalize_answer(answer) if answer is not None else None,
                type=_string(item, "type", qwhere, optional=True),
                choices=[normalize_answer(_as_string(c, f"choices[{k}]", qwhere)) for k, c in enumerate(choices)],
                categories=_categories(item, qwhere),
            )
        )
    return episode_id, frames, questions


def _categories(item: dict, where: str) -> dict[str, list[str]]:
    """A question's optional ``categories``: group name -> the names it is counted under."""
    value = item.get("categories") or {}
    if not isinstance(value, dict):
        raise DataError(f"{where}: field 'categories' must map group names to lists of strings")
    out = {}
    for group, names in value.items():
        if not isinstance(names, list):
            raise DataError(f"{where}: categories[{group!r}] must be a list of strings, got {json.dumps(names)}")
        out[group] = [_as_string(name, f"categories[{group!r}]", where) for name in names]
    return out


def _string(obj: dict, name: str, where: str, optional: bool = False) -> str | None:
    """``obj[name]`` when it is a string (``None`` when optional and absent or null), else an error."""
    value = obj.get(name)
    if value is None and optional:
        return None
    return _as_string(value, name, where)


def _as_string(value: object, name: str, where: str) -> str:
    if not isinstance(value, str):
        raise DataError(f"{where}: field {name!r} must be a string, got {json.dumps(value, default=repr)}")
    return value


def _list(obj: dict, name: str, where: str) -> list:
    value = obj.get(name, [])
    if not isinstance(value, list):
        raise DataError(f"{where}: field {name!r} must be a list")
    return value


def iter_episode_records(path: Path) -> Iterator[tuple[object, str]]:
    """(parsed object, where) for every record of an episode file: each non-blank line of a JSONL
    file ("file:line"), or, where the first record goes on past its line (one episode written by hand
    and pretty-printed), the file as one JSON document: that object ("file"), or each object of that
    array ("file: record i")."""
    if not path.is_file():
        raise DataError(f"missing file {path}")
    seen = False
    with path.open(encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, 1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                unfinished = err.pos >= len(line.rstrip())  # the record goes on past its line
                if unfinished and not seen:
                    yield from _document_records(path)
                    return
                hint = " (a record of a JSONL file is one line)" if unfinished else ""
                raise DataError(f"{where}: malformed JSON at column {err.colno}: {err.msg}{hint}") from None
            seen = True
            yield record, where
    if not seen:
        raise DataError(f"{path} is empty")


def _document_records(path: Path) -> Iterator[tuple[object, str]]:
    """The records of a file that holds one JSON document: an object, or an array of them."""
    document = load_json(path)
    if not isinstance(document, list):
        yield document, str(path)
        return
    if not document:
        raise DataError(f"{path} is empty")
    for i, record in enumerate(document, 1):
        yield record, f"{path}: record {i}"


def split_files(raw: Path, split: str) -> list[Path]:
    """``raw`` is one JSONL file, or a folder holding ``{split}.jsonl`` or ``{split}/*.jsonl``."""
    if raw.is_file():
        return [raw]
    single = raw / f"{split}.jsonl"
    if single.is_file():
        return [single]
    folder = raw / split
    files = sorted(folder.glob("*.jsonl")) if folder.is_dir() else []
    if not files:
        raise DataError(f"no episode files for split {split!r}: expected {single} or {folder}/*.jsonl")
    return files


def read_episodes(raw: Path, split: str, counts: DropCounts, max_graphs: int | None = None) -> Iterator[Episode]:
    """Episodes of one split; an episode without questions is counted as skipped."""
    seen_ids: set[str] = set()
    for path in split_files(Path(raw), split):
        for obj, where in iter_episode_records(path):
            episode_id, frames, questions = parse_episode(obj, where)
            if episode_id in seen_ids:
                raise DataError(f"{where}: episode id {episode_id!r} appears twice")
            seen_ids.add(episode_id)
            if not questions:
                counts.records_skipped += 1
                continue
            episode = assemble_episode(episode_id, frames, questions, counts, max_graphs)
            if episode is not None:
                yield episode


def episode_record(episode: Episode) -> dict:
    """An episode in the episode format, with ``frame_id`` and ``t_norm`` on every frame and each
    question's own frames and times (what ``dygenc inspect`` prints)."""
    t_norm = normalize_times([f.t for f in episode.frames])
    frames = [
        {
            "frame_id": f.frame_id,
            "t": f.t,
            "t_norm": tn,
            "nodes": [{"id": str(i), "label": label} for i, label in enumerate(f.graph.nodes)],
            "edges": [{"source": str(s), "target": str(d), "label": label} for s, d, label in f.graph.edges],
        }
        for f, tn in zip(episode.frames, t_norm)
    ]
    qa = []
    for q in episode.questions:
        own = normalize_times([f.t for f in episode.question_frames(q)])
        item = {
            "question_id": q.question_id,
            "question": q.question,
            "answer": q.answer,
            "type": q.type,
            "choices": q.choices,
            "frame_ids": q.frame_ids,
            "t_norm": own,
        }
        qa.append({**item, "categories": q.categories} if q.categories else item)
    return {"episode_id": episode.episode_id, "frames": frames, "qa": qa}
