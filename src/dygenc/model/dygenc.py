"""DyGEnc: graph sequence -> graph tokens -> temporal encoding -> Q-Former -> soft tokens -> LLM.

One module serves every variant of the paper's tables through ``ModelParams``:

- ``dygenc``: graph encoder on; ``sequence_encoder`` decides between k query tokens and all m graph
  tokens, ``temporal_encoding`` between none / RoPE / APE / TE;
- ``full_text`` / ``zero_shot``: graph encoder off, the graphs textualized into the prompt (trained
  with LoRA, or not at all);
- ``question_only``: no graph at all (the floor that shows what the graphs add).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dygenc.data.batch import GraphBatch
from dygenc.model.graph_encoder import GraphTransformer
from dygenc.model.llm import EncodedPrompt, PromptBuilder, with_choices
from dygenc.model.projector import Projector
from dygenc.model.qformer import QFormer
from dygenc.model.temporal import build_temporal_encoding
from dygenc.params import ModelParams


class GraphPath(nn.Module):
    """Everything before the projector: [graphs of B questions] -> [B, k (or m), graph_dim]."""

    def __init__(self, cfg: ModelParams, feature_dim: int, question_dim: int) -> None:
        super().__init__()
        g = cfg.gnn
        self.encoder = GraphTransformer(
            feature_dim, g.hidden_dim, cfg.graph_dim, g.layers, g.heads, g.dropout, g.pooling
        )
        self.temporal = build_temporal_encoding(cfg.temporal_encoding, cfg.graph_dim)
        q = cfg.qformer
        self.sequence_encoder = (
            QFormer(cfg.graph_dim, cfg.num_query_tokens, q.layers, q.heads, q.ffn_mult, q.dropout,
                    question_dim if q.question_aware else None)  # fmt: skip
            if cfg.sequence_encoder
            else None
        )

    def graph_tokens(self, batch: GraphBatch) -> tuple[Tensor, Tensor]:
        """-> tokens [B, m, d] (one per graph, time-encoded, zero at padding) and padding mask [B, m]."""
        h = self.encoder(batch.x, batch.edge_index, batch.edge_attr, batch.node_graph, batch.num_graphs)  # [G, d]
        m = int(batch.seq_lens.max())
        tokens = h.new_zeros(batch.size, m, h.shape[1])
        tokens[batch.graph_question, batch.graph_slot] = h
        t = batch.t_norm.new_zeros(batch.size, m)
        t[batch.graph_question, batch.graph_slot] = batch.t_norm
        padding = torch.arange(m, device=h.device)[None, :] >= batch.seq_lens[:, None]
        tokens = self.temporal(tokens, t).masked_fill(padding.unsqueeze(-1), 0.0)
        return tokens, padding

    def forward(self, batch: GraphBatch, return_attention: bool = False):
        """-> (tokens [B, n, d], padding [B, n]) with n = k (sequence encoder) or m, plus the Q-Former's
        cross-attention per layer ([B, heads, k, m]) when asked."""
        tokens, padding = self.graph_tokens(batch)
        if self.sequence_encoder is None:
            return (tokens, padding, []) if return_attention else (tokens, padding)
        out = self.sequence_encoder(tokens, padding, batch.question_emb, return_attention=return_attention)
        queries, attention = out if return_attention else (out, [])
        no_padding = torch.zeros(queries.shape[:2], dtype=torch.bool, device=queries.device)
        return (queries, no_padding, attention) if return_attention else (queries, no_padding)


class DyGEnc(nn.Module):
    """The full model around a (LoRA-wrapped) causal LM.

    ``loss`` computes cross-entropy on the answer tokens only, projecting hidden states to the
    vocabulary at answer positions alone; ``generate`` decodes greedily.
    """

    def __init__(self, cfg: ModelParams, llm: nn.Module, tokenizer, feature_dim: int, question_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.llm = llm
        self.tokenizer = tokenizer
        self.prompts = PromptBuilder(tokenizer, cfg.system_prompt)
        if cfg.uses_graph_encoder:
            self.graph_path = GraphPath(cfg, feature_dim, question_dim)
            d_llm = llm.get_input_embeddings().weight.shape[1]
            hidden = question_dim if cfg.projector == "aligned" else d_llm
            self.projector = Projector(cfg.graph_dim, d_llm, hidden, cfg.projector)
        else:
            self.graph_path = None
            self.projector = None

    def cast_frozen(self, dtype: torch.dtype) -> None:
        """Stores the frozen LLM weights in ``dtype`` (bf16 under bf16 autocast: no per-step casts of
        130M weights); trained parameters stay in float32."""
        for p in self.llm.parameters():
            if not p.requires_grad:
                p.data = p.data.to(dtype)

    # -- inputs -------------------------------------------------------------------------------
    def soft_tokens(self, batch: GraphBatch) -> tuple[Tensor, list[int]]:
        """-> [B, n, d_llm] soft tokens and how many of them each question uses."""
        tokens, padding = self.graph_path(batch)
        counts = (~padding).sum(1).tolist()
        return self.projector(tokens), counts

    def encode_prompts(self, batch: GraphBatch, counts: list[int] | None, with_answers: bool) -> list[EncodedPrompt]:
        text = self.cfg.graph_text_in_prompt
        return [
            self.prompts.encode(
                with_choices(question, batch.meta[i].get("choices")) if self.cfg.prompt_choices else question,
                num_soft_tokens=counts[i] if counts else 0,
                graph_text=batch.graph_texts[i] if text else None,
                answer=(batch.answers[i] or "") if with_answers else None,
            )
            for i, question in enumerate(batch.questions)
        ]

    def _embed(self, ids: Tensor, prompts: list[EncodedPrompt], offsets: list[int], soft: Tensor | None) -> Tensor:
        embeds = self.llm.get_input_embeddings()(ids)  # [B, T, d_llm]
        if soft is None:
            return embeds
        rows, cols, slots = [], [], []
        for b, (prompt, offset) in enumerate(zip(prompts, offsets)):
            rows += [b] * len(prompt.soft_slots)
            cols += [offset + s for s in prompt.soft_slots]
            slots += list(range(len(prompt.soft_slots)))
        embeds = embeds.clone()
        embeds[rows, cols] = soft[rows, slots].to(embeds.dtype)
        return embeds

    def _soft(self, batch: GraphBatch):
        return self.soft_tokens(batch) if self.graph_path is not None else (None, None)

    # -- training -----------------------------------------------------------------------------
    def training_inputs(self, batch: GraphBatch) -> tuple[Tensor, Tensor, Tensor]:
        """Right-padded prompt + answer sequences -> (input embeddings [B, T, d_llm], attention mask
        [B, T], targets [B, T] holding the answer tokens and -100 elsewhere)."""
        soft, counts = self._soft(batch)
        prompts = self.encode_prompts(batch, counts, with_answers=True)
        width = max(len(p.input_ids) + len(p.answer_ids) for p in prompts)
        ids = torch.full((len(prompts), width), self.prompts.filler, dtype=torch.long)
        targets = torch.full((len(prompts), width), -100, dtype=torch.long)
        mask = torch.zeros((len(prompts), width), dtype=torch.long)
        for b, p in enumerate(prompts):
            sequence = p.input_ids + p.answer_ids
            ids[b, : len(sequence)] = torch.tensor(sequence)
            targets[b, len(p.input_ids) : len(sequence)] = torch.tensor(p.answer_ids)
            mask[b, : len(sequence)] = 1
        device = batch.x.device
        embeds = self._embed(ids.to(device), prompts, [0] * len(prompts), soft)
        return embeds, mask.to(device), targets.to(device)

    def loss(self, batch: GraphBatch) -> Tensor:
        """Mean cross-entropy over the answer tokens, projecting to the vocabulary there only."""
        embeds, mask, targets = self.training_inputs(batch)
        base = self.llm.get_base_model() if hasattr(self.llm, "get_base_model") else self.llm
        hidden = base.get_decoder()(inputs_embeds=embeds, attention_mask=mask).last_hidden_state  # [B, T, d]
        predict = targets[:, 1:] != -100  # position p predicts token p + 1
        logits = base.get_output_embeddings()(hidden[:, :-1][predict])  # [answer tokens, V]
        return F.cross_entropy(logits.float(), targets[:, 1:][predict])

    # -- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, batch: GraphBatch, max_new_tokens: int = 20) -> list[str]:
        """Greedy answers, one per question (left-padded batch)."""
        soft, counts = self._soft(batch)
        prompts = self.encode_prompts(batch, counts, with_answers=False)
        width = max(len(p.input_ids) for p in prompts)
        offsets = [width - len(p.input_ids) for p in prompts]
        ids = torch.full((len(prompts), width), self.prompts.filler, dtype=torch.long)
        mask = torch.zeros((len(prompts), width), dtype=torch.long)
        for b, (p, offset) in enumerate(zip(prompts, offsets)):
            ids[b, offset:] = torch.tensor(p.input_ids)
            mask[b, offset:] = 1
        device = batch.x.device
        ids, mask = ids.to(device), mask.to(device)
        embeds = self._embed(ids, prompts, offsets, soft)
        out = self.llm.generate(
            inputs_embeds=embeds,
            attention_mask=mask,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            eos_token_id=self.prompts.stop_ids,
            pad_token_id=self.prompts.filler,
        )
        return [text.strip() for text in self.tokenizer.batch_decode(out, skip_special_tokens=True)]

    def trainable_state(self) -> dict[str, Tensor]:
        """What training changes: parameters that receive gradients and the graph modules' buffers
        (BatchNorm statistics). The frozen LLM is referenced by name, never copied."""
        keep = {name for name, p in self.named_parameters() if p.requires_grad}
        keep |= {name for name, _ in self.named_buffers() if not name.startswith("llm.")}
        return {k: v for k, v in self.state_dict().items() if k in keep}

    def graph_part_tokens(self, batch: GraphBatch) -> tuple[list[int], list[int]]:
        """LLM input tokens spent on the graphs per question: (this model's, the full text's)."""
        full = [self.prompts.count_tokens(text) for text in batch.graph_texts]
        if self.graph_path is None:
            mine = full if self.cfg.graph_text_in_prompt else [0] * batch.size
        else:
            n = self.cfg.num_query_tokens if self.cfg.sequence_encoder else None
            mine = [(n or int(m)) + 2 for m in batch.seq_lens.tolist()]  # + <graph> and </graph>
        return mine, full
