"""End to end through the CLI: simulate a small scene, build its DEM, compare it with the truth.

The one test that runs the whole chain as a user would (three subcommands, files between them)
and asserts the geometry: the built DEM must beat the best-fit plane to the truth and lie within
a ground sample distance of it on average. It stays well under three minutes on two cores.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cli.main import main
from dem import read_dem
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.scoring import plane_residuals


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_simulate_build_compare(tmp_path: Path, capsys):
    data, build, cmp_dir = tmp_path / "ds", tmp_path / "build", tmp_path / "cmp"
    assert main(["simulate", "--preset", "large", "--out", str(data), "--views", "4", "--size", "48",
                 "--seed", "1", "-q", "--json"]) == 0
    capsys.readouterr()
    assert main(["build", str(data), "--out", str(build), "--model", "surface", "--quality", "draft",
                 "--iters", "250", "-q", "--json"]) == 0
    report = _json(capsys)
    ds = load_dataset(data)
    truth_path = ds.truth["dem"]
    assert main(["compare", str(build / "dem.tif"), "--truth", str(truth_path), "--out", str(cmp_dir),
                 "-q", "--json"]) == 0
    stats = _json(capsys)
    truth_stats = stats["truth"] if "truth" in stats else stats
    # the build's own comparison and the compare subcommand agree
    assert abs(truth_stats["mae"] - report["truth"]["mae"]) < 1e-6 * max(1.0, report["truth"]["mae"])

    # the best-fit plane to the truth over the cells the DEM covers: a DEM that does not beat it
    # has learned no terrain
    dem, truth = read_dem(build / "dem.tif"), read_dem(truth_path)
    lon, lat = dem.grid.lonlat()
    t = truth.sample(lon, lat)
    ok = np.isfinite(t) & np.isfinite(dem.heights)
    enu = ds.frame.lonlat_to_local(lon[ok], lat[ok], t[ok])
    plane_mae = float(np.mean(np.abs(plane_residuals(enu[:, 0], enu[:, 1], t[ok]))))
    gsd = float(ds.gsd_m)
    assert ok.sum() > 100
    assert truth_stats["mae"] < 0.6 * plane_mae, (truth_stats["mae"], plane_mae)
    assert truth_stats["mae"] < gsd, (truth_stats["mae"], gsd)
    assert (cmp_dir / "report.json").is_file() and (cmp_dir / "error.tif").is_file()
