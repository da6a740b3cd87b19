"""Typed view of ``params.yaml``: every knob of the pipeline, validated once and passed down.

``params.yaml`` is the one source of defaults: the dataclasses below give types and meaning only,
and loading refuses a missing key as firmly as an unknown one, naming it. Overlays (a profile such
as ``profiles/paper.yaml``, the paper's recipe) and dotted overrides apply on top of it.

Choice fields are checked against registries that live beside their implementations: a section
names them in ``CHOICES``; the implementations refuse an unknown choice, and
:meth:`Params.check_choices` checks whole sections up front (an ablation grid before it starts, the
train stage before it loads anything), importing just the registries asked for.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import yaml

from dygenc.errors import ParamsError
from dygenc.model.config import ModelConfig

PROFILES = Path(__file__).resolve().parent / "profiles"  # the packaged overlays (paper, paper-gpu)


@dataclass
class SampleParams:
    """The embedded STAR-format sample written by `dygenc sample`."""

    seed: int
    train_questions: int
    val_questions: int
    test_questions: int
    novel_questions: int  # each open-vocabulary test split (held-out objects / verbs); 0: none
    questions_per_type: int  # at most this many questions of each type per episode


@dataclass
class PrepareParams:
    dataset: str  # star | agqa | episodes
    splits: dict[str, str]  # output split -> the raw split it is read from
    val_fraction: float  # where val and train read one raw split: the share of its videos val takes
    max_graphs: int | None  # questions with more kept graphs are dropped from the capped splits
    capped_splits: list[str]
    lap_pe_k: int  # Laplacian eigenvector PE width per node
    episodes_per_shard: int
    seed: int

    CHOICES: ClassVar[dict[str, str]] = {"dataset": "dygenc.data.readers:READERS"}


@dataclass
class EmbedParams:
    encoder: str  # sentence-transformers / Hugging Face id or path
    dtype: str  # float64: vectors do not depend on the batch they were computed in (bit-identical runs)
    batch_size: int
    cache_dir: str | None  # (encoder, text) cache; null: $DYGENC_CACHE_DIR or ~/.cache/dygenc
    rename_words: int  # words of the encoder's vocabulary no split uses, embedded for train.rename_labels


@dataclass
class AlignParams:
    """Stage 1: the graph path trained alone against the text encoder's answer embeddings."""

    enabled: bool
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    temperature: float
    seed: int
    shuffle_buffer: int  # questions shuffled at once (whole episodes with episode_batches)
    episode_batches: bool  # batches of whole episodes: each graph encoded once for all its questions
    flip_pe_signs: bool  # random Laplacian-PE signs per graph while training
    rename_labels: float  # share of training episodes whose objects are renamed to random words (0: the paper)
    rename_verbs: float  # share of training episodes whose actions are renamed to random verbs (0: the paper)


@dataclass
class TrainParams:
    """Stage 2: the whole model, loss on the answer tokens."""

    epochs: int
    batch_size: int
    micro_batch_size: int
    lr: float  # LoRA and the graph special tokens
    graph_lr: float  # the graph path (GNN, temporal encoding, Q-Former)
    projector_lr: float | None  # the projector (null: graph_lr)
    weight_decay: float
    betas: list[float]
    warmup_epochs: float
    grad_clip: float
    patience: int
    seed: int
    shuffle_buffer: int  # questions shuffled at once (whole episodes with episode_batches)
    episode_batches: bool
    flip_pe_signs: bool
    rename_labels: float  # share of training episodes whose objects are renamed to random words (0: the paper)
    rename_verbs: float  # share of training episodes whose actions are renamed to random verbs (0: the paper)
    val_accuracy_questions: int  # greedy accuracy on the first N validation questions per epoch
    val_max_new_tokens: int
    limit_train_batches: float  # fraction of each epoch to train on (costly variants)


@dataclass
class RuntimeParams:
    """How and where the stages run; shared by the stages that run the model."""

    accelerator: str
    devices: str | int
    num_nodes: int
    strategy: str
    precision: str  # auto: bf16-mixed where the CPU / GPU supports it
    num_workers: int
    max_graphs: int  # longest graph sequence accepted (a longer one is refused, naming the question)
    attn_implementation: str  # auto: eager on CPU for short prompts, sdpa on GPU and for long prompts
    gradient_checkpointing: bool  # train: the LLM recomputes its activations in backward
    merge_lora: bool  # answering / evaluation load the LLM with the LoRA adapter folded into its weights
    greedy_loop: bool  # greedy decoding by a plain loop over the KV cache (false: Hugging Face generate)
    draft_answers: bool  # the greedy loop verifies the episode's labels and the choices as drafts (same tokens)

    CHOICES: ClassVar[dict[str, str]] = {
        "precision": "dygenc.precision:PRECISIONS",
        "attn_implementation": "dygenc.model.llm:ATTENTION",
    }


