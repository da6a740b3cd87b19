"""The data model every reader produces: graphs, frames, questions and episodes.

One graph builder (:class:`GraphBuilder`) turns a frame's objects and labelled relations into a
:class:`Graph`; one preprocessing function (:func:`select_frames`) applies the paper's rules (drop
empty graphs, drop consecutive duplicates, keep original times, normalize per question), and
:func:`edge_durations` reads how long each edge lasts off the kept frames' times. What the
labels say is read here too: which edge labels are actions (a verb's base form that the training
answers name, :func:`action_edges`) and how a verb inflects (lemminflect), for grounding and
translation alike.
"""

from __future__ import annotations

import functools
import re
import string
from collections import Counter, defaultdict
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field

from lemminflect import getAllInflections, getAllLemmas, getInflection

from dygenc.errors import DataError

EDGE_LABEL_SEPARATOR = ", "
# the inflection of a verb form where several fit (*put*: base, past and participle): the past first
VERB_TAGS = ("VBD", "VBN", "VB", "VBZ", "VBG")


@dataclass(frozen=True)
class Graph:
    """A textual scene graph: node labels and labelled directed edges ``(source, target, label)``."""

    nodes: tuple[str, ...]
    edges: tuple[tuple[int, int, str], ...]

    @property
    def is_empty(self) -> bool:
        return not self.nodes

    def to_json(self) -> dict:
        return {"nodes": list(self.nodes), "edges": [list(e) for e in self.edges]}

    @classmethod
    def from_json(cls, obj: dict) -> Graph:
        return cls(
            nodes=tuple(obj["nodes"]),
            edges=tuple((int(s), int(t), str(label)) for s, t, label in obj["edges"]),
        )


class GraphBuilder:
    """Collects one frame's nodes and relations, keyed by the reader's own ids.

    Several labels on one ordered pair become one edge whose label joins them in order of arrival
    ("holding, touching"). Nodes are ordered by key so that equal frames give equal graphs whatever
    order the raw file lists them in.
    """

    def __init__(self) -> None:
        self._labels: dict[str, str] = {}
        self._relations: dict[tuple[str, str], list[str]] = {}

    def add_node(self, key: str, label: str) -> None:
        previous = self._labels.setdefault(key, label)
        if previous != label:
            raise DataError(f"node {key!r} has two labels: {previous!r} and {label!r}")

    def add_edge(self, source: str, target: str, label: str) -> None:
        for key in (source, target):
            if key not in self._labels:
                raise DataError(f"edge {source!r} -[{label}]-> {target!r} names unknown node {key!r}")
        labels = self._relations.setdefault((source, target), [])
        if label not in labels:
            labels.append(label)

    def build(self) -> Graph:
        keys = sorted(self._labels, key=_natural_key)
        index = {key: i for i, key in enumerate(keys)}
        edges = sorted(
            (index[s], index[t], EDGE_LABEL_SEPARATOR.join(labels)) for (s, t), labels in self._relations.items()
        )
        return Graph(nodes=tuple(self._labels[k] for k in keys), edges=tuple(edges))


