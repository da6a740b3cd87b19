"""The robot pipeline (robot/dvc.yaml) is off by default: `dvc repro` of the project runs only the
main pipeline, and the robot stages run when named."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def dvc(*args, cwd):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1"}
    result = subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, env=env, capture_output=True, text=True)
    return result.stdout + result.stderr


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("project")
    for item in ("dvc.yaml", "params.yaml", "robot", "src"):
        (shutil.copytree if (ROOT / item).is_dir() else shutil.copy)(ROOT / item, root / item)
    (root / "data" / "robot").mkdir(parents=True)
    (root / "data" / "robot" / "kitchen.mp4").write_bytes(b"")
    (root / "data" / "robot" / "questions.jsonl").write_text("")
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    dvc("init", "-q", cwd=root)
    return root


def test_dvc_repro_of_the_project_does_not_run_the_robot_pipeline(project):
    # --dry lists every stage that would run; -k goes on past the stages whose inputs a dry run lacks
    main = dvc("repro", "--dry", "-k", cwd=project)
    assert "Running stage 'prepare'" in main and "robot" not in main
    everything = dvc("repro", "--dry", "-k", "--all-pipelines", cwd=project)  # DVC does see it when asked
    assert "Running stage 'prepare'" in everything and "Running stage 'robot/dvc.yaml:robot_episodes'" in everything


def test_the_robot_pipeline_runs_when_named(project):
    robot = dvc("repro", "--dry", "-k", "robot/dvc.yaml", cwd=project)
    assert "Running stage 'robot/dvc.yaml:robot_episodes'" in robot
    assert "dygenc perceive data/robot/*.mp4 --questions data/robot/questions.jsonl" in robot
    assert "Running stage 'prepare'" not in robot  # the main pipeline stays as it is


def test_the_robot_prepare_stage_prepares_an_episode_file(tmp_path, monkeypatch):
    """robot_prepare's command as dvc.yaml writes it, on an episode file in place of perceive's output."""
    import shlex

    import yaml

    from dygenc.cli import main

    cmd = yaml.safe_load((ROOT / "robot" / "dvc.yaml").read_text())["stages"]["robot_prepare"]["cmd"]
    argv = shlex.split(cmd)[1:]
    argv[argv.index("--raw") + 1] = str(ROOT / "examples" / "episode.jsonl")
    monkeypatch.chdir(tmp_path)
    assert main(["--params", str(ROOT / "params.yaml"), *argv]) == 0
    assert (tmp_path / "artifacts" / "robot" / "shards" / "val").is_dir()
    assert (tmp_path / "metrics" / "robot_prepare.json").is_file()
