"""LightningModules: the losses, metrics, optimizers and schedules of the two training stages.

- :class:`GraphAlignmentModule` (stage 1, optional): the graph path alone learns to point at the
  text embedding of the answer among the batch's candidate answers (InfoNCE), without the LLM.
- :class:`DyGEncModule` (stage 2): the whole model, cross-entropy on the answer tokens.

Both keep their checkpoints in the model's own key convention (the trained weights only), so the
best checkpoint, a stage-1 output and an exported model hold the same names.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchmetrics import MeanMetric

from dygenc.data.batch import Batch
from dygenc.data.graphs import answer_matches
from dygenc.data.prompts import PromptBuilder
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


def choice_logits(scores: Tensor, batch: Batch) -> Tensor:
    """Per question, the scores of its own choices (all candidates when it has none), -inf at
    padding: scores [B, C] -> [B, c], to compare with ``batch.choice_target``."""
    logits = scores.gather(1, batch.choice_index.clamp(min=0))
    return logits.masked_fill(batch.choice_index < 0, float("-inf"))


def update_accuracy(metric: MeanMetric, logits: Tensor, target: Tensor) -> None:
    """Multiple-choice accuracy over the questions whose answer is among their choices."""
    metric.update((logits.argmax(1) == target).float(), weight=(target >= 0).float())


class GraphAlignmentModule(L.LightningModule):
    """Stage 1: graph path + a linear head into the text encoder's space, trained with InfoNCE
    against the text embeddings of the batch's candidate answers (answers and choices).

    Validation metrics are torchmetrics states, summed over the ranks when they are logged at the end
    of the epoch: the accuracy is that of the whole split (the loss scores each question against its
    own batch's candidates, so it depends on how the split is batched)."""

    def __init__(self, graph_path: GraphPath, *, graph_dim: int, text_dim: int, params: AlignParams) -> None:
        super().__init__()
        self.graph_path = graph_path
        self.head = nn.Linear(graph_dim, text_dim)
        self.params = params
        self.train_accuracy, self.val_accuracy, self.val_loss = MeanMetric(), MeanMetric(), MeanMetric()

    def scores(self, batch: Batch) -> Tensor:
        """[B, C] cosine similarities / temperature between each question's pooled query tokens and
        every candidate answer of the batch."""
        out = self.graph_path(batch.graphs, batch.question_emb)
        keep = (~out.padding).unsqueeze(-1).to(out.tokens.dtype)
        pooled = (out.tokens * keep).sum(1) / keep.sum(1).clamp(min=1.0)
        h = F.normalize(self.head(pooled).float(), dim=-1)
        return h @ F.normalize(batch.candidate_emb.float(), dim=-1).T / self.params.temperature

    def _step(self, batch: Batch, accuracy: MeanMetric) -> Tensor:
        scores = self.scores(batch)
        update_accuracy(accuracy, choice_logits(scores, batch), batch.choice_target)
        return F.cross_entropy(scores, batch.answer_index, ignore_index=-1)

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        loss = self._step(batch, self.train_accuracy)
        self.log("align/loss", loss, batch_size=batch.size, prog_bar=True, on_epoch=True, on_step=True)
        self.log("align/accuracy", self.train_accuracy, prog_bar=True, on_epoch=True, on_step=False)
        return loss

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        self.val_loss.update(self._step(batch, self.val_accuracy), weight=batch.size)

    def on_validation_epoch_end(self) -> None:
        # logged here, by every rank: a rank whose share is empty still takes part in the sum
        self.log("align_val/loss", self.val_loss, prog_bar=True)
        self.log("align_val/accuracy", self.val_accuracy, prog_bar=True)

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.params.lr, weight_decay=self.params.weight_decay)
        return _warmup_cosine(optimizer, self.trainer, warmup_epochs=1.0)

    def weights(self) -> dict[str, Tensor]:
        """The stage-1 output: ``graph_path.*`` (as :class:`DyGEnc` names them) and ``head.*``."""
        return {k: v.detach().contiguous() for k, v in self.state_dict().items()}

    @torch.no_grad()
    def accuracy_by_type(self, batches: Iterable[Batch]) -> dict[str, float]:
        """Multiple-choice accuracy over ``batches`` (a whole split), per question type and, for AGQA's
        questions, per reasoning family and type (*action-recognition/sequencing binary*)."""
        self.eval()
        hits: dict[str, list[bool]] = defaultdict(list)
        for batch in batches:
            picked = choice_logits(self.scores(batch), batch).argmax(1).tolist()
            for record, choice, target in zip(batch.records, picked, batch.choice_target.tolist()):
                if target < 0:
                    continue
                kind = record["type"] or "all"
                hits[kind].append(choice == target)
                family = (record.get("categories") or {}).get("global")
                if family:
                    hits[f"{'/'.join(family)} {kind}"].append(choice == target)
        return {name: sum(h) / len(h) for name, h in sorted(hits.items())}