@functools.lru_cache(maxsize=65536)
def _natural_key(key: str) -> tuple:
    """Orders "o2" before "o10" and keeps any other string order stable."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", key))


@dataclass(frozen=True)
class Frame:
    """One key frame: its original id, its time (frame number or seconds) and its graph."""

    frame_id: str
    t: float
    graph: Graph


PERSON = "person"  # the subject of every question: never its answer, never renamed


def episode_labels(frames: Sequence[Frame]) -> list[str]:
    """The distinct node labels of a graph sequence but the person, in order of first appearance."""
    return list(dict.fromkeys(label for f in frames for label in f.graph.nodes if label != PERSON))


def answer_phrases(answers: Iterable[tuple[str, Sequence[str]]], limit: int = 64) -> list[str]:
    """The words answers put before a label of their episode (*threw* in *threw book*, *put down* in
    *put down cup*), from (answer, the episode's labels) pairs, most frequent first and at most
    ``limit``: decoding drafts them, followed by the labels of the episode it answers about."""
    counts: Counter[str] = Counter()
    for answer, labels in answers:
        for label in sorted(labels, key=len, reverse=True):
            if answer.endswith(f" {label}") and answer[: -len(label) - 1].strip():
                counts[answer[: -len(label) - 1].strip()] += 1
                break
    return [phrase for phrase, _ in counts.most_common(limit)]


def label_free_answers(answers: Iterable[tuple[str, Sequence[str]]], limit: int = 256) -> list[str]:
    """The answers (normalized) that name none of their episode's labels (AGQA's *yes*, *no*,
    *before*), from (answer, the episode's labels) pairs, most frequent first and at most ``limit``:
    grounding leaves them as they are."""
    counts: Counter[str] = Counter()
    for answer, labels in answers:
        said = f" {normalize_answer(answer)} "
        if said.strip() and not any(f" {normalize_answer(label)} " in said for label in labels):
            counts[said.strip()] += 1
    return [answer for answer, _ in counts.most_common(limit)]


@functools.lru_cache(maxsize=65536)
def verb_lemmas(word: str) -> tuple[str, ...]:
    """The verbs ``word`` is a form of, by lemminflect's dictionary (*took*: take; *lay*: lie, lay)."""
    return getAllLemmas(word.lower(), "VERB").get("VERB", ())


def relation_labels(questions: Iterable[tuple[str | None, Sequence[Frame]]]) -> list[str]:
    """The edge labels of the episodes of (answer, frames) pairs that no answer names as its action
    (an answer's first word a form of the label's verb: *took* names ``take``), sorted: the training
    relations, which grounding never takes for an action (*near*, *on*, *holding*)."""
    labels: set[str] = set()
    actions: set[str] = set()
    for answer, frames in questions:
        parts = {p for f in frames for *_, joined in f.graph.edges for p in joined.split(EDGE_LABEL_SEPARATOR)}
        labels |= parts
        words = (answer or "").split()
        lemmas = verb_lemmas(words[0]) if words else ()
        actions |= {p for p in parts if p.split() and p.split()[0] in lemmas}
    return sorted(labels - actions)


def names_action(label: str, relations: Collection[str]) -> bool:
    """Whether an edge label is an action: a verb's base form, alone or with its particle (*cut*,
    *switch on*), and not one of ``relations`` (*near*); relations written as participles or joined
    by "_" (*holding*, *in_front_of*) never are."""
    first = label.split()[0] if label.strip() else ""
    return bool(first) and label not in relations and "_" not in label and first.lower() in verb_lemmas(first)


# the words that may follow an action's verb on an edge (*put down*, *turn on*, *drink from*)
PARTICLES = frozenset({"down", "up", "on", "onto", "off", "in", "into", "out", "from", "through", "at", "with", "away"})
INFLECTED_TAGS = ("VBG", "VBZ", "VBD")  # the verb forms people and perception write actions in


def base_action(label: str, relations: Collection[str]) -> str | None:
    """The base form of an edge label written as an inflected verb with any particles (*opening*:
    open, *picks up*: pick up, *closed*: close), as a person or a perception model writes an action
    the training edges carry in the base form; None for a label that is one of ``relations``
    (*holding*, *sitting on* stay relations), already an action, joined by "_", or no verb form."""
    words = label.split()
    if not words or label in relations or "_" in label or names_action(label, relations):
        return None
    if any(word.lower() not in PARTICLES for word in words[1:]):
        return None
    first = words[0].lower()
    for lemma in verb_lemmas(first):
        forms = getAllInflections(lemma, "VERB")
        if any(first in forms.get(tag, ()) for tag in INFLECTED_TAGS):
            return " ".join([lemma, *words[1:]])
    return None


def renamed_graph(graph: Graph, objects: dict[str, str], edges: dict[str, str]) -> Graph:
    """``graph`` with its node labels renamed by ``objects`` and each part of a joined edge label
    (*holding, take*) by ``edges``; its structure stays, so its Laplacian PE stays valid."""
    renamed = tuple(
        (s, d, EDGE_LABEL_SEPARATOR.join(edges.get(p, p) for p in label.split(EDGE_LABEL_SEPARATOR)))
        for s, d, label in graph.edges
    )
    return Graph(tuple(objects.get(n, n) for n in graph.nodes), renamed if edges else graph.edges)


def action_edges(
    frames: Sequence[Frame], relations: Collection[str], target: str | None = None
) -> list[tuple[int, str]]:
    """(frame index, action) of each action on the episode's edges (a joined label, ``holding, cut``,
    counts each of its parts), frame by frame; with ``target`` only those from the person to a node
    labelled ``target``."""
    out = []
    for k, frame in enumerate(frames):
        nodes = frame.graph.nodes
        for source, dest, joined in frame.graph.edges:
            if target is None or (nodes[source] == PERSON and nodes[dest] == target):
                out += [(k, part) for part in joined.split(EDGE_LABEL_SEPARATOR) if names_action(part, relations)]
    return out


EDGE_DURATION_FEATURES = 3  # per edge: its action's run, whether that run is still going at the end, its pair's run


def edge_durations(frames: Sequence[Frame], times: Sequence[float]) -> list[list[tuple[float, float, float]]]:
    """How long each edge of a graph sequence lasts, in the sequence's ``times`` (normalized: a share
    of the question's span), frame by frame and edge by edge as the graphs list them.

    An edge's features are (the run of its longest-lasting action part, 1.0 where that run is still
    going at the last frame and 0.0 otherwise, the run of its two nodes being joined by any edge);
    an edge without an action part (*holding, in front of*) has 0.0 for the first two. A run lasts
    from the first frame of consecutive frames that have it to the first frame that has not, or to
    the last frame where it is still going. Nodes are told apart by their labels. Deduplication
    keeps the original times, so the runs are the durations: *Were they tidying the shelf for longer
    than they were opening the laptop?* compares two numbers the edges carry.
    """
    present: dict[tuple, list[int]] = defaultdict(list)  # (source, target[, action part]) -> frames, in order
    for k, frame in enumerate(frames):
        nodes = frame.graph.nodes
        for source, dest, joined in frame.graph.edges:
            pair = (nodes[source], nodes[dest])
            keys = [pair] + [(*pair, part) for part in _action_parts(joined)]
            for key in dict.fromkeys(keys):
                if not present[key] or present[key][-1] != k:
                    present[key].append(k)
    run: dict[tuple, tuple[float, bool]] = {}  # (key, frame) -> (length, still going at the end)
    for key, ks in present.items():
        starts = [i for i, k in enumerate(ks) if i == 0 or ks[i - 1] != k - 1]
        for first, stop in zip(starts, [*starts[1:], len(ks)]):
            end = ks[stop - 1] + 1  # the first frame without it
            going = end >= len(frames)
            length = float(times[-1 if going else end] - times[ks[first]])
            for k in ks[first:stop]:
                run[key, k] = (length, going)
    out = []
    for k, frame in enumerate(frames):
        nodes = frame.graph.nodes
        features = []
        for source, dest, joined in frame.graph.edges:
            pair = (nodes[source], nodes[dest])
            actions = [run[(*pair, part), k] for part in _action_parts(joined)]
            length, going = max(actions, default=(0.0, False))
            features.append((length, float(going), run[pair, k][0]))
        out.append(features)
    return out


@functools.lru_cache(maxsize=65536)
def _action_parts(joined: str) -> tuple[str, ...]:
    """The parts of a joined edge label that name an action by their form alone (no relation list)."""
    return tuple(part for part in joined.split(EDGE_LABEL_SEPARATOR) if names_action(part, ()))


def label_contexts(
    frames: Sequence[Frame], relations: Collection[str]
) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """What each label of a graph sequence is seen with on the person's edges: (node label -> the
    edge labels from the person to it, relations and actions; action -> the node labels it acts on
    and the labels beside it on its edges)."""
    objects: dict[str, set[str]] = {}
    actions: dict[str, set[str]] = {}
    for frame in frames:
        nodes = frame.graph.nodes
        for source, dest, joined in frame.graph.edges:
            if nodes[source] != PERSON:
                continue
            parts = joined.split(EDGE_LABEL_SEPARATOR)
            objects.setdefault(nodes[dest], set()).update(parts)
            for part in parts:
                if names_action(part, relations):
                    actions.setdefault(part, set()).update([nodes[dest], *(p for p in parts if p != part)])
    return objects, actions


def inflect_like(action: str, generated: str) -> str:
    """``action`` (a base form, with any particle: *switch on*) in the inflection of the generated
    verb form (*turned*: *switched on*; the past where the form is ambiguous, as *put* is)."""
    lemmas = verb_lemmas(generated)
    forms = [getAllInflections(lemma, "VERB") for lemma in lemmas]
    tags = [tag for tag in VERB_TAGS if any(generated.lower() in f.get(tag, ()) for f in forms)]
    tag = tags[0] if tags else "VB" if generated.lower() in lemmas else "VBD"
    verb, *particle = action.split()
    return " ".join([verb if tag == "VB" else getInflection(verb, tag)[0], *particle])


def verb_forms(verb: str) -> set[str]:
    """Every inflection of ``verb`` (a base form) lemminflect knows, the base form included."""
    return {verb} | {form for forms in getAllInflections(verb, "VERB").values() for form in forms}


@dataclass
class Question:
    """A question about an episode, answered from the frames named by ``frame_ids``.

    ``answer`` is the dataset's answer text (the LLM's target); :func:`normalize_answer` gives the
    form used for scoring. ``categories`` holds dataset-specific groupings (AGQA's reasoning,
    semantic, structural and answer-type categories).
    """

    question_id: str
    question: str
    answer: str | None = None
    type: str | None = None
    choices: list[str] = field(default_factory=list)
    frame_ids: list[str] = field(default_factory=list)
    categories: dict[str, list[str]] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "question_id": self.question_id,
            "question": self.question,
            "answer": self.answer,
            "type": self.type,
            "choices": list(self.choices),
            "frame_ids": list(self.frame_ids),
            "categories": {k: list(v) for k, v in self.categories.items()},
        }

    @classmethod
    def from_json(cls, obj: dict) -> Question:
        return cls(
            question_id=obj["question_id"],
            question=obj["question"],
            answer=obj.get("answer"),
            type=obj.get("type"),
            choices=list(obj.get("choices") or []),
            frame_ids=list(obj.get("frame_ids") or []),
            categories={k: list(v) for k, v in (obj.get("categories") or {}).items()},
        )


