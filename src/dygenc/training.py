"""LightningModules: the losses, optimizers and schedules of the two training stages.

- :class:`GraphAlignmentModule` (stage 1, optional): the graph path alone learns to point at the
  text embedding of the answer among the batch's candidate answers (InfoNCE), without the LLM.
- :class:`DyGEncModule` (stage 2): the whole model, loss on the answer tokens.
"""

from __future__ import annotations

import math

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dygenc.data.batch import GraphBatch
from dygenc.data.graphs import answer_matches
from dygenc.model.dygenc import DyGEnc, GraphPath
from dygenc.params import AlignParams, TrainParams


def lr_multiplier(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up to 1 over ``warmup_steps``, then half-cycle cosine decay to 0 at ``total_steps``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def _warmup_cosine(optimizer, trainer: L.Trainer, warmup_epochs: float):
    total = max(1, int(trainer.estimated_stepping_batches))
    warmup = int(round(total / max(1, trainer.max_epochs) * warmup_epochs))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_multiplier(step, warmup, total))
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def _zero_loss(module: nn.Module) -> Tensor:
    """A zero that still touches every trainable parameter, so a skipped batch steps nothing but
    keeps distributed ranks in sync."""
    return sum(p.sum() * 0.0 for p in module.parameters() if p.requires_grad)


def multiple_choice_logits(scores: Tensor, batch: GraphBatch) -> tuple[Tensor, Tensor]:
    """Per question, the scores of its own choices (or of all candidates when it has none) and the
    position of the right answer among them. scores: [B, C] -> ([B, max choices], [B])."""
    candidates = [choices or list(range(scores.shape[1])) for choices in batch.choice_index]
    logits = scores.new_full((batch.size, max(len(rows) for rows in candidates)), float("-inf"))
    target = torch.full((batch.size,), -1, dtype=torch.long, device=scores.device)
    for b, rows in enumerate(candidates):
        logits[b, : len(rows)] = scores[b, rows]
        answer = int(batch.answer_index[b])
        if answer in rows:
            target[b] = rows.index(answer)
    return logits, target


class GraphAlignmentModule(L.LightningModule):
    """Stage 1: graph path + a linear head into the text encoder's space, trained with InfoNCE
    against the text embeddings of the batch's candidate answers (answers and choices)."""

    def __init__(self, graph_path: GraphPath, graph_dim: int, text_dim: int, params: AlignParams) -> None:
        super().__init__()
        self.graph_path = graph_path
        self.head = nn.Linear(graph_dim, text_dim)
        self.params = params

    def scores(self, batch: GraphBatch) -> Tensor:
        """[B, C] cosine similarities / temperature between each question's pooled query tokens and
        every candidate answer of the batch."""
        tokens, padding = self.graph_path(batch)
        keep = (~padding).unsqueeze(-1).to(tokens.dtype)
        pooled = (tokens * keep).sum(1) / keep.sum(1).clamp(min=1.0)
        h = F.normalize(self.head(pooled).float(), dim=-1)
        return h @ F.normalize(batch.candidate_emb.float(), dim=-1).T / self.params.temperature

    def _step(self, batch: GraphBatch, stage: str) -> Tensor:
        scores = self.scores(batch)
        answered = batch.answer_index >= 0
        loss = F.cross_entropy(scores[answered], batch.answer_index[answered])
        logits, target = multiple_choice_logits(scores, batch)
        known = target >= 0
        accuracy = (logits[known].argmax(1) == target[known]).float().mean()
        self.log(f"{stage}/loss", loss, batch_size=batch.size, prog_bar=True, on_epoch=True, on_step=stage == "align")
        self.log(f"{stage}/accuracy", accuracy, batch_size=batch.size, prog_bar=True, on_epoch=True, on_step=False)
        return loss

    def training_step(self, batch: GraphBatch, batch_idx: int) -> Tensor:
        return self._step(batch, "align")

    def validation_step(self, batch: GraphBatch, batch_idx: int) -> None:
        self._step(batch, "align_val")

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.params.lr, weight_decay=self.params.weight_decay)
        return _warmup_cosine(optimizer, self.trainer, warmup_epochs=1.0)


class DyGEncModule(L.LightningModule):
    """Stage 2: the whole model. Loss on the answer tokens; AdamW with one learning rate for the LLM's
    LoRA / special tokens and another for the newly initialized graph modules; warm-up + cosine per
    optimizer step. A batch whose loss is not finite is skipped and counted."""

    def __init__(self, model: DyGEnc, params: TrainParams, quick_eval: list[GraphBatch] | None = None) -> None:
        super().__init__()
        self.model = model
        self.params = params
        self.quick_eval = quick_eval or []
        self.skipped_batches = 0
        self.strict_loading = False  # checkpoints hold the trained weights only, not the frozen LLM
        model.train()  # from_pretrained returns the LLM in eval mode; LoRA dropout must be live

    def training_step(self, batch: GraphBatch, batch_idx: int) -> Tensor:
        loss = self.model.loss(batch)
        if not torch.isfinite(loss):
            self.skipped_batches += 1
            self.log("train/skipped_batches", float(self.skipped_batches), batch_size=batch.size)
            return _zero_loss(self.model)
        self.log("train/loss", loss, batch_size=batch.size, prog_bar=True)
        return loss

    def validation_step(self, batch: GraphBatch, batch_idx: int) -> None:
        self.log("val/loss", self.model.loss(batch), batch_size=batch.size, prog_bar=True, on_epoch=True)

    def on_validation_epoch_end(self) -> None:
        if not self.quick_eval or self.trainer.sanity_checking:
            return
        hits = []
        for batch in self.quick_eval:
            predictions = self.model.generate(batch.to(self.device), max_new_tokens=12)
            hits += [answer_matches(p, a) for p, a in zip(predictions, batch.answers)]
        self.log("val/accuracy_subset", sum(hits) / max(1, len(hits)), prog_bar=True)

    def on_train_epoch_end(self) -> None:
        self.log("train/skipped_batches_total", float(self.skipped_batches))

    def parameter_groups(self) -> list[dict]:
        groups = [{"name": "llm", "params": [p for p in self.model.llm.parameters() if p.requires_grad],
                   "lr": self.params.lr}]  # fmt: skip
        if self.model.graph_path is not None:
            groups.append({"name": "graph", "params": list(self.model.graph_path.parameters()), "lr": self.params.graph_lr})
            groups.append({"name": "projector", "params": list(self.model.projector.parameters()),
                           "lr": self.params.projector_lr or self.params.graph_lr})  # fmt: skip
        return groups

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(
            self.parameter_groups(), weight_decay=self.params.weight_decay, betas=tuple(self.params.betas)
        )
        return _warmup_cosine(optimizer, self.trainer, self.params.warmup_epochs)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {f"model.{k}": v for k, v in self.model.trainable_state().items()}
