"""Comparisons: zeros against itself, the shift found back, exclusions, no overlap, real data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from dem import (
    DEM,
    AltimetryShots,
    DEMError,
    compare_altimetry,
    compare_dems,
    read_altimetry,
    read_dem,
    write_dem,
)
from dem.stats import STAT_KEYS
from tests.conftest import data_file
from tests.dem.synthetic import site_dem, terrain_at

SHIFT = (12.0, -7.0, 3.0)  # east, north, up (m)


@pytest.fixture(scope="module")
def truth_file(tmp_path_factory):
    d, frame = site_dem(30.0, 10.0, half_m=500.0, posting=10.0)
    path = write_dem(d, tmp_path_factory.mktemp("truth") / "dem.tif")
    return path, d, frame


def test_dem_compared_with_itself_gives_zeros(truth_file):
    path, d, _ = truth_file
    back = read_dem(path)
    r = compare_dems(back, path, align="3d")
    for k in STAT_KEYS[1:]:
        assert r[k] == 0.0 and r["aligned"][k] == pytest.approx(0.0, abs=1e-6)
    assert r["n"] == int(d.valid_mask.sum()) and r["n_excluded"] == 0
    np.testing.assert_allclose(r["shift"], 0.0, atol=1e-6)


def test_shifted_copy_gives_the_shift_back_under_3d_alignment(truth_file, tmp_path):
    path, d, _ = truth_file
    shifted, _ = site_dem(30.0, 10.0, grid=d.grid, shift=SHIFT)
    r = compare_dems(shifted, path, align="3d", out_diff=tmp_path / "diff.tif")
    np.testing.assert_allclose(r["shift"], SHIFT, atol=0.05)  # 0.5 % of the 10 m posting
    assert r["alignment"]["converged"] and r["alignment"]["horizontal_observable"]
    assert r["aligned"]["nmad"] < 0.1 * r["nmad"]  # alignment removes most of the difference
    diff = read_dem(tmp_path / "diff.tif")
    assert diff.tags["PRODUCT"] == "error"
    np.testing.assert_allclose(diff.heights, shifted.heights - d.heights, atol=1e-4, equal_nan=True)
    vertical = compare_dems(shifted, path, align="vertical")
    assert vertical["shift"][:2] == [0.0, 0.0] and vertical["aligned"]["median"] == pytest.approx(0.0, abs=1e-6)


def test_altimetry_against_a_shifted_dem_gives_the_shift(truth_file):
    _, d, frame = truth_file
    shifted, _ = site_dem(30.0, 10.0, grid=d.grid, shift=SHIFT)
    rng = np.random.default_rng(5)
    lon = 30.0 + rng.uniform(-0.012, 0.012, 600)
    lat = 10.0 + rng.uniform(-0.012, 0.012, 600)
    shots = AltimetryShots(lon=lon, lat=lat, height_m=terrain_at(frame, lon, lat))
    r = compare_altimetry(shifted, shots, align="3d")
    np.testing.assert_allclose(r["shift"], SHIFT, atol=0.05)
    assert set(STAT_KEYS) <= set(r) and set(STAT_KEYS) == set(r["aligned"])
    # what remains is the bilinear DEM's own interpolation error (crater rims at a 10 m posting)
    plain = compare_altimetry(d, shots)
    assert r["aligned"]["nmad"] < 1.5 * plain["nmad"] + 0.01 < 0.05 < r["nmad"]
    assert r["aligned"]["rmse"] < 1.2 * plain["rmse"] and "aligned" not in plain and "shift" not in plain


def test_flat_terrain_cannot_fix_a_horizontal_shift(truth_file):
    _, d, _ = truth_file
    flat = DEM(np.full(d.shape, 5.0), d.grid)
    lon, lat, _ = flat.valid_points(max_points=200)
    r = compare_altimetry(flat, AltimetryShots(lon=lon, lat=lat, height_m=np.full(lon.shape, 2.0)), align="3d")
    assert not r["alignment"]["horizontal_observable"]
    np.testing.assert_allclose(r["shift"], [0.0, 0.0, 3.0], atol=1e-6)


def test_exclusions_are_counted(truth_file):
    _, d, frame = truth_file
    holed = DEM(d.heights.copy(), d.grid)
    holed.heights[:, : d.shape[1] // 2] = np.nan  # the western half has no data
    lon = np.array([29.99, 30.01, 30.01, 31.0, 30.005, 30.005])
    lat = np.array([10.0, 10.0, 10.001, 10.0, 10.0, np.nan])
    flag = np.array([0, 0, 1, 0, 0, 0])
    h = terrain_at(frame, np.nan_to_num(lon), np.nan_to_num(lat))
    r = compare_altimetry(holed, AltimetryShots(lon=lon, lat=lat, height_m=h, flag=flag))
    # west (nodata) and far away (outside) are excluded; the flagged and the NaN shot are flagged
    assert (r["n"], r["n_excluded"], r["n_flagged"], r["n_shots"]) == (2, 2, 2, 6)


def test_no_overlap_is_a_clear_error(truth_file):
    _, d, _ = truth_file
    far = AltimetryShots(lon=[-100.0, -100.1], lat=[40.0, 40.1], height_m=[0.0, 0.0])
    with pytest.raises(DEMError, match=r"no altimetry shot falls on a valid DEM cell.*lon -100\.1000\.\.-100\.0000"):
        compare_altimetry(d, far)
    other, _ = site_dem(-60.0, -20.0, half_m=200.0, posting=10.0)
    with pytest.raises(DEMError, match="do not overlap"):
        compare_dems(d, other)
    with pytest.raises(DEMError, match="align must be"):
        compare_dems(d, d, align="icp")


def test_reference_in_another_crs_is_sampled_at_the_dem_cells():
    # the same terrain at 70 N on a polar stereographic grid and on a geographic one
    a, frame = site_dem(15.0, 70.0, half_m=400.0, posting=5.0)
    b, _ = site_dem(15.0, 70.0, half_m=700.0, posting=5.0, crs="IAU_2015:30100")  # covers a's rotated box
    assert a.grid.iau_code == 30130 and b.grid.iau_code == 30100
    r = compare_dems(a, b)
    assert r["n_excluded"] == 0
    assert abs(r["median"]) < 0.05 and r["nmad"] < 0.1  # only interpolation differences remain


def test_real_lola_shots_against_the_real_lola_global_dem():
    shots = read_altimetry(data_file("altimetry/RDR_hadley_LOLA_first3000.csv"))
    r = compare_altimetry(read_dem(data_file("altimetry/LDEM_4.LBL")), shots, align="vertical")
    # independent route from the label alone: the raw 16-bit IMG, HEIGHT = DN * 0.5, simple
    # cylindrical with CENTER_LONGITUDE 180, MAP_SCALE 7580.84 m, LINE / SAMPLE_PROJECTION_OFFSET
    # 359.5 / 719.5 (0-based index coordinates of the cell centres), bilinear by scipy
    raw = np.fromfile(data_file("altimetry/LDEM_4.IMG"), dtype="<i2").reshape(720, 1440) * 0.5
    metres_per_deg = np.pi / 180.0 * 1737400.0
    col = (np.mod(shots.lon, 360.0) - 180.0) * metres_per_deg / 7580.84 + 719.5
    row = 359.5 - shots.lat * metres_per_deg / 7580.84
    e = map_coordinates(raw, [row, col], order=1) - shots.height_m
    assert r["n"] == 3000 and r["n_excluded"] == 0
    assert r["mean"] == pytest.approx(e.mean(), abs=1e-6)
    assert r["rmse"] == pytest.approx(np.sqrt(np.mean(e ** 2)), abs=1e-6)
    assert r["median"] == pytest.approx(np.median(e), abs=1e-6)
    assert r["max"] == pytest.approx(np.abs(e).max(), abs=1e-6)
    assert r["nmad"] == pytest.approx(1.4826 * np.median(np.abs(e - np.median(e))), abs=1e-6)
    # (MAP_SCALE is rounded: 4 px/deg exactly would be 7580.8376 m, 2e-4 px off at Hadley, 0.08 m
    # in the mean error; GDAL and the label's MAP_SCALE agree, as the tight tolerances show)
    # consistent with a 7.6 km grid: the error is the relief the grid cannot hold, i.e. the spread
    # of the shots about their mean within each grid cell (Hadley Rille is 1 km wide, 300 m deep)
    cell = np.floor(row + 0.5).astype(int) * 1440 + np.floor(col + 0.5).astype(int)
    _, inv = np.unique(cell, return_inverse=True)
    mean_in_cell = np.bincount(inv, shots.height_m) / np.bincount(inv)
    sub_pixel = float(np.sqrt(np.mean((shots.height_m - mean_in_cell[inv]) ** 2)))
    assert 0.5 < r["rmse"] / sub_pixel < 2.0
    assert abs(r["median"]) < r["nmad"] < 300.0
    assert r["aligned"]["median"] == pytest.approx(0.0, abs=1e-9) and r["shift"][2] == pytest.approx(r["median"])
    assert len(r["tracks"]) == 5 and sum(t["n"] for t in r["tracks"]) == 3000


def test_real_nac_dem_against_the_lola_global_dem():
    r = compare_dems(data_file("dem/USGS_A15_Q111_LRO_NAC_DEM_26N004E_150cmp.30mpp.tif"),
                     data_file("altimetry/LDEM_4.LBL"))
    # a 30 m NAC DEM and the 7.6 km LOLA grid agree in the median; their spread is relief
    assert r["n"] > 100_000 and abs(r["median"]) < 20.0 and r["nmad"] < 300.0
    assert not math.isnan(r["le90"])
