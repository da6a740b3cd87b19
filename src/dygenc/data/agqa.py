"""Reader for AGQA 2.0: scene-graph pickle, balanced QA file and ``ENG.txt``, at full size.

Layout under the raw folder::

    AGQA_scene_graphs/AGQA_{split}_stsgs.pkl   video_id -> {vertex_id -> vertex}
    AGQA_balanced/{split}_balanced.txt         question_id -> question record (one JSON object)
    ENG.txt                                    class id -> English (JSON)

A frame's graph links the person ("o1") to each object through the frame's attention, contact,
spatial and verb relations. A question uses the frames its ``sg_grounding`` names, or all frames
of the video when the grounding covers the whole video.

AGQA 2.0's train split is a 1.5 GB question file and a 444 MB pickle, so nothing holds either
whole in the reading process:

1. a child process loads the pickle (restricted to plain data), turns each video into its frame
   graphs and action frames, writes them to a temporary file and exits, which returns the
   unpickled structure's memory before episodes are built: unpickled, the vertices take several
   times the pickle's size, the peak of the whole read;
2. meanwhile this process streams the question file with ijson and spills the question records
   to temporary buckets, each holding the records of a run of videos in order of first appearance
   (on disk, about two thirds of the question file);
3. a pool of worker processes, one per core, checks the records and assembles the episodes of one
   bucket at a time; the buckets are taken up in order and their episodes yielded in order, a few
   buckets ahead at most.

The episodes, their order and the drop counts are those of reading both files whole (videos in
order of their first question, questions in file order), whatever the number of workers.
Temporary files go to the system's temporary folder (``TMPDIR``).
"""

from __future__ import annotations

import collections
import gc
import multiprocessing
import os
import pickle
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from dygenc.data.graphs import (
    DropCounts,
    Episode,
    Frame,
    GraphBuilder,
    Question,
    assemble_episode,
    normalize_answer,
)
from dygenc.errors import DataError
from dygenc.io import load_json

PERSON = "o1"
RELATION_KINDS = ("attention", "contact", "spatial", "verb")
CATEGORY_FIELDS = ("global", "semantic", "structural", "ans_type")
# AGQA's 0 / 1 field for a question about a composition no training question has, as a category
NOVEL_COMP = {0: "seen composition", 1: "novel composition"}
VIDEOS_PER_BUCKET = 64  # the unit of parallel work: a few thousand questions
SPILL_RECORDS = 1024  # questions a bucket buffers before appending them to its file
_FRAME_ID = re.compile(r"^\d{6}$")
_SPAN = re.compile(r"^(\d+)-(\d+)$")
# workers start fresh: forking would copy the parent's threads (torch's) mid-flight
_CONTEXT = multiprocessing.get_context("spawn")

# Globals a plain-data pickle may name: old protocols spell sets through their types and bytes
# through codecs.encode; none of them runs anything beyond building the value.
_SAFE_GLOBALS = {("builtins", name) for name in ("set", "frozenset", "list", "dict", "tuple", "bytearray")}
_SAFE_GLOBALS.add(("_codecs", "encode"))


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles plain containers and scalars only: any other global is refused, so nothing runs.

    CPython's unpickler keeps its own stack instead of recursing, so entries linked along chains
    of any length (AGQA's ``prev`` / ``next``) load without touching the recursion limit.
    """

    def __init__(self, file, source: str):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module.replace("__builtin__", "builtins"), name) in _SAFE_GLOBALS:  # Python 2 spelling
            return super().find_class(module, name)
        raise DataError(
            f"{self.source}: refusing to unpickle {module}.{name}: the scene-graph pickle may hold "
            "only plain containers and scalars"
        )


def load_restricted_pickle(path: Path) -> Any:
    """The plain data in the pickle at ``path``, read from the file (not a copy in memory)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"missing file {path}")
    if path.stat().st_size == 0:
        raise DataError(f"{path} is empty")
    gc.disable()  # unpickling builds millions of containers; collecting meanwhile costs minutes
    try:
        with open(path, "rb") as handle:
            return RestrictedUnpickler(handle, str(path)).load()
    except DataError:
        raise
    except Exception as err:  # a corrupt pickle raises many kinds of error
        raise DataError(f"{path}: not a readable pickle ({type(err).__name__}: {err})") from None
    finally:
        gc.enable()


