"""Graph encoder: a GraphTransformer over text-encoded nodes and edges, pooled to one token per graph."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.nn import AttentionalAggregation, TransformerConv, global_mean_pool


def _norm(kind: str, dim: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm1d(dim)
    if kind == "layer":
        return nn.LayerNorm(dim)
    return nn.Identity()


class GraphTransformer(nn.Module):
    """TransformerConv layers with edge features (Shi et al.), norm + GELU + dropout between them,
    and a pooling of each graph's nodes to one vector.

    Args:
        in_dim: node feature width (text embedding + Laplacian PE); edge features have the same width.
        hidden_dim: width of the hidden layers (split over ``heads``).
        out_dim: width of the graph token.
        reverse_edges: also pass messages target -> source (with a learned marker added to the edge
            features), so that the person node hears about what it acts on.
        pooling: "mean" (the paper), "attention" (a learned gate over nodes) or "none" (return the
            node vectors themselves: every node becomes a token).
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        out_dim: int,
        layers: int = 3,
        heads: int = 4,
        dropout: float = 0.1,
        norm: str = "batch",
        reverse_edges: bool = False,
        pooling: str = "mean",
        input_skip: bool = False,
    ) -> None:
        super().__init__()
        widths = [in_dim] + [hidden_dim] * (layers - 1) + [out_dim]
        self.convs = nn.ModuleList(
            TransformerConv(widths[i], widths[i + 1] // heads, heads=heads, edge_dim=in_dim) for i in range(layers)
        )
        self.norms = nn.ModuleList(_norm(norm, widths[i + 1]) for i in range(layers - 1))
        self.dropout = nn.Dropout(dropout)
        self.act = nn.GELU()
        self.reverse_marker = nn.Parameter(torch.zeros(in_dim)) if reverse_edges else None
        self.input_skip = nn.Linear(in_dim, out_dim, bias=False) if input_skip else None
        self.pooling = pooling
        self.pool = (
            AttentionalAggregation(nn.Sequential(nn.Linear(out_dim, out_dim // 2), nn.GELU(), nn.Linear(out_dim // 2, 1)))
            if pooling == "attention"
            else None
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for conv in self.convs:
            conv.reset_parameters()
        for norm in self.norms:
            if hasattr(norm, "reset_parameters"):
                norm.reset_parameters()
        if self.reverse_marker is not None:
            nn.init.normal_(self.reverse_marker, std=0.02)
        if self.input_skip is not None:  # starts as a copy of each node's own label embedding
            with torch.no_grad():
                self.input_skip.weight.zero_()
                n = min(self.input_skip.in_features, self.input_skip.out_features)
                self.input_skip.weight[:n, :n] = torch.eye(n)
        if self.pool is not None:
            self.pool.reset_parameters()

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor, batch: Tensor, num_graphs: int) -> Tensor:
        """x: [N, in_dim], edge_index: [2, E], edge_attr: [E, in_dim], batch: [N] graph of each node
        -> [num_graphs, out_dim] (or [N, out_dim] with pooling "none")."""
        skip = self.input_skip(x) if self.input_skip is not None else None
        if self.reverse_marker is not None:
            edge_index = torch.cat([edge_index, edge_index.flip(0)], dim=1)
            edge_attr = torch.cat([edge_attr, edge_attr + self.reverse_marker], dim=0)
        for i, conv in enumerate(self.convs):
            x = conv(x, edge_index, edge_attr)
            if i < len(self.norms):
                x = self.dropout(self.act(self.norms[i](x)))
        if skip is not None:
            x = x + skip
        if self.pooling == "none":
            return x
        if self.pool is not None:
            return self.pool(x, batch, dim_size=num_graphs)
        return global_mean_pool(x, batch, size=num_graphs)
