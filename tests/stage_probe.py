"""Runs one `dygenc` command and records what it read, for tests/test_stage_deps.py:

    python tests/stage_probe.py OUT.json [dygenc arguments...]

OUT.json gets ``params``: every params key the command read after loading (a read of a section's
value counts for its key), and ``modules``: the files of every project module it imported.
"""

import dataclasses
import json
import sys
from pathlib import Path

already = set(sys.modules)  # what the interpreter's start-up imported, before the command

import dygenc.params as params_module  # noqa: E402
from dygenc.cli import main  # noqa: E402

reads: set[str] = set()
paths: dict[int, str] = {}


def record(cls: type) -> None:
    fields = {f.name for f in dataclasses.fields(cls)}
    original = cls.__getattribute__

    def getattribute(self, name):
        value = original(self, name)
        path = paths.get(id(self))
        if path is not None and name in fields and not dataclasses.is_dataclass(value):
            reads.add(f"{path}{name}")
        return value

    cls.__getattribute__ = getattribute


def register(instance, prefix: str = "") -> None:
    paths[id(instance)] = prefix
    for f in dataclasses.fields(instance):
        value = object.__getattribute__(instance, f.name)
        if dataclasses.is_dataclass(value):
            if type(value).__getattribute__ is object.__getattribute__:
                record(type(value))
            register(value, f"{prefix}{f.name}.")


load_params = params_module.load_params


def recording_load(*args, **kwargs):
    params = load_params(*args, **kwargs)  # loading and validating read everything: not counted
    register(params)
    return params


def probe() -> int:
    params_module.load_params = recording_load
    code = main(sys.argv[2:])
    root = Path(params_module.__file__).resolve().parents[1]  # src/
    modules = sorted(
        str(Path(m.__file__).resolve().relative_to(root.parent))
        for name, m in list(sys.modules.items())
        if name.startswith("dygenc") and name not in already and getattr(m, "__file__", None)
    )
    Path(sys.argv[1]).write_text(json.dumps({"code": code, "params": sorted(reads), "modules": modules}))
    return code


# a stage's worker processes (AGQA's reader spawns them) import this file again: only the parent probes
if __name__ == "__main__":
    sys.exit(probe())
