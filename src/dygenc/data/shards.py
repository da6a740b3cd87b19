"""WebDataset shards: one sample per episode, its graphs stored once beside all of its questions.

A split folder holds ``{split}-NNNNNN.tar`` shards and an ``index.json`` written last (its presence
means the split is complete). A sample has two members, both safe formats:

- ``episode.json``: the episode (frames with nodes and edges, questions with their frame ids);
- ``lap_pe.npy``: float32 [total nodes over the episode's frames, k], frame after frame.

Shards are read by URL: a local folder, or any location WebDataset or fsspec can open (``s3://``,
``gs://``, ``https://``, ``pipe:``).
"""

from __future__ import annotations

import dataclasses
import importlib
import io
import json
import math
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dygenc.data.clauses import clause_texts
from dygenc.data.embeddings import laplacian_pe
from dygenc.data.graphs import (
    Episode,
    Question,
    answer_phrases,
    episode_labels,
    label_contexts,
    label_free_answers,
    normalize_times,
    relation_labels,
)
from dygenc.errors import DataError
from dygenc.io import atomic_dir

SAMPLE_MEMBERS = ("episode.json", "lap_pe.npy")
INDEX_FILE = "index.json"


class SplitWriter:
    """Writes one split's shards into a folder (``{split}-NNNNNN.tar``, then ``index.json`` last) and
    returns the index, which records what later stages need to know: the dataset format and the
    Laplacian PE width. Several writers can be open at once (one raw split routed to two)."""

    def __init__(self, folder: Path, split: str, lap_pe_k: int, max_episodes_per_shard: int, dataset: str):
        import webdataset as wds

        self._wds = wds
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.lap_pe_k = lap_pe_k
        self.per_shard = max_episodes_per_shard
        self.stats = {
            "dataset": dataset,
            "split": split,
            "episodes": 0,
            "questions": 0,
            "graphs": 0,
            "nodes": 0,
            "edges": 0,
            "lap_pe_k": lap_pe_k,
            "shards": [],
            "question_graphs": [],
        }
        self._writer = None
        self._pe_by_structure: dict[tuple, np.ndarray] = {}

    def _structure_pe(self, graph) -> np.ndarray:
        # consecutive frames mostly differ in labels only; the PE depends on structure alone
        key = (len(graph.nodes), tuple((s, t) for s, t, _ in graph.edges))
        if key not in self._pe_by_structure:
            self._pe_by_structure[key] = laplacian_pe(graph, self.lap_pe_k)
        return self._pe_by_structure[key]

    def add(self, episode: Episode) -> None:
        stats = self.stats
        if self._writer is None or stats["episodes"] % self.per_shard == 0:
            if self._writer is not None:
                self._writer.close()
            name = f"{stats['split']}-{len(stats['shards']):06d}.tar"
            stats["shards"].append(name)
            # a fixed mtime keeps shards byte-identical across runs (DVC hashes them)
            self._writer = self._wds.TarWriter(str(self.folder / name), encoder=False, mtime=0.0)
        pe = [self._structure_pe(frame.graph) for frame in episode.frames]
        buffer = io.BytesIO()
        np.save(buffer, np.concatenate(pe) if pe else np.zeros((0, self.lap_pe_k), np.float32), allow_pickle=False)
        self._writer.write(
            {
                "__key__": f"{stats['episodes']:08d}",
                "episode.json": json.dumps(episode.to_json()).encode("utf-8"),
                "lap_pe.npy": buffer.getvalue(),
            }
        )
        stats["episodes"] += 1
        stats["questions"] += len(episode.questions)
        stats["graphs"] += len(episode.frames)
        stats["nodes"] += sum(len(f.graph.nodes) for f in episode.frames)
        stats["edges"] += sum(len(f.graph.edges) for f in episode.frames)
        stats["question_graphs"].extend(len(q.frame_ids) for q in episode.questions)

    def close(self) -> dict:
        if self._writer is not None:
            self._writer.close()
        (self.folder / INDEX_FILE).write_text(json.dumps(self.stats), encoding="utf-8")
        return self.stats


