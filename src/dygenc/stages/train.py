"""The ``train`` stage (stage 2): DyGEnc end to end (or a baseline), early stopping on the
validation loss, the best checkpoint exported as the model folder, one MLflow run; resumable."""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import time
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint
from safetensors.torch import load_file

from dygenc.data.batch import Collator
from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.prompts import PromptBuilder
from dygenc.data.renaming import LabelRenamer, label_renamer
from dygenc.data.shards import shard_info, training_vocabulary
from dygenc.errors import DataError
from dygenc.io import load_json, write_json
from dygenc.model.checkpoint import assert_same_architecture, build_model, save_model
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import enable_gradient_checkpointing
from dygenc.params import Params, flatten, to_dict
from dygenc.precision import resolve_precision
from dygenc.stages import align as align_stage
from dygenc.stages.fitting import log_training_data, make_trainer, mlflow_logger
from dygenc.tracking import provenance
from dygenc.training import DyGEncModule

SECTIONS = ("model", "train", "runtime", "mlflow")  # what this stage reads, logged as the run's params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", required=True)
    parser.add_argument("--embeddings", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--align", type=Path, help="output of `dygenc align` to start the graph path from")
    parser.add_argument("--checkpoints", type=Path, default=Path("checkpoints/train"), help="resumable checkpoints")
    parser.add_argument("--metrics", type=Path)


def main(args: argparse.Namespace, params: Params) -> None:
    result = run(params, args.shards, args.embeddings, args.out, args.align, args.checkpoints, args.metrics)
    if result is None:  # another rank than 0 of a distributed run
        return
    print(
        f"train: {result['variant']} trained {result['epochs']} epochs in {result['train_seconds']} s, best "
        f"validation loss {result['best_val_loss']}; model in {args.out}, MLflow run {result['run_id']}"
    )


def start_from_alignment(model: DyGEnc, align_dir: Path, table: LabelTable, prompts: PromptBuilder) -> dict:
    """Hands stage 1 over to stage 2 (see :meth:`DyGEnc.init_from_alignment`); returns align.json.
    Weights trained for another graph path are refused, naming both sides."""
    info = load_json(align_dir / align_stage.INFO)
    if not info.get("enabled"):
        return info
    assert_same_architecture(info["model"], model.config.graph_path_settings(), f"stage 1 in {align_dir}")
    if info["text_encoder"] != table.encoder:
        raise DataError(
            f"stage 1 in {align_dir} used text encoder {info['text_encoder']!r}, the embeddings {table.encoder!r}"
        )
    # labels and answers: what soft tokens stand for (label renaming's words are neither)
    renaming = set(table.rename_words)
    short = [t for t in table.texts if len(t.split()) <= 4 and t not in renaming]
    model.init_from_alignment(
        load_file(str(align_dir / align_stage.WEIGHTS)),
        table.vectors[table.rows(short)],
        [prompts.plain(t) for t in short],
    )
    return info


def _fingerprint(params: Params, align_info: dict, shards: str) -> str:
    """What a resumable training depends on: this stage's params, stage 1 and the data."""
    values = {name: to_dict(getattr(params, name)) for name in SECTIONS}
    data = {k: v for k, v in provenance().items() if k != "git.dirty"}
    values.update(align=align_info, data=data, shards=shards)
    return hashlib.sha256(json.dumps(values, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run(
    params: Params,
    shards: str,
    embeddings: str,
    out: str | Path,
    align: str | Path | None = None,
    checkpoints: str | Path = "checkpoints/train",
    metrics: str | Path | None = None,
) -> dict | None:
    """Trains, logs to MLflow and exports the best model. An interrupted run restarts from
    ``checkpoints/last.ckpt`` and continues the same MLflow run, as long as params and data are
    unchanged. Under data parallelism every rank trains (and resumes) alike; global rank 0 alone
    keeps the checkpoint folder, logs, exports and returns the result, the others return ``None``."""
    t, runtime = params.train, params.runtime
    params.check_choices(["model", "runtime"])  # before any work: this stage reads both sections whole
    L.seed_everything(t.seed, workers=True)
    table = LabelTable.load(embeddings)
    vocabulary = training_vocabulary(shards)
    rename = label_renamer(
        table.rename_words, "train", t.rename_labels, t.rename_verbs, embeddings, vocabulary["relation_labels"], t.seed
    )
    data = shard_info(shards)
    feature_dim = table.dim + data["lap_pe_k"]
    model, tokenizer = build_model(
        params.model, feature_dim=feature_dim, question_dim=table.dim, attn_implementation=runtime.attn_implementation
    )
    if resolve_precision(runtime.precision) == "bf16-mixed":
        model.cast_frozen(torch.bfloat16)
    if runtime.gradient_checkpointing:
        enable_gradient_checkpointing(model.llm)
    prompts = PromptBuilder(tokenizer, params.model.system_prompt)
    align_info = start_from_alignment(model, Path(align), table, prompts) if align else {"enabled": False}

    def collator(layouts: tuple[str, ...], flip: bool = False, rename: LabelRenamer | None = None) -> Collator:
        embedder = Embedder(table.encoder, table.dtype) if rename else None
        return Collator(
            table,
            params.model,
            runtime.max_graphs,
            prompts,
            layouts,
            flip_pe_signs=flip,
            rename=rename,
            embedder=embedder,
        )

    dm = DyGEncDataModule(
        shards,
        batch_size=t.micro_batch_size,
        train_collate=collator(("answer",), flip=t.flip_pe_signs, rename=rename),
        val_collate=collator(("answer", "prompt")),
        shuffle_buffer=t.shuffle_buffer,
        episode_batches=t.episode_batches,
        seed=t.seed,
        num_workers=runtime.num_workers,
    )
    module = DyGEncModule(model, t, prompts)

    checkpoints = Path(checkpoints)
    checkpointing = ModelCheckpoint(
        dirpath=checkpoints, filename="best", monitor="val/loss", mode="min", save_top_k=1, save_last=True
    )
    callbacks = [checkpointing, EarlyStopping("val/loss", patience=t.patience, mode="min"), LearningRateMonitor("step")]
    trainer = make_trainer(
        runtime,
        epochs=t.epochs,
        callbacks=callbacks,
        accumulate=t.batch_size // t.micro_batch_size,
        clip=t.grad_clip,
        limit_train_batches=t.limit_train_batches,
    )
    state_file = checkpoints / "resume.json"
    fingerprint = _fingerprint(params, align_info, shards)
    state = load_json(state_file) if state_file.is_file() else {}
    # every rank decides alike: the others start once rank 0 has written the state (Lightning's
    # launcher), or read the state rank 0 left from the interrupted run (torchrun, SLURM)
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

    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    if not resume and trainer.is_global_zero:
        logger.log_hyperparams(flatten({name: to_dict(getattr(params, name)) for name in SECTIONS}))
        log_training_data(logger, shards, data["dataset"])
        stage1 = {
            f"align/{k}": v for k, v in align_info.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
        logger.log_metrics({"model/trainable_params": trainable, "model/total_params": total, **stage1})
        if align_info.get("run_id"):
            logger.experiment.set_tag(logger.run_id, "dygenc.align_run_id", align_info["run_id"])

    start = time.perf_counter()
    if t.epochs > 0 and trainable > 0:
        trainer.fit(module, datamodule=dm, ckpt_path=str(checkpoints / "last.ckpt") if resume else None)
    if not trainer.is_global_zero:
        return None
    best = checkpointing.best_model_path
    if best:  # the exported model is the best checkpoint's weights, loaded strictly
        model.load_trained_state(torch.load(best, map_location="cpu", weights_only=True)["state_dict"], best)
        logger.experiment.log_artifact(logger.run_id, best, "checkpoints")
    seconds = time.perf_counter() - start
    result = {
        "variant": params.model.variant,
        "best_val_loss": float(checkpointing.best_model_score) if checkpointing.best_model_score is not None else None,
        "epochs": trainer.current_epoch,
        "train_seconds": round(seconds, 1),
        "trainable_params": trainable,
        "total_params": total,
        "skipped_batches": module.skipped_batches,
        "run_id": logger.run_id,
    }
    save_model(
        out,
        model.cpu(),
        {
            "feature_dim": feature_dim,
            "question_dim": table.dim,
            "text_encoder": table.encoder,
            "text_encoder_dtype": table.dtype,
            "lap_pe_k": data["lap_pe_k"],
            "dataset": data["dataset"],
            **vocabulary,
            "mlflow_run_id": logger.run_id,
            "train": result,
        },
    )
    logger.experiment.log_artifacts(logger.run_id, str(out), "model")
    logger.log_metrics({"train/seconds": seconds})
    logger.finalize("success")
    state_file.unlink(missing_ok=True)  # finished: a later run starts afresh
    if metrics:
        write_json(metrics, result)
    return result
