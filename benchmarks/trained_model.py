"""What the scripts that study a trained model share: the model loaded with the params' runtime
settings and a collator for its inputs, and the graph path's own vote in the text encoder's space."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dygenc.data.batch import Batch, Collator
from dygenc.data.embeddings import LabelTable
from dygenc.data.prompts import PromptBuilder, PromptLayouts
from dygenc.model.checkpoint import load_model
from dygenc.model.dygenc import DyGEnc
from dygenc.params import Params, load_params
from dygenc.precision import inference_autocast


@dataclass
class Trained:
    params: Params
    model: DyGEnc
    config: dict  # the model folder's record
    collate: Collator
    autocast: object  # a context manager factory: the precision the model evaluates in


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--shards", default="artifacts/shards")
    parser.add_argument("--embeddings", default="artifacts/embeddings")


def load(args: argparse.Namespace, layouts: tuple[str, ...]) -> Trained:
    """The model of ``args.model`` as evaluation runs it, with a collator of ``layouts``; the graph
    path's vote needs a graph path ending in the text space (``model.projector: aligned``)."""
    params = load_params(args.params)
    model, tokenizer, config = load_model(args.model, params.runtime.attn_implementation, merge_lora=True)
    if model.projector is None or model.projector.kind != "aligned":
        raise SystemExit(
            f"{args.model}: the graph path's vote needs model.projector=aligned (a graph path ending in text space)"
        )
    prompts = PromptBuilder(tokenizer, model.config.system_prompt)
    table = LabelTable.load(args.embeddings)
    collate = Collator(table, model.config, params.runtime.max_graphs, PromptLayouts(prompts, layouts))
    return Trained(params, model, config, collate, inference_autocast(model, params.runtime.precision))


@torch.no_grad()
def graph_vote(model: DyGEnc, batch: Batch) -> torch.Tensor:
    """[B, text dim] each question's graph path through the projector's first half (the stage-1
    head), averaged over its soft tokens, unit length."""
    tokens = model.graph_path(batch.graphs, batch.question_emb).tokens
    return F.normalize(model.projector.inner(tokens).float().mean(1), dim=-1)
