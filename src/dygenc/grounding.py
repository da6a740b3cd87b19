"""Answers grounded in the episode's own graphs: the object an answer names, found among the
episode's node labels through the text encoder.

A generated answer names its object last (``The box.``, ``took box``): an answer that contains a node
label of its episode (the person aside) names it; otherwise each run of its final words is compared by
cosine with the embeddings of the episode's labels, and with ``grounding.enabled`` the closest run is
replaced by its nearest label when their similarity is at least ``grounding.min_similarity``: a
model that emits a training-vocabulary word ("towel") for an object it never saw ("washcloth") is
mapped back to the graph. With ``grounding.pointer_weight`` w > 0 the graph path points too: the
label chosen maximizes (cosine of the run with the label) + w x (the share of the question's
attention that the label's nodes take, :meth:`GraphPath.node_attention`), so the node the graph
path found wins even when the word generated resembles another label, or none. The same match
tells a robot which node (label, frames, node ids) the answer is about (``dygenc answer --explain``).

With ``grounding.actions`` the answer's verb is grounded too: an answer that starts with a verb
("Held the pillow.") whose episode has no action edge of that verb (the model wrote a training verb
for one it never saw) takes the action on the edge from the person to the node it names ("cut"),
inflected as the generated verb was (*held* is a past tense: *cut*; *hid*, *switched on*). An action is
an edge label in a verb's base form that the model never saw as a relation (its training edge
labels no training answer names as its action: ``relation_labels`` of the model's config). Where the
node has several actions, the one in the frame the pointer weighs most for that node is taken (the
latest without the pointer).

With ``grounding.absent_labels`` an answer that names a training label (an object the model was
trained on) that neither its episode nor its question has is grounded however far its words are
from every label of the episode: the model wrote a word of its training world (*the light*) for
something in this one, and the episode's label the match chooses replaces it whatever the
similarity. An answer about something the question names (*Did they take the cup or the box?*)
keeps it.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from lemminflect import getAllLemmas, getInflection

from dygenc.data.batch import Batch, slot_labels
from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import PERSON, Frame, action_edges, inflect_like, normalize_answer, verb_lemmas
from dygenc.data.shards import QuestionSample
from dygenc.params import GroundingParams

MAX_SLOT_WORDS = 4  # the longest run of final words tried as the answer's object
ARTICLES = frozenset({"the", "a", "an"})
DETERMINERS = ARTICLES | {"some"}  # what an answer puts before its object ("taking some groceries")


def object_slots(answer: str) -> list[tuple[str, str]]:
    """(text kept before, candidate object) for each run of the answer's final words, up to
    ``MAX_SLOT_WORDS``, without the closing punctuation: an answer names its object last
    ("The box.", "took box", "Took the box."). A run whose second word is a determiner is not an
    object: in "refrigerating a cup" or "with a lid" the object follows the determiner, and a label
    matched to the whole run would drop the verb or the preposition."""
    words = answer.strip().rstrip(".!?,;: ").split()
    return [
        (" ".join(words[:i]), " ".join(words[i:]))
        for i in range(max(0, len(words) - MAX_SLOT_WORDS), len(words))
        if i + 1 >= len(words) or words[i + 1].lower() not in DETERMINERS
    ]


def names_plural(label: str) -> bool:
    """Whether a label's head noun is a plural: a regular one (*groceries*, *hands*) or a noun whose
    only form is its plural (*clothes*, *scissors*); the head is its last word before any
    *with ...*, of the last of its ``/`` alternatives."""
    head = label.split(" with ")[0].split()[-1].split("/")[-1].lower() if label.strip() else ""
    lemmas = getAllLemmas(head, "NOUN").get("NOUN", ())
    if not lemmas:
        return False
    return head not in lemmas or (head.endswith("s") and getInflection(head, "NNS") == (head,))


def verb_particles(phrases: Iterable[str]) -> dict[str, str]:
    """Per verb form, the particle the training answers put after it (*drank* -> *from*, *putting* ->
    *down*, *took* -> none), from ``answer_phrases`` (:func:`~dygenc.data.graphs.answer_phrases`, most
    frequent first: the most frequent phrase of a form decides)."""
    particles: dict[str, str] = {}
    for phrase in phrases:
        verb, *rest = phrase.lower().split()
        particles.setdefault(verb, " ".join(w for w in rest if w not in DETERMINERS))
    return particles


def with_verb(answer: str, action: str, object_words: int = 0, particles: dict[str, str] | None = None) -> str:
    """``answer`` with its first word (a verb form) replaced by ``action`` in that form's inflection
    and capitalization; with ``object_words`` n, the words between the verb and the answer's last n
    (its object) but the articles go: the generated particle belongs to the generated verb. A
    one-word action then takes the particle its form has in ``particles`` (:func:`verb_particles`:
    *lay sofa* grounded to *sit* is *sat on sofa*); an action with a particle has its own."""
    words = answer.strip().rstrip(".!?,;: ").split()
    generated = words[0]
    verb = inflect_like(action, generated)
    middle = words[1 : len(words) - object_words]
    if object_words:
        particle = (particles or {}).get(verb, "") if len(action.split()) == 1 else ""
        middle = particle.split() + [w for w in middle if w.lower() in DETERMINERS]
    verb = verb[0].upper() + verb[1:] if generated[0].isupper() else verb
    end = "." if answer.rstrip().endswith(".") else ""
    return " ".join([verb, *middle, *words[len(words) - object_words :]]) + end


@dataclass
class Match:
    """The episode label an answer names: one it contains (``exact``, similarity 1), else the label
    chosen for one of its final word runs, which ``before`` precedes: the nearest by cosine, or with
    the graph path's pointer the best by cosine and attention together. ``similarity`` is the chosen label's
    cosine with its run, ``closest`` the highest cosine of any run with any label (whether the answer
    names something like a label at all: what ``grounding.min_similarity`` gates)."""

    label: str
    similarity: float
    exact: bool
    before: str = ""
    closest: float = 1.0
    absent: bool = False  # the answer names a training label that its episode and question lack

    def located(self, frames: Sequence[Frame]) -> dict:
        """The label with the frames it appears in and its node id in each (what a robot acts on)."""
        nodes = {f.frame_id: f.graph.nodes.index(self.label) for f in frames if self.label in f.graph.nodes}
        return {
            "label": self.label,
            "similarity": round(self.similarity, 4),
            "exact": self.exact,
            "frames": list(nodes),
            "node_ids": nodes,
        }


def named_label(text: str, labels: Sequence[str]) -> str | None:
    """The longest of ``labels`` that ``text`` names as whole words (normalized), or None."""
    said = f" {normalize_answer(text)} "
    named = [c for c in labels if normalize_answer(c) and f" {normalize_answer(c)} " in said]
    return max(named, key=len) if named else None


@dataclass(frozen=True)
class LabelAttention:
    """One question's node attention by episode label: ``frames[label][k]`` is the share of the
    question's attention that the label's nodes take in frame k (the shares of all labels and
    frames, the person's aside, sum to at most 1)."""

    frames: dict[str, dict[int, float]]

    def share(self, label: str | None) -> float:
        """The label's share over all frames (0 for a label the episode lacks, or None)."""
        return sum(self.frames.get(label, {}).values()) if label is not None else 0.0


def node_attention_shares(model, batch: Batch, samples: Sequence[QuestionSample]) -> list[LabelAttention] | None:
    """The graph path's node attention per question of ``batch`` (``samples``, collated) by label
    (:func:`attention_shares`); None for a model without question pooling and Q-Former."""
    path = model.graph_path
    if path is None or not path.points_at_nodes:
        return None
    return attention_shares(path.node_attention(batch.graphs, batch.question_emb).cpu().numpy(), samples)


def attention_shares(node_attention: np.ndarray, samples: Sequence[QuestionSample]) -> list[LabelAttention]:
    """Per question, each label's share of its node attention frame by frame ([R] rows of
    :meth:`GraphPath.node_attention`, laid out as :func:`slot_labels` says), the person left out."""
    frames = [f for s in samples for f in range(len(s.frames)) for _ in s.frames[f].graph.nodes]  # [R]
    shares: list[dict[str, dict[int, float]]] = [defaultdict(lambda: defaultdict(float)) for _ in samples]
    for (question, label), frame, weight in zip(slot_labels(samples), frames, node_attention.tolist()):
        if label != PERSON:
            shares[question][label][frame] += weight
    return [LabelAttention({label: dict(by_frame) for label, by_frame in s.items()}) for s in shares]


@dataclass
class ActionMatch:
    """The action an answer was given: the edge label (``action``) from the person to the answer's
    node in frame ``frame`` (an index into the question's frames), and the answer rewritten with it."""

    action: str
    frame: int
    answer: str

    def located(self, frames: Sequence[Frame]) -> dict:
        """The action with the frame it was taken from (what a robot acts on)."""
        return {"label": self.action, "frame_id": frames[self.frame].frame_id}


@dataclass
class GroundedAnswer:
    """An answer as generated and as grounded, with the label it names (``node``) and the action
    its verb was given (``action``; None where it kept its verb)."""

    generated: str
    grounded: str
    node: Match | None
    action: ActionMatch | None


class Grounder:
    """Matches answers to episode labels through the (cached) text encoder."""

    def __init__(
        self,
        embedder: Embedder,
        params: GroundingParams,
        relations: Iterable[str],
        label_free_answers: Iterable[str] = (),
        training_labels: Iterable[str] = (),
        answer_phrases: Iterable[str] = (),
    ) -> None:
        """``relations``: the model's training relations (``relation_labels`` of its config), never
        taken for an action; ``label_free_answers``: the training answers that name no label
        (normalized), which are never grounded; ``training_labels``: the node labels of its
        training episodes (``grounding.absent_labels``); ``answer_phrases``: what its training answers put
        before a label (the particle a grounded verb takes, :func:`verb_particles`)."""
        self.embedder = embedder
        self.params = params
        self.relations = frozenset(relations)
        self.label_free = frozenset(label_free_answers)
        self.training_labels = tuple(training_labels)
        self.particles = verb_particles(answer_phrases)

    @classmethod
    def for_model(cls, embedder: Embedder, params: GroundingParams, config: dict) -> Grounder:
        """The grounder of a saved model, with what its config records of its training answers."""
        return cls(
            embedder,
            params,
            config["relation_labels"],
            config["label_free_answers"],
            config["object_contexts"],
            config["answer_phrases"],
        )

    def match(
        self,
        answers: Sequence[str],
        labels: Sequence[Sequence[str]],
        attention: Sequence[LabelAttention] | None = None,
        questions: Sequence[str] | None = None,
    ) -> list[Match | None]:
        """Per answer the label of its episode (``labels[i]``) it names; None without labels, and
        for an answer the training answers gave without naming a label (*yes*). With
        ``grounding.absent_labels`` a match is ``absent`` where the answer names a training label
        that the episode lacks and the question (``questions[i]``, where given) does not name.
        ``attention`` (per answer, the share of the question's node attention each label takes:
        :func:`attention_shares`) adds the graph path's pointer at ``grounding.pointer_weight``;
        without it, or at weight 0, text similarity alone decides."""
        weight = self.params.pointer_weight if attention is not None else 0.0
        slots = [object_slots(a) for a in answers]
        texts = [t for row in slots for _, t in row] + [label for row in labels for label in row]
        texts = list(dict.fromkeys(texts))
        vectors = self.embedder.embed(texts) if texts else np.zeros((0, 1), dtype=np.float32)
        vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
        row = {t: i for i, t in enumerate(texts)}
        out: list[Match | None] = []
        for i, (answer, runs, candidates) in enumerate(zip(answers, slots, labels)):
            if not candidates or not runs or normalize_answer(answer) in self.label_free:
                out.append(None)
                continue
            named = named_label(answer, candidates)
            if named is not None:
                out.append(Match(named, 1.0, True))
                continue
            sims = vectors[[row[t] for _, t in runs]] @ vectors[[row[c] for c in candidates]].T  # [runs, labels]
            score = sims + weight * np.array([attention[i].share(c) for c in candidates]) if weight else sims
            best_run, best_label = np.unravel_index(int(np.argmax(score)), score.shape)
            chosen = float(sims[best_run, best_label])
            trained = named_label(answer, self.training_labels) if self.params.absent_labels else None
            absent = trained is not None and (questions is None or named_label(questions[i], [trained]) is None)
            before, run = runs[best_run]
            article, *rest = run.split()
            if rest and article.lower() in DETERMINERS:  # "watching a phone": the label replaces "phone"
                before = f"{before} {article}".strip()
            out.append(Match(candidates[best_label], chosen, False, before, float(sims.max()), absent))
        return out

    def ground_object(self, answer: str, match: Match | None) -> str:
        """The answer with its object replaced by the matched label where the match is close enough,
        or names a training label absent from the episode (``grounding.absent_labels``; whether
        grounding is on is the caller's choice), the article before it agreeing with the label (*a*
        or *some* where the label is plural: *taking a grocery* -> *taking some groceries*, *holding
        some groceries* -> *holding a box*); else the answer as generated."""
        if match is None or match.exact:
            return answer
        if match.closest < self.params.min_similarity and not match.absent:
            return answer
        end = "." if answer.rstrip().endswith(".") else ""
        before = match.before.split()
        if before and before[-1].lower() in {"a", "an", "some"}:
            if names_plural(match.label):
                before[-1] = "some"
            elif before[-1].lower() == "some":
                before[-1] = "a"
        return " ".join([*before, match.label]) + end

    def ground_action(
        self, answer: str, label: str, frames: Sequence[Frame], attention: LabelAttention | None = None
    ) -> ActionMatch | None:
        """The action for an answer that ends with ``label`` and starts with a verb no action edge of
        the episode has (``grounding.actions``): the action on an edge from the person to ``label``'s
        node, from the frame ``attention`` weighs most for it (else the latest), inflected as the
        generated verb; None where the answer keeps its verb."""
        if not self.params.actions:
            return None
        words = answer.strip().rstrip(".!?,;: ").split()
        n = len(label.split())
        if len(words) <= n or normalize_answer(" ".join(words[-n:])) != normalize_answer(label):
            return None
        generated = words[0]
        lemmas = verb_lemmas(generated)
        if not lemmas or any(a.split()[0] in lemmas for _, a in action_edges(frames, self.relations)):
            return None
        candidates = action_edges(frames, self.relations, label)
        if not candidates:
            return None
        weights = attention.frames.get(label, {}) if attention is not None else {}
        frame, action = max(candidates, key=lambda c: (weights.get(c[0], 0.0), c[0]))
        return ActionMatch(action, frame, with_verb(answer, action, n, self.particles))

    def ground(
        self,
        answer: str,
        match: Match | None,
        frames: Sequence[Frame] = (),
        attention: LabelAttention | None = None,
    ) -> GroundedAnswer:
        """The answer grounded: its object (:meth:`ground_object`), then its verb on the episode's
        ``frames`` (:meth:`ground_action`)."""
        grounded = self.ground_object(answer, match)
        action = self.ground_action(grounded, match.label, frames, attention) if match is not None else None
        return GroundedAnswer(answer, action.answer if action is not None else grounded, match, action)