def write_split(
    episodes: Iterable[Episode], out: str | Path, split: str, lap_pe_k: int, max_episodes_per_shard: int, dataset: str
) -> dict:
    """Writes one split's shards into ``out`` (replaced atomically) and returns its index."""
    with atomic_dir(out) as tmp:
        writer = SplitWriter(tmp, split, lap_pe_k, max_episodes_per_shard, dataset)
        for episode in episodes:
            writer.add(episode)
        return writer.close()


def read_index(split_dir: str) -> dict:
    """The index of a split folder or URL, with a clear error when the split is incomplete."""
    import fsspec

    url = f"{split_dir.rstrip('/')}/{INDEX_FILE}"
    try:
        with fsspec.open(url, "r", encoding="utf-8") as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise DataError(
            f"{split_dir} holds no {INDEX_FILE}: not a complete shard split (run `dygenc prepare`)"
        ) from None
    except json.JSONDecodeError as err:
        raise DataError(f"{url}: malformed JSON ({err.msg})") from None


def split_dirs(shards: str | Path) -> list[Path]:
    """The complete split folders of a local shard folder (or the folder itself when it is one)."""
    shards = Path(shards)
    if (shards / INDEX_FILE).is_file():
        return [shards]
    dirs = sorted(p for p in shards.iterdir() if (p / INDEX_FILE).is_file()) if shards.is_dir() else []
    if not dirs:
        raise DataError(f"{shards} holds no prepared split (a folder with {INDEX_FILE}); run `dygenc prepare`")
    return dirs


def shard_info(shards: str, split: str = "train") -> dict:
    """What prepare recorded for a shard folder: ``dataset`` and ``lap_pe_k`` (from one split's index)."""
    index = read_index(f"{str(shards).rstrip('/')}/{split}")
    return {"dataset": index["dataset"], "lap_pe_k": int(index["lap_pe_k"])}


def shard_urls(split_dir: str | Path) -> list[str]:
    split_dir = str(split_dir)
    return [f"{split_dir.rstrip('/')}/{name}" for name in read_index(split_dir)["shards"]]


def _fsspec_opener(url: str, mode: str = "rb", bufsize: int = 8192, **_):
    import fsspec

    return fsspec.open(url, mode).open()


def _register_fsspec_schemes() -> None:
    """Lets WebDataset stream from any store fsspec can open (s3, gcs, azure, ...)."""
    schemes = importlib.import_module("webdataset.gopen").gopen_schemes
    for scheme in ("s3", "gcs", "az", "abfs", "abfss", "oss", "hdfs", "webhdfs"):
        schemes.setdefault(scheme, _fsspec_opener)


def decode_sample(sample: dict) -> tuple[Episode, np.ndarray]:
    """An episode and its Laplacian PE from raw shard members; nothing but JSON and npy is read."""
    where = f"{sample.get('__url__', '?')} sample {sample.get('__key__', '?')}"
    unexpected = sorted(k for k in sample if not k.startswith("__") and k not in SAMPLE_MEMBERS)
    if unexpected:
        raise DataError(f"{where}: unexpected members {unexpected}; shards hold only {list(SAMPLE_MEMBERS)}")
    try:
        episode = Episode.from_json(json.loads(sample["episode.json"]))
        pe = np.load(io.BytesIO(sample["lap_pe.npy"]), allow_pickle=False)
    except (KeyError, ValueError) as err:
        raise DataError(f"{where}: unreadable sample ({err})") from None
    total_nodes = sum(len(f.graph.nodes) for f in episode.frames)
    if pe.shape[0] != total_nodes:
        raise DataError(f"{where}: lap_pe.npy has {pe.shape[0]} rows for {total_nodes} nodes")
    return episode, pe.astype(np.float32, copy=False)


