"""Label-renaming augmentation: the objects (and actions) of some training episodes renamed on the
fly to random words (verbs), so that reading the label off the graph is the only way to name the
answer, and matching a question's verb with the edge that carries it the only way to find the node.

The word list is drawn once by the ``embed`` stage (``embed.rename_words``) from the text encoder's
own vocabulary, without any word the training split's texts use (it reads no other split: nothing
fitted depends on a test split), and embedded into the label table. The renamed questions, answers
and choices are new strings, which the collator embeds through the cached
:class:`~dygenc.data.embeddings.Embedder`. Actions are renamed to those words that are verbs
(lemminflect knows their inflections), each form of the old verb in the texts to the same form of
the new one (*threw* -> *picketed*).
"""

from __future__ import annotations

import random
import re
from collections.abc import Collection, Iterable, Sequence
from dataclasses import replace

import numpy as np
from lemminflect import getAllInflections

from dygenc.data.graphs import (
    Frame,
    action_edges,
    episode_labels,
    inflect_like,
    rename_text,
    renamed_graph,
    verb_forms,
    verb_lemmas,
)
from dygenc.data.shards import QuestionSample
from dygenc.errors import ParamsError

_WORD = re.compile(r"[a-z]+")


def draw_rename_words(vocabulary: Iterable[str], used_texts: Iterable[str], n: int, seed: int = 0) -> list[str]:
    """``n`` lower-case alphabetic words of 4 to 12 letters from ``vocabulary`` (a tokenizer's
    vocabulary) that no word of ``used_texts`` is, sorted; fewer when the vocabulary has fewer."""
    used = {w for text in used_texts for w in _WORD.findall(text.lower())}
    candidates = sorted({w for w in vocabulary if _WORD.fullmatch(w) and 4 <= len(w) <= 12 and w not in used})
    return sorted(random.Random(seed).sample(candidates, min(n, len(candidates))))


def is_verb(word: str) -> bool:
    """Whether ``word`` is a verb's base form with a past tense in lemminflect's dictionary (a word
    renaming can put in an action's place)."""
    return word in verb_lemmas(word) and bool(getAllInflections(word, "VERB").get("VBD"))


def renamed_words(objects: dict[str, str], actions: dict[str, str], whole_actions: bool = False) -> dict[str, str]:
    """The words a text is renamed by: each label of ``objects``, and every form of each old verb of
    ``actions`` to the new verb's form of the same inflection (as grounding inflects: the past
    where a form is ambiguous). With ``whole_actions`` the new label takes the old one's place whole:
    every form of the old verb with its particle becomes the new label so inflected (*plugging in*
    -> *turning on*), and the verb without its particle (*plugged the cord in*) the new verb alone;
    else only the verb changes and the text's particle stays (*switching on* -> *grabbing on*)."""
    words = dict(objects)
    for old, new in actions.items():
        verb, *particle = old.split()
        for form in verb_forms(verb):
            if whole_actions and particle:
                words[" ".join([form, *particle])] = inflect_like(new, form)
            words[form] = inflect_like(new if whole_actions and not particle else new.split()[0], form)
    return words


def rename_sample(
    sample: QuestionSample, objects: dict[str, str], actions: dict[str, str], whole_actions: bool = False
) -> QuestionSample:
    """One question with its node labels (``objects``) and actions (``actions``: old -> new)
    renamed in its graphs, question, answer and choices; times and structure stay, so its Laplacian
    PE stays valid. On the edges a renamed action's first word becomes the new verb and its
    particle stays (*switch on* -> *grab on*: renaming), or with ``whole_actions`` the new label
    replaces the old one whole (*set down* -> *put*: translation into training actions); the texts
    follow (:func:`renamed_words`)."""
    words = renamed_words(objects, actions, whole_actions)
    edges = {old: new if whole_actions else " ".join([new, *old.split()[1:]]) for old, new in actions.items()}
    q = sample.question
    question = replace(
        q,
        question=rename_text(q.question, words),
        answer=rename_text(q.answer, words) if q.answer else q.answer,
        choices=[rename_text(c, words) for c in q.choices],
    )
    frames = [Frame(f.frame_id, f.t, renamed_graph(f.graph, objects, edges)) for f in sample.frames]
    return replace(sample, frames=frames, question=question)


class LabelRenamer:
    """Renames, with probability ``objects`` per episode of a batch, every node label of the episode
    but the person to distinct random words of ``words``, and with probability ``actions`` every
    action of the episode (an edge label :func:`~dygenc.data.graphs.action_edges` finds, given the
    training ``relations``) to distinct random verbs among them, the same for all of its questions
    (so that the batch still encodes each of its graphs once).

    Whether an episode is renamed is drawn at each batch from numpy's generator, which Lightning
    seeds; the words an episode gets are drawn once (seeded by ``seed`` and the episode id), so that
    its renamed strings recur from epoch to epoch and the embedding cache holds them after the first."""

    def __init__(
        self, words: Sequence[str], objects: float, actions: float, relations: Collection[str] = (), seed: int = 0
    ) -> None:
        self.words = list(words)
        self.verbs = [w for w in self.words if is_verb(w)]
        self.objects = objects
        self.actions = actions
        self.relations = frozenset(relations)
        self.seed = seed

    def _draw(self, pool: Sequence[str], key: str, labels: Sequence[str]) -> dict[str, str]:
        if len(labels) > len(pool):
            return {}
        picks = random.Random(f"{self.seed}:{key}").sample(range(len(pool)), len(labels))
        return {label: pool[i] for label, i in zip(labels, picks)}

    def __call__(self, samples: list[QuestionSample]) -> list[QuestionSample]:
        renamings: dict[str, tuple[dict[str, str], dict[str, str]]] = {}
        out = []
        for sample in samples:
            episode = sample.episode_id
            if episode not in renamings:
                objects, actions = {}, {}
                if self.objects and np.random.random() < self.objects:
                    objects = self._draw(self.words, episode, episode_labels(sample.frames))
                if self.actions and np.random.random() < self.actions:
                    found = dict.fromkeys(a for _, a in action_edges(sample.frames, self.relations))
                    actions = self._draw(self.verbs, f"{episode}:verbs", list(found))
                renamings[episode] = objects, actions
            objects, actions = renamings[episode]
            out.append(rename_sample(sample, objects, actions) if objects or actions else sample)
        return out


def label_renamer(
    words: Sequence[str],
    section: str,
    objects: float,
    actions: float,
    embeddings: str,
    relations: Collection[str] = (),
    seed: int = 0,
) -> LabelRenamer | None:
    """The renamer a stage's ``section`` (``align`` / ``train``) asks for with its ``rename_objects``
    and ``rename_actions`` shares, drawing from the label table's ``words``; ``None`` when both are
    0. Refuses a table without words, or one without verbs among them."""
    if not objects and not actions:
        return None
    knob = f"{section}.rename_objects" if objects else f"{section}.rename_actions"
    if not words:
        raise ParamsError(
            f"{knob}={objects or actions} renames labels to the words embed.rename_words draws, but the "
            f"embeddings in {embeddings} hold none: set embed.rename_words (e.g. 5000) and re-run `dygenc embed`"
        )
    renamer = LabelRenamer(words, objects, actions, relations, seed)
    if actions and not renamer.verbs:
        raise ParamsError(
            f"{section}.rename_actions={actions} renames actions to the verbs among the words embed.rename_words "
            f"draws, but none of the {len(words)} in {embeddings} is a verb: draw more words"
        )
    return renamer
