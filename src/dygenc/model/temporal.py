"""Temporal encodings of graph tokens by their normalized original frame time t in [0, 1].

All share ``forward(tokens [B, m, d], t [B, m]) -> [B, m, d]``. Times are scaled by ``time_scale``
(positions 0..time_scale, ``model.time_scale``) so that the encodings separate frames that are close
in time.

:class:`AnchorTime` is not one of them: it places each frame relative to the event a question's
temporal clause names, not on the clock.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.utils import scatter, softmax

from dygenc.data.batch import GraphBatch
from dygenc.data.graphs import EDGE_DURATION_FEATURES
from dygenc.errors import ParamsError

# Anchor scores are sums of two cosines, a match a few tenths above the rest: the gain makes the
# softmax over frames pick the matching frames from the start (as the pooling's prize gain)
ANCHOR_GAIN = 30.0


def _frequencies(dim: int, base: float = 10000.0) -> Tensor:
    return base ** (-torch.arange(0, dim, 2, dtype=torch.float32) / dim)  # [dim / 2]


class RotaryTimeEncoding(nn.Module):
    """RoPE (Su et al.): rotates each pair of channels by an angle proportional to time, so that the
    dot product of two encoded tokens depends on their time difference only."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.register_buffer("inv_freq", _frequencies(dim), persistent=False)

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        angles = (t * self.time_scale).unsqueeze(-1) * self.inv_freq  # [B, m, d/2]
        cos, sin = angles.cos().to(tokens.dtype), angles.sin().to(tokens.dtype)
        even, odd = tokens[..., 0::2], tokens[..., 1::2]
        rotated = torch.stack([even * cos - odd * sin, even * sin + odd * cos], dim=-1)
        return rotated.flatten(-2)


class SinusoidalTimeEncoding(nn.Module):
    """APE (Vaswani et al.): adds fixed sinusoids of the (scaled) time."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.register_buffer("inv_freq", _frequencies(dim), persistent=False)

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        angles = (t * self.time_scale).unsqueeze(-1) * self.inv_freq
        pe = torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)
        return tokens + pe.to(tokens.dtype)


class LearnableTimeEncoding(nn.Module):
    """TE (Cong et al., GraphMixer): cos(w * t + b) with learnable frequencies and phases, added to
    the tokens. Created once, registered, trained and saved with the model."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.linear = nn.Linear(1, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # GraphMixer's initialization: frequencies spread over many orders of magnitude, no phase
        with torch.no_grad():
            dim = self.linear.out_features
            self.linear.weight.copy_((1.0 / 10 ** torch.linspace(0, 9, dim)).unsqueeze(1))
            self.linear.bias.zero_()

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        return tokens + torch.cos(self.linear((t * self.time_scale).unsqueeze(-1))).to(tokens.dtype)


class NoTimeEncoding(nn.Module):
    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        return tokens


