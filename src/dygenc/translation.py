"""Episodes translated into the training vocabulary before the model answers, and its answers
translated back: how a model trained on the sample's 36 objects and 17 actions answers about a
kettle, or a whiteboard that was *wiped*.

An edge written as an inflected verb (*opening*, *picks up*; ``translation.inflected_actions``) is
first read as the action in its base form, the form training edges carry it in, unless it is a
training relation (*holding*). A node label of an episode that no training episode has
(``translation.objects``), and an action no training episode has (``translation.actions``), is
then renamed in the episode's graphs, questions
and choices to a training label of its kind that the episode does not use, each unseen label to a
distinct one, the best pairs first. A pair's score is the text encoder's cosine of the two labels
plus ``translation.context_weight`` times how much of what the unseen label is seen with on the
person's edges (a node: the relations and actions that reach it; an action: the nodes it acts on
and the relations beside it) the training label was seen with in training: a *mug* that is held and
drunk from becomes the cup, a *sip* beside *drinking_from* becomes *drink*, whatever their words
resemble. The train stage records those training contexts in the model's config
(``object_contexts``, ``action_contexts``; :func:`~dygenc.data.graphs.label_contexts`). The model
then answers about an episode made of labels it was trained on, the edge it must find carrying a
verb it knows, and the answer's labels are renamed back: its object to the episode's own label,
its verb to the unseen action in the inflection it was generated in, with the action's particle
(*Washed the table.* → *Wiped the whiteboard.*). The translation is drawn from the episode's own
graphs alone, never its questions or answers: a robot's episode is translated the same way. A
multiple-choice question's choices may name things the episode lacks: those take training labels
the episode's translation leaves free, so that every choice is asked in training words.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections import Counter
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import (
    EDGE_LABEL_SEPARATOR,
    PARTICLES,
    Frame,
    base_action,
    episode_labels,
    label_contexts,
    normalize_answer,
    rename_text,
    renamed_graph,
    verb_lemmas,
)
from dygenc.data.renaming import rename_sample, renamed_words
from dygenc.data.shards import QuestionSample
from dygenc.grounding import ARTICLES, GroundedAnswer, Grounder, LabelAttention, Match, with_verb
from dygenc.params import TranslationParams


def pair_greedily(similarity: np.ndarray, groups: Sequence[str] | None = None) -> list[tuple[int, int]]:
    """(row, column) pairs of a [rows, columns] similarity matrix, each row at most once and each
    column, or with ``groups`` (one name per column) each group of columns, at most once, the most
    similar pair first."""
    groups = list(groups) if groups is not None else list(range(similarity.shape[1]))
    pairs, rows, used = [], set(), set()
    for flat in np.argsort(-similarity, axis=None, kind="stable"):
        row, column = divmod(int(flat), similarity.shape[1])
        if row not in rows and groups[column] not in used:
            pairs.append((row, column))
            rows.add(row)
            used.add(groups[column])
    return pairs


@dataclass(frozen=True)
class Translation:
    """One episode's renaming into the training vocabulary: unseen node label -> training label
    (``objects``), unseen action -> training action (``actions``); and for its choices alone, the
    unseen objects and verbs they name that the episode does not have (``choice_objects``,
    ``choice_actions``); ``kept``: the episode's labels it leaves as they are; ``inflected``: the
    edge labels written as inflected verbs -> their base forms, read before the rest (the actions
    ``actions`` renames are those base forms)."""

    objects: dict[str, str]
    actions: dict[str, str]
    choice_objects: dict[str, str] = field(default_factory=dict)
    choice_actions: dict[str, str] = field(default_factory=dict)
    kept: frozenset[str] = frozenset()
    inflected: dict[str, str] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.objects or self.actions or self.choice_objects or self.choice_actions or self.inflected)

    def apply(self, sample: QuestionSample) -> QuestionSample:
        """The question in training labels: graphs, question, answer and choices."""
        if not self:
            return sample
        if self.inflected:
            sample = dataclasses.replace(sample, frames=base_forms(sample.frames, self.inflected))
        renamed = rename_sample(sample, self.objects, self.actions, whole_actions=True)
        if not (self.choice_objects or self.choice_actions):
            return renamed
        words = renamed_words(self.choice_objects, self.choice_actions, whole_actions=True)
        choices = [rename_text(c, words) for c in renamed.question.choices]
        return dataclasses.replace(renamed, question=dataclasses.replace(renamed.question, choices=choices))

    def label(self, label: str | None) -> str | None:
        """The episode's own label of a training label the translation put in its place."""
        back = {known: own for own, known in self.objects.items()}
        return back.get(label, label) if label is not None else None

    def action(self, label: str | None) -> str | None:
        """The episode's own action of a training action the translation put in its place, as its
        edges write it."""
        if label is None:
            return None
        back = {known: own for own, known in self.actions.items()}
        written = {base: own for own, base in self.inflected.items()}
        own = back.get(label, label)
        return written.get(own, own)

    def restore(self, answer: str, label: str | None = None) -> str:
        """An answer in training labels told in the episode's own: its objects renamed back, and a
        first word that is a form of a translated action's verb replaced by the episode's action
        (``label``, the training-side label the answer names, tells which final words are its
        object). Whole labels are renamed: a kept label that holds a renamed one stays (*canvas bag*
        beside a *bag* in a tote's place)."""
        if not self or not answer.strip():
            return answer
        back = {label: label for label in self.kept} | {known: own for own, known in self.objects.items()}
        answer = rename_text(answer, back)
        lemmas = set(verb_lemmas(answer.split()[0]))
        action = next((own for own, known in self.actions.items() if known.split()[0] in lemmas), None)
        if action is None:
            return answer
        own = self.label(label)
        named = own is not None and f" {normalize_answer(answer)}".endswith(f" {normalize_answer(own)}")
        return with_verb(answer, action, len(own.split()) if named else 0)

    def grounded(
        self,
        grounder: Grounder,
        answer: str,
        match: Match | None,
        frames: Sequence[Frame],
        attention: LabelAttention | None = None,
    ) -> GroundedAnswer:
        """An answer to the translated question (``answer``, its ``match`` and the ``frames`` in
        training labels) grounded (:meth:`Grounder.ground`) and told in the episode's own labels."""
        label = match.label if match else None
        found = grounder.ground(answer, match, frames, attention)
        grounded = self.restore(found.grounded, label)
        action = found.action
        return GroundedAnswer(
            generated=self.restore(answer, label),
            grounded=grounded,
            node=dataclasses.replace(match, label=self.label(label)) if match else None,
            action=dataclasses.replace(action, action=self.action(action.action), answer=grounded) if action else None,
        )


