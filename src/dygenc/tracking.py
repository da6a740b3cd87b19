"""MLflow set-up and provenance: where runs go, and which code and data produced them."""

from __future__ import annotations

import subprocess
from pathlib import Path

import yaml

from dygenc.params import MLflowParams


def tracking_uri(cfg: MLflowParams) -> str:
    """The configured URI, with a relative SQLite path made absolute (so every stage, and `mlflow ui`
    started from the project root, see the same store)."""
    uri = cfg.tracking_uri
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri[len(prefix) :].startswith("/"):
        return prefix + str(Path(uri[len(prefix) :]).resolve())
    return uri


def artifact_location() -> str:
    """Artifacts of new experiments in ./mlartifacts beside a local SQLite store."""
    return (Path.cwd() / "mlartifacts").resolve().as_uri()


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
    lock = Path("dvc.lock")
    if lock.is_file():
        stages = (yaml.safe_load(lock.read_text()) or {}).get("stages") or {}
        for stage in ("prepare", "embed"):
            for out in stages.get(stage, {}).get("outs", []):
                tags[f"dvc.{out['path']}.md5"] = str(out.get("md5"))
    return tags
