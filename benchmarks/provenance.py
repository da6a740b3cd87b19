"""What every benchmark's JSON says of its run: when, on what machine, by which command, and how
busy the machine was (the 1-minute load average at the start and at the end)."""

from __future__ import annotations

import datetime
import os
import platform
import sys
from pathlib import Path


def provenance(load_start: float | None = None) -> dict:
    """The run's date, machine and command; with ``load_start`` (``os.getloadavg()[0]`` when the
    timing began) the load average then and now."""
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()},
    }
    if load_start is not None:
        out["load_average_1min"] = {"start": load_start, "end": os.getloadavg()[0]}
    return {**out, "command": " ".join([Path(sys.executable).name, *sys.argv])}
