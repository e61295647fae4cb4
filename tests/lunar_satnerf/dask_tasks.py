"""Tasks for the Dask tests that kill the worker running them (imported by the workers)."""

from __future__ import annotations

import os
from pathlib import Path


def die_once(job) -> str:
    """Kill this worker process the first time (leaving a mark in ``job.dataset``), return after."""
    mark = Path(job.dataset) / f"{job.name}.attempts"
    n = int(mark.read_text()) if mark.exists() else 0
    mark.write_text(str(n + 1))
    if n == 0:
        os._exit(1)
    return f"{job.name} after {n + 1} attempts"


def always_die(job) -> str:
    os._exit(1)


def fail(job) -> str:
    if job.name == "bad":
        raise ValueError("this tile cannot be built")
    return job.name
