"""DyGEnc: graph sequence -> graph tokens -> temporal encoding -> Q-Former -> soft tokens -> LLM.

One module serves every variant of the paper's tables through :class:`ModelConfig`:

- ``dygenc``: graph encoder on; ``sequence_encoder`` decides between k query tokens and all m graph
  tokens, ``temporal_encoding`` between none / RoPE / APE / TE;
- ``full_text`` / ``zero_shot``: graph encoder off, the graphs textualized into the prompt by the
  collator (trained with LoRA, or not at all);
- ``question_only``: no graph at all (the floor that shows what the graphs add).

The model takes tensors only: the collator (:mod:`dygenc.data.batch`) tokenizes the prompts and lays
out where the soft tokens go and which tokens are scored. Losses and metrics live in the
LightningModules (:mod:`dygenc.training`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dygenc.data.batch import Batch, GraphBatch
from dygenc.data.graphs import EDGE_DURATION_FEATURES
from dygenc.data.prompts import TokenBatch
from dygenc.errors import ParamsError
from dygenc.model.config import ModelConfig
from dygenc.model.graph_encoder import GraphTransformer
from dygenc.model.llm import (
    CopyLogitsProcessor,
    CopyPrior,
    Prefix,
    continuation_logprobs,
    greedy_decode,
    packed_attention,
    shared_prefix_cache,
    text_to_embedding_map,
)
from dygenc.model.llm import prefill as prefill_llm
from dygenc.model.projector import Projector
from dygenc.model.qformer import QFormer
from dygenc.model.temporal import AnchorTime, build_temporal_encoding


@dataclass
class GraphPathOutput:
    tokens: Tensor  # [B, n, d] with n = k (sequence encoder) or m (all graph tokens)
    padding: Tensor  # [B, n] True where a question has no token
    attention: list[Tensor] = field(default_factory=list)  # Q-Former cross-attention per layer [B, heads, k, m]


class GraphPath(nn.Module):
    """Everything before the projector: the graphs of B questions -> [B, k (or m), graph_dim]."""

    def __init__(self, config: ModelConfig, *, feature_dim: int, question_dim: int) -> None:
        super().__init__()
        g, q = config.gnn, config.qformer
        self.encoder = GraphTransformer(
            in_dim=feature_dim,
            edge_dim=feature_dim + (EDGE_DURATION_FEATURES if config.edge_durations else 0),
            hidden_dim=g.hidden_dim,
            out_dim=config.graph_dim,
            layers=g.layers,
            heads=g.heads,
            dropout=g.dropout,
            pooling=g.pooling,
            question_dim=question_dim,
            question_prize=g.question_prize,
        )
        self.temporal = build_temporal_encoding(config.temporal_encoding, config.graph_dim, config.time_scale)
        self.anchor_time = AnchorTime(config.graph_dim, config.edge_durations) if config.anchor_time else None
        self.sequence_encoder = (
            QFormer(
                dim=config.graph_dim,
                num_queries=config.num_query_tokens,
                layers=q.layers,
                heads=q.heads,
                ffn_mult=q.ffn_mult,
                dropout=q.dropout,
                question_dim=question_dim if q.question_aware else None,
                frame_offsets=q.frame_offsets,
                null_key=q.null_key,
            )
            if config.sequence_encoder
            else None
        )

    def reset_parameters(self) -> None:
        for module in (self.encoder, self.temporal, self.anchor_time, self.sequence_encoder):
            if hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def graph_tokens(
        self, graphs: GraphBatch, question_emb: Tensor, rows: tuple | None = None
    ) -> tuple[Tensor, Tensor]:
        """-> tokens [B, m, d] (one per key frame, time-encoded, zero at padding) and padding [B, m].
        ``rows``: question pooling's rows (:meth:`_pooling_rows`), when the caller already has them."""
        padding = graphs.sequence < 0
        if self.encoder.pools_per_question:  # every question pools its own frames' nodes
            b, m = graphs.sequence.shape
            h, question, index, prize = rows or self._pooling_rows(graphs, question_emb)
            tokens = self.encoder.pool(h, question, index, b * m, prize).view(b, m, -1)
        else:  # each distinct graph pooled once; each question gathers its own sequence
            h = self.encoder(graphs.x, graphs.edge_index, graphs.edge_attr, graphs.node_graph, graphs.num_graphs)
            tokens = h[graphs.sequence.clamp(min=0)]  # [B, m, d]
        tokens = self.temporal(tokens, graphs.t_norm).masked_fill(padding.unsqueeze(-1), 0.0)
        if self.anchor_time is not None:  # after the clock: RoPE would turn the anchor's directions
            tokens = tokens + self.anchor_time(graphs, padding).to(tokens.dtype)
        return tokens, padding

    def _pooling_rows(self, graphs: GraphBatch, question_emb: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """What question pooling reads per (node, question-frame) row: the node's state [R, d], the
        question's embedding [R, q], the row's slot [R] and, with the question prize, the node label's
        cosine to the question [R] (the node features start with the label's embedding, in the
        question's space; None without the prize). With the anchor time the prize reads the question's
        head clause: the anchor's own objects are the anchor time's to find."""
        m = graphs.sequence.shape[1]
        h = self.encoder.node_states(graphs.x, graphs.edge_index, graphs.edge_attr)  # [N, d]
        question_of_row = graphs.slot_index // m
        question = question_emb[question_of_row]
        prize = None
        if self.encoder.pool.prize_gate is not None:
            named = question if graphs.head_emb is None else graphs.head_emb[question_of_row]
            labels = graphs.x[graphs.slot_nodes, : question.shape[-1]]
            prize = nn.functional.cosine_similarity(labels.float(), named.float(), dim=-1)
        return h[graphs.slot_nodes], question, graphs.slot_index, prize

    @property
    def points_at_nodes(self) -> bool:
        """Whether :meth:`node_attention` applies: question pooling and a Q-Former."""
        return self.encoder.pools_per_question and self.sequence_encoder is not None

    @torch.no_grad()
    def node_attention(self, graphs: GraphBatch, question_emb: Tensor) -> Tensor:
        """[R] how much of each question's attention each of its frames' nodes takes (the rows of
        ``graphs.slot_nodes``): the last Q-Former layer's cross-attention on the node's frame (mean
        over heads and queries) x the node's question-pooling weight in that frame. Per question the
        rows sum to 1 (less the Q-Former's null key's share); a pointer over the episode's nodes that
        reads no label's meaning."""
        if not self.points_at_nodes:
            raise ValueError("node attention needs model.gnn.pooling=question and the Q-Former")
        b, m = graphs.sequence.shape
        rows = self._pooling_rows(graphs, question_emb)  # the node states once, for the weights and the tokens
        h, question, index, prize = rows
        pooled = self.encoder.pool.weights(h, question, index, b * m, prize).squeeze(-1)
        attention = self(graphs, question_emb, return_attention=True, rows=rows).attention[-1]
        frames = attention.float().mean(dim=(1, 2))  # [B, m]
        return pooled.float() * frames.flatten()[graphs.slot_index]

    def forward(
        self, graphs: GraphBatch, question_emb: Tensor, return_attention: bool = False, rows: tuple | None = None
    ) -> GraphPathOutput:
        tokens, padding = self.graph_tokens(graphs, question_emb, rows)
        if self.sequence_encoder is None:
            return GraphPathOutput(tokens, padding)
        out = self.sequence_encoder(tokens, padding, question_emb, return_attention=return_attention)
        no_padding = torch.zeros(out.queries.shape[:2], dtype=torch.bool, device=out.queries.device)
        return GraphPathOutput(out.queries, no_padding, out.attention)


class DyGEnc(nn.Module):
    """The full model around a (LoRA-wrapped) causal LM.

    ``forward`` returns the LLM's logits at the scored positions of a token layout only (the answer
    tokens of teacher forcing, or each answer choice), never the full [R, T, V] tensor.
    """

    def __init__(self, config: ModelConfig, llm: nn.Module, *, feature_dim: int, question_dim: int) -> None:
        super().__init__()
        self.config = config
        self.llm = llm
        d_llm = llm.get_input_embeddings().weight.shape[1]
        if config.uses_graph_encoder:
            self.graph_path = GraphPath(config, feature_dim=feature_dim, question_dim=question_dim)
            hidden = question_dim if config.projector == "aligned" else d_llm
            self.projector = Projector(in_dim=config.graph_dim, out_dim=d_llm, hidden_dim=hidden, kind=config.projector)
        else:
            self.graph_path = None
            self.projector = None

    def reset_parameters(self) -> None:
        """Fresh graph modules (the LLM's weights are pretrained and its adapter starts at zero)."""
        if self.graph_path is not None:
            self.graph_path.reset_parameters()
            self.projector.reset_parameters()

    def cast_frozen(self, dtype: torch.dtype) -> None:
        """Stores the frozen LLM weights in ``dtype`` (bf16 under bf16 autocast: no per-step casts of
        130M weights); trained parameters stay in float32."""
        for p in self.llm.parameters():
            if not p.requires_grad:
                p.data = p.data.to(dtype)

    @property
    def _base(self) -> nn.Module:
        return self.llm.get_base_model() if hasattr(self.llm, "get_base_model") else self.llm

    # -- inputs -------------------------------------------------------------------------------------
    def soft_tokens(self, batch: Batch) -> Tensor | None:
        """[B, n, d_llm] soft tokens (None for the variants without graph encoder)."""
        if self.graph_path is None:
            return None
        return self.projector(self.graph_path(batch.graphs, batch.question_emb).tokens)

    def input_embeddings(self, tokens: TokenBatch, soft: Tensor | None) -> Tensor:
        """The rows' token embeddings [R, T, d_llm] with the soft tokens written into their slots."""
        embeds = self.llm.get_input_embeddings()(tokens.input_ids)
        if soft is None:
            return embeds
        flat = embeds.flatten(0, 1).index_copy(0, tokens.soft_dst, soft.flatten(0, 1)[tokens.soft_src].to(embeds.dtype))
        return flat.view_as(embeds)

    # -- scoring and generation ---------------------------------------------------------------------
    def forward(
        self, batch: Batch, tokens: TokenBatch, soft: Tensor | None = None, share_prefix: bool = True
    ) -> Tensor:
        """Logits [N, vocabulary] of the layout's N scored tokens (``tokens.targets``), projecting the
        hidden states to the vocabulary at those positions only. ``soft`` reuses soft tokens already
        computed for the batch (several layouts of the same questions). ``share_prefix`` runs the
        rows' common prefix (``tokens.shared_prefix``) once and the rest of every row after it."""
        embeds = self.input_embeddings(tokens, self.soft_tokens(batch) if soft is None else soft)
        cache, shared = shared_prefix_cache(self._base, embeds, tokens.shared_prefix if share_prefix else 0)
        packed = tokens.segments is not None
        hidden = self._base.get_decoder()(
            inputs_embeds=embeds[:, shared:],
            attention_mask=(
                packed_attention(self._base, tokens.segments, tokens.shared_prefix, shared)
                if packed
                else tokens.attention_mask
            ),
            position_ids=tokens.positions[:, shared:] if packed else None,
            cache=cache if shared else None,
            use_cache=bool(shared),
        ).last_hidden_state  # [rows, T - shared, d]
        # flat position row * T + p of the whole rows is row * (T - shared) + p - shared here
        scored = tokens.target_pos - (tokens.target_pos // tokens.input_ids.shape[1] + 1) * shared
        return self._base.get_output_embeddings()(hidden.flatten(0, 1)[scored])

    @torch.no_grad()
    def prefill(self, batch: Batch, soft: Tensor | None = None, drafted: bool = False) -> Prefix:
        """``batch.prompt_tokens`` through the LLM once, for :meth:`generate` and :meth:`choice_logprobs`;
        ``drafted`` also verifies ``batch.answer_drafts`` in the same forward (for :meth:`generate` alone)."""
        tokens = batch.prompt_tokens
        embeds = self.input_embeddings(tokens, self.soft_tokens(batch) if soft is None else soft)
        drafts = batch.answer_drafts if drafted else None
        return prefill_llm(self._base, embeds, tokens.attention_mask, drafts, tokens.shared_prefix)

    @torch.no_grad()
    def choice_logprobs(self, batch: Batch, prefix: Prefix) -> Tensor:
        """[R] mean log-likelihood per token of each row of ``batch.choice_tokens`` (an answer choice
        and the end-of-turn marker) after its question's prompt."""
        choices = batch.choice_tokens
        logp = continuation_logprobs(self._base, prefix, choices)
        return logp.sum(1) / choices.attention_mask.sum(1)

    @torch.no_grad()
    def generate(
        self,
        batch: Batch,
        max_new_tokens: int,
        stop_ids: list[int],
        pad_id: int,
        soft: Tensor | None = None,
        loop: bool = True,
        prefix: Prefix | None = None,
        copy: CopyPrior | None = None,
    ) -> Tensor:
        """Greedy answers: generated token ids [B, <= max_new_tokens] for ``batch.prompt_tokens``, each
        row ending at its first stop token and ``pad_id`` after it. ``loop`` decodes with
        :func:`greedy_decode` (one forward per token over the KV cache, or several tokens per forward
        with ``batch.answer_drafts``), from ``prefix`` when the prompts were already run (which it
        extends); ``loop=False`` with Hugging Face ``generate``,
        the reference it matches token for token, which runs the prompts itself. ``copy`` mixes a
        copy distribution into each next token's (:class:`CopyPrior`), on either path."""
        if loop:
            prefix = prefix or self.prefill(batch, soft, drafted=copy is None)
            return greedy_decode(self._base, prefix, max_new_tokens, stop_ids, pad_id, batch.answer_drafts, copy)
        from transformers import LogitsProcessorList

        tokens = batch.prompt_tokens
        return self.llm.generate(
            inputs_embeds=self.input_embeddings(tokens, self.soft_tokens(batch) if soft is None else soft),
            attention_mask=tokens.attention_mask,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            eos_token_id=stop_ids,
            pad_token_id=pad_id,
            logits_processor=LogitsProcessorList([CopyLogitsProcessor(copy)] if copy is not None else []),
        )

    # -- trained state ------------------------------------------------------------------------------
    def trainable_state(self) -> dict[str, Tensor]:
        """What training changes: parameters that receive gradients and the graph modules' buffers
        (BatchNorm statistics), under the module's own names. The frozen LLM is referenced by name in
        the model config, never copied. The one key convention of every saved weight file."""
        keep = {name for name, p in self.named_parameters() if p.requires_grad}
        keep |= {name for name, _ in self.named_buffers() if not name.startswith("llm.")}
        return {k: v for k, v in self.state_dict().items() if k in keep}

    def load_trained_state(self, weights: dict[str, Tensor], source: str) -> None:
        """Loads a :meth:`trainable_state`, insisting that it covers exactly what training changes."""
        expected = set(self.trainable_state())
        missing, unexpected = sorted(expected - weights.keys()), sorted(weights.keys() - expected)
        if missing or unexpected:
            raise ParamsError(
                f"{source} does not fit this model: missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}"
            )
        self.load_state_dict(weights, strict=False)  # strict about the trained part, checked above

    def init_from_alignment(self, weights: dict[str, Tensor], text_vectors: Tensor, token_ids: list[list[int]]) -> None:
        """Starts stage 2 from stage 1: the graph path's weights (keys ``graph_path.*``, as in this
        module) and, for an ``aligned`` projector, the stage-1 head (``head.weight`` / ``head.bias``)
        followed by a least-squares map from the text encoder's space into the LLM's input
        embeddings, fitted on short strings (``text_vectors`` [S, D] and their ``token_ids``)."""
        graph_keys = {k for k in self.state_dict() if k.startswith("graph_path.")}
        missing = sorted(graph_keys - weights.keys())
        if missing:
            raise ParamsError(f"the stage-1 weights lack {missing[:3]}: align with the same model params")
        self.load_state_dict({k: weights[k] for k in graph_keys}, strict=False)
        if self.config.projector == "aligned":
            weight, bias = text_to_embedding_map(text_vectors, token_ids, self.llm)
            self.projector.start_aligned(weights["head.weight"], weights["head.bias"], weight, bias)