def _pipeline(split_dir: str, shuffle: int, seed: int):
    import webdataset as wds

    _register_fsspec_schemes()
    urls = shard_urls(split_dir)
    return wds.WebDataset(
        urls,
        shardshuffle=len(urls) if shuffle else False,
        # every rank and worker reads the same order; QuestionStream takes its share by question
        nodesplitter=None,
        workersplitter=None,
        empty_check=False,
        seed=seed,
    ).map(decode_sample)


def iter_episodes(split_dir: str | Path) -> Iterator[tuple[Episode, np.ndarray]]:
    """Streams (episode, lap_pe) from a split, in shard order."""
    yield from _pipeline(str(split_dir), shuffle=0, seed=0)


def train_split(shards: str | Path) -> str:
    """The training split's folder (or URL) in a shard folder: what everything fitted reads."""
    return f"{str(shards).rstrip('/')}/train"


def episode_texts(episode: Episode) -> tuple[list[str], list[str]]:
    """(label occurrences, question-side strings) of an episode: node and edge labels, and the
    questions (with their temporal clauses), answers and choices."""
    labels = [label for f in episode.frames for label in f.graph.nodes]
    labels += [label for f in episode.frames for _, _, label in f.graph.edges]
    questions = []
    for q in episode.questions:
        questions += [q.question, *clause_texts(q.question)]
        questions += [q.answer] if q.answer else []
        questions += q.choices
    return labels, questions


def split_texts(split_dir: str | Path) -> list[str]:
    """Every distinct label, question, answer and choice of one split, sorted."""
    texts: set[str] = set()
    for episode, _ in iter_episodes(split_dir):
        labels, questions = episode_texts(episode)
        texts.update(labels, questions)
    return sorted(texts)


@dataclass
class QuestionSample:
    """One question with the graphs it reads: what the DataModule batches.

    ``frames`` are the question's kept graphs in time order, ``t_norm`` their normalized times and
    ``lap_pe`` one [num_nodes, k] array per graph; ``position`` is the question's place in the
    split's order of this epoch (the same on every rank).
    """

    episode_id: str
    question: Question
    frames: list
    t_norm: list[float]
    lap_pe: list[np.ndarray]
    position: int = 0


def expand_questions(episode: Episode, pe: np.ndarray) -> Iterator[QuestionSample]:
    """One :class:`QuestionSample` per question of an episode."""
    offsets = np.cumsum([0] + [len(f.graph.nodes) for f in episode.frames])
    per_frame = {f.frame_id: pe[offsets[i] : offsets[i + 1]] for i, f in enumerate(episode.frames)}
    for question in episode.questions:
        frames = episode.question_frames(question)
        yield QuestionSample(
            episode_id=episode.episode_id,
            question=question,
            frames=frames,
            t_norm=normalize_times([f.t for f in frames]),
            lap_pe=[per_frame[f.frame_id] for f in frames],
        )