# ---------------------------------------------------------------------------------------------
# Scene graphs


def _english(eng: dict[str, str], class_id: str, where: str) -> str:
    if class_id not in eng:
        raise DataError(f"{where}: class {class_id!r} is not in ENG.txt")
    return eng[class_id]


def _describe(ref: Any) -> str:
    # never repr a vertex: its prev / next links make the repr as long as the video
    return repr(ref) if isinstance(ref, (str, int, float)) or ref is None else f"a {type(ref).__name__}"


def _vertex(graph: dict, ref: Any, where: str) -> dict:
    """A linked entry: AGQA's pickles hold the vertex dict itself; a hand-written file may name it
    by its vertex id."""
    if isinstance(ref, dict):
        return ref
    vertex = graph.get(ref) if isinstance(ref, str) else None
    if not isinstance(vertex, dict):
        raise DataError(f"{where} points to vertex {_describe(ref)}, which the scene graph does not hold")
    return vertex


def _class(vertex: dict, where: str) -> str:
    if "class" not in vertex:
        raise DataError(f"{where}: vertex {_describe(vertex.get('id'))} has no 'class'")
    return str(vertex["class"])


def _frame_object_classes(graph: dict, frame: dict, where: str) -> list[str]:
    """Classes of a frame's objects: ``objects`` is ``{"names", "vertices"}`` in AGQA's pickles (a
    list of object references in simpler files)."""
    objects = frame.get("objects") or []
    if isinstance(objects, dict):
        if objects.get("vertices") is None:
            return [str(name) for name in objects.get("names") or []]
        objects = objects["vertices"]
    if not isinstance(objects, list):
        raise DataError(f"{where}: 'objects' is {_describe(objects)}, not a list or a names / vertices dict")
    return [_class(_vertex(graph, ref, where), where) for ref in objects]


def video_frames(video_id: str, graph: dict, eng: dict[str, str], source: str) -> dict[str, Frame]:
    """Frame id -> graph for one video of the stsgs pickle."""
    if not isinstance(graph, dict):
        raise DataError(f"{source}: video {video_id} is not a vertex dict")
    frames: dict[str, Frame] = {}
    for vertex_id, vertex in graph.items():
        if not isinstance(vertex, dict) or vertex.get("type") != "frame":
            continue
        where = f"{source}: video {video_id} frame {vertex_id}"
        frame_id = str(vertex_id)
        if not _FRAME_ID.match(frame_id):
            raise DataError(f"{where}: frame vertex id is not a 6-digit frame number")
        builder = GraphBuilder()
        for obj_class in _frame_object_classes(graph, vertex, where):
            builder.add_node(obj_class, _english(eng, obj_class, where))
        for kind in RELATION_KINDS:
            for ref in vertex.get(kind) or []:
                relation = _vertex(graph, ref, where)
                rel_id = ref if isinstance(ref, str) else relation.get("id")
                rel_where = f"{where} relation {rel_id if isinstance(rel_id, str) else '(no id)'}"
                label = _english(eng, _class(relation, rel_where), rel_where)
                for obj_ref in relation.get("objects") or []:
                    obj_class = _class(_vertex(graph, obj_ref, rel_where), rel_where)
                    builder.add_node(PERSON, _english(eng, PERSON, where))
                    builder.add_node(obj_class, _english(eng, obj_class, where))
                    builder.add_edge(PERSON, obj_class, label)
        frames[frame_id] = Frame(frame_id, float(int(frame_id)), builder.build())
    return frames


