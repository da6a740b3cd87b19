"""Answers grounded in the episode's own graphs: the object an answer names, found among the
episode's node labels through the text encoder.

A generated answer names its object last (``The box.``, ``Took the box.``): that slot is compared by
cosine with the embeddings of the episode's node labels (the person aside). With ``grounding.enabled``
a slot that is no label of the episode is replaced by the nearest label when their similarity is at
least ``grounding.min_similarity``: a model that emits a training-vocabulary word ("towel") for an
object it never saw ("washcloth") is mapped back to the graph. The same match tells a robot which node
(label, frames, node ids) the answer is about (``dygenc answer --explain``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import Frame, normalize_answer
from dygenc.params import GroundingParams

PERSON = "person"  # the subject of every question, never its answer
_LAST_THE = re.compile(r"^(.*\bthe\s+)(.+?)[\s.!?,;:]*$", re.IGNORECASE | re.DOTALL)


def object_slot(answer: str) -> tuple[str, str]:
    """(text before the object, the object) of an answer: what follows its last "the", else all of
    it, without the closing punctuation."""
    match = _LAST_THE.match(answer.strip())
    if match:
        return match.group(1), match.group(2)
    return "", answer.strip().rstrip(".!?,;: ")


def episode_labels(frames: Sequence[Frame]) -> list[str]:
    """The distinct node labels of a graph sequence but the person, in order of first appearance."""
    return list(dict.fromkeys(label for f in frames for label in f.graph.nodes if label != PERSON))


@dataclass
class Match:
    """The episode label an answer names: exactly (similarity 1) or the nearest by cosine."""

    label: str
    similarity: float
    exact: bool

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


class Grounder:
    """Matches answers to episode labels through the (cached) text encoder."""

    def __init__(self, embedder: Embedder, params: GroundingParams) -> None:
        self.embedder = embedder
        self.params = params

    def match(self, answers: Sequence[str], labels: Sequence[Sequence[str]]) -> list[Match | None]:
        """Per answer the label of its episode (``labels[i]``) it names; None without labels."""
        slots = [object_slot(a)[1] for a in answers]
        texts = list(dict.fromkeys([*slots, *(label for row in labels for label in row)]))
        vectors = self.embedder.embed(texts) if texts else np.zeros((0, 1), dtype=np.float32)
        vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
        row = {t: i for i, t in enumerate(texts)}
        out: list[Match | None] = []
        for slot, candidates in zip(slots, labels):
            if not candidates:
                out.append(None)
                continue
            same = [c for c in candidates if normalize_answer(c) == normalize_answer(slot)]
            if same:
                out.append(Match(same[0], 1.0, True))
                continue
            sims = vectors[[row[c] for c in candidates]] @ vectors[row[slot]]
            best = int(np.argmax(sims))
            out.append(Match(candidates[best], float(sims[best]), False))
        return out

    def ground(self, answer: str, match: Match | None) -> str:
        """The answer with its object replaced by the matched label where the match is close enough
        (whether grounding is on is the caller's choice); else the answer as generated."""
        if match is None or match.exact or match.similarity < self.params.min_similarity:
            return answer
        before, _ = object_slot(answer)
        return f"{before}{match.label}."
