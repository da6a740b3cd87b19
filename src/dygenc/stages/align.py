"""The ``align`` stage (stage 1, optional): the graph path alone learns to point at the text
embedding of the answer, without the LLM (BLIP-2's first-stage idea). With ``align.enabled: false``
it writes a record saying so, and stage 2 starts from fresh graph modules (the paper's recipe)."""

from __future__ import annotations

import argparse
from pathlib import Path

import lightning as L

from dygenc.data.batch import Collator
from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.embeddings import LabelTable
from dygenc.data.renaming import label_renamer
from dygenc.data.shards import closed_answers, shard_info, train_split, training_vocabulary
from dygenc.fitting import fit_alignment
from dygenc.io import write_json
from dygenc.model.checkpoint import save_alignment
from dygenc.model.dygenc import GraphPath
from dygenc.params import Params
from dygenc.training import GraphAlignmentModule


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", required=True)
    parser.add_argument("--embeddings", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--metrics", type=Path)


def main(args: argparse.Namespace, params: Params) -> None:
    result = run(params, args.shards, args.embeddings, args.out, args.metrics)
    if result is None:  # another rank than 0 of a distributed run
        return
    if result["enabled"]:
        print(
            f"align: graph path pre-trained for {result['epochs']} epochs in {result['seconds']} s; "
            f"validation multiple-choice accuracy {result['val_accuracy']:.3f}"
        )
    else:
        print("align: disabled (align.enabled=false); the train stage starts from fresh graph modules")


def run(
    params: Params, shards: str, embeddings: str, out: str | Path, metrics: str | Path | None = None
) -> dict | None:
    """Trains stage 1 and writes its output (:func:`~dygenc.model.checkpoint.save_alignment`); under
    data parallelism global rank 0 writes and returns the result, the other ranks return ``None``."""
    cfg, model, max_graphs = params.align, params.model, params.runtime.max_graphs
    if not cfg.enabled:
        result = {"enabled": False}
        save_alignment(out, result)
    else:
        L.seed_everything(cfg.seed, workers=True)
        table, data = LabelTable.load(embeddings), shard_info(shards)
        feature_dim = table.dim + data["lap_pe_k"]
        closed = closed_answers(train_split(shards), cfg.closed_answers)
        relations = training_vocabulary(shards)["relation_labels"] if cfg.rename_actions else ()
        rename = label_renamer(
            table.rename_words, "align", cfg.rename_objects, cfg.rename_actions, embeddings, relations, cfg.seed
        )
        dm = DyGEncDataModule(
            shards,
            batch_size=cfg.batch_size,
            train_collate=Collator(
                table, model, max_graphs, flip_pe_signs=cfg.flip_pe_signs, closed_answers=closed, rename=rename
            ),
            val_collate=Collator(table, model, max_graphs, closed_answers=closed),
            shuffle_buffer=cfg.shuffle_buffer,
            episode_batches=cfg.episode_batches,
            seed=cfg.seed,
            num_workers=params.runtime.num_workers,
        )
        graph_path = GraphPath(model, feature_dim=feature_dim, question_dim=table.dim)
        module = GraphAlignmentModule(graph_path, graph_dim=model.graph_dim, text_dim=table.dim, params=cfg)
        fitted = fit_alignment(module, dm, params, data["dataset"])
        if fitted is None:
            return None
        by_type = module.accuracy_by_type(dm.loader(dm.stream(dm.val_split), dm.val_collate))
        scores = fitted.trainer.callback_metrics
        result = {
            "enabled": True,
            "val_accuracy_by_type": by_type,
            "epochs": fitted.trainer.current_epoch,
            "seconds": round(fitted.seconds, 1),
            "val_accuracy": float(scores.get("align_val/accuracy", float("nan"))),
            "val_loss": float(scores.get("align_val/loss", float("nan"))),
            "run_id": fitted.logger.run_id,
        }
        fitted.logger.log_metrics({f"align_val/accuracy_{name}": value for name, value in by_type.items()})
        architecture = {"model": model.graph_path_settings(), "feature_dim": feature_dim, "text_encoder": table.encoder}
        save_alignment(out, {**result, **architecture}, module.weights())
    if metrics:
        write_json(metrics, result)
    return result
