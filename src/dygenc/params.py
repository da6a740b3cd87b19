"""Typed view of ``params.yaml``: every knob of the pipeline, validated once and passed down.

``params.yaml`` is the one source of defaults and describes each knob: the dataclasses below give
types only, and loading refuses a missing key as firmly as an unknown one, naming it. Overlays (a profile such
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
    seed: int
    train_questions: int
    val_questions: int
    test_questions: int
    novel_questions: int
    questions_per_type: int
    agqa_train_questions: int
    agqa_test_questions: int
    agqa_questions_per_video: int
    episode_train_questions: int
    episode_test_questions: int
    episode_short_share: float
    episode_perceived_share: float
    episode_sparse_share: float
    train_template_boost: dict[str, float]


@dataclass
class DatasetParams:
    dataset: str
    splits: dict[str, str]

    CHOICES: ClassVar[dict[str, str]] = {"dataset": "dygenc.data.readers:READERS"}


@dataclass
class PrepareParams:
    dataset: str
    splits: dict[str, str]
    also: dict[str, DatasetParams]
    val_fraction: float
    max_graphs: int | None
    capped_splits: list[str]
    lap_pe_k: int
    episodes_per_shard: int
    seed: int

    CHOICES: ClassVar[dict[str, str]] = {"dataset": "dygenc.data.readers:READERS"}


@dataclass
class EmbedParams:
    encoder: str
    dtype: str
    batch_size: int
    cache_dir: str | None
    rename_words: int


@dataclass
class AlignParams:
    enabled: bool
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    temperature: float
    seed: int
    shuffle_buffer: int
    episode_batches: bool
    flip_pe_signs: bool
    closed_answers: int
    rename_objects: float
    rename_actions: float


@dataclass
class TrainParams:
    epochs: int
    batch_size: int
    micro_batch_size: int
    lr: float
    graph_lr: float
    projector_lr: float | None
    weight_decay: float
    betas: list[float]
    warmup_epochs: float
    grad_clip: float
    patience: int
    seed: int
    shuffle_buffer: int
    episode_batches: bool
    flip_pe_signs: bool
    rename_objects: float
    rename_actions: float
    val_accuracy_questions: int
    val_max_new_tokens: int
    limit_train_batches: float


@dataclass
class RuntimeParams:
    accelerator: str
    devices: str | int
    num_nodes: int
    strategy: str
    precision: str
    num_workers: int
    max_graphs: int
    attn_implementation: str
    gradient_checkpointing: bool
    deterministic: bool | str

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
    enabled: bool
    min_similarity: float
    pointer_weight: float
    actions: bool
    absent_labels: bool
    copy_weight: float


@dataclass
class TranslationParams:
    inflected_actions: bool
    objects: bool
    actions: bool
    context_weight: float
    choices: bool


@dataclass
class EvaluateParams:
    splits: list[str]
    limit_questions: int | None
    batch_size: int
    max_new_tokens: int
    shuffle_seed: int
    compare_retrieval: bool
    text_metrics: bool
    bertscore_model: str
    choice_pointer_weight: float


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
    base_url: str
    model: str
    api_key_env: str | None


@dataclass
class PerceiveParams:
    method: str
    interval_s: float
    keep_changed_only: bool
    frame_rate: float | None
    image_max_side: int
    vlm: EndpointParams
    llm: EndpointParams
    factual_model: str
    structured_output: str
    temperature: float
    max_tokens: int
    max_triplets: int
    concurrency: int
    timeout_s: float
    retries: int
    backoff_s: float
    cache_dir: str | None
    vocabulary: str | None
    min_similarity: float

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
        if self.runtime.deterministic not in (True, False, "warn"):
            raise ParamsError(f"runtime.deterministic must be true, false or warn, got {self.runtime.deterministic!r}")
        if not 0.0 <= self.grounding.copy_weight < 1.0:
            raise ParamsError(f"grounding.copy_weight must be within [0, 1), got {self.grounding.copy_weight}")
        for section in ("align", "train"):
            for key in ("rename_objects", "rename_actions"):
                share = getattr(getattr(self, section), key)
                if not 0.0 <= share <= 1.0:
                    raise ParamsError(f"{section}.{key} is a share of episodes within [0, 1], got {share}")
        for key in ("episode_short_share", "episode_perceived_share", "episode_sparse_share"):
            if not 0.0 <= getattr(self.sample, key) <= 1.0:
                raise ParamsError(f"sample.{key} must be within [0, 1], got {getattr(self.sample, key)}")
        if m.num_query_tokens < 1:
            raise ParamsError(f"model.num_query_tokens must be at least 1, got {m.num_query_tokens}")
        if m.gnn.question_prize and m.gnn.pooling != "question":
            raise ParamsError(
                f"model.gnn.question_prize=true steers question pooling: it needs model.gnn.pooling='question', "
                f"got {m.gnn.pooling!r}"
            )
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
        if args and args[1] is not str:
            return {str(k): _convert(v, args[1], f"{name}.{k}") for k, v in value.items()}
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
