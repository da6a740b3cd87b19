"""The model's configuration: the ``model:`` section of params.yaml, and what a saved model records.

Plain dataclasses without defaults (params.yaml holds every value). Each names the registries that
list its valid choices; the registries live beside the implementations (see ``CHOICES``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

# What each variant builds is decided by the properties of ModelConfig below.
VARIANTS = {
    "dygenc": "graph encoder, temporal encoding, Q-Former, projector, LoRA-tuned LLM",
    "full_text": "the graphs textualized in the prompt, LoRA trained (the paper's fine-tuning baseline)",
    "zero_shot": "the graphs textualized in the prompt, nothing trained",
    "question_only": "no graph at all: the floor that shows what the graphs add",
}


@dataclass
class GraphEncoderConfig:
    layers: int
    heads: int
    hidden_dim: int
    dropout: float
    pooling: str
    question_prize: bool

    CHOICES: ClassVar[dict[str, str]] = {"pooling": "dygenc.model.graph_encoder:POOLINGS"}


@dataclass
class QFormerConfig:
    layers: int
    heads: int
    ffn_mult: int
    dropout: float
    question_aware: bool
    frame_offsets: int
    null_key: bool


@dataclass
class LoRAConfig:
    r: int
    alpha: int
    dropout: float
    target_modules: list[str]


@dataclass
class ModelConfig:
    """Everything that decides the architecture of a DyGEnc (or of a baseline without graph encoder)."""

    variant: str
    llm: str
    temporal_encoding: str
    time_scale: float
    anchor_time: bool
    edge_durations: bool
    sequence_encoder: bool
    num_query_tokens: int
    graph_dim: int
    system_prompt: str
    projector: str
    gnn: GraphEncoderConfig
    qformer: QFormerConfig
    lora: LoRAConfig

    CHOICES: ClassVar[dict[str, str]] = {
        "variant": "dygenc.model.config:VARIANTS",
        "temporal_encoding": "dygenc.model.temporal:TEMPORAL_ENCODINGS",
        "projector": "dygenc.model.projector:PROJECTORS",
    }

    @property
    def uses_graph_encoder(self) -> bool:
        return self.variant == "dygenc"

    @property
    def graph_text_in_prompt(self) -> bool:
        return self.variant in ("full_text", "zero_shot")

    @property
    def trains_llm(self) -> bool:
        return self.variant != "zero_shot"

    def graph_path_settings(self) -> dict:
        """The settings the graph path's weights depend on (what stage 1 trains and records)."""
        return {
            k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
            for k, v in ((key, getattr(self, key)) for key in GRAPH_PATH_KEYS)
        }

    def soft_tokens_per_question(self, num_graphs: int) -> int:
        """How many soft tokens a question with ``num_graphs`` graphs hands the LLM."""
        if not self.uses_graph_encoder:
            return 0
        return self.num_query_tokens if self.sequence_encoder else num_graphs


GRAPH_PATH_KEYS = (
    "variant",
    "temporal_encoding",
    "time_scale",
    "anchor_time",
    "edge_durations",
    "sequence_encoder",
    "num_query_tokens",
    "graph_dim",
    "gnn",
    "qformer",
)
