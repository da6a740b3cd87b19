"""Building a DyGEnc from params, and saving / loading a trained one.

A saved model is a folder with ``config.json`` (the model params, the LLM and text encoder it needs,
the feature widths) and ``weights.safetensors`` (only what training changed: graph modules,
projector, LoRA adapter, the graph special tokens). The frozen LLM is referenced by id, not copied.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from dygenc.data.graphs import DataError
from dygenc.io import atomic_dir, load_json
from dygenc.model.dygenc import DyGEnc
from dygenc.model.llm import GRAPH_END, GRAPH_START, add_lora, load_llm
from dygenc.params import ModelParams, ParamsError, build_section, flatten

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT_VERSION = 1
_RUNTIME_ONLY = {"max_graphs", "attn_implementation"}  # may differ between training and use


def build_model(cfg: ModelParams, feature_dim: int, question_dim: int, cache_dir: str | None = None) -> DyGEnc:
    llm, tokenizer = load_llm(cfg.llm, cache_dir, cfg.attn_implementation, long_prompts=cfg.graph_text_in_prompt)
    if cfg.variant != "zero_shot":
        llm = add_lora(llm, cfg.lora, tokenizer.convert_tokens_to_ids([GRAPH_START, GRAPH_END]))
    return DyGEnc(cfg, llm, tokenizer, feature_dim, question_dim)


def save_model(out: str | os.PathLike, model: DyGEnc, info: dict) -> None:
    """Writes the model folder atomically; ``info`` must name ``feature_dim``, ``question_dim``,
    ``text_encoder`` and ``lap_pe_k`` (and may carry provenance such as the MLflow run id)."""
    for key in ("feature_dim", "question_dim", "text_encoder", "lap_pe_k"):
        if key not in info:
            raise ValueError(f"save_model needs info[{key!r}]")
    config = {"format_version": FORMAT_VERSION, "model": dataclasses.asdict(model.cfg), **info}
    weights = {k: v.detach().contiguous().clone() for k, v in model.trainable_state().items()}
    with atomic_dir(out) as tmp:
        save_file(weights, str(tmp / WEIGHTS_FILE))
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2), encoding="utf-8")


def read_config(model_dir: str | os.PathLike) -> dict:
    config = load_json(Path(model_dir) / CONFIG_FILE)
    if config.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{model_dir}: unsupported model format {config.get('format_version')!r}")
    return config


def check_compatible(model_dir: str | os.PathLike, trained: ModelParams, expected: ModelParams) -> None:
    """Refuses a checkpoint whose architecture differs from the params, naming both sides."""
    ours = {k: v for k, v in flatten(dataclasses.asdict(trained)).items() if k not in _RUNTIME_ONLY}
    theirs = {k: v for k, v in flatten(dataclasses.asdict(expected)).items() if k not in _RUNTIME_ONLY}
    diff = sorted(k for k in ours if ours[k] != theirs.get(k))
    if diff:
        trained_side = ", ".join(f"model.{k}={ours[k]!r}" for k in diff)
        asked_side = ", ".join(f"model.{k}={theirs.get(k)!r}" for k in diff)
        raise ParamsError(f"checkpoint {model_dir} was trained with {trained_side}, but the params ask for {asked_side}")


def load_model(
    model_dir: str | os.PathLike, expected: ModelParams | None = None, cache_dir: str | None = None
) -> tuple[DyGEnc, dict]:
    """A trained model in eval mode and its config; ``expected`` (the current params) must match."""
    config = read_config(model_dir)
    cfg = build_section(ModelParams, config["model"], "model")
    if expected is not None:
        check_compatible(model_dir, cfg, expected)
        for name in _RUNTIME_ONLY:
            setattr(cfg, name, getattr(expected, name))
    model = build_model(cfg, int(config["feature_dim"]), int(config["question_dim"]), cache_dir)
    weights = load_file(str(Path(model_dir) / WEIGHTS_FILE))
    load_trained_state(model, weights, str(model_dir))
    return model.eval(), config


def load_trained_state(model: DyGEnc, weights: dict[str, torch.Tensor], source: str) -> None:
    """Loads a trainable-state dict, insisting that it covers everything training changes."""
    expected = set(model.trainable_state())
    missing = sorted(expected - weights.keys())
    unexpected = sorted(weights.keys() - expected)
    if missing or unexpected:
        raise ParamsError(
            f"{source} does not fit this model: missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
            f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}"
        )
    model.load_state_dict(weights, strict=False)
