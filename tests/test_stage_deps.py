"""dvc.yaml declares exactly what each stage reads: every params key its code reads and every project
module it imports (and nothing it does not), so that `dvc repro` re-runs a stage exactly when one of
them changes. Each stage's command runs, as dvc.yaml writes it, on a tiny copy of the project under
tests/stage_probe.py, which records the params keys read and the modules imported."""

import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import make_tiny_project

ROOT = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).resolve().parent / "stage_probe.py"
STAGES = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
# loaded by the `evaluate` library from their folder (as evaluate modules), not imported
EVALUATE_MODULES = "src/dygenc/evaluation/metrics"
# where a stage logs its run, not what it computes: a grid variant, which names the store by its
# absolute path, then takes stage 1 from DVC's run cache instead of running it again
LOGGING_ONLY = {"align": ("mlflow.tracking_uri", "mlflow.experiment")}


@pytest.fixture(scope="module")
def reads(tmp_path_factory, tiny_llm_dir) -> dict[str, dict]:
    """Each stage run in pipeline order, with what it read."""
    project = make_tiny_project(tmp_path_factory.mktemp("deps"), tiny_llm_dir)
    recorded = {}
    for name, stage in STAGES.items():
        program, *argv = shlex.split(stage["cmd"])
        assert program == "dygenc", f"stage {name} runs {program}, not a dygenc subcommand"
        out = project / f"{name}.reads.json"
        result = subprocess.run(
            [sys.executable, str(PROBE), str(out), *argv], cwd=project, capture_output=True, text=True, timeout=900
        )
        assert result.returncode == 0, f"stage {name}: {result.stderr[-3000:]}"
        recorded[name] = json.loads(out.read_text())
    return recorded


def covered(key: str, declared: list[str]) -> bool:
    return any(key == d or key.startswith(f"{d}.") or key.startswith(f"{d}/") for d in declared)


@pytest.mark.parametrize("name", list(STAGES))
def test_dvc_yaml_declares_exactly_the_params_a_stage_reads(reads, name):
    declared = [p for entry in STAGES[name].get("params", []) for p in ([entry] if isinstance(entry, str) else entry)]
    read = reads[name]["params"]
    allowed = [*declared, *LOGGING_ONLY.get(name, ())]
    undeclared = [key for key in read if not covered(key, allowed)]
    assert not undeclared, f"stage {name} reads {undeclared}, which dvc.yaml does not list in its params"
    unread = [d for d in allowed if not any(covered(key, [d]) for key in read)]
    assert not unread, f"dvc.yaml or LOGGING_ONLY lists params {unread} for stage {name}, which it never reads"


@pytest.mark.parametrize("name", list(STAGES))
def test_dvc_yaml_declares_exactly_the_source_files_a_stage_imports(reads, name):
    deps = [d for d in STAGES[name].get("deps", []) if d.startswith("src/")]
    imported = [m for m in reads[name]["modules"] if not m.endswith("__init__.py")]
    undeclared = [m for m in imported if not covered(m, deps)]
    assert not undeclared, f"stage {name} imports {undeclared}, which dvc.yaml does not list in its deps"
    folders = [d for d in deps if not d.endswith(".py")]
    assert folders in ([], [EVALUATE_MODULES]), f"stage {name} depends on whole folders {folders}: list the files"
    unused = [d for d in deps if d.endswith(".py") and d not in imported]
    assert not unused, f"dvc.yaml lists {unused} for stage {name}, which it does not import"


def test_the_probe_sees_reads_and_imports(reads):
    """The check above cannot pass vacuously: the train stage reads its section and imports the model."""
    assert "train.lr" in reads["train"]["params"] and "src/dygenc/model/dygenc.py" in reads["train"]["modules"]
    assert "model.llm" not in reads["prepare"]["params"]
    model_files = [m for m in reads["prepare"]["modules"] if m.startswith("src/dygenc/model/")]
    assert model_files == ["src/dygenc/model/__init__.py", "src/dygenc/model/config.py"]