def video_actions(video_id: str, graph: dict, source: str) -> dict[str, list[str]]:
    """Action vertex id ("c076/1") -> the frame ids it spans (``all_f``)."""
    actions = {}
    for vertex_id, vertex in graph.items():
        if isinstance(vertex, dict) and vertex.get("type") == "action":
            frames = vertex.get("all_f")
            if not isinstance(frames, list):
                raise DataError(f"{source}: video {video_id} action {vertex_id}: 'all_f' is not a list of frame ids")
            actions[str(vertex_id)] = [str(f) for f in frames]
    return actions


def index_scene_graphs(graphs_path: Path, eng: dict[str, str], store: Path) -> dict[str, tuple[int, int]]:
    """Reads the stsgs pickle and writes each video's ``(frames, actions)`` to ``store`` (pickled
    by this module, read back only by it); returns video id -> (offset, size) in ``store``.

    Runs in a child process of :func:`read_agqa`: the unpickled videos go when it exits.
    """
    graphs = load_restricted_pickle(graphs_path)
    if not isinstance(graphs, dict):
        raise DataError(f"{graphs_path}: expected a dict of video id -> scene graph")
    index: dict[str, tuple[int, int]] = {}
    gc.disable()  # a full collection would walk every unpickled vertex, again and again
    try:
        with open(store, "wb") as out:
            for video_id, graph in graphs.items():
                frames = video_frames(str(video_id), graph, eng, str(graphs_path))
                actions = video_actions(str(video_id), graph, str(graphs_path))
                blob = pickle.dumps((list(frames.values()), actions), protocol=pickle.HIGHEST_PROTOCOL)
                index[str(video_id)] = (out.tell(), len(blob))
                out.write(blob)
    finally:
        gc.enable()
    return index


# ---------------------------------------------------------------------------------------------
# Questions


def grounded_frames(grounding: dict | None, actions: dict[str, list[str]], where: str) -> list[str] | None:
    """Frame ids named by ``sg_grounding``; ``None`` means the whole video.

    A vertex id is a frame ("000247"), an action ("c076/1": the frames it spans) or an entry of
    one frame ("o4/000105", "r22/000209"). A span "X-X", or one of zero length, covers the whole
    video.
    """
    frames: set[str] = set()
    for span, vertex_ids in (grounding or {}).items():
        match = _SPAN.match(str(span))
        if str(span) == "X-X" or (match and match.group(1) == match.group(2)):
            return None
        for vertex_id in vertex_ids or []:
            vertex_id = str(vertex_id)
            frame = vertex_id[-6:]  # string tests, not regexes: there are tens of millions of ids
            if vertex_id in actions:
                frames.update(actions[vertex_id])
            elif frame.isascii() and frame.isdigit() and (len(vertex_id) == 6 or vertex_id[-7:-6] == "/"):
                frames.add(frame)
            else:
                raise DataError(
                    f"{where} sg_grounding {span!r} names vertex {vertex_id!r}, which the scene graph does not hold"
                )
    return sorted(frames) if frames else None


# the fields of a question record the episodes use: only these are spilled
_USED_FIELDS = ("question", "answer", "video_id", "sg_grounding", *CATEGORY_FIELDS, "novel_comp")


