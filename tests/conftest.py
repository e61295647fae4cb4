"""Shared fixtures: where real data lives, and the tolerance table per dtype."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCAL_DATA = ROOT / "tests" / "data"
SHARED_DATA = Path(os.environ.get("LUNAR_SATNERF_SHARED_DATA", ROOT.parent / "shared" / "data"))

#: absolute / relative tolerances per dtype (kornia-style single table)
TOLERANCES = {
    np.float64: {"atol": 1e-9, "rtol": 1e-12},
    np.float32: {"atol": 1e-4, "rtol": 1e-5},
}


def data_file(*candidates: str) -> Path:
    """First existing file among tests/data/<c> and ../shared/data/<c>; skip the test if none."""
    for rel in candidates:
        for base in (LOCAL_DATA, SHARED_DATA):
            p = base / rel
            if p.exists():
                return p
    pytest.skip(f"real data file {candidates[0]!r} not found in {LOCAL_DATA} or {SHARED_DATA} "
                "(set LUNAR_SATNERF_SHARED_DATA to the shared/data folder)")


@pytest.fixture
def nac_isd_paths():
    return (data_file("lro_nac/M1121188383LE.json", "cameras/lro_nac/M1121188383LE.json"),
            data_file("lro_nac/M1121202582LE.json", "cameras/lro_nac/M1121202582LE.json"))


@pytest.fixture
def rpc_dir():
    return data_file("cameras/rpc/rpc_IKONOS.txt").parent
