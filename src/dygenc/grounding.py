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
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dygenc.data.batch import Batch, slot_labels
from dygenc.data.embeddings import Embedder
from dygenc.data.graphs import PERSON, Frame, normalize_answer
from dygenc.data.shards import QuestionSample
from dygenc.params import GroundingParams

MAX_SLOT_WORDS = 4  # the longest run of final words tried as the answer's object


def object_slots(answer: str) -> list[tuple[str, str]]:
    """(text kept before, candidate object) for each run of the answer's final words, up to
    ``MAX_SLOT_WORDS``, without the closing punctuation: an answer names its object last
    ("The box.", "took box", "Took the box.")."""
    words = answer.strip().rstrip(".!?,;: ").split()
    return [(" ".join(words[:i]), " ".join(words[i:])) for i in range(max(0, len(words) - MAX_SLOT_WORDS), len(words))]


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


def node_attention_shares(model, batch: Batch, samples: Sequence[QuestionSample]) -> list[dict[str, float]] | None:
    """The graph path's node attention per question of ``batch`` (``samples``, collated) as label
    shares (:func:`attention_shares`); None for a model without question pooling and Q-Former."""
    path = model.graph_path
    if path is None or not path.points_at_nodes:
        return None
    return attention_shares(path.node_attention(batch.graphs, batch.question_emb).cpu().numpy(), samples)


def attention_shares(node_attention: np.ndarray, samples: Sequence[QuestionSample]) -> list[dict[str, float]]:
    """Per question, each label's share of its node attention ([R] rows of
    :meth:`GraphPath.node_attention`, laid out as :func:`slot_labels` says), the person left out."""
    shares: list[dict[str, float]] = [defaultdict(float) for _ in samples]
    for (question, label), weight in zip(slot_labels(samples), node_attention.tolist()):
        if label != PERSON:
            shares[question][label] += weight
    return [dict(s) for s in shares]


class Grounder:
    """Matches answers to episode labels through the (cached) text encoder."""

    def __init__(self, embedder: Embedder, params: GroundingParams) -> None:
        self.embedder = embedder
        self.params = params

    def match(
        self,
        answers: Sequence[str],
        labels: Sequence[Sequence[str]],
        attention: Sequence[dict[str, float]] | None = None,
    ) -> list[Match | None]:
        """Per answer the label of its episode (``labels[i]``) it names; None without labels.
        ``attention`` (per answer, label -> the share of the question's node attention it takes:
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
            if not candidates or not runs:
                out.append(None)
                continue
            named = named_label(answer, candidates)
            if named is not None:
                out.append(Match(named, 1.0, True))
                continue
            sims = vectors[[row[t] for _, t in runs]] @ vectors[[row[c] for c in candidates]].T  # [runs, labels]
            score = sims + weight * np.array([attention[i].get(c, 0.0) for c in candidates]) if weight else sims
            best_run, best_label = np.unravel_index(int(np.argmax(score)), score.shape)
            chosen = float(sims[best_run, best_label])
            out.append(Match(candidates[best_label], chosen, False, runs[best_run][0], float(sims.max())))
        return out

    def ground(self, answer: str, match: Match | None) -> str:
        """The answer with its object replaced by the matched label where the match is close enough
        (whether grounding is on is the caller's choice); else the answer as generated."""
        if match is None or match.exact or match.closest < self.params.min_similarity:
            return answer
        end = "." if answer.rstrip().endswith(".") else ""
        return f"{match.before} {match.label}".strip() + end
