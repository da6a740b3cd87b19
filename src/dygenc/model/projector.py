"""Projector: an MLP from the graph-token space into the LLM's input-embedding space."""

from __future__ import annotations

from torch import Tensor, nn


class Projector(nn.Module):
    """Linear - GELU - Linear: [..., in_dim] -> [..., out_dim]."""

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = hidden_dim or out_dim
        self.net = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, out_dim))

    def reset_parameters(self) -> None:
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)
