"""Building a DyGEnc from its config, and saving / loading a trained one.

A saved model is a folder with ``config.json`` (the model config, the LLM and text encoder it needs,
the feature widths, provenance) and ``weights.safetensors`` (:meth:`DyGEnc.trainable_state`: graph
modules, projector, LoRA adapter, the graph special tokens, under the module's own names). The
frozen LLM is referenced by id, not copied.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from safetensors.torch import load_file, save_file

from dygenc.data.prompts import GRAPH_END, GRAPH_START
from dygenc.errors import DataError, ParamsError
from dygenc.io import atomic_dir, load_json
from dygenc.model.config import ModelConfig
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import add_lora, load_llm
from dygenc.params import build_section, flatten

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT_VERSION = 2
REQUIRED_INFO = ("feature_dim", "question_dim", "text_encoder", "text_encoder_dtype", "lap_pe_k")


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
    config = load_json(Path(model_dir) / CONFIG_FILE)
    if config.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{model_dir}: unsupported model format {config.get('format_version')!r}: retrain it")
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
