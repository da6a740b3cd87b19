"""Sequence encoder: a Q-Former whose k learnable queries cross-attend to the m graph tokens."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

# Attention weights are at most 1: the gain lets Adam's small steps reach a bias that can outweigh
# the content logits within one stage-1 run
OFFSET_GAIN = 30.0


@dataclass
class QFormerOutput:
    queries: Tensor  # [B, k, d]
    attention: list[Tensor] = field(default_factory=list)  # per layer [B, heads, k, m], when asked for


class QFormerLayer(nn.Module):
    """Pre-norm block: self-attention over the queries, cross-attention to the graph tokens, FFN."""

    def __init__(self, *, dim: int, heads: int, ffn_mult: int, dropout: float, null_key: bool = False) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_query = nn.LayerNorm(dim)
        self.norm_memory = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True, add_bias_kv=null_key)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_mult * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_mult * dim, dim)
        )
        self.dropout = nn.Dropout(dropout)

    def reset_parameters(self) -> None:
        for attention in (self.self_attn, self.cross_attn):
            attention._reset_parameters()  # nn.MultiheadAttention's own initialization
            attention.out_proj.reset_parameters()
        for norm in (self.norm_self, self.norm_query, self.norm_memory, self.norm_ffn):
            norm.reset_parameters()
        for linear in (self.ffn[0], self.ffn[3]):
            linear.reset_parameters()

    def forward(
        self,
        queries: Tensor,
        memory: Tensor,
        padding_mask: Tensor,
        bias: Tensor | None = None,
        need_weights: bool = False,
    ):
        """queries: [B, k, d], memory: [B, m, d], padding_mask: [B, m] (True = padding), bias: [B, heads,
        k, m] added to the cross-attention logits -> ([B, k, d], cross-attention weights [B, heads, k, m]
        or None). With a null key the weights on the m frames sum to 1 minus the null key's share."""
        q = self.norm_self(queries)
        queries = queries + self.dropout(self.self_attn(q, q, q, need_weights=False)[0])
        mask = None
        if bias is not None:  # one float mask for both (PyTorch deprecates mixing a bool and a float mask)
            mask = bias.masked_fill(padding_mask[:, None, None, :], float("-inf")).flatten(0, 1)
        attended, weights = self.cross_attn(
            self.norm_query(queries),
            self.norm_memory(memory),
            self.norm_memory(memory),
            key_padding_mask=None if mask is not None else padding_mask,
            attn_mask=mask,
            need_weights=need_weights,
            average_attn_weights=False,
        )
        if weights is not None:
            weights = weights[..., : memory.shape[1]]  # the null key (add_bias_kv) is appended last
        queries = queries + self.dropout(attended)
        queries = queries + self.dropout(self.ffn(self.norm_ffn(queries)))
        return queries, weights


class QFormer(nn.Module):
    """k learnable query tokens that gather a variable-length sequence into a fixed k tokens.

    With ``question_dim`` set, the question's text embedding is projected and added to every query
    (question-aware queries, as in InstructBLIP), so the queries look for what the question asks.

    With ``frame_offsets`` W > 0 (needs ``question_dim``), each layer after the first also attends
    relative to what the same head attended in the layer before: its logit for frame j gains
    sum_d w_d * a_{j-d} over d = -W..W, a being the previous layer's attention of that head and w
    read off the question. "What happened after X?" then takes two lookups in two layers: find X,
    then the frame after it, which a query that only compares contents with times cannot express.
    The weights start at zero (the paper's Q-Former).

    With ``null_key``, every cross-attention also has a learned key and value that belong to no frame
    (``add_bias_kv``). Softmax weights over the frames alone sum to 1 whatever they hold, so a query
    cannot say that no frame has what the question asks (*Did they hold a book?*); attending to the
    null key can.
    """

    def __init__(
        self,
        *,
        dim: int,
        num_queries: int,
        layers: int,
        heads: int,
        ffn_mult: int,
        dropout: float,
        question_dim: int | None = None,
        frame_offsets: int = 0,
        null_key: bool = False,
    ) -> None:
        super().__init__()
        if frame_offsets and not question_dim:
            raise ValueError("frame offsets are read off the question: pass question_dim")
        self.heads = heads
        self.frame_offsets = frame_offsets
        self.queries = nn.Parameter(torch.empty(1, num_queries, dim))
        self.question_proj = nn.Linear(question_dim, dim) if question_dim else None
        # per later layer and head, one weight per offset -W..W
        self.offset_proj = (
            nn.Linear(question_dim, (layers - 1) * heads * (2 * frame_offsets + 1)) if frame_offsets else None
        )
        self.layers = nn.ModuleList(
            QFormerLayer(dim=dim, heads=heads, ffn_mult=ffn_mult, dropout=dropout, null_key=null_key)
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.queries, std=0.02)
        if self.question_proj is not None:
            self.question_proj.reset_parameters()
        if self.offset_proj is not None:
            nn.init.zeros_(self.offset_proj.weight)
            nn.init.zeros_(self.offset_proj.bias)
        for layer in self.layers:
            layer.reset_parameters()
        self.norm.reset_parameters()

    def forward(
        self, tokens: Tensor, padding_mask: Tensor, question: Tensor | None = None, return_attention: bool = False
    ) -> QFormerOutput:
        """tokens: [B, m, d], padding_mask: [B, m] (True = padding), question: [B, question_dim]
        -> queries [B, k, d], and one cross-attention tensor [B, heads, k, m] per layer when asked."""
        queries = self.queries.expand(tokens.shape[0], -1, -1)
        if self.question_proj is not None:
            if question is None:
                raise ValueError("this Q-Former is question-aware: pass the question embedding")
            queries = queries + self.question_proj(question).unsqueeze(1)
        offsets = None
        if self.offset_proj is not None:  # [layers - 1, B, heads, 2W + 1]
            offsets = OFFSET_GAIN * self.offset_proj(question).view(
                tokens.shape[0], len(self.layers) - 1, self.heads, -1
            )
            offsets = offsets.transpose(0, 1)
        attention, weights = [], None
        for i, layer in enumerate(self.layers):
            bias = self._relative_bias(weights, offsets[i - 1]) if offsets is not None and i else None
            queries, weights = layer(
                queries, tokens, padding_mask, bias, need_weights=return_attention or offsets is not None
            )
            if return_attention:
                attention.append(weights)
        return QFormerOutput(self.norm(queries), attention)

    def _relative_bias(self, attention: Tensor, weights: Tensor) -> Tensor:
        """attention: [B, heads, k, m] of the layer before, weights: [B, heads, 2W + 1]
        -> [B, heads, k, m] logit bias: sum_d weights[d] * attention shifted d frames later."""
        w, m = self.frame_offsets, attention.shape[-1]
        shifted = torch.stack(
            [
                nn.functional.pad(attention, (d, 0))[..., :m]
                if d >= 0
                else nn.functional.pad(attention, (0, -d))[..., -m:]
                for d in range(-w, w + 1)
            ],
            dim=-1,
        )  # [B, heads, k, m, 2W + 1]: entry j of offset d is attention[j - d]
        return torch.einsum("bhkmd,bhd->bhkm", shifted, weights)