@dataclass
class RetrievalParams:
    enabled: bool
    topk: int
    topk_e: int
    cost_e: float


@dataclass
class GroundingParams:
    """Generated answers mapped to the nearest node label of their episode (text encoder cosine)."""

    enabled: bool  # false: the answer as generated (the paper)
    min_similarity: float  # a label at least this similar replaces an answer that names no label of the episode
    pointer_weight: (
        float  # the graph path's node attention beside text similarity in choosing the label (0: text alone)
    )
    actions: bool  # an answer's verb that no action of the episode has takes the action on its node's edge (false: the object alone)


@dataclass
class TranslationParams:
    """Episodes' unseen labels renamed to training labels before answering, and back in the answer."""

    objects: bool  # a node label no training episode has takes the most similar free training label (false: the paper)
    actions: bool  # an action no training episode has takes the most similar free training action (false: the paper)
    context_weight: float  # similarity = cosine + w x the share of what the label is seen with that the training label was (0: the cosine alone)


@dataclass
class EvaluateParams:
    splits: list[str]  # the first is reported (test); the others beside it (val, which chose the model)
    limit_questions: int | None  # evaluate on the first N questions only (costly variants)
    batch_size: int
    max_new_tokens: int
    shuffle_seed: int
    compare_retrieval: bool  # also report accuracy with PCST subgraph retrieval
    text_metrics: bool  # BLEU, METEOR, BERTScore of the generated answers
    bertscore_model: str
    choice_pointer_weight: (
        float  # multiple choice: + w x the graph path's node attention on the label a choice names (0: the LLM alone)
    )


@dataclass
class MLflowParams:
    tracking_uri: str
    experiment: str
    run_name: str | None
    tags: dict[str, str]


@dataclass
class RegistryParams:
    registered_model: str
    champion_alias: str


@dataclass
class EndpointParams:
    """One OpenAI-compatible chat-completions server and the model it serves."""

    base_url: str
    model: str
    api_key_env: str | None  # environment variable holding the API key (null: the server needs none)


@dataclass
class PerceiveParams:
    """``dygenc perceive``: camera video, frames or captions -> one scene graph per key frame."""

    method: str  # caption_factual | caption_llm | vlm (the paper's methods 1, 2, 3)
    interval_s: float  # one key frame per interval (0: every frame / caption)
    keep_changed_only: bool  # write a frame only when its graph differs from the previous one
    frame_rate: float | None  # frame folders: file names are frame numbers at this rate (null: seconds)
    image_max_side: int  # key frames are sent as JPEG, shrunk to this many pixels on the longer side
    vlm: EndpointParams  # captions (caption_*) or triplets (vlm)
    llm: EndpointParams  # triplets from captions (caption_llm)
    factual_model: str  # caption_factual: seq2seq id or path
    structured_output: str  # auto | json_schema | json_object | text
    temperature: float
    max_tokens: int
    max_triplets: int  # per frame
    concurrency: int  # requests in flight at once
    timeout_s: float  # per request
    retries: int  # further attempts after a timeout, a connection error, 408 / 429 / 5xx
    backoff_s: float  # first wait between attempts; doubles each time (Retry-After wins)
    cache_dir: str | None  # answers on disk; default $DYGENC_CACHE_DIR/perception
    vocabulary: str | None  # mapping to a training vocabulary: a JSON / YAML file or STAR's mapping_annotations
    min_similarity: float  # nearest-neighbour mapping through embed.encoder below this keeps the label

    CHOICES: ClassVar[dict[str, str]] = {
        "method": "dygenc.perception.methods:METHODS",
        "structured_output": "dygenc.perception.client:STRUCTURED_OUTPUTS",
    }

    def validate(self) -> None:
        for name in ("interval_s", "retries", "backoff_s", "temperature", "image_max_side"):
            if getattr(self, name) < 0:
                raise ParamsError(f"perceive.{name} must not be negative, got {getattr(self, name)}")
        for name in ("concurrency", "max_tokens", "max_triplets", "timeout_s"):
            if getattr(self, name) <= 0:
                raise ParamsError(f"perceive.{name} must be positive, got {getattr(self, name)}")
        if self.frame_rate is not None and self.frame_rate <= 0:
            raise ParamsError(f"perceive.frame_rate must be positive or null, got {self.frame_rate}")
        if not -1.0 <= self.min_similarity <= 1.0:
            raise ParamsError(f"perceive.min_similarity is a cosine similarity in [-1, 1], got {self.min_similarity}")
        for name in ("vlm", "llm"):
            endpoint = getattr(self, name)
            if not endpoint.base_url.startswith(("http://", "https://")):
                raise ParamsError(f"perceive.{name}.base_url must be an http(s) URL, got {endpoint.base_url!r}")


