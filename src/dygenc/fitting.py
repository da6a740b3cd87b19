"""Fitting the two training stages: the Lightning trainer built from ``runtime``, the MLflow run,
and stage 2's early stopping, best checkpoint and resumption.

Under data parallelism every rank runs the whole stage (Lightning's launcher starts the same command
once per device; torchrun and SLURM start it once per rank): the MLflow run, the files a stage writes
and the exported model belong to global rank 0 alone. A stage builds its trainer first, which knows
the process's rank (``trainer.is_global_zero``) from the launcher's environment, and gives it the
logger after; the logger does nothing on the other ranks. The fitting functions return ``None`` on
the other ranks.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_only

from dygenc.data.datamodule import DyGEncDataModule
from dygenc.io import load_json, write_json
from dygenc.params import MLflowParams, Params, RuntimeParams, flatten, to_dict
from dygenc.precision import resolve_precision
from dygenc.tracking import ensure_experiment, log_datasets, provenance, tracking_uri
from dygenc.training import DyGEncModule, GraphAlignmentModule

SECTIONS = ("model", "train", "runtime", "mlflow")  # what stage 2 reads: its run's params and resume key


def mlflow_logger(
    cfg: MLflowParams,
    stage: str,
    variant: str,
    *,
    run_name: str | None = None,
    tags: dict | None = None,
    run_id: str | None = None,
) -> MLFlowLogger:
    """A logger for a new run (named ``run_name``, else ``{stage}-{variant}``) or for resuming ``run_id``;
    build the trainer first, so that only global rank 0 touches the tracking store."""
    if rank_zero_only.rank == 0:
        ensure_experiment(cfg)
    all_tags = {"dygenc.stage": stage, "dygenc.variant": variant, **provenance(), **(tags or {})}
    return MLFlowLogger(
        experiment_name=cfg.experiment,
        run_name=run_name or f"{stage}-{variant}",
        tracking_uri=tracking_uri(cfg),
        tags=all_tags if run_id is None else None,
        run_id=run_id,
    )


def log_training_data(logger: MLFlowLogger, shards: str, dataset: str) -> None:
    """The run's training and validation data as MLflow dataset inputs."""
    log_datasets(logger.experiment, logger.run_id, shards, dataset, {"train": "training", "val": "validation"})


def make_trainer(
    runtime: RuntimeParams,
    *,
    epochs: int,
    callbacks: list,
    precision: str | None = None,
    accumulate: int = 1,
    clip: float | None = None,
    limit_train_batches: float = 1.0,
) -> L.Trainer:
    """A Lightning trainer on ``runtime``'s accelerator, devices, nodes, strategy and precision
    (``precision`` overrides the latter), without logger yet (see the module's docstring).

    ``runtime.deterministic`` picks PyTorch's deterministic kernels: on a CPU the default kernel of
    ``x[index]``'s backward (``index_put_`` accumulating) adds with atomics, in an order that changes
    with the threads' timing, so two runs of a stage would otherwise drift apart."""
    return L.Trainer(
        max_epochs=epochs,
        accelerator=runtime.accelerator,
        devices=runtime.devices,
        num_nodes=runtime.num_nodes,
        strategy=runtime.strategy,
        precision=resolve_precision(precision or runtime.precision),
        deterministic=runtime.deterministic,
        accumulate_grad_batches=accumulate,
        gradient_clip_val=clip,
        logger=False,
        callbacks=[*callbacks, TQDMProgressBar(refresh_rate=1 if sys.stderr.isatty() else 10)],
        reload_dataloaders_every_n_epochs=1,
        limit_train_batches=limit_train_batches,
        log_every_n_steps=1,
        num_sanity_val_steps=0,
        enable_model_summary=False,
        # only where a ModelCheckpoint says where (else Lightning writes into ./<experiment id>/)
        enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in callbacks),
    )


@dataclass
class Fitted:
    """A finished fit on global rank 0: its trainer, its MLflow run and the time it took."""

    trainer: L.Trainer
    logger: MLFlowLogger
    seconds: float
    best_score: float | None = None
    state_file: Path | None = None  # stage 2's resume record, removed once the run is complete

    def finish(self, metrics: dict, artifacts: Path | None = None) -> None:
        """Logs ``metrics`` and the ``artifacts`` folder to the run and closes it."""
        if artifacts is not None:
            self.logger.experiment.log_artifacts(self.logger.run_id, str(artifacts), "model")
        self.logger.log_metrics(metrics)
        self.logger.finalize("success")
        if self.state_file is not None:
            self.state_file.unlink(missing_ok=True)  # finished: a later run starts afresh


