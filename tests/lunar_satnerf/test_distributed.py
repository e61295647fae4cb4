"""Tiled builds on Dask: local workers, a separately started scheduler, resume, failures."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from cli.main import main  # noqa: E402
from dem import read_dem, read_raster  # noqa: E402
from lunar_satnerf.tiles import TileJob, TileOptions  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
#: tiny tile builds: 2 x 2 tiles of 2.5 m (+0.5 m overlap) at 0.25 m, a density model, 3 steps
FAST = ["--model", "snerf", "--quality", "draft", "--iters", "3", "--tr", "0.25", "-q"]
TILED = ["--tile-size", "2.5", "--tile-overlap", "0.5"]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from lunar_satnerf.scene import simulate

    return simulate("small", tmp_path_factory.mktemp("dask") / "ds", views=3, size=24, seed=3)


@pytest.fixture(scope="module")
def tiled(ds, tmp_path_factory):
    """A 2 x 2 tiled build through two local worker processes."""
    out = tmp_path_factory.mktemp("tiled") / "b"
    assert main(["build", str(ds), "--out", str(out), *FAST, *TILED, "--workers", "2"]) == 0
    return out


@pytest.fixture
def local_client():
    """An in-process cluster (threads): tiles without the start-up of worker processes."""
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            yield client


def test_tiled_build_writes_tiles_mosaic_and_seams(tiled):
    report = json.loads((tiled / "report.json").read_text())
    names = ["0_0", "0_1", "1_0", "1_1"]
    assert [t["name"] for t in report["tiles"]["items"]] == names
    assert all(t["status"] == "done" and t["iters"] == 3 for t in report["tiles"]["items"])
    for n in names:
        for f in ("dem.tif", "report.json", "checkpoints/field.pt"):
            assert (tiled / "tiles" / n / f).is_file(), (n, f)
    for f in ("dem.tif", "albedo.tif", "hillshade.tif", "uncertainty.tif"):
        assert (tiled / f).is_file(), f
    # a seam in every overlap: 4 edge neighbours and 2 diagonal ones
    pairs = sorted(tuple(s["tiles"]) for s in report["seams"])
    assert pairs == [("0_0", "0_1"), ("0_0", "1_0"), ("0_0", "1_1"), ("0_1", "1_0"), ("0_1", "1_1"), ("1_0", "1_1")]
    assert all(s["n"] > 0 and np.isfinite(s["rms"]) and s["rms_gsd"] == pytest.approx(s["rms"] / 0.2395833, rel=1e-3)
               for s in report["seams"])
    assert report["truth"]["n"] > 0 and report["tiles_failed"] == []
    # outside the overlaps the mosaic is its one tile exactly, moved by the tile's solved offset
    offsets = {t["name"]: t["offset_m"] for t in report["tiles"]["items"]}
    assert sum(offsets.values()) == pytest.approx(0.0, abs=1e-9)
    assert {tuple(s["tiles"]) for s in report["seams_unaligned"]} == set(pairs)
    mosaic = read_dem(tiled / "dem.tif")
    tile = read_dem(tiled / "tiles" / "0_0" / "dem.tif")
    assert mosaic.grid.transform.c == tile.grid.transform.c and mosaic.grid.transform.f == tile.grid.transform.f
    core = np.asarray(tile.heights, np.float64)[:6, :6]
    assert np.all(np.isfinite(core))
    np.testing.assert_allclose(np.asarray(mosaic.heights, np.float64)[:6, :6], core + offsets["0_0"], rtol=0, atol=1e-5)


def test_resume_keeps_finished_tiles_and_a_failed_tile_is_reported(tiled, tmp_path, capsys):
    out = tmp_path / "b"
    shutil.copytree(tiled, out)
    shutil.rmtree(out / "tiles" / "1_1")
    (out / "tiles" / "1_1").write_text("not a folder")  # this tile's build must fail
    rc = main(["build", str(json.loads((tiled / "report.json").read_text())["dataset"]), "--out", str(out), *FAST,
               *TILED, "--workers", "1", "--resume"])
    assert rc == 1
    report = json.loads((out / "report.json").read_text())
    status = {t["name"]: t["status"] for t in report["tiles"]["items"]}
    assert status == {"0_0": "kept", "0_1": "kept", "1_0": "kept", "1_1": "failed"}
    assert [f["name"] for f in report["tiles_failed"]] == ["1_1"] and "file" in report["tiles_failed"][0]["error"]
    assert np.isnan(read_dem(out / "dem.tif").heights[-1, -1])  # the failed tile's corner: no tile has it
    # fixed, --resume builds only the missing tile: the same seed gives the same tile, so the same mosaic
    (out / "tiles" / "1_1").unlink()
    assert main(["build", report["dataset"], "--out", str(out), *FAST, *TILED, "--workers", "1", "--resume"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert {t["name"]: t["status"] for t in again["tiles"]["items"]}["1_1"] == "done"
    assert np.array_equal(read_dem(out / "dem.tif").heights, read_dem(tiled / "dem.tif").heights, equal_nan=True)


def test_one_tile_equals_the_untiled_build(ds, tmp_path, local_client):
    from lunar_satnerf import build

    opts = dict(model="snerf", quality="draft", iters=3, progress=False)
    plain = build(ds, tmp_path / "plain", **opts)
    tiled = build(ds, tmp_path / "tiled", **opts, tiles=TileOptions(size_m=100.0, overlap_m=10.0), client=local_client)
    assert len(tiled["tiles"]["items"]) == 1
    a, b = read_dem(tmp_path / "plain" / "dem.tif"), read_dem(tmp_path / "tiled" / "dem.tif")
    assert a.grid == b.grid
    ha, hb = np.asarray(a.heights, np.float64), np.asarray(b.heights, np.float64)
    assert np.array_equal(np.isnan(ha), np.isnan(hb)) and np.nanmax(np.abs(ha - hb)) <= 1e-6
    assert plain["truth"]["mae"] == pytest.approx(tiled["truth"]["mae"], abs=1e-6)


def test_anchored_tiles_meet_their_neighbours(ds, tmp_path, local_client):
    """2 x 2 tiles of the surface model (300 steps each): trained in four waves, each later tile
    anchored on its finished neighbours' heights, every seam is under 0.1 GSD before any
    alignment (measured 0.02-0.09), while tiles trained independently disagree by up to 1.5 GSD
    before their vertical alignment and still 0.16 GSD after it."""
    from lunar_satnerf import build

    opts = dict(model="surface", quality="draft", iters=300, posting_m=0.25, progress=False)
    reports = {mode: build(ds, tmp_path / mode, **opts, client=local_client,
                           tiles=TileOptions(size_m=2.5, overlap_m=0.5, seams=mode))
               for mode in ("anchored", "independent")}
    items = {t["name"]: t for t in reports["anchored"]["tiles"]["items"]}
    assert {n: t["wave"] for n, t in items.items()} == {"0_0": 0, "0_1": 1, "1_0": 2, "1_1": 3}
    assert items["0_0"]["seam_control_points"] == 0
    assert 0 < items["0_1"]["seam_control_points"] < items["1_0"]["seam_control_points"] < items["1_1"][
        "seam_control_points"]
    control = (tmp_path / "anchored" / "tile_datasets" / "1_1" / "control.csv")
    assert control.is_file() and json.loads(control.with_name("scene.json").read_text())["control_heights"] == \
        "control.csv"
    worst = {m: max(s["rms_gsd"] for s in r["seams_unaligned"]) for m, r in reports.items()}
    assert worst["anchored"] < 0.1 and max(s["rms_gsd"] for s in reports["anchored"]["seams"]) < 0.1, worst
    assert worst["independent"] > 3.0 * worst["anchored"], worst
    assert reports["independent"]["tiles"]["seams"] == "independent"
    assert all("wave" in t and t["wave"] == 0 for t in reports["independent"]["tiles"]["items"])


def test_unreachable_scheduler_exits_2_in_seconds(ds, tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    t = time.monotonic()
    rc = main(["build", str(ds), "--out", str(tmp_path / "b"), *FAST, *TILED, "--scheduler", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "scheduler" in err, err
    assert time.monotonic() - t < 15.0
    assert not (tmp_path / "b").exists() or not any(p.suffix == ".tif" for p in (tmp_path / "b").rglob("*"))


def test_worker_killed_mid_tile_is_retried_or_reported(tmp_path):
    from lunar_satnerf.distributed import open_client, run_tasks
    from tests.lunar_satnerf.dask_tasks import always_die, die_once, fail

    jobs = [TileJob("a", str(tmp_path), ""), TileJob("b", str(tmp_path), "")]
    # retries above the one death each task causes: a loaded machine can make the scheduler count a
    # slow restart as one more
    with open_client(TileOptions(size_m=1.0, workers=1, retries=4), 2) as client:
        for job in jobs:  # one at a time: a task queued on a dying worker is counted as one of its victims
            assert run_tasks(client, die_once, [job]) == {job.name: ("done", f"{job.name} after 2 attempts")}
    with open_client(TileOptions(size_m=1.0, workers=1, retries=0), 2) as client:
        dead = run_tasks(client, always_die, jobs[:1])
        assert dead["a"][0] == "failed" and "KilledWorker" in dead["a"][1]
        mixed = run_tasks(client, fail, [TileJob("bad", "", ""), TileJob("good", "", "")])
        assert mixed == {"bad": ("failed", "ValueError: this tile cannot be built"), "good": ("done", "good")}


def test_build_through_a_started_scheduler_and_worker(ds, tiled, tmp_path):
    """`dask scheduler` + `dask worker` started here: the same tiles and mosaic as local workers."""
    sched_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched = subprocess.Popen([*dask, "--scheduler-file", str(sched_file), "--no-dashboard", "--host", "127.0.0.1"],
                             env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        for _ in range(200):
            if sched_file.is_file() and json.loads(sched_file.read_text() or "{}").get("address"):
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                   "--no-dashboard"], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out = tmp_path / "b"
        assert main(["build", str(ds), "--out", str(out), *FAST, *TILED, "--scheduler", address]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["tiles"]["scheduler"] == address and all(t["status"] == "done" for t in report["tiles"]["items"])
        assert np.array_equal(read_dem(out / "dem.tif").heights, read_dem(tiled / "dem.tif").heights, equal_nan=True)
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                p.wait(timeout=30)


def test_zero_overlap_leaves_no_gap_between_tiles(ds, tmp_path, local_client):
    """Tiles that only touch: the mosaic has a value in every cell along their common edges, and
    every tile's DEM is whole (a tile's few LOLA shots once fitted a plane so tilted that it left
    the altitude slab at the tile's corner, whose cells then had no surface: plane_inside_slab)."""
    from lunar_satnerf import build

    report = build(ds, tmp_path / "b", model="snerf", quality="draft", iters=2, posting_m=0.25, progress=False,
                   tiles=TileOptions(size_m=2.5, overlap_m=0.0), client=local_client)
    assert [t["status"] for t in report["tiles"]["items"]] == ["done"] * 4
    assert all(t["bounds"] == t["core"] for t in report["tiles"]["items"])
    mosaic = read_dem(tmp_path / "b" / "dem.tif")
    h = np.asarray(mosaic.heights)
    assert h.shape == (21, 21)  # 5 m at 0.25 m, snapped outward to whole cells of the map
    tiles_valid = all(np.isfinite(read_dem(tmp_path / "b" / "tiles" / n / "dem.tif").heights).all()
                      for n in ("0_0", "0_1", "1_0", "1_1"))
    assert tiles_valid and np.isfinite(h).all()
    # the tiles' grids, each snapped outward, still meet: every seam shares at least one row or column
    assert {tuple(x["tiles"]) for x in report["seams_unaligned"] if x["n"] > 0} >= {("0_0", "0_1"), ("0_0", "1_0")}