@dataclass
class Episode:
    """A scene observed over time: its frames (sorted by time) and the questions asked about it."""

    episode_id: str
    frames: list[Frame]
    questions: list[Question]

    def frame_index(self) -> dict[str, int]:
        return {frame.frame_id: i for i, frame in enumerate(self.frames)}

    def question_frames(self, question: Question) -> list[Frame]:
        index = self.frame_index()
        try:
            return [self.frames[index[f]] for f in question.frame_ids]
        except KeyError as err:
            raise DataError(
                f"episode {self.episode_id}: question {question.question_id} names frame "
                f"{err.args[0]!r}, which the episode does not hold"
            ) from None

    def to_json(self) -> dict:
        return {
            "episode_id": self.episode_id,
            "frames": [{"frame_id": f.frame_id, "t": f.t, **f.graph.to_json()} for f in self.frames],
            "questions": [q.to_json() for q in self.questions],
        }

    @classmethod
    def from_json(cls, obj: dict) -> Episode:
        return cls(
            episode_id=obj["episode_id"],
            frames=[Frame(f["frame_id"], float(f["t"]), Graph.from_json(f)) for f in obj["frames"]],
            questions=[Question.from_json(q) for q in obj["questions"]],
        )


@dataclass
class DropCounts:
    """What preprocessing removed, summed over a split."""

    frames_seen: int = 0
    empty_frames: int = 0
    duplicate_frames: int = 0
    questions_seen: int = 0
    questions_without_frames: int = 0
    questions_over_cap: int = 0
    records_skipped: int = 0

    def add(self, other: DropCounts) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def to_json(self) -> dict:
        return dict(self.__dict__)