def fit_alignment(
    module: GraphAlignmentModule, datamodule: DyGEncDataModule, params: Params, dataset: str
) -> Fitted | None:
    """Stage 1 in a new MLflow run, in full precision (the graph path alone is small: it costs
    little and keeps stage 1 exact)."""
    cfg = params.align
    trainer = make_trainer(params.runtime, epochs=cfg.epochs, callbacks=[], clip=1.0, precision="32-true")
    logger = trainer.logger = mlflow_logger(params.mlflow, "align", params.model.variant)
    logger.log_hyperparams(flatten({"align": to_dict(cfg), "model": params.model.graph_path_settings()}))
    if trainer.is_global_zero:
        log_training_data(logger, datamodule.shards, dataset)
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule)
    if not trainer.is_global_zero:
        return None
    return Fitted(trainer, logger, time.perf_counter() - start)


def fit_resumable(
    module: DyGEncModule,
    datamodule: DyGEncDataModule,
    params: Params,
    checkpoints: Path,
    dataset: str,
    stage1: dict,
) -> Fitted | None:
    """Stage 2 with early stopping on the validation loss, ending on the best checkpoint's weights.

    An interrupted run restarts from ``checkpoints/last.ckpt`` and continues the same MLflow run, as
    long as this stage's params, stage 1 (``stage1``, its record) and the data are unchanged. Every
    rank decides alike: the others start once rank 0 has written the resume record (Lightning's
    launcher), or read the record rank 0 left from the interrupted run (torchrun, SLURM)."""
    t = params.train
    checkpointing = ModelCheckpoint(
        dirpath=checkpoints, filename="best", monitor="val/loss", mode="min", save_top_k=1, save_last=True
    )
    trainer = make_trainer(
        params.runtime,
        epochs=t.epochs,
        callbacks=[
            checkpointing,
            EarlyStopping("val/loss", patience=t.patience, mode="min"),
            LearningRateMonitor("step"),
        ],
        accumulate=t.batch_size // t.micro_batch_size,
        clip=t.grad_clip,
        limit_train_batches=t.limit_train_batches,
    )
    state_file = checkpoints / "resume.json"
    fingerprint = _fingerprint(params, stage1, datamodule.shards)
    state = load_json(state_file) if state_file.is_file() else {}
    resume = state.get("fingerprint") == fingerprint and (checkpoints / "last.ckpt").is_file()
    cfg = params.mlflow
    logger = trainer.logger = mlflow_logger(
        cfg,
        "train",
        params.model.variant,
        run_name=cfg.run_name,
        tags=cfg.tags,
        run_id=state.get("run_id") if resume else None,
    )
    if trainer.is_global_zero:
        if not resume:
            shutil.rmtree(checkpoints, ignore_errors=True)
        checkpoints.mkdir(parents=True, exist_ok=True)
        write_json(state_file, {"fingerprint": fingerprint, "run_id": logger.run_id})
        if not resume:
            _log_start(logger, params, module, datamodule.shards, dataset, stage1)
    start = time.perf_counter()
    if t.epochs > 0 and any(p.requires_grad for p in module.parameters()):
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(checkpoints / "last.ckpt") if resume else None)
    if not trainer.is_global_zero:
        return None
    best = checkpointing.best_model_path
    if best:  # the model ends on the best checkpoint's weights, loaded strictly
        module.model.load_trained_state(torch.load(best, map_location="cpu", weights_only=True)["state_dict"], best)
        logger.experiment.log_artifact(logger.run_id, best, "checkpoints")
    score = float(checkpointing.best_model_score) if checkpointing.best_model_score is not None else None
    return Fitted(trainer, logger, time.perf_counter() - start, score, state_file)


def _log_start(logger: MLFlowLogger, params: Params, module: DyGEncModule, shards: str, dataset: str, stage1: dict):
    """A new stage-2 run's params, data, model size and stage-1 figures."""
    model = module.model
    logger.log_hyperparams(flatten({name: to_dict(getattr(params, name)) for name in SECTIONS}))
    log_training_data(logger, shards, dataset)
    figures = {f"align/{k}": v for k, v in stage1.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    logger.log_metrics({"model/trainable_params": trainable, "model/total_params": total, **figures})
    if stage1.get("run_id"):
        logger.experiment.set_tag(logger.run_id, "dygenc.align_run_id", stage1["run_id"])


def _fingerprint(params: Params, stage1: dict, shards: str) -> str:
    """What a resumable training depends on: this stage's params, stage 1 and the data."""
    values = {name: to_dict(getattr(params, name)) for name in SECTIONS}
    data = {k: v for k, v in provenance().items() if k != "git.dirty"}
    values.update(align=stage1, data=data, shards=shards)
    return hashlib.sha256(json.dumps(values, sort_keys=True, default=str).encode()).hexdigest()[:16]
