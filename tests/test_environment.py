"""The tools dygenc starts: run in their own process group, and stopped with it."""

import signal
import subprocess
import sys
import time
from pathlib import Path

from dygenc.environment import run_tool

# a tool that starts a child of its own (as `dvc exp run` starts a stage's command), writes the
# child's pid to argv[1], and waits
TOOL = (
    "import subprocess, sys, time; "
    "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); "
    "open(sys.argv[1], 'w').write(str(child.pid)); time.sleep(120)"
)
# what dygenc does with such a tool (the grid with `dvc exp run`)
CALLER = "import sys; from dygenc.environment import run_tool; sys.exit(run_tool([sys.executable, '-c', sys.argv[1], sys.argv[2]], grace_s=5))"


def running(pid: int) -> bool:
    """Whether a process exists and has not ended (a zombie waiting for its parent has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def wait_for(condition, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def test_a_tool_runs_to_its_end_and_gives_its_exit_code():
    assert run_tool([sys.executable, "-c", "import sys; sys.exit(3)"]) == 3


def test_a_terminated_caller_stops_the_tool_and_what_the_tool_started(tmp_path):
    pid_file = tmp_path / "grandchild.pid"
    caller = subprocess.Popen([sys.executable, "-c", CALLER, TOOL, str(pid_file)])
    try:
        assert wait_for(lambda: pid_file.exists() and pid_file.read_text(), 60), "the tool never started its child"
        grandchild = int(pid_file.read_text())
        assert running(grandchild)
        caller.send_signal(signal.SIGTERM)
        assert caller.wait(timeout=30) == 128 + signal.SIGTERM
        assert wait_for(lambda: not running(grandchild), 10), "the tool's child outlived the terminated caller"
    finally:
        caller.kill()