def select_frames(frames: Sequence[Frame], counts: DropCounts | None = None) -> list[Frame]:
    """The paper's preprocessing of one question's frames (already in time order).

    Frames with an empty graph are dropped, and so is a frame whose graph equals the previous kept
    one; kept frames keep their original time so that durations survive deduplication.
    """
    kept: list[Frame] = []
    for frame in frames:
        if counts is not None:
            counts.frames_seen += 1
        if frame.graph.is_empty:
            if counts is not None:
                counts.empty_frames += 1
            continue
        if kept and kept[-1].graph == frame.graph:
            if counts is not None:
                counts.duplicate_frames += 1
            continue
        kept.append(frame)
    return kept


def normalize_times(times: Sequence[float]) -> list[float]:
    """Maps a question's frame times to [0, 1]: (t - t_first) / (t_last - t_first); one frame gets 0."""
    if not times:
        return []
    first, last = times[0], times[-1]
    span = last - first
    if span <= 0:
        return [0.0 for _ in times]
    return [(t - first) / span for t in times]


def assemble_episode(
    episode_id: str,
    frames: Iterable[Frame],
    questions: Iterable[Question],
    counts: DropCounts,
    max_graphs: int | None = None,
) -> Episode | None:
    """Applies :func:`select_frames` per question and keeps the union of the kept frames once.

    ``frames`` holds every frame any question may use; each question's ``frame_ids`` names its own
    (an empty list means all of them). Questions left with no frame, or with more than
    ``max_graphs`` kept graphs, are dropped and counted. Returns ``None`` when no question is left.
    """
    by_id: dict[str, Frame] = {}
    for frame in frames:
        if frame.frame_id in by_id:
            raise DataError(f"episode {episode_id}: frame {frame.frame_id!r} appears twice")
        by_id[frame.frame_id] = frame
    ordered = sorted(by_id.values(), key=lambda f: (f.t, f.frame_id))
    kept_questions: list[Question] = []
    used: dict[str, Frame] = {}
    for question in questions:
        counts.questions_seen += 1
        if question.frame_ids:
            wanted = set(question.frame_ids)
            missing = wanted - by_id.keys()
            if missing:
                raise DataError(
                    f"episode {episode_id}: question {question.question_id} names frames "
                    f"{sorted(missing)} that the episode does not hold"
                )
            candidates = [f for f in ordered if f.frame_id in wanted]
        else:
            candidates = ordered
        kept = select_frames(candidates, counts)
        if not kept:
            counts.questions_without_frames += 1
            continue
        if max_graphs is not None and len(kept) > max_graphs:
            counts.questions_over_cap += 1
            continue
        question.frame_ids = [f.frame_id for f in kept]
        used.update((f.frame_id, f) for f in kept)
        kept_questions.append(question)
    if not kept_questions:
        return None
    episode_frames = sorted(used.values(), key=lambda f: (f.t, f.frame_id))
    return Episode(episode_id=episode_id, frames=episode_frames, questions=kept_questions)


