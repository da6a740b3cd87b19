"""MLflow set-up and provenance: where runs go, and which code and data produced them."""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

import yaml

from dygenc.data.shards import read_index
from dygenc.params import MLflowParams

# MLflow 3 opens an experiment on its GenAI overview unless it is marked as model training.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"
SQLITE = "sqlite:///"  # a local store: sqlite:///relative.db, sqlite:////absolute.db


def tracking_uri(cfg: MLflowParams) -> str:
    """The configured URI, with a relative SQLite path made absolute (so every stage, and `mlflow ui`
    started from the project root, see the same store)."""
    store = _sqlite_store(cfg.tracking_uri)
    return cfg.tracking_uri if store is None or store.is_absolute() else SQLITE + str(store.resolve())


def artifact_location(cfg: MLflowParams) -> str | None:
    """Artifacts of new experiments in ``mlartifacts`` beside a local SQLite store, wherever the
    process runs (a DVC experiment runs in a temporary copy of the project that it then deletes);
    ``None`` for a tracking server, which has its own."""
    store = _sqlite_store(tracking_uri(cfg))
    return None if store is None else (store.parent / "mlartifacts").as_uri()


def _sqlite_store(uri: str) -> Path | None:
    """The database file of a local SQLite tracking URI, ``None`` for any other."""
    return Path(uri[len(SQLITE) :]) if uri.startswith(SQLITE) else None


def ensure_experiment(cfg: MLflowParams) -> str:
    """The experiment's id, creating it as a model-training experiment (so `mlflow ui` opens on its
    runs) and marking an existing one so."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri(cfg))
    experiment = client.get_experiment_by_name(cfg.experiment)
    if experiment is None:
        try:
            return client.create_experiment(
                cfg.experiment, artifact_location=artifact_location(cfg), tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING}
            )
        except MlflowException:  # another process created it in the meantime
            experiment = client.get_experiment_by_name(cfg.experiment)
    if experiment.tags.get(EXPERIMENT_KIND_TAG) != MODEL_TRAINING:
        client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)
    return experiment.experiment_id


def data_version(shards: str) -> str:
    """The version of a shard folder: DVC's hash of it where dvc.lock records one, else a digest of
    its split indexes (a folder prepared outside DVC, or one read from object storage)."""
    local = "://" not in shards
    if local:
        locked = _locked_outputs().get(os.path.relpath(shards))
        if locked:
            return locked
    digest = hashlib.sha256()
    for split in _split_names(shards):
        digest.update(repr(sorted(read_index(f"{shards.rstrip('/')}/{split}").items())).encode())
    return digest.hexdigest()[:32]


def _split_names(shards: str) -> list[str]:
    import fsspec

    fs, root = fsspec.core.url_to_fs(shards)
    return sorted(Path(p).parent.name for p in fs.glob(f"{root.rstrip('/')}/*/index.json"))


def log_datasets(client, run_id: str, shards: str, name: str, contexts: dict[str, str]) -> None:
    """Logs each split as an MLflow dataset input of the run: ``{name}/{split}``, the shard folder's
    :func:`data_version` as digest, and the context ("training", "validation", "evaluation"), so the
    runs table's Dataset column shows which data version a run used."""
    from mlflow.data.dataset_source_registry import resolve_dataset_source
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.entities import DatasetInput, InputTag

    digest = data_version(shards)
    base = shards.rstrip("/") if "://" in shards else str(Path(shards).resolve())
    inputs = []
    for split, context in contexts.items():
        dataset = MetaDataset(resolve_dataset_source(f"{base}/{split}"), name=f"{name}/{split}", digest=digest)
        inputs.append(DatasetInput(dataset._to_mlflow_entity(), tags=[InputTag("mlflow.data.context", context)]))
    client.log_inputs(run_id, datasets=inputs)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def provenance() -> dict[str, str]:
    """Tags naming the git commit and the DVC-tracked data behind a run."""
    tags: dict[str, str] = {}
    commit = _git("rev-parse", "HEAD")
    if commit:
        tags["mlflow.source.git.commit"] = commit
        tags["git.commit"] = commit
        tags["git.dirty"] = str(bool(_git("status", "--porcelain", "--untracked-files=no")))
    data_dvc = Path("data.dvc")
    if data_dvc.is_file():
        outs = (yaml.safe_load(data_dvc.read_text()) or {}).get("outs") or []
        if outs:
            tags["dvc.data.md5"] = str(outs[0].get("md5"))
    for stage in ("prepare", "embed"):
        for path, md5 in _locked_outputs(stage).items():
            tags[f"dvc.{path}.md5"] = md5
    return tags


def _locked_outputs(stage: str | None = None) -> dict[str, str]:
    """Output path -> DVC hash, from dvc.lock (one stage's, or every stage's)."""
    lock = Path("dvc.lock")
    if not lock.is_file():
        return {}
    stages = (yaml.safe_load(lock.read_text()) or {}).get("stages") or {}
    return {
        str(out["path"]): str(out.get("md5"))
        for name, entry in stages.items()
        if stage in (None, name)
        for out in entry.get("outs", [])
    }
