"""Projector: from the graph-token space into the LLM's input-embedding space."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Projector(nn.Module):
    """``mlp`` (the paper): Linear - GELU - Linear, [..., in_dim] -> [..., out_dim].

    ``aligned``: Linear - L2-normalize - Linear through the text encoder's space (``hidden_dim`` =
    its width), so that it can start as [stage-1 head -> unit text embedding -> least-squares map
    into the LLM's input embeddings] (:meth:`start_aligned`): the soft token then begins near the
    LLM's own embedding of the answer words.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int | None = None, kind: str = "mlp") -> None:
        super().__init__()
        self.kind = kind
        hidden_dim = hidden_dim or out_dim
        self.inner = nn.Linear(in_dim, hidden_dim)
        self.outer = nn.Linear(hidden_dim, out_dim)

    def reset_parameters(self) -> None:
        self.inner.reset_parameters()
        self.outer.reset_parameters()

    @torch.no_grad()
    def start_aligned(self, head: nn.Linear, text_to_llm: Tensor, bias: Tensor) -> None:
        """head: the stage-1 Linear(in_dim -> text dim); text_to_llm: [text dim, out_dim]; bias: [out_dim]."""
        if self.kind != "aligned":
            raise ValueError("start_aligned needs a projector of kind 'aligned'")
        self.inner.weight.copy_(head.weight)
        self.inner.bias.copy_(head.bias)
        self.outer.weight.copy_(text_to_llm.T)
        self.outer.bias.copy_(bias)

    def forward(self, x: Tensor) -> Tensor:
        h = self.inner(x)
        h = F.normalize(h, dim=-1) if self.kind == "aligned" else F.gelu(h)
        return self.outer(h)