_PUNCTUATION = re.compile("[" + re.escape(string.punctuation.replace("/", "")) + "]")


def normalize_answer(text: str) -> str:
    """Scoring form of an answer: lower case, punctuation except "/" removed, "the " dropped."""
    text = _PUNCTUATION.sub(" ", text.lower())
    words = [w for w in text.split() if w != "the"]
    return " ".join(words)


def answer_matches(prediction: str, answer: str | None) -> bool:
    """The benchmarks' accuracy rule: the normalized answer occurs in the normalized prediction,
    as whole words ("door" does not match "doorway")."""
    if not answer:
        return False
    return f" {normalize_answer(answer)} " in f" {normalize_answer(prediction)} "


def rename_text(text: str, mapping: dict[str, str]) -> str:
    """``text`` with every label of ``mapping`` (whole words, any case) replaced, a capital initial kept."""
    if not mapping or not text:
        return text
    lower = {k.lower(): v for k, v in mapping.items()}
    pattern = re.compile(
        r"\b(" + "|".join(re.escape(k) for k in sorted(lower, key=len, reverse=True)) + r")\b", re.IGNORECASE
    )

    def swap(match: re.Match) -> str:
        new = lower[match.group(0).lower()]
        return new[0].upper() + new[1:] if match.group(0)[0].isupper() else new

    return pattern.sub(swap, text)


def textualize(graph: Graph, t: int | float | str) -> str:
    """The authors' text form of one graph, used by the full-text baselines and compression counts."""
    nodes = ", ".join(f"{i}: {label}" for i, label in enumerate(graph.nodes))
    edges = "; ".join(f"{s} {label} {d}" for s, d, label in graph.edges)
    return f"Start of graph {t}\nNodes:\n{nodes}\nEdges:\n{edges}\nEnd of graph {t}"