@dataclass
class Params:
    sample: SampleParams
    prepare: PrepareParams
    embed: EmbedParams
    model: ModelConfig
    align: AlignParams
    train: TrainParams
    runtime: RuntimeParams
    retrieval: RetrievalParams
    grounding: GroundingParams
    translation: TranslationParams
    evaluate: EvaluateParams
    mlflow: MLflowParams
    registry: RegistryParams
    perceive: PerceiveParams

    def validate(self) -> Params:
        """Combinations that cannot work, refused before any work starts."""
        m = self.model
        _check_section_choices(m, "model", only=("variant",))  # what the checks below depend on
        if not m.uses_graph_encoder:
            if m.temporal_encoding != "none":
                raise ParamsError(
                    f"model.temporal_encoding={m.temporal_encoding!r} needs the graph encoder, but "
                    f"model.variant={m.variant!r} has none: set model.temporal_encoding to 'none' "
                    f"or model.variant to 'dygenc'"
                )
            if m.sequence_encoder:
                raise ParamsError(
                    f"model.sequence_encoder=true needs the graph encoder, but model.variant={m.variant!r} "
                    "has none: set model.sequence_encoder to false or model.variant to 'dygenc'"
                )
        if m.num_query_tokens < 1:
            raise ParamsError(f"model.num_query_tokens must be at least 1, got {m.num_query_tokens}")
        if m.qformer.question_aware and not m.sequence_encoder:
            raise ParamsError("model.qformer.question_aware=true needs model.sequence_encoder=true")
        if m.qformer.frame_offsets < 0:
            raise ParamsError(f"model.qformer.frame_offsets must be 0 or more, got {m.qformer.frame_offsets}")
        if m.qformer.frame_offsets and not (m.qformer.question_aware and m.qformer.layers >= 2):
            raise ParamsError(
                "model.qformer.frame_offsets > 0 reads its weights off the question and acts from the second "
                "layer on: it needs model.qformer.question_aware=true and model.qformer.layers >= 2"
            )
        if m.graph_dim % m.qformer.heads or m.graph_dim % 2:
            raise ParamsError(f"model.graph_dim={m.graph_dim} must be even and divisible by qformer.heads")
        if m.gnn.hidden_dim % m.gnn.heads:
            raise ParamsError(f"model.gnn.hidden_dim={m.gnn.hidden_dim} must be divisible by model.gnn.heads")
        if m.projector == "aligned" and not self.align.enabled:
            raise ParamsError("model.projector=aligned starts from the stage-1 head: set align.enabled=true")
        if self.align.enabled and not m.uses_graph_encoder:
            raise ParamsError(f"align.enabled=true pre-trains the graph encoder, which variant {m.variant!r} lacks")
        t = self.train
        if t.batch_size % t.micro_batch_size:
            raise ParamsError(
                f"train.batch_size={t.batch_size} must be a multiple of train.micro_batch_size={t.micro_batch_size}"
            )
        if len(t.betas) != 2:
            raise ParamsError(f"train.betas must hold two numbers, got {t.betas}")
        self.perceive.validate()
        return self

    def check_choices(self, sections: typing.Iterable[str] | None = None) -> Params:
        """Checks the choice fields of ``sections`` (default: all) against their implementations'
        registries; an unknown choice names the key and lists the valid ones."""
        for name in sections or [f.name for f in dataclasses.fields(self)]:
            _check_section_choices(getattr(self, name), name)
        return self