def parse_question(qid: str, record: dict, where: str) -> tuple[Question, str, dict | None]:
    """(question, video id, sg_grounding) of a question record, checked field by field."""
    for name in ("question", "answer", "video_id"):
        if name not in record:
            raise DataError(f"{where}: missing field {name!r}")
    for name in ("question", "video_id"):
        if not isinstance(record[name], str):
            raise DataError(f"{where}: field {name!r} is {type(record[name]).__name__}, not a string")
    if not isinstance(record["answer"], (str, int, float)):
        raise DataError(f"{where}: field 'answer' is {type(record['answer']).__name__}, not a string")
    grounding = record.get("sg_grounding")
    if grounding is not None and not (
        isinstance(grounding, dict) and all(isinstance(ids, list) or ids is None for ids in grounding.values())
    ):
        raise DataError(f"{where}: field 'sg_grounding' must map spans to lists of vertex ids")
    categories = {}
    for name in CATEGORY_FIELDS:
        value = record.get(name)
        if value:
            categories[name] = [str(v) for v in value] if isinstance(value, list) else [str(value)]
    if record.get("novel_comp") is not None:
        if record["novel_comp"] not in NOVEL_COMP or isinstance(record["novel_comp"], float):
            raise DataError(f"{where}: field 'novel_comp' is {record['novel_comp']!r}, not 0 or 1")
        categories["novel_comp"] = [NOVEL_COMP[int(record["novel_comp"])]]
    question = Question(
        question_id=str(qid),
        question=record["question"],
        answer=normalize_answer(str(record["answer"])),
        type=str(record.get("ans_type") or "") or None,
        categories=categories,
    )
    return question, record["video_id"], grounding


