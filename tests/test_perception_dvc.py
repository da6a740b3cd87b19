"""The robot pipeline (robot/dvc.yaml) is a DVC project of its own inside this one: `dvc repro` and
`dvc status` of the project see only the main pipeline, and `dvc --cd robot repro` runs the robot's."""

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


def test_dvc_repro_and_status_of_the_project_never_see_the_robot_pipeline(project):
    # --dry lists every stage that would run; -k goes on past the stages whose inputs a dry run lacks
    main = dvc("repro", "--dry", "-k", "--all-pipelines", cwd=project)
    assert "Running stage 'prepare'" in main and "robot" not in main
    assert "robot" not in dvc("status", cwd=project)


def test_the_robot_pipeline_runs_from_its_own_folder(project):
    robot = dvc("--cd", "robot", "repro", "--dry", "-k", cwd=project)
    assert "Running stage 'robot_episodes'" in robot
    assert (
        "dygenc --params ../params.yaml perceive ../data/robot/*.mp4 --questions ../data/robot/questions.jsonl" in robot
    )
    assert "Running stage 'prepare'" not in robot  # the main pipeline stays as it is


def test_the_robot_prepare_stage_prepares_an_episode_file(tmp_path, monkeypatch):
    """robot_prepare's command as dvc.yaml writes it, on an episode file in place of perceive's output."""
    import shlex

    import yaml

    from dygenc.cli import main

    cmd = yaml.safe_load((ROOT / "robot" / "dvc.yaml").read_text())["stages"]["robot_prepare"]["cmd"]
    argv = shlex.split(cmd)[1:]
    argv[argv.index("--raw") + 1] = str(ROOT / "examples" / "episode.jsonl")
    (tmp_path / "robot").mkdir()
    shutil.copy(ROOT / "params.yaml", tmp_path / "params.yaml")
    monkeypatch.chdir(tmp_path / "robot")  # where DVC runs it
    assert main(argv) == 0
    assert (tmp_path / "robot" / "shards" / "val").is_dir()
    assert (tmp_path / "robot" / "prepare.json").is_file()