def _check_section_choices(section: Any, prefix: str, only: tuple[str, ...] | None = None) -> None:
    for field, location in getattr(section, "CHOICES", {}).items():
        if only is not None and field not in only:
            continue
        module, attribute = location.split(":")
        valid = getattr(importlib.import_module(module), attribute)
        value = getattr(section, field)
        if value not in valid:
            raise ParamsError(f"{prefix}.{field}={value!r} is not valid; choose one of: {', '.join(valid)}")
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if dataclasses.is_dataclass(value) and only is None:
            _check_section_choices(value, f"{prefix}.{f.name}")


def _convert(value: Any, annotation: Any, name: str) -> Any:
    """Checks a YAML value against a field annotation, building nested dataclasses."""
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ParamsError(f"{name} must be a mapping, got {value!r}")
        return build_section(annotation, value, name)
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, name)
            except ParamsError as err:
                errors.append(str(err))
        raise ParamsError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is list:
        if not isinstance(value, list):
            raise ParamsError(f"{name} must be a list, got {value!r}")
        return [_convert(v, args[0], f"{name}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ParamsError(f"{name} must be a mapping, got {value!r}")
        return {str(k): str(v) for k, v in value.items()}
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{name} must be a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{name} must be an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{name} must be true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ParamsError(f"{name} must be a string, got {value!r}")
        return value
    return value


def build_section(cls: type, values: dict, prefix: str) -> Any:
    """One (possibly nested) params dataclass from a mapping; unknown and missing keys are refused."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    where = f"{prefix}." if prefix else ""
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ParamsError(f"unknown parameter {where}{unknown[0]}; valid keys here: {', '.join(sorted(fields))}")
    missing = [name for name in fields if name not in values]
    if missing:
        raise ParamsError(f"missing parameter {', '.join(where + name for name in missing)}")
    hints = typing.get_type_hints(cls)
    return cls(**{name: _convert(values[name], hints[name], where + name) for name in fields})


def set_dotted(values: dict, dotted: str, value: Any) -> None:
    """``set_dotted(d, "model.gnn.layers", 3)`` sets ``d["model"]["gnn"]["layers"] = 3``."""
    *path, last = dotted.split(".")
    for key in path:
        values = values.setdefault(key, {})
    values[last] = value


def _overlay(base: dict, overlay: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in overlay.items():
        out[key] = _overlay(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ParamsError(f"{path} not found: run from the project folder or pass --params")
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise ParamsError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(values, dict):
        raise ParamsError(f"{path}: expected a mapping of sections")
    return values


def from_dict(values: dict) -> Params:
    """Params from a complete mapping (every key present), validated."""
    return build_section(Params, values, "").validate()


def load_params(
    path: str | Path = "params.yaml", overlays: typing.Sequence[str | Path] = (), overrides: dict | None = None
) -> Params:
    """params.yaml, then each overlay file (a partial params mapping such as a profile), then dotted
    ``overrides`` ({"train.epochs": 1}); the result must name every key exactly once."""
    path = Path(path)
    values = _read_yaml(path)
    source = str(path)
    for overlay in overlays:
        values = _overlay(values, _read_yaml(Path(overlay)))
        source += f" + {overlay}"
    for dotted, value in (overrides or {}).items():
        set_dotted(values, dotted, value)
    try:
        return from_dict(values)
    except ParamsError as err:
        raise ParamsError(f"{source}: {err}") from None


def profile_path(name: str | Path) -> Path:
    """A packaged profile by name (``paper`` -> ``profiles/paper.yaml``) or any overlay file."""
    packaged = PROFILES / f"{name}.yaml"
    if packaged.is_file():
        return packaged
    if Path(name).is_file():
        return Path(name)
    known = ", ".join(sorted(p.stem for p in PROFILES.glob("*.yaml")))
    raise ParamsError(f"no profile {str(name)!r}: neither a packaged profile ({known}) nor a file")


def to_dict(section: Any) -> dict:
    return dataclasses.asdict(section)


def flatten(values: dict, prefix: str = "") -> dict[str, Any]:
    """{"model": {"gnn": {"layers": 3}}} -> {"model.gnn.layers": 3} (for MLflow params)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def overlay_settings(path: str | Path) -> dict[str, Any]:
    """A profile file as dotted settings ({"train.lr": 2e-5, ...}), e.g. for an ablation variant."""
    return flatten(_read_yaml(Path(path)))