class _Buckets:
    """Question records spilled to files by video: bucket k holds the records of the videos whose
    first question is the (64k)-th to (64k+63)-th video's, in file order."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.rank: dict[str, int] = {}  # video id -> order of its first question
        self.pending: list[list[tuple[str, dict]]] = []

    def path(self, bucket: int) -> Path:
        return self.folder / f"questions-{bucket:06d}.pkl"

    def add(self, video_id: str, qid: str, record: dict) -> None:
        rank = self.rank.setdefault(video_id, len(self.rank))
        bucket = rank // VIDEOS_PER_BUCKET
        if bucket == len(self.pending):
            self.pending.append([])
        self.pending[bucket].append((qid, record))
        if len(self.pending[bucket]) >= SPILL_RECORDS:
            self._flush(bucket)

    def _flush(self, bucket: int) -> None:
        with open(self.path(bucket), "ab") as handle:
            pickle.dump(self.pending[bucket], handle, protocol=pickle.HIGHEST_PROTOCOL)
        self.pending[bucket] = []

    def close(self) -> list[tuple[Path, list[str]]]:
        for bucket, records in enumerate(self.pending):
            if records:
                self._flush(bucket)
        videos = list(self.rank)
        return [
            (self.path(b), videos[b * VIDEOS_PER_BUCKET : (b + 1) * VIDEOS_PER_BUCKET])
            for b in range(len(self.pending))
        ]


def spill_questions(qa_path: Path, folder: Path) -> list[tuple[Path, list[str]]]:
    """Streams the balanced question file into :class:`_Buckets` under ``folder``; returns each
    bucket's file and videos, in order. Holds no more than the buckets' small buffers.

    Only what bucketing needs is checked here (a record with a video id); the workers check the
    rest, in parallel.
    """
    import ijson

    buckets = _Buckets(folder)
    with open(qa_path, "rb") as handle:
        _expect_object(handle, qa_path)
        last = None
        try:
            for qid, record in ijson.kvitems(handle, "", use_float=True):
                where = f"{qa_path} question {qid}"
                if not isinstance(record, dict):
                    raise DataError(f"{where}: expected a question object, found {type(record).__name__}")
                video_id = record.get("video_id")
                if video_id is None:
                    raise DataError(f"{where}: missing field 'video_id'")
                if not isinstance(video_id, str):
                    raise DataError(f"{where}: field 'video_id' is {type(video_id).__name__}, not a string")
                buckets.add(video_id, qid, {k: record[k] for k in _USED_FIELDS if k in record})
                last = qid
        except ijson.JSONError as err:
            after = f" after question {last}" if last is not None else ""
            raise DataError(f"{qa_path}: malformed JSON{after}: {str(err).splitlines()[0]}") from None
    return buckets.close()


def _expect_object(handle: BinaryIO, path: Path) -> None:
    head = handle.read(4096).lstrip()
    if not head:
        raise DataError(f"{path} is empty")
    if not head.startswith(b"{"):
        raise DataError(f"{path}: expected a JSON object of question id -> question")
    handle.seek(0)


def _read_spilled(path: Path) -> Iterator[tuple[str, dict]]:
    with open(path, "rb") as handle:
        while True:
            try:
                chunk = pickle.load(handle)
            except EOFError:
                return
            yield from chunk


def assemble_bucket(
    bucket: Path, store: Path, index: dict[str, tuple[int, int]], max_graphs: int | None, qa_path: str
) -> tuple[list[Episode], DropCounts]:
    """The episodes of one bucket of questions, in order, and what was dropped on the way.

    Runs in a worker process of :func:`read_agqa`; ``index`` locates the bucket's videos in the
    ``store`` that :func:`index_scene_graphs` wrote.
    """
    counts = DropCounts()
    by_video: dict[str, list[tuple[Question, dict | None]]] = collections.defaultdict(list)
    for qid, record in _read_spilled(bucket):
        question, video_id, grounding = parse_question(qid, record, f"{qa_path} question {qid}")
        by_video[video_id].append((question, grounding))
    episodes = []
    with open(store, "rb") as handle:
        for video_id, questions in by_video.items():
            if video_id not in index:
                counts.records_skipped += len(questions)  # the pickle holds no scene graph for this video
                continue
            offset, size = index[video_id]
            handle.seek(offset)
            frames, actions = pickle.loads(handle.read(size))
            frame_ids = {f.frame_id for f in frames}
            grounded = []
            for question, grounding in questions:
                wanted = grounded_frames(grounding, actions, f"{qa_path} question {question.question_id}")
                if wanted is not None:
                    # grounding can name frames that have no frame vertex, hence no graph
                    question.frame_ids = [f for f in wanted if f in frame_ids]
                    if not question.frame_ids:
                        counts.records_skipped += 1
                        continue
                grounded.append(question)
            episode = assemble_episode(video_id, frames, grounded, counts, max_graphs)
            if episode is not None:
                episodes.append(episode)
    return episodes, counts


def worker_count() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def read_agqa(raw: Path, split: str, counts: DropCounts, max_graphs: int | None = None) -> Iterator[Episode]:
    """Episodes of one AGQA split: one per video, its questions sharing the video's frames.

    Bounded memory and parallel (see the module docstring); ``counts`` receives what was dropped.
    """
    raw = Path(raw)
    eng = load_json(raw / "ENG.txt")
    if not isinstance(eng, dict):
        raise DataError(f"{raw / 'ENG.txt'}: expected a JSON object mapping class ids to English")
    graphs_path = raw / "AGQA_scene_graphs" / f"AGQA_{split}_stsgs.pkl"
    qa_path = raw / "AGQA_balanced" / f"{split}_balanced.txt"
    for path in (graphs_path, qa_path):
        if not path.is_file():
            raise DataError(f"missing file {path}")
    workers = worker_count()
    with tempfile.TemporaryDirectory(prefix=f"dygenc-agqa-{split}-") as tmp:
        store = Path(tmp) / "videos.pkl"
        with _CONTEXT.Pool(1) as loader:  # leaving the block ends the process, and its memory
            indexed = loader.apply_async(index_scene_graphs, (graphs_path, eng, store))
            buckets = spill_questions(qa_path, Path(tmp))
            index = indexed.get()
        with _CONTEXT.Pool(workers) as pool:
            pending: collections.deque = collections.deque()
            for bucket, videos in buckets:
                part = {v: index[v] for v in videos if v in index}  # what the bucket's worker needs
                pending.append(pool.apply_async(assemble_bucket, (bucket, store, part, max_graphs, str(qa_path))))
                if len(pending) > workers:  # a few buckets ahead of the consumer, no more
                    yield from _collect(pending.popleft(), counts)
            while pending:
                yield from _collect(pending.popleft(), counts)


def _collect(result, counts: DropCounts) -> Iterator[Episode]:
    episodes, bucket_counts = result.get()
    counts.add(bucket_counts)
    yield from episodes
