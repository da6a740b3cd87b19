"""The ``align`` stage (stage 1, optional): the graph path alone learns to point at the text
embedding of the answer, without the LLM (BLIP-2's first-stage idea).

Writes ``graph_path.safetensors`` (``graph_path.*`` under :class:`DyGEnc`'s names, and the head
``head.*``) and ``align.json`` (the result, and the model config and widths it was trained with, so
that the train stage can refuse weights of another architecture). With ``align.enabled: false`` it
writes a record saying so and stage 2 starts from fresh graph modules (the paper's recipe).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import lightning as L
import torch
from safetensors.torch import save_file

from dygenc.data.batch import Collator
from dygenc.data.datamodule import DyGEncDataModule
from dygenc.data.embeddings import Embedder, LabelTable
from dygenc.data.renaming import label_renamer
from dygenc.data.shards import shard_info, training_vocabulary
from dygenc.io import atomic_dir, write_json
from dygenc.model.dygenc import GraphPath
from dygenc.params import Params, flatten, to_dict
from dygenc.stages.fitting import log_training_data, make_trainer, mlflow_logger
from dygenc.training import GraphAlignmentModule, choice_logits

WEIGHTS = "graph_path.safetensors"
INFO = "align.json"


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


@torch.no_grad()
def accuracy_by_type(module: GraphAlignmentModule, dm: DyGEncDataModule) -> dict[str, float]:
    """Multiple-choice accuracy of the trained graph path on the whole validation split, per question type."""
    module.eval()
    hits: dict[str, list[bool]] = defaultdict(list)
    for batch in dm.loader(dm.stream(dm.val_split), dm.val_collate):
        picked = choice_logits(module.scores(batch), batch).argmax(1).tolist()
        for record, choice, target in zip(batch.records, picked, batch.choice_target.tolist()):
            if target >= 0:
                hits[record["type"] or "all"].append(choice == target)
    return {name: sum(h) / len(h) for name, h in sorted(hits.items())}


def run(
    params: Params, shards: str, embeddings: str, out: str | Path, metrics: str | Path | None = None
) -> dict | None:
    """Trains stage 1 and writes its output; under data parallelism global rank 0 writes and returns
    the result, the other ranks return ``None``."""
    cfg, model, runtime = params.align, params.model, params.runtime
    result: dict = {"enabled": cfg.enabled}
    if cfg.enabled:
        L.seed_everything(cfg.seed, workers=True)
        table = LabelTable.load(embeddings)
        data = shard_info(shards)
        feature_dim = table.dim + data["lap_pe_k"]
        relations = training_vocabulary(shards)["relation_labels"] if cfg.rename_verbs else ()
        rename = label_renamer(
            table.rename_words, "align", cfg.rename_labels, cfg.rename_verbs, embeddings, relations, cfg.seed
        )
        train_collate = Collator(
            table,
            model,
            runtime.max_graphs,
            flip_pe_signs=cfg.flip_pe_signs,
            rename=rename,
            embedder=Embedder(table.encoder, table.dtype) if rename else None,
        )
        dm = DyGEncDataModule(
            shards,
            batch_size=cfg.batch_size,
            train_collate=train_collate,
            val_collate=Collator(table, model, runtime.max_graphs),
            shuffle_buffer=cfg.shuffle_buffer,
            episode_batches=cfg.episode_batches,
            seed=cfg.seed,
            num_workers=runtime.num_workers,
        )
        graph_path = GraphPath(model, feature_dim=feature_dim, question_dim=table.dim)
        module = GraphAlignmentModule(graph_path, graph_dim=model.graph_dim, text_dim=table.dim, params=cfg)
        # the graph path alone is small: full precision costs little and keeps stage 1 exact
        trainer = make_trainer(runtime, epochs=cfg.epochs, callbacks=[], clip=1.0, precision="32-true")
        logger = trainer.logger = mlflow_logger(params.mlflow, "align", model.variant)
        logger.log_hyperparams(flatten({"align": to_dict(cfg), "model": model.graph_path_settings()}))
        if trainer.is_global_zero:
            log_training_data(logger, shards, data["dataset"])
        start = time.perf_counter()
        trainer.fit(module, datamodule=dm)
        if not trainer.is_global_zero:
            return None
        by_type = accuracy_by_type(module, dm)
        logger.log_metrics({f"align_val/accuracy_{name}": value for name, value in by_type.items()})
        result.update(
            {
                "val_accuracy_by_type": by_type,
                "epochs": trainer.current_epoch,
                "seconds": round(time.perf_counter() - start, 1),
                "val_accuracy": float(trainer.callback_metrics.get("align_val/accuracy", float("nan"))),
                "val_loss": float(trainer.callback_metrics.get("align_val/loss", float("nan"))),
                "run_id": logger.run_id,
            }
        )
        architecture = {"model": model.graph_path_settings(), "feature_dim": feature_dim, "text_encoder": table.encoder}
    with atomic_dir(out) as tmp:
        if cfg.enabled:
            save_file(module.weights(), str(tmp / WEIGHTS))
            write_json(tmp / INFO, {**result, **architecture})
        else:
            write_json(tmp / INFO, result)
    if metrics:
        write_json(metrics, result)
    return result
