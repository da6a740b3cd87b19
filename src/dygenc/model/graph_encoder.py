"""Graph encoder: a GraphTransformer over text-encoded nodes and edges, pooled to one token per graph
(or, with question pooling, to one token per graph and question)."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.nn import AttentionalAggregation, TransformerConv, global_mean_pool
from torch_geometric.utils import scatter, softmax

from dygenc.errors import ParamsError

# The prize is a cosine, its useful spread a few tenths: the gain lets Adam's small steps make it
# outweigh the gate's own logits within one stage-1 run (as the Q-Former's offset gain)
PRIZE_GAIN = 30.0

POOLINGS = {
    "mean": "the mean of the node states (the paper)",
    "attention": "a learned gate over the nodes, so the node an action acts on can outweigh the furniture",
    "question": "the gate also reads the question: each question pools each of its frames for what it asks",
}


class QuestionPooling(nn.Module):
    """Attention pooling whose gate sees the node state and the question: the weights of a frame's
    nodes differ from one question to the next, so a question about what the person could sit on
    keeps the sofa that another question's pooling would average away.

    With ``prize``, each row also has a prize, its label's text cosine to the question (G-Retriever's
    node prize): a learned multiple of it joins the gate's logit, and the pooled prize rides in the
    token along a learned direction, so the frames hold how well they match what the question names
    (*Did they hold a book?*: a frame with a book, or none).

    ``forward(h [R, d], question [R, q], index [R], size, prize [R]) -> [size, d]``: R (node,
    question-frame) rows, ``index`` the question-frame each row pools into."""

    def __init__(self, dim: int, question_dim: int, prize: bool = False) -> None:
        super().__init__()
        self.question = nn.Linear(question_dim, dim)
        self.gate = nn.Sequential(nn.Linear(dim, dim // 2), nn.GELU(), nn.Linear(dim // 2, 1))
        self.prize_gate = nn.Parameter(torch.empty(1)) if prize else None
        self.prize_token = nn.Parameter(torch.empty(dim)) if prize else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for linear in (self.question, self.gate[0], self.gate[2]):
            linear.reset_parameters()
        if self.prize_gate is not None:
            nn.init.zeros_(self.prize_gate)
            nn.init.normal_(self.prize_token)

    def weights(self, h: Tensor, question: Tensor, index: Tensor, size: int, prize: Tensor | None = None) -> Tensor:
        """[R, 1] each row's share of its question-frame (they sum to 1 per frame)."""
        logits = self.gate(h + self.question(question))
        if self.prize_gate is not None:
            logits = logits + PRIZE_GAIN * self.prize_gate * prize.unsqueeze(-1)
        return softmax(logits, index, num_nodes=size)

    def forward(self, h: Tensor, question: Tensor, index: Tensor, size: int, prize: Tensor | None = None) -> Tensor:
        weights = self.weights(h, question, index, size, prize)
        pooled = scatter(weights * h, index, dim=0, dim_size=size, reduce="sum")
        if self.prize_token is not None:
            pooled = pooled + scatter(weights * prize.unsqueeze(-1), index, dim=0, dim_size=size) * self.prize_token
        return pooled


class GraphTransformer(nn.Module):
    """TransformerConv layers with edge features (Shi et al.), BatchNorm + GELU + dropout between
    them, and a pooling of each graph's nodes to one vector.

    Args:
        in_dim: node feature width (text embedding + Laplacian PE).
        edge_dim: edge feature width (``in_dim``, or more with the edge durations).
        hidden_dim: width of the hidden layers (split over ``heads``).
        out_dim: width of the graph token.
        pooling: one of :data:`POOLINGS`.
    """

    def __init__(
        self,
        *,
        in_dim: int,
        edge_dim: int,
        hidden_dim: int,
        out_dim: int,
        layers: int,
        heads: int,
        dropout: float,
        pooling: str,
        question_dim: int | None = None,
        question_prize: bool = False,
    ) -> None:
        super().__init__()
        if pooling not in POOLINGS:
            raise ParamsError(f"model.gnn.pooling={pooling!r} is not valid; choose one of: {', '.join(POOLINGS)}")
        widths = [in_dim] + [hidden_dim] * (layers - 1) + [out_dim]
        self.convs = nn.ModuleList(
            TransformerConv(widths[i], widths[i + 1] // heads, heads=heads, edge_dim=edge_dim) for i in range(layers)
        )
        self.norms = nn.ModuleList(nn.BatchNorm1d(widths[i + 1]) for i in range(layers - 1))
        self.dropout = nn.Dropout(dropout)
        self.act = nn.GELU()
        self.pools_per_question = pooling == "question"
        if pooling == "attention":
            gate = nn.Sequential(nn.Linear(out_dim, out_dim // 2), nn.GELU(), nn.Linear(out_dim // 2, 1))
            self.pool = AttentionalAggregation(gate)
        elif pooling == "question":
            if question_dim is None:
                raise ValueError("question pooling needs the question embedding's width")
            self.pool = QuestionPooling(out_dim, question_dim, prize=question_prize)
        else:
            self.pool = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for conv in self.convs:
            conv.reset_parameters()
        for norm in self.norms:
            norm.reset_parameters()
        if self.pool is not None:
            self.pool.reset_parameters()

    def node_states(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        """x: [N, in_dim], edge_index: [2, E], edge_attr: [E, edge_dim] -> [N, out_dim]."""
        for i, conv in enumerate(self.convs):
            x = conv(x, edge_index, edge_attr)
            if i < len(self.norms):
                x = self.dropout(self.act(self.norms[i](x)))
        return x

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor, batch: Tensor, num_graphs: int) -> Tensor:
        """One token per graph (mean or attention pooling): batch [N] is each node's graph -> [num_graphs,
        out_dim]. Question pooling pools per question instead (:class:`QuestionPooling`)."""
        if self.pools_per_question:
            raise ValueError("question pooling pools per question: use node_states and pool")
        x = self.node_states(x, edge_index, edge_attr)
        if self.pool is not None:
            return self.pool(x, batch, dim_size=num_graphs)
        return global_mean_pool(x, batch, size=num_graphs)
