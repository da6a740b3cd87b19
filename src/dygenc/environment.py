"""The environment dygenc runs in, and the tools it starts from there.

One convention: every tool dygenc starts (DVC for the grids, MLflow's scoring server for `serve`, and
what those start in turn: the stage commands, uvicorn) comes from the same environment as the running
interpreter, whether or not that environment is activated in the user's shell. The virtualenv that
`make` creates also runs :func:`put_scripts_first` at every interpreter start (a ``.pth`` file), so a
plain ``.venv/bin/dvc repro`` finds ``.venv/bin/dygenc`` for its stage commands.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading


def scripts_dir() -> str:
    """The folder holding this environment's scripts (``dygenc``, ``dvc``, ``mlflow``, ``uvicorn``)."""
    return os.path.dirname(os.path.abspath(sys.executable))


def put_scripts_first(env: dict[str, str] | None = None) -> dict[str, str]:
    """Moves :func:`scripts_dir` to the front of ``PATH`` in ``env`` (default: this process's own
    environment, changed in place) and returns it."""
    env = os.environ if env is None else env
    scripts = scripts_dir()
    rest = [p for p in env.get("PATH", "").split(os.pathsep) if p and p != scripts]
    env["PATH"] = os.pathsep.join([scripts, *rest])
    return env


def tool_command(module: str, *args: str) -> list[str]:
    """A tool of this environment as a command line: ``python -m module args`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def tool_env(**extra: str) -> dict[str, str]:
    """A copy of this process's environment for a subprocess, with this environment's scripts first."""
    return put_scripts_first({**os.environ, **extra})


def run_tool(command: list[str], env: dict[str, str] | None = None, grace_s: float = 30.0) -> int:
    """Runs ``command`` to its end in a process group of its own and returns its exit code.

    Should this process be interrupted meanwhile (Ctrl-C, or SIGTERM from a scheduler or ``kill``),
    the whole group is sent SIGTERM, and SIGKILL after ``grace_s`` seconds, before the interruption
    goes on: nothing the tool started (the stage commands of ``dvc exp run``) is left running."""
    process = subprocess.Popen(command, env=env, start_new_session=True)
    handles_sigterm = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit_on_signal) if handles_sigterm else None
    try:
        return process.wait()
    except BaseException:
        _stop_group(process, grace_s)
        raise
    finally:
        if handles_sigterm:
            signal.signal(signal.SIGTERM, previous)


def _exit_on_signal(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


def _stop_group(process: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM to the tool's group, then SIGKILL to what is left of it once the tool has ended or
    ``grace_s`` has passed."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(grace_s)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()


STARTUP_HOOK = "dygenc-scripts-first.pth"


def install_startup_hook() -> str:
    """Writes a ``.pth`` file into this environment's site-packages that runs :func:`put_scripts_first`
    at every interpreter start (Python's ``site`` executes ``.pth`` lines that begin with ``import``).
    Returns its path."""
    import sysconfig

    path = os.path.join(sysconfig.get_path("purelib"), STARTUP_HOOK)
    with open(path, "w", encoding="utf-8") as handle:
        handle.write("import dygenc.environment; dygenc.environment.put_scripts_first()\n")
    return path
