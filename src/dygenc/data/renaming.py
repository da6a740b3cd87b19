"""Label-renaming augmentation: objects (and actions) renamed on the fly to random words (verbs)
while training, so that reading the label off the graph is the only way to name the answer, and
matching a question's verb with the edge that carries it the only way to find the node.

The word list is drawn once by the ``embed`` stage (``embed.rename_words``) from the text encoder's
own vocabulary, without any word that any split's texts use (so no test word, the open-vocabulary
splits' held-out words included, is ever trained on), and embedded into the label table: renamed
graphs are looked up like any other. The renamed questions, answers and choices are new strings,
embedded through the cached :class:`~dygenc.data.embeddings.Embedder` by the collator. Actions
are renamed to those words that are verbs (lemminflect knows their inflections), each form of the
old verb in the texts to the same form of the new one (*threw* → *picketed*), the renamed edge
labels embedded on the fly as well.
"""

from __future__ import annotations

import random
import re
from collections.abc import Collection, Iterable, Sequence
from dataclasses import replace

import numpy as np
from lemminflect import getAllInflections

from dygenc.data.graphs import (
    EDGE_LABEL_SEPARATOR,
    Frame,
    Graph,
    action_edges,
    episode_labels,
    inflect_like,
    verb_forms,
    verb_lemmas,
)
from dygenc.data.shards import QuestionSample
from dygenc.errors import ParamsError

_WORD = re.compile(r"[a-z]+")


def draw_rename_words(vocabulary: Iterable[str], used_texts: Iterable[str], n: int, seed: int = 0) -> list[str]:
    """``n`` lower-case alphabetic words of 4 to 12 letters from ``vocabulary`` (a tokenizer's
    vocabulary) that no word of ``used_texts`` (every string of every split) is, sorted; fewer when
    the vocabulary has fewer."""
    used = {w for text in used_texts for w in _WORD.findall(text.lower())}
    candidates = sorted({w for w in vocabulary if _WORD.fullmatch(w) and 4 <= len(w) <= 12 and w not in used})
    return sorted(random.Random(seed).sample(candidates, min(n, len(candidates))))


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


def is_verb(word: str) -> bool:
    """Whether ``word`` is a verb's base form with a past tense in lemminflect's dictionary (a word
    renaming can put in an action's place)."""
    return word in verb_lemmas(word) and bool(getAllInflections(word, "VERB").get("VBD"))


def rename_sample(
    sample: QuestionSample,
    mapping: dict[str, str],
    verbs: dict[str, str] | None = None,
    whole_labels: bool = False,
) -> QuestionSample:
    """One question with its node labels (``mapping``) and action labels (``verbs``: action -> a
    verb) renamed in its graphs, question, answer and choices (times and structure unchanged, so
    its Laplacian PE stays valid). A renamed action's first word is the new verb, its particle
    stays (*switch on* → *grab on*), or with ``whole_labels`` the new label replaces the old
    whole (*set down* → *put*: translation into training actions); in the texts every form of the
    old verb takes the new verb's form of the same inflection (as grounding inflects: the past
    where a form is ambiguous)."""
    verbs = verbs or {}
    words = dict(mapping)
    for old, new in verbs.items():
        verb = old.split()[0]
        words.update({form: inflect_like(new, form) for form in verb_forms(verb)})
    edges = {old: new if whole_labels else " ".join([new, *old.split()[1:]]) for old, new in verbs.items()}

    def graph(g: Graph) -> Graph:
        renamed = tuple(
            (s, d, EDGE_LABEL_SEPARATOR.join(edges.get(p, p) for p in label.split(EDGE_LABEL_SEPARATOR)))
            for s, d, label in g.edges
        )
        return Graph(tuple(mapping.get(n, n) for n in g.nodes), renamed if edges else g.edges)

    frames = [Frame(f.frame_id, f.t, graph(f.graph)) for f in sample.frames]
    q = sample.question
    question = replace(
        q,
        question=rename_text(q.question, words),
        answer=rename_text(q.answer, words) if q.answer else q.answer,
        choices=[rename_text(c, words) for c in q.choices],
    )
    return replace(sample, frames=frames, question=question)