class QuestionStream(torch.utils.data.IterableDataset):
    """Streams a split's episodes from its shards and expands each into its questions.

    With ``shuffle`` > 0 the shard order and a buffer of that many items are shuffled with ``seed``
    (the data module passes a new one each epoch): questions, or with ``by_episode`` whole episodes,
    whose questions then follow one another, so that a batch holds few episodes and encodes each of
    their graphs once for all of their questions.

    Under data parallelism every rank reads the same order and keeps its own contiguous share of it
    (``rank`` of ``world_size``; contiguous, so that episodes stay together): the split is cut by
    question, not by shard, so a split with fewer shards than ranks is shared too. With ``pad`` every
    share holds ``ceil(questions / world_size)`` questions, the last ones completed with the first
    questions of the order, as Lightning's ``DistributedSampler`` does, so that all ranks take the same
    number of steps; without it (validation) the shares are disjoint and the last may be shorter. A
    DataLoader worker keeps every ``num_workers``-th question of its rank's share.
    """

    def __init__(
        self,
        split_dir: str | Path,
        shuffle: int = 0,
        seed: int = 0,
        by_episode: bool = False,
        *,
        rank: int = 0,
        world_size: int = 1,
        pad: bool = True,
    ):
        super().__init__()
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.split_dir = str(split_dir)
        self.shuffle = shuffle
        self.seed = seed
        self.by_episode = by_episode
        self.num_questions = n = int(read_index(self.split_dir)["questions"])
        per_rank = math.ceil(n / world_size)
        start = rank * per_rank
        # padded, positions past the end of the order wrap around to its start
        self.start, self.stop = (start, start + per_rank) if pad and n else (min(start, n), min(start + per_rank, n))

    def __len__(self) -> int:
        """The questions of this rank's share."""
        return self.stop - self.start

    def __iter__(self) -> Iterator[QuestionSample]:
        pipeline = _pipeline(self.split_dir, self.shuffle, self.seed)
        if self.shuffle and self.by_episode:
            pipeline = pipeline.shuffle(self.shuffle, initial=self.shuffle, seed=self.seed)
        pipeline = pipeline.compose(_expand_all)
        if self.shuffle and not self.by_episode:
            pipeline = pipeline.shuffle(self.shuffle, initial=self.shuffle, seed=self.seed)
        worker = torch.utils.data.get_worker_info()
        workers, worker_id = (worker.num_workers, worker.id) if worker is not None else (1, 0)
        n = self.num_questions
        wrapped = {p % n: p for p in range(max(self.start, n), self.stop)}  # padding: source -> position
        last_needed = max([min(self.stop, n) - 1, *wrapped])
        padding: dict[int, QuestionSample] = {}
        for i, sample in enumerate(pipeline):
            if self.start <= i < self.stop and (i - self.start) % workers == worker_id:
                sample.position = i
                yield sample
            if i in wrapped:
                padding[wrapped[i]] = sample
            if i >= last_needed:
                break  # the rest of the order belongs to other ranks
        for position in sorted(padding):
            if (position - self.start) % workers == worker_id:
                yield dataclasses.replace(padding[position], position=position % n)


def _expand_all(source: Iterable[tuple[Episode, np.ndarray]]) -> Iterator[QuestionSample]:
    for episode, pe in source:
        yield from expand_questions(episode, pe)


def closed_answers(split_dir: str | Path, n: int) -> list[str]:
    """The ``n`` most frequent answers of a split's binary questions (*yes*, *no*, *before*,
    *after*), most frequent first: none where it has no binary question."""
    if n <= 0:
        return []
    counts = Counter(
        s.question.answer for s in QuestionStream(split_dir) if s.question.type == "binary" and s.question.answer
    )
    return [answer for answer, _ in counts.most_common(n)]


def training_vocabulary(shards: str | Path) -> dict:
    """What the training split says of its labels, recorded in the model's config: the phrases its
    answers put before a label (decoding drafts them at answer time), the answers that name no
    label and the edge labels they never name as an action (grounding leaves the former alone;
    grounding and verb renaming never take the latter for an action), and its node labels and
    actions with what each is seen with (what translation renames an episode's unseen ones to)."""
    train = train_split(shards)

    def answered() -> Iterator[QuestionSample]:  # streamed once per list: a full-size split never sits in memory
        return (s for s in QuestionStream(train) if s.question.answer)

    relations = relation_labels((s.question.answer, s.frames) for s in answered())
    objects: dict[str, set[str]] = {}
    actions: dict[str, set[str]] = {}
    # episode by episode: an episode's frames are the union of its questions' frames, read once
    for episode, _ in iter_episodes(train):
        objects.update((label, objects.get(label, set())) for label in episode_labels(episode.frames))
        for known, seen in zip((objects, actions), label_contexts(episode.frames, relations)):
            for label, context in seen.items():
                known.setdefault(label, set()).update(context)
    return {
        "answer_phrases": answer_phrases((s.question.answer, episode_labels(s.frames)) for s in answered()),
        "label_free_answers": label_free_answers((s.question.answer, episode_labels(s.frames)) for s in answered()),
        "relation_labels": relations,
        "object_contexts": {label: sorted(context) for label, context in sorted(objects.items())},
        "action_contexts": {label: sorted(context) for label, context in sorted(actions.items())},
    }