NO_TRANSLATION = Translation({}, {})


def base_forms(frames: Sequence[Frame], inflected: dict[str, str]) -> list[Frame]:
    """``frames`` with each edge label part of ``inflected`` in its base form."""
    if not inflected:
        return list(frames)
    return [Frame(f.frame_id, f.t, renamed_graph(f.graph, {}, inflected)) for f in frames]


class Translator:
    """Translates episodes into a model's training vocabulary (:class:`Translation`)."""

    def __init__(
        self,
        embedder: Embedder,
        params: TranslationParams,
        objects: dict[str, Sequence[str]],
        actions: dict[str, Sequence[str]],
        relations: Iterable[str],
    ) -> None:
        """``objects``, ``actions``: the model's training node labels and actions, each with what
        it was seen with (:func:`~dygenc.data.graphs.label_contexts`; its config's
        ``object_contexts``, ``action_contexts``), ``relations`` its training relations."""
        self.embedder = embedder
        self.params = params
        self.relations = frozenset(relations)
        self.objects = Vocabulary(objects if params.objects else None)
        self.actions = Vocabulary(actions if params.actions else None)
        self.action_verbs = {
            action.split()[0] for action in self.actions.contexts
        }  # a particle's verb: "switch on" -> "switch"

    @classmethod
    def for_model(cls, embedder: Embedder, params: TranslationParams, config: dict) -> Translator:
        return cls(embedder, params, config["object_contexts"], config["action_contexts"], config["relation_labels"])

    def __bool__(self) -> bool:
        return bool(self.objects or self.actions or self.params.inflected_actions)

    def translation(self, frames: Sequence[Frame], choices: Sequence[str] = ()) -> Translation:
        """The translation of an episode's graph sequence, and of what its question's ``choices``
        name beyond it. A distractor naming a thing the episode lacks would otherwise keep its unseen
        word while the right choice is asked in a training one: it takes a training label too, one
        the episode's translation leaves free, by its words alone (the episode shows nothing of it)."""
        inflected = self.inflected_actions(frames)
        frames = base_forms(frames, inflected)
        objects, actions = label_contexts(frames, self.relations)
        labels = episode_labels(frames) if self.objects else []
        own_objects = self._pair({label: objects.get(label, set()) for label in labels}, self.objects)
        own_actions = self._pair(actions if self.actions else {}, self.actions, by_verb=True)
        outside_objects, outside_verbs = self._outside(choices, labels, actions) if self.params.choices else ({}, {})
        return Translation(
            own_objects,
            own_actions,
            self._pair(outside_objects, self.objects, taken={*labels, *own_objects.values()}),
            self._pair(outside_verbs, self.actions, taken={*actions, *own_actions.values()}, by_verb=True),
            frozenset(label for label in labels if label not in own_objects),
            inflected,
        )

    def inflected_actions(self, frames: Sequence[Frame]) -> dict[str, str]:
        """The episode's edge labels written as inflected verbs -> their base forms
        (:func:`~dygenc.data.graphs.base_action`, given the training relations); none with
        ``translation.inflected_actions`` off."""
        if not self.params.inflected_actions:
            return {}
        parts = {p for f in frames for *_, joined in f.graph.edges for p in joined.split(EDGE_LABEL_SEPARATOR)}
        return {part: base for part in sorted(parts) if (base := base_action(part, self.relations))}

    def __call__(self, samples: Sequence[QuestionSample]) -> tuple[list[QuestionSample], list[Translation]]:
        """The questions in training labels, with each one's translation (of its own frames and choices)."""
        translations = [self.translation(s.frames, s.question.choices) if self else NO_TRANSLATION for s in samples]
        return [t.apply(s) for t, s in zip(translations, samples)], translations

    def _outside(
        self, choices: Sequence[str], labels: Sequence[str], actions: Iterable[str]
    ) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
        """The unseen objects and verbs ``choices`` name that neither the episode (its ``labels``,
        its ``actions``) nor training has, each with an empty context. A choice names an object
        (*The kettle.*) or an action on one (*Polished the kettle.*, *Set down the kettle.*): a verb
        first, then any particles, then the object."""
        known_verbs = self.action_verbs | {action.split()[0] for action in actions}
        objects: dict[str, set[str]] = {}
        verbs: dict[str, set[str]] = {}
        for choice in choices:
            words = normalize_answer(choice).split()
            names_object = (choice.lower().split() or [""])[0] in ARTICLES  # "The kettle."
            lemmas = verb_lemmas(words[0]) if len(words) > 1 and not names_object else ()
            if lemmas:
                if self.actions and not known_verbs.intersection(lemmas):
                    verbs[lemmas[0]] = set()
                words = list(itertools.dropwhile(lambda w: w in PARTICLES, words[1:]))
            label = " ".join(words)
            if self.objects and label and label not in self.objects.contexts and label not in labels:
                objects[label] = set()
        return objects, verbs

    def _pair(
        self, seen: dict[str, set[str]], known: Vocabulary, taken: Collection[str] = (), by_verb: bool = False
    ) -> dict[str, str]:
        """Each label of ``seen`` (label -> what the episode shows it with) that ``known`` lacks to a
        distinct known label neither ``seen`` nor ``taken`` holds: the best pairs first by cosine +
        ``translation.context_weight`` x :meth:`Vocabulary.fit`. With ``by_verb`` (actions) a verb
        is one label, its particles aside: no two unseen actions take *turn* and *turn on*, nor one
        the verb of an action the episode keeps, so that an answer's verb tells back one action."""
        key = (lambda label: label.split()[0]) if by_verb else (lambda label: label)
        unseen = [label for label in seen if label not in known.contexts]
        kept = {key(label) for label in [*seen, *taken] if label not in unseen}
        free = [label for label in known.contexts if key(label) not in kept]
        if not unseen or not free:
            return {}
        vectors = self.embedder.embed([*unseen, *free])
        vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
        score = vectors[: len(unseen)] @ vectors[len(unseen) :].T  # [unseen, free]
        if self.params.context_weight:
            score = score + self.params.context_weight * np.array(
                [[known.fit(seen[u], k) for k in free] for u in unseen]
            )
        return {unseen[i]: free[j] for i, j in pair_greedily(score, [key(label) for label in free])}


class Vocabulary:
    """Training labels of one kind (node labels or actions), each with what it was seen with."""

    def __init__(self, contexts: dict[str, Sequence[str]] | None) -> None:
        self.contexts = {label: frozenset(items) for label, items in (contexts or {}).items()}
        self.seen_with = Counter(item for items in self.contexts.values() for item in items)

    def weight(self, item: str) -> float:
        """An item every label is seen with (*near*) tells nothing (0); one few are, much."""
        return math.log((len(self.contexts) + 1) / (self.seen_with[item] + 1))

    def __bool__(self) -> bool:
        return bool(self.contexts)

    def fit(self, context: Iterable[str], label: str) -> float:
        """How much of an unseen label's ``context`` the known ``label`` was seen with in training,
        each item weighted by how few labels were (1: all of it, 0: none or no context)."""
        weights = {item: self.weight(item) for item in context}
        total = sum(weights.values())
        return sum(w for item, w in weights.items() if item in self.contexts[label]) / total if total else 0.0
