"""PNG plots and saved comparison products: they exist, are PNGs of the expected size, and the
JSON report is standard JSON holding the statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dem import AltimetryShots, DEMError, altimetry_comparison, dem_comparison, save_comparison
from dem.plots import error_histogram_png, error_map_png, track_profiles_png
from tests.dem.synthetic import site_dem, terrain_at

PNG = b"\x89PNG\r\n\x1a\n"


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.fixture(scope="module")
def scene():
    d, frame = site_dem(-20.0, -35.0, half_m=300.0, posting=10.0)
    shifted, _ = site_dem(-20.0, -35.0, grid=d.grid, shift=(3.0, 0.0, 1.0))
    lat = np.linspace(-35.004, -34.996, 120)
    lon = np.full_like(lat, -20.0) + np.linspace(-0.001, 0.001, 120)
    utc = [f"2011-05-01T10:00:{i * 0.04:06.3f}" for i in range(120)]
    shots = AltimetryShots(lon=lon, lat=lat, height_m=terrain_at(frame, lon, lat), utc=utc)
    return d, shifted, shots


def test_saved_altimetry_products(scene, tmp_path):
    _, shifted, shots = scene
    cmp = altimetry_comparison(shifted, shots, align="vertical")
    paths = save_comparison(cmp, tmp_path / "out", inputs=["dem.tif", "shots.csv"])
    assert set(paths) == {"error_map", "error_hist", "tracks", "report"}
    w, h = _png_size(paths["error_map"])
    assert w > 400 and h > 400
    report = json.loads(paths["report"].read_text())
    assert report["n"] == 120 and report["inputs"] == ["dem.tif", "shots.csv"]
    assert report["aligned"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert report["tracks"][0]["n"] == 120
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["error_hist.png", "error_map.png",
                                                                    "report.json", "tracks.png"]


def test_saved_dem_products(scene, tmp_path):
    d, shifted, _ = scene
    paths = save_comparison(dem_comparison(shifted, d, align="3d"), tmp_path)
    assert set(paths) == {"error_tif", "error_map", "error_hist", "report"}
    assert _png_size(paths["error_hist"])[0] > 300
    assert json.loads(paths["report"].read_text())["shift"][0] == pytest.approx(3.0, abs=0.1)


def test_plot_functions_directly(scene, tmp_path):
    d, _, _ = scene
    with pytest.raises(DEMError, match="exactly one"):
        error_map_png(tmp_path / "x.png", d)
    with pytest.raises(DEMError, match="no finite"):
        error_histogram_png(tmp_path / "x.png", [np.nan])
    assert _png_size(track_profiles_png(tmp_path / "empty.png", []))[0] > 100
    assert _png_size(error_map_png(tmp_path / "m.png", d, errors=np.zeros(d.shape)))[1] > 100
    assert not (tmp_path / "x.png").exists()
