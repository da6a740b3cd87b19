"""The README's commands, run exactly as written, in a shell whose PATH lacks the virtualenv, on a tiny
copy of the project (a 2-layer random Llama, 48 training questions): the DVC pipeline end to end as
`make demo` runs it, an experiment, the answer commands, the server and its curl request, a grid's
dry run."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import make_tiny_project

from dygenc.environment import STARTUP_HOOK

ROOT = Path(__file__).resolve().parents[1]
BASH_BLOCKS = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
STAGES = ("prepare", "embed", "align", "train", "evaluate", "register")


def readme_command(start: str) -> str:
    """The one line of the README's bash blocks that starts with ``start``, verbatim."""
    lines = [line for block in BASH_BLOCKS for line in block.splitlines() if line.startswith(start)]
    assert len(lines) == 1, f"the README should hold one command starting with {start!r}, found {lines}"
    return lines[0]


def outside_env() -> dict[str, str]:
    """This environment, as a shell where the virtualenv is not activated sees it."""
    scripts = os.path.dirname(os.path.abspath(sys.executable))
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV" and not k.startswith("MLFLOW_")}
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if p and p != scripts)
    return env


def shell(command: str, cwd: Path, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "-c", command], cwd=cwd, env=outside_env(), capture_output=True, text=True, timeout=timeout
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def project(tmp_path_factory, tiny_llm_dir):
    import sysconfig

    assert (Path(sysconfig.get_path("purelib")) / STARTUP_HOOK).is_file(), (
        "this environment lacks the startup hook `make` installs: run `make install-dev`"
    )
    return make_tiny_project(tmp_path_factory.mktemp("project"), tiny_llm_dir)


@pytest.fixture(scope="module")
def reproduced(project):
    result = shell(readme_command(".venv/bin/dvc repro"), project)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return project, result


def test_dvc_repro_runs_every_stage_and_registers_a_champion(reproduced):
    project, result = reproduced
    for stage in STAGES:
        assert f"Running stage '{stage}'" in result.stdout
    metrics = json.loads((project / "metrics" / "eval.json").read_text())
    reported = metrics[metrics["split"]]
    assert metrics["split"] == "test" and {"metrics", "by_type", "shuffled_graphs", "n_questions"} <= set(reported)
    decision = json.loads((project / "metrics" / "register.json").read_text())
    assert decision["promoted"] and decision["version"] == 1
    assert not [p.name for p in project.iterdir() if p.name.isdigit()]  # no stray Lightning checkpoint folders
    lock = yaml.safe_load((project / "dvc.lock").read_text())
    assert set(lock["stages"]) == set(STAGES)
    again = shell(".venv/bin/dvc repro", project)
    assert again.returncode == 0 and "Running stage" not in again.stdout  # nothing changed, nothing re-runs

    # the runs name the data version DVC recorded for the shards
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{project}/mlflow.db")
    run = client.get_run(metrics["mlflow_run_id"])
    shards_md5 = next(o["md5"] for o in lock["stages"]["prepare"]["outs"] if o["path"] == "artifacts/shards")
    assert {i.dataset.digest for i in run.inputs.dataset_inputs} == {shards_md5}
    experiment = client.get_experiment(run.info.experiment_id)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"


def test_dvc_metrics_show_is_one_short_table(reproduced):
    project, _ = reproduced
    shown = shell(".venv/bin/dvc metrics show", project)
    assert shown.returncode == 0, shown.stderr
    lines = [line for line in shown.stdout.splitlines() if line.strip()]
    assert len(lines) == 2 and lines[1].startswith("metrics/summary.json"), shown.stdout
    header = lines[0].split()
    assert {"accuracy", "shuffled", "novel_obj", "agqa", "agqa_bin", "reworded", "train_s", "eval_s"} <= set(header)
    assert max(map(len, lines)) <= 180, shown.stdout
    detailed = shell(".venv/bin/dvc metrics show metrics/eval.json --json", project)
    assert detailed.returncode == 0 and "multiple_choice_accuracy" in detailed.stdout, detailed.stderr


def test_exp_run_as_written(reproduced):
    project, _ = reproduced
    result = shell(readme_command(".venv/bin/dvc exp run -S train.epochs="), project)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Running stage 'train'" in result.stdout and "Running stage 'prepare'" not in result.stdout


def test_answer_and_inspect_as_written(reproduced):
    project, _ = reproduced
    answered = shell(
        readme_command(".venv/bin/dygenc answer --model models:/dygenc@champion --episode examples/"), project
    )
    assert answered.returncode == 0, answered.stderr
    assert answered.stdout.count("[kitchen-42]") == 2  # the example's two questions
    asked = shell(readme_command(".venv/bin/dygenc answer --episode examples/episode.jsonl"), project)
    assert asked.returncode == 0 and "Which object did the person open?" in asked.stdout, asked.stderr
    inspected = shell(".venv/bin/dygenc inspect artifacts/shards/val | head -1", project)
    assert inspected.returncode == 0 and json.loads(inspected.stdout)["frames"]


def test_grid_dry_run_as_written(reproduced):
    project, _ = reproduced
    result = shell(readme_command(".venv/bin/dygenc grid run temporal --dry-run"), project)
    assert result.returncode == 0, result.stderr
    assert [line.split()[:4] for line in result.stdout.splitlines()] == [["dvc", "exp", "run", "--temp"]] * 3


def test_serve_and_the_readme_curl_request(reproduced):
    project, _ = reproduced
    port = str(free_port())
    serve = readme_command(".venv/bin/dygenc serve").replace("5001", port)
    curl = readme_command("curl -s localhost:5001/invocations").replace("5001", port)
    server = subprocess.Popen(
        ["bash", "-c", f"exec {serve}"],
        cwd=project,
        env=outside_env(),
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 180
        while shell(f"curl -sf localhost:{port}/ping", project).returncode != 0:
            assert server.poll() is None, server.stdout.read()
            assert time.monotonic() < deadline, "the server did not come up within 3 minutes"
            time.sleep(1)
        answered = shell(curl, project)
        assert answered.returncode == 0, answered.stderr
        (prediction,) = json.loads(answered.stdout)["predictions"]
        assert prediction["episode_id"] == "e1" and isinstance(prediction["answer"], str)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)


def test_the_results_table_is_the_committed_headline(tmp_path):
    """tools/readme_results.py --check passes on the committed README, summary and evaluation, and
    fails once either says anything else."""
    script = [sys.executable, str(ROOT / "tools" / "readme_results.py"), "--check"]
    checked = subprocess.run(script, capture_output=True, text=True)
    assert checked.returncode == 0, checked.stdout
    summary = json.loads((ROOT / "metrics" / "summary.json").read_text())
    readme = (ROOT / "README.md").read_text()
    assert f"| accuracy (open-ended answers, the benchmarks' rule) | **{summary['accuracy']:.3f}** |" in readme
    drifted = tmp_path / "summary.json"
    drifted.write_text(json.dumps({**summary, "mc_acc": summary["mc_acc"] - 0.1}))
    changed = subprocess.run([*script, "--summary", str(drifted)], capture_output=True, text=True)
    assert changed.returncode == 1 and "differs" in changed.stdout
    evaluation = json.loads((ROOT / "metrics" / "eval.json").read_text())
    evaluation["test_agqa"]["by_type"]["accuracy"]["ans_type"]["open"] += 0.1
    drifted = tmp_path / "eval.json"
    drifted.write_text(json.dumps(evaluation))
    changed = subprocess.run([*script, "--eval", str(drifted)], capture_output=True, text=True)
    assert changed.returncode == 1 and "differs" in changed.stdout
