"""What the two training stages share: the Lightning trainer built from ``runtime``, the MLflow
logger, and the data-version record of a run.

Under data parallelism every rank runs the whole stage (Lightning's launcher starts the same command
once per device; torchrun and SLURM start it once per rank): the MLflow run, the files a stage writes
and the exported model belong to global rank 0 alone. A stage builds its trainer first, which knows
the process's rank (``trainer.is_global_zero``) from the launcher's environment, and gives it the
logger after; the logger does nothing on the other ranks."""

from __future__ import annotations

import sys

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_only

from dygenc.params import MLflowParams, RuntimeParams
from dygenc.precision import resolve_precision
from dygenc.tracking import ensure_experiment, log_datasets, provenance, tracking_uri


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
    (``precision`` overrides the latter), without logger yet (see the module's docstring)."""
    return L.Trainer(
        max_epochs=epochs,
        accelerator=runtime.accelerator,
        devices=runtime.devices,
        num_nodes=runtime.num_nodes,
        strategy=runtime.strategy,
        precision=resolve_precision(precision or runtime.precision),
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
