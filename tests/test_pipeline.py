"""The DVC pipeline end to end, as `make demo` runs it, on tiny settings (a 2-layer random Llama)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def dvc(*args, cwd):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1"}
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.fixture(scope="module")
def project(tmp_path_factory, tiny_llm_dir):
    root = tmp_path_factory.mktemp("project")
    for item in ("dvc.yaml", "params.yaml", "src"):
        (shutil.copytree if (ROOT / item).is_dir() else shutil.copy)(ROOT / item, root / item)
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["sample"].update(train_questions=48, val_questions=16)
    params["model"].update(llm=str(tiny_llm_dir), graph_dim=32)
    params["model"]["gnn"].update(layers=2, heads=2, hidden_dim=32)
    params["model"]["qformer"].update(heads=2, ffn_mult=2)
    params["align"].update(epochs=1, batch_size=16)
    params["train"].update(epochs=1, batch_size=16, micro_batch_size=16, val_accuracy_questions=8, precision="32-true")
    params["evaluate"].update(max_new_tokens=3)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    assert dvc("init", "-q", cwd=root).returncode == 0
    from dygenc.cli import main

    assert main(["--params", str(root / "params.yaml"), "sample", str(root / "data")]) == 0
    return root


def test_dvc_repro_runs_every_stage_and_registers_a_champion(project):
    result = dvc("repro", cwd=project)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for stage in ("prepare", "embed", "align", "train", "evaluate", "register"):
        assert f"Running stage '{stage}'" in result.stdout
    metrics = json.loads((project / "metrics" / "eval.json").read_text())
    assert {"accuracy", "accuracy_by_type", "accuracy_shuffled_graphs", "n_questions"} <= set(metrics)
    decision = json.loads((project / "metrics" / "register.json").read_text())
    assert decision["promoted"] and decision["version"] == 1
    assert not [p.name for p in project.iterdir() if p.name.isdigit()]  # no stray Lightning checkpoint folders
    lock = yaml.safe_load((project / "dvc.lock").read_text())
    assert set(lock["stages"]) == {"prepare", "embed", "align", "train", "evaluate", "register"}
    again = dvc("repro", cwd=project)
    assert again.returncode == 0 and "Running stage" not in again.stdout  # nothing changed, nothing re-runs
    shown = dvc("metrics", "show", "--json", cwd=project)
    assert shown.returncode == 0 and "metrics/eval.json" in shown.stdout
