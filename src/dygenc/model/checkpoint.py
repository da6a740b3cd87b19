"""Building a DyGEnc from its config, and saving / loading a trained one and stage 1's output.

A saved model is a folder with ``config.json`` (the model config, the LLM and text encoder it needs,
the feature widths, what the training split says of its labels, provenance) and
``weights.safetensors`` (:meth:`DyGEnc.trainable_state`: graph modules, projector, LoRA adapter, the
graph special tokens, under the module's own names). The frozen LLM is referenced by id, not copied.

Stage 1's output is a folder with ``align.json`` (its result, and the model settings and widths it
was trained with) and, where it ran, ``graph_path.safetensors`` (``graph_path.*`` under
:class:`DyGEnc`'s names and the head ``head.*``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from safetensors.torch import load_file, save_file
from torch import Tensor

from dygenc.data.embeddings import LabelTable
from dygenc.data.prompts import GRAPH_END, GRAPH_START, PromptBuilder
from dygenc.data.shards import split_texts
from dygenc.errors import DataError, ParamsError
from dygenc.io import atomic_dir, load_json, write_json
from dygenc.model.config import ModelConfig
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import add_lora, load_llm
from dygenc.params import build_section, flatten

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT_VERSION = 3
# model settings added after the format: a model saved before one existed was trained without it
SETTINGS_ADDED = {"edge_durations": False}
# the widths and encoder the model reads, and what the training split says of its labels
# (:func:`~dygenc.data.shards.training_vocabulary`): what answering needs
REQUIRED_INFO = (
    "feature_dim",
    "question_dim",
    "text_encoder",
    "text_encoder_dtype",
    "lap_pe_k",
    "answer_phrases",
    "label_free_answers",
    "relation_labels",
    "object_contexts",
    "action_contexts",
)
ALIGN_INFO = "align.json"
ALIGN_WEIGHTS = "graph_path.safetensors"


def build_model(config: ModelConfig, *, feature_dim: int, question_dim: int, attn_implementation: str):
    """A freshly initialized DyGEnc around its (LoRA-wrapped) LLM, and the LLM's tokenizer."""
    llm, tokenizer = load_llm(config.llm, attn_implementation, long_prompts=config.graph_text_in_prompt)
    if config.trains_llm:
        llm = add_lora(llm, config.lora, tokenizer.convert_tokens_to_ids([GRAPH_START, GRAPH_END]))
    return DyGEnc(config, llm, feature_dim=feature_dim, question_dim=question_dim), tokenizer


def save_model(out: str | os.PathLike, model: DyGEnc, info: dict) -> None:
    """Writes the model folder atomically; ``info`` names :data:`REQUIRED_INFO` (read from the
    artifacts the model was trained on) and may carry provenance such as the MLflow run id."""
    missing = [key for key in REQUIRED_INFO if key not in info]
    if missing:
        raise ValueError(f"save_model needs info{missing}")
    config = {"format_version": FORMAT_VERSION, "model": dataclasses.asdict(model.config), **info}
    weights = {k: v.detach().contiguous().clone() for k, v in model.trainable_state().items()}
    with atomic_dir(out) as tmp:
        save_file(weights, str(tmp / WEIGHTS_FILE))
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2), encoding="utf-8")


def read_config(model_dir: str | os.PathLike) -> dict:
    """A saved model's ``config.json``; a model of another format is refused, naming both versions."""
    config = load_json(Path(model_dir) / CONFIG_FILE)
    version = config.get("format_version")
    if version != FORMAT_VERSION:
        raise DataError(
            f"{model_dir}: a model of format {version!r}; this dygenc reads format {FORMAT_VERSION}: "
            "retrain it with `dygenc train` (or `dvc repro`)"
        )
    config["model"] = {**SETTINGS_ADDED, **config["model"]}
    return config


def model_config(values: dict, source: str) -> ModelConfig:
    try:
        return build_section(ModelConfig, values, "model")
    except ParamsError as err:
        raise DataError(f"{source}: {err}") from None


def load_model(model_dir: str | os.PathLike, attn_implementation: str, merge_lora: bool = False):
    """A trained model in eval mode, its tokenizer, and its config (the folder's record, authoritative).

    ``merge_lora`` folds the LoRA adapter and the trained graph-token rows into the LLM's weights
    (inference only: the merged model computes the same function with one matrix product per
    projection instead of three)."""
    config = read_config(model_dir)
    model, tokenizer = build_model(
        model_config(config["model"], f"{model_dir}/{CONFIG_FILE}"),
        feature_dim=int(config["feature_dim"]),
        question_dim=int(config["question_dim"]),
        attn_implementation=attn_implementation,
    )
    weights = load_file(str(Path(model_dir) / WEIGHTS_FILE))
    model.load_trained_state(weights, str(Path(model_dir) / WEIGHTS_FILE))
    if merge_lora and hasattr(model.llm, "merge_and_unload"):
        model.llm = model.llm.merge_and_unload()
    return model.eval(), tokenizer, config


def assert_same_architecture(trained: dict, asked: dict, source: str) -> None:
    """Refuses weights trained with other model settings (``{key: value}`` of the model config, as
    recorded and as asked for now), naming both sides."""
    ours, theirs = flatten(trained), flatten(asked)
    diff = sorted(k for k in theirs if ours.get(k) != theirs[k])
    if diff:
        trained_side = ", ".join(f"model.{k}={ours.get(k)!r}" for k in diff)
        asked_side = ", ".join(f"model.{k}={theirs[k]!r}" for k in diff)
        raise ParamsError(f"{source} was trained with {trained_side}, but the params ask for {asked_side}")


def save_alignment(out: str | os.PathLike, info: dict, weights: dict[str, Tensor] | None = None) -> None:
    """Writes stage 1's output folder atomically: ``info`` and, where stage 1 ran, its ``weights``."""
    with atomic_dir(out) as tmp:
        if weights is not None:
            save_file(weights, str(tmp / ALIGN_WEIGHTS))
        write_json(tmp / ALIGN_INFO, info)


def start_from_alignment(
    model: DyGEnc, align_dir: str | os.PathLike, table: LabelTable, prompts: PromptBuilder, train_dir: str
) -> dict:
    """Hands stage 1 over to stage 2 (:meth:`DyGEnc.init_from_alignment`, the aligned projector's
    map fitted on the short strings of the training split ``train_dir``: labels and answers, what
    soft tokens stand for; no other split's string shapes a weight); returns stage 1's record.
    Weights trained for another graph path or text encoder are refused, naming both sides."""
    align_dir = Path(align_dir)
    info = load_json(align_dir / ALIGN_INFO)
    if not info.get("enabled"):
        return info
    assert_same_architecture(info["model"], model.config.graph_path_settings(), f"stage 1 in {align_dir}")
    if info["text_encoder"] != table.encoder:
        raise DataError(
            f"stage 1 in {align_dir} used text encoder {info['text_encoder']!r}, the embeddings {table.encoder!r}"
        )
    short = [t for t in split_texts(train_dir) if len(t.split()) <= 4]
    model.init_from_alignment(
        load_file(str(align_dir / ALIGN_WEIGHTS)), table.vectors[table.rows(short)], [prompts.plain(t) for t in short]
    )
    return info