class AnchorTime(nn.Module):
    """Where each frame lies relative to the anchor, the event after a question's *before*, *after*,
    *while* ... (:mod:`dygenc.data.clauses`).

    Each edge of a frame scores the text cosines of its label and of its target node's label to the
    anchor clause (*they held the towel*: a *holding* edge to the towel); a frame scores its best
    edge. A softmax over the question's frames locates the anchor, and each frame's token gains how
    much of the anchor lies after it, on it and before it, along three learned directions. *Did they
    open the door before or after ...?* is then read off the frame where the door opens, and *What
    did they do after ...?* off the frames the anchor precedes, instead of comparing two times that
    the Q-Former's queries would first have to find. Questions without an anchor gain nothing.

    With ``durations`` (the graphs' edges carry :func:`~dygenc.data.graphs.edge_durations`), every
    frame's token also gains how long the anchor lasts, along a fourth direction: the run of each
    anchor frame's best-matching edges (a softmax over the frame's edges), weighed by the frame's
    share of the anchor. *Were they tidying the shelf for longer than they were opening the laptop?*
    pools the shelf's frames for the head, so the laptop's run would otherwise be pooled away.

    ``forward(graphs, padding [B, m]) -> [B, m, d]``, zero at padding.
    """

    def __init__(self, dim: int, durations: bool = False) -> None:
        super().__init__()
        self.durations = durations
        self.sharpness = nn.Parameter(torch.empty(1))
        # anchor after, on, before the frame (and how long it lasts)
        self.directions = nn.Parameter(torch.empty(4 if durations else 3, dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.ones_(self.sharpness)
        nn.init.normal_(self.directions)

    @staticmethod
    def edge_scores(graphs: GraphBatch) -> Tensor:
        """[E, B] each edge against each question's anchor: cos(edge label, anchor) + cos(target label, anchor)."""
        dim = graphs.anchor_emb.shape[-1]
        anchor = nn.functional.normalize(graphs.anchor_emb.float(), dim=-1)  # [B, D]
        edges = nn.functional.normalize(graphs.edge_attr[:, :dim].float(), dim=-1)  # [E, D]
        targets = nn.functional.normalize(graphs.x[graphs.edge_index[1], :dim].float(), dim=-1)  # [E, D]
        return (edges + targets) @ anchor.T

    @classmethod
    def scores(cls, graphs: GraphBatch, per_edge: Tensor | None = None) -> Tensor:
        """[B, m] each question-frame's best edge (``per_edge``: :meth:`edge_scores`, if the caller has them)."""
        per_edge = cls.edge_scores(graphs) if per_edge is None else per_edge
        graph_of_edge = graphs.node_graph[graphs.edge_index[0]]
        per_graph = scatter(per_edge, graph_of_edge, dim=0, dim_size=graphs.num_graphs, reduce="max")
        return per_graph.T.gather(1, graphs.sequence.clamp(min=0))  # [B, m]

    def locate(self, graphs: GraphBatch, padding: Tensor, per_edge: Tensor | None = None) -> Tensor:
        """[B, m] the anchor's share of each frame (a softmax over the question's frames; it means
        nothing where ``graphs.has_anchor`` is false)."""
        logits = (ANCHOR_GAIN * self.sharpness * self.scores(graphs, per_edge)).masked_fill(padding, float("-inf"))
        return torch.softmax(logits, dim=-1).nan_to_num()

    def anchor_run(self, graphs: GraphBatch, on: Tensor, per_edge: Tensor | None = None) -> Tensor:
        """[B] how long the anchor lasts: the action run of each frame's edges, weighed by a softmax
        over the frame's edges of their anchor scores, then by the frame's share ``on`` [B, m]."""
        per_edge = self.edge_scores(graphs) if per_edge is None else per_edge
        graph_of_edge = graphs.node_graph[graphs.edge_index[0]]
        logits = ANCHOR_GAIN * self.sharpness * per_edge  # [E, B]
        share = softmax(logits, graph_of_edge, num_nodes=graphs.num_graphs, dim=0)
        run = graphs.edge_attr[:, -EDGE_DURATION_FEATURES].float()  # [E]
        per_graph = scatter(share * run[:, None], graph_of_edge, dim=0, dim_size=graphs.num_graphs)  # [G, B]
        return (on * per_graph.T.gather(1, graphs.sequence.clamp(min=0))).sum(-1)

    def forward(self, graphs: GraphBatch, padding: Tensor) -> Tensor:
        per_edge = self.edge_scores(graphs)  # once, for where the anchor lies and how long it lasts
        on = self.locate(graphs, padding, per_edge)  # [B, m]
        up_to = on.cumsum(dim=-1)
        place = [1.0 - up_to, on, up_to - on]  # after, on, before the frame
        if self.durations:
            place.append(self.anchor_run(graphs, on, per_edge)[:, None].expand_as(on))
        place = torch.stack(place, dim=-1) * graphs.has_anchor[:, None, None].to(on.dtype)  # [B, m, 3 or 4]
        return (place @ self.directions).masked_fill(padding.unsqueeze(-1), 0.0)


TEMPORAL_ENCODINGS: dict[str, type[nn.Module]] = {
    "none": NoTimeEncoding,
    "rope": RotaryTimeEncoding,
    "ape": SinusoidalTimeEncoding,
    "te": LearnableTimeEncoding,
}


def build_temporal_encoding(kind: str, dim: int, time_scale: float) -> nn.Module:
    if kind not in TEMPORAL_ENCODINGS:
        raise ParamsError(
            f"model.temporal_encoding={kind!r} is not valid; choose one of: {', '.join(TEMPORAL_ENCODINGS)}"
        )
    return TEMPORAL_ENCODINGS[kind](dim, time_scale)
