"""Label-renaming augmentation: objects renamed on the fly to random words while training, so that
reading the label off the graph is the only way to name the answer.

The word list is drawn once by the ``embed`` stage (``embed.rename_words``) from the text encoder's
own vocabulary, without any word that any split's texts use (so no test word, the open-vocabulary
splits' held-out words included, is ever trained on), and embedded into the label table: renamed
graphs are looked up like any other. The renamed questions, answers and choices are new strings,
embedded through the cached :class:`~dygenc.data.embeddings.Embedder` by the collator.
"""

from __future__ import annotations

import random
import re
from collections.abc import Iterable, Sequence
from dataclasses import replace

import numpy as np

from dygenc.data.graphs import Frame, Graph, episode_labels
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


def rename_sample(sample: QuestionSample, mapping: dict[str, str]) -> QuestionSample:
    """One question with its node labels renamed in its graphs, question, answer and choices (edge
    labels, times and structure unchanged, so its Laplacian PE stays valid)."""
    frames = [
        Frame(f.frame_id, f.t, Graph(tuple(mapping.get(n, n) for n in f.graph.nodes), f.graph.edges))
        for f in sample.frames
    ]
    q = sample.question
    question = replace(
        q,
        question=rename_text(q.question, mapping),
        answer=rename_text(q.answer, mapping) if q.answer else q.answer,
        choices=[rename_text(c, mapping) for c in q.choices],
    )
    return replace(sample, frames=frames, question=question)


class LabelRenamer:
    """Renames, with probability ``probability`` per episode of a batch, every node label of the
    episode but the person to distinct random words, the same for all of its questions (so the
    batch still encodes each of its graphs once). Whether an episode is renamed is drawn each time
    from numpy's generator, which Lightning seeds; its words are drawn once per episode (seeded by
    ``seed`` and the episode id), so that the renamed strings recur from epoch to epoch and are
    embedded once (drawn anew at every renaming, their embedding took stage 1 from 214 s to 528 s at
    a share of 0.5; drawn once, 266 s at 0.25)."""

    def __init__(self, words: Sequence[str], probability: float, seed: int = 0) -> None:
        if not 0 <= probability <= 1:
            raise ValueError(f"renaming probability {probability} is not in [0, 1]")
        self.words = list(words)
        self.probability = probability
        self.seed = seed

    def words_for(self, episode_id: str, labels: Sequence[str]) -> dict[str, str]:
        """The episode's renaming: each label to a distinct word, the same at every call."""
        picks = random.Random(f"{self.seed}:{episode_id}").sample(range(len(self.words)), len(labels))
        return {label: self.words[i] for label, i in zip(labels, picks)}

    def __call__(self, samples: list[QuestionSample]) -> list[QuestionSample]:
        mappings: dict[str, dict[str, str]] = {}
        out = []
        for sample in samples:
            if sample.episode_id not in mappings:
                labels = episode_labels(sample.frames)
                renamed = np.random.random() < self.probability and len(labels) <= len(self.words)
                mappings[sample.episode_id] = self.words_for(sample.episode_id, labels) if renamed else {}
            mapping = mappings[sample.episode_id]
            out.append(rename_sample(sample, mapping) if mapping else sample)
        return out


def label_renamer(
    words: Sequence[str], probability: float, knob: str, embeddings: str, seed: int = 0
) -> LabelRenamer | None:
    """The renamer a stage's ``knob`` (``align.rename_labels`` / ``train.rename_labels``) asks for,
    drawing from the label table's ``words``; ``None`` when the knob is 0. Refuses a table without words."""
    if not probability:
        return None
    if not words:
        raise ParamsError(
            f"{knob}={probability} renames labels to the words embed.rename_words embeds, but the "
            f"embeddings in {embeddings} hold none: set embed.rename_words (e.g. 5000) and re-run `dygenc embed`"
        )
    return LabelRenamer(words, probability, seed)