class DyGEncModule(L.LightningModule):
    """Stage 2: the whole model. Cross-entropy on the answer tokens; AdamW with one learning rate for
    the LLM's LoRA / special tokens, one for the graph path and one for the projector; warm-up +
    cosine per optimizer step; greedy accuracy on the first validation questions each epoch. A batch
    whose loss is not finite is skipped and counted.

    The validation loss is the mean over all answer tokens of the split and the accuracy that over
    its first ``val_accuracy_questions`` questions, both summed over the ranks (torchmetrics) when
    logged at the end of the epoch, so early stopping and checkpointing see the same value on every
    rank."""

    def __init__(self, model: DyGEnc, params: TrainParams, prompts: PromptBuilder) -> None:
        super().__init__()
        self.model = model
        self.params = params
        self.prompts = prompts
        self.val_loss, self.val_accuracy = MeanMetric(), MeanMetric()
        self.skipped_batches = 0
        model.train()  # from_pretrained returns the LLM in eval mode; LoRA dropout must be live

    def loss(self, batch: Batch) -> tuple[Tensor, int]:
        """The mean cross-entropy over the batch's answer tokens, and their number (the weight that
        makes a mean over batches, or over ranks, the mean over all tokens of the split)."""
        logits = self.model(batch, batch.answer_tokens)  # [T, V] at the answer tokens' positions
        targets = batch.answer_tokens.targets  # [T]
        return F.cross_entropy(logits.float(), targets), targets.numel()

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        loss, _ = self.loss(batch)
        if not torch.isfinite(loss):
            self.skipped_batches += 1
            self.log("train/skipped_batches", float(self.skipped_batches), batch_size=batch.size)
            return _zero_loss(self.model)
        self.log("train/loss", loss, batch_size=batch.size, prog_bar=True)
        return loss

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        loss, tokens = self.loss(batch)
        self.val_loss.update(loss, weight=tokens)
        subset = torch.tensor([r["position"] < self.params.val_accuracy_questions for r in batch.records])
        if subset.any():
            ids = self.model.generate(batch, self.params.val_max_new_tokens, self.prompts.stop_ids, self.prompts.pad_id)
            hits = [answer_matches(p, r["answer"]) for p, r in zip(self.prompts.decode(ids), batch.records)]
            self.val_accuracy.update(torch.tensor(hits, dtype=torch.float32), weight=subset.float())

    def on_validation_epoch_end(self) -> None:
        # logged here, by every rank: a rank whose share is empty still takes part in the sum
        self.log("val/loss", self.val_loss, prog_bar=True)
        if self.params.val_accuracy_questions > 0:
            self.log("val/accuracy_subset", self.val_accuracy, prog_bar=True)

    def on_train_epoch_end(self) -> None:
        self.log("train/skipped_batches_total", float(self.skipped_batches))

    def parameter_groups(self) -> list[dict]:
        groups = [
            {"name": "llm", "params": [p for p in self.model.llm.parameters() if p.requires_grad], "lr": self.params.lr}
        ]
        if self.model.graph_path is not None:
            groups.append(
                {"name": "graph", "params": list(self.model.graph_path.parameters()), "lr": self.params.graph_lr}
            )
            groups.append(
                {
                    "name": "projector",
                    "params": list(self.model.projector.parameters()),
                    "lr": self.params.projector_lr or self.params.graph_lr,
                }
            )
        return groups

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(
            self.parameter_groups(), weight_decay=self.params.weight_decay, betas=tuple(self.params.betas)
        )
        return _warmup_cosine(optimizer, self.trainer, self.params.warmup_epochs)

    # Checkpoints hold the trained weights only, under the model's own names (not the frozen LLM).
    def state_dict(self, *args, **kwargs) -> dict[str, Tensor]:
        return self.model.trainable_state()

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        self.model.load_trained_state(state_dict, "the checkpoint")
        return nn.modules.module._IncompatibleKeys([], [])