class LabelRenamer:
    """Renames, with probability ``probability`` per episode of a batch, every node label of the
    episode but the person to distinct random words, and with probability ``verb_probability``
    every action of the episode (an edge label :func:`~dygenc.data.graphs.action_edges` finds, given
    the training ``relations``) to distinct random verbs of ``words``, the same for all of its
    questions (so the batch still encodes each of its graphs once). Whether an episode is renamed is
    drawn each time from numpy's generator, which Lightning seeds; its words are drawn once per
    episode (seeded by ``seed`` and the episode id), so that the renamed strings recur from epoch to
    epoch and are embedded once (drawn anew at every renaming, their embedding took stage 1 from 214
    s to 528 s at a share of 0.5; drawn once, 266 s at 0.25)."""

    def __init__(
        self,
        words: Sequence[str],
        probability: float,
        seed: int = 0,
        verb_probability: float = 0.0,
        relations: Collection[str] = (),
    ) -> None:
        for p in (probability, verb_probability):
            if not 0 <= p <= 1:
                raise ValueError(f"renaming probability {p} is not in [0, 1]")
        self.words = list(words)
        self.verbs = [w for w in self.words if is_verb(w)]
        self.probability = probability
        self.verb_probability = verb_probability
        self.relations = frozenset(relations)
        self.seed = seed

    def words_for(self, episode_id: str, labels: Sequence[str]) -> dict[str, str]:
        """The episode's renaming: each label to a distinct word, the same at every call."""
        picks = random.Random(f"{self.seed}:{episode_id}").sample(range(len(self.words)), len(labels))
        return {label: self.words[i] for label, i in zip(labels, picks)}

    def verbs_for(self, episode_id: str, actions: Sequence[str]) -> dict[str, str]:
        """The episode's renaming of its actions: each to a distinct verb, the same at every call."""
        picks = random.Random(f"{self.seed}:{episode_id}:verbs").sample(range(len(self.verbs)), len(actions))
        return {action: self.verbs[i] for action, i in zip(actions, picks)}

    def __call__(self, samples: list[QuestionSample]) -> list[QuestionSample]:
        mappings: dict[str, tuple[dict[str, str], dict[str, str]]] = {}
        out = []
        for sample in samples:
            if sample.episode_id not in mappings:
                labels = episode_labels(sample.frames)
                renamed = np.random.random() < self.probability and len(labels) <= len(self.words)
                # drawn only when verbs are renamed: renaming objects alone keeps its random stream
                acted = bool(self.verb_probability) and np.random.random() < self.verb_probability
                actions = (
                    list(dict.fromkeys(a for _, a in action_edges(sample.frames, self.relations))) if acted else []
                )
                mappings[sample.episode_id] = (
                    self.words_for(sample.episode_id, labels) if renamed else {},
                    self.verbs_for(sample.episode_id, actions) if acted and len(actions) <= len(self.verbs) else {},
                )
            objects, verbs = mappings[sample.episode_id]
            out.append(rename_sample(sample, objects, verbs) if objects or verbs else sample)
        return out


def label_renamer(
    words: Sequence[str],
    section: str,
    probability: float,
    verb_probability: float,
    embeddings: str,
    relations: Collection[str] = (),
    seed: int = 0,
) -> LabelRenamer | None:
    """The renamer a stage's ``section`` (``align`` / ``train``) asks for with its ``rename_labels``
    (``probability``) and ``rename_verbs`` (``verb_probability``), drawing from the label table's
    ``words``; ``None`` when both are 0. Refuses a table without words, or without verbs among them."""
    if not probability and not verb_probability:
        return None
    knob = f"{section}.rename_labels" if probability else f"{section}.rename_verbs"
    if not words:
        raise ParamsError(
            f"{knob}={probability or verb_probability} renames labels to the words embed.rename_words embeds, but the "
            f"embeddings in {embeddings} hold none: set embed.rename_words (e.g. 5000) and re-run `dygenc embed`"
        )
    renamer = LabelRenamer(words, probability, seed, verb_probability, relations)
    if verb_probability and not renamer.verbs:
        raise ParamsError(
            f"{section}.rename_verbs={verb_probability} renames actions to the verbs among the words "
            f"embed.rename_words embeds, but the {len(words)} in {embeddings} hold none: embed more words"
        )
    return renamer
