"""The ``train`` stage (stage 2): DyGEnc end to end (or a baseline), early stopping on the
validation loss, the best checkpoint exported as the model folder, one MLflow run; resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

import lightning as L
import torch

from dygenc.data.batch import Collator
from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.embeddings import LabelTable
from dygenc.data.prompts import PromptBuilder, PromptLayouts
from dygenc.data.renaming import label_renamer
from dygenc.data.shards import shard_info, train_split, training_vocabulary
from dygenc.fitting import fit_resumable
from dygenc.io import write_json
from dygenc.model.checkpoint import build_model, save_model, start_from_alignment
from dygenc.model.llm import enable_gradient_checkpointing, takes_custom_masks
from dygenc.params import Params
from dygenc.precision import resolve_precision
from dygenc.training import DyGEncModule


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


def run(
    params: Params,
    shards: str,
    embeddings: str,
    out: str | Path,
    align: str | Path | None = None,
    checkpoints: str | Path = "checkpoints/train",
    metrics: str | Path | None = None,
) -> dict | None:
    """Builds the model (from stage 1's output ``align``), fits it (:func:`~dygenc.fitting.fit_resumable`)
    and exports the best weights to ``out``. Under data parallelism global rank 0 alone exports and
    returns the result, the other ranks return ``None``."""
    t, runtime = params.train, params.runtime
    params.check_choices(["model", "runtime"])  # before any work: this stage reads both sections whole
    L.seed_everything(t.seed, workers=True)
    table, data = LabelTable.load(embeddings), shard_info(shards)
    feature_dim = table.dim + data["lap_pe_k"]
    model, tokenizer = build_model(
        params.model, feature_dim=feature_dim, question_dim=table.dim, attn_implementation=runtime.attn_implementation
    )
    if resolve_precision(runtime.precision) == "bf16-mixed":
        model.cast_frozen(torch.bfloat16)
    if runtime.gradient_checkpointing:
        enable_gradient_checkpointing(model.llm)
    prompts = PromptBuilder(tokenizer, params.model.system_prompt)
    pack = takes_custom_masks(model.llm)  # the loss's prompts packed into rows, no padding to the longest
    stage1 = start_from_alignment(model, align, table, prompts, train_split(shards)) if align else {"enabled": False}
    vocabulary = training_vocabulary(shards)  # one pass over the training split: the renamer's relations, the config
    rename = label_renamer(
        table.rename_words,
        "train",
        t.rename_objects,
        t.rename_actions,
        embeddings,
        vocabulary["relation_labels"],
        t.seed,
    )
    datamodule = DyGEncDataModule(
        shards,
        batch_size=t.micro_batch_size,
        train_collate=Collator(
            table,
            params.model,
            runtime.max_graphs,
            PromptLayouts(prompts, ["answer"], pack_answers=pack),
            flip_pe_signs=t.flip_pe_signs,
            rename=rename,
        ),
        val_collate=Collator(
            table, params.model, runtime.max_graphs, PromptLayouts(prompts, ["answer", "prompt"], pack_answers=pack)
        ),
        shuffle_buffer=t.shuffle_buffer,
        episode_batches=t.episode_batches,
        seed=t.seed,
        num_workers=runtime.num_workers,
    )
    module = DyGEncModule(model, t, prompts)
    fitted = fit_resumable(module, datamodule, params, Path(checkpoints), data["dataset"], stage1)
    if fitted is None:
        return None
    result = {
        "variant": params.model.variant,
        "best_val_loss": fitted.best_score,
        "epochs": fitted.trainer.current_epoch,
        "train_seconds": round(fitted.seconds, 1),
        "trainable_params": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "total_params": sum(p.numel() for p in model.parameters()),
        "skipped_batches": module.skipped_batches,
        "run_id": fitted.logger.run_id,
    }
    info = {
        "feature_dim": feature_dim,
        "question_dim": table.dim,
        "text_encoder": table.encoder,
        "text_encoder_dtype": table.dtype,
        "lap_pe_k": data["lap_pe_k"],
        "dataset": data["dataset"],
        **vocabulary,
        "mlflow_run_id": fitted.logger.run_id,
        "train": result,
    }
    save_model(out, model.cpu(), info)
    fitted.finish({"train/seconds": fitted.seconds}, artifacts=Path(out))
    if metrics:
        write_json(metrics, result)
    return result
