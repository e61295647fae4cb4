"""Tiles: the grid, the cameras that see a tile, the feathered mosaic and its seams (no Dask here)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from affine import Affine
from hypothesis import given, settings, strategies as st

from dem import DEMError, MapGrid
from dem import read_dem, write_heights, write_raster
from dem.mosaic import Mosaic, TileStack, feather_weights, offset_in, seam_stats, seam_stats_files, solve_offsets
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.tiles import TileOptions, tile_grid, tile_manifest

SITE = (-2.5, 2.5, -2.5, 2.5)


def test_tile_grid_edges_overlap_and_one_tile():
    tiles = tile_grid(SITE, 2.0, 0.5)
    assert [t.name for t in tiles] == [f"{r}_{c}" for r in range(3) for c in range(3)]
    # cores tile the site exactly, the last row and column cut short at the scene edge
    assert tiles[0].core == (-2.5, -0.5, 0.5, 2.5)
    assert tiles[-1].core == (1.5, 2.5, -2.5, -1.5)
    assert sum((t.core[1] - t.core[0]) * (t.core[3] - t.core[2]) for t in tiles) == pytest.approx(25.0, abs=1e-12)
    # the training box: the core grown by half the overlap, clipped to the site
    assert tiles[4].bounds == (-0.75, 1.75, -1.75, 0.75)
    assert tiles[0].bounds == (-2.5, -0.25, 0.25, 2.5)
    # zero overlap: neighbours touch and share nothing
    flat = tile_grid(SITE, 2.0, 0.0)
    assert all(t.bounds == t.core for t in flat)
    # a tile larger than the site: one tile, the site itself
    (one,) = tile_grid(SITE, 100.0, 10.0)
    assert one.bounds == SITE and one.core == SITE


@pytest.mark.parametrize("kw, word", [({"size_m": 0.0}, "--tile-size"), ({"size_m": 2.0, "overlap_m": -1.0}, "--tile-overlap"),
                                      ({"size_m": 2.0, "overlap_m": 2.0}, "smaller"),
                                      ({"size_m": 2.0, "workers": 0}, "--workers"),
                                      ({"size_m": 2.0, "scheduler": "localhost:8786"}, "tcp://"),
                                      ({"size_m": 2.0, "seams": "waves"}, "anchored, independent"),
                                      ({"size_m": 2.0, "seam_sigma_gsd": 0.0}, "positive")])
def test_tile_options_refuse_bad_values(kw, word):
    with pytest.raises(ConfigError, match=word):
        TileOptions(**kw).check()


def _grid(x0, y0, shape, res=1.0):
    return MapGrid(30110, Affine(res, 0, x0, 0, -res, y0), shape)


def test_feather_weights_and_alignment():
    w = feather_weights((5, 6))
    assert w[2, 2] == 3 and w[0, 3] == 1 and w[4, 5] == 1
    g = _grid(0.0, 10.0, (10, 10))
    assert offset_in(g, _grid(3.0, 8.0, (4, 4))) == (2, 3)
    with pytest.raises(DEMError, match="whole number"):
        offset_in(g, _grid(3.5, 8.0, (4, 4)))
    with pytest.raises(DEMError, match="posting"):
        offset_in(g, _grid(3.0, 8.0, (4, 4), res=2.0))


def test_mosaic_continuous_in_overlap_and_exact_outside():
    g = _grid(0.0, 8.0, (8, 12))
    a, b = np.full((8, 8), 1.0), np.full((8, 8), 3.0)
    ga, gb = _grid(0.0, 8.0, (8, 8)), _grid(4.0, 8.0, (8, 8))  # overlap: columns 4-7
    m = Mosaic(g)
    m.add(a, ga)
    m.add(b, gb)
    z = m.values()
    assert np.all(z[:, :4] == 1.0) and np.all(z[:, 8:] == 3.0)  # one tile: its value exactly
    row = z[4]
    assert np.all(np.diff(row[3:9]) > 0)  # a ramp across the overlap, no step
    assert np.max(np.abs(np.diff(row))) < 2.0 / 3.0 + 1e-12  # no jump as large as the tiles' difference
    s = seam_stats(a, ga, b, gb)
    assert s["n"] == 32 and s["mean"] == pytest.approx(-2.0) and s["rms"] == pytest.approx(2.0)


def test_mosaic_hole_filled_by_neighbour():
    g = _grid(0.0, 8.0, (8, 12))
    a = np.full((8, 8), 1.0)
    a[2:5, 5:7] = np.nan  # a hole inside the overlap
    b = np.full((8, 8), 1.0)
    b[0, 0] = np.nan
    m = Mosaic(g)
    m.add(a, _grid(0.0, 8.0, (8, 8)))
    m.add(b, _grid(4.0, 8.0, (8, 8)))
    z = m.values()
    assert np.all(np.isfinite(z)) and np.allclose(z, 1.0, rtol=0, atol=1e-15)
    assert seam_stats(a, _grid(0.0, 8.0, (8, 8)), b, _grid(4.0, 8.0, (8, 8)))["n"] == 32 - 6 - 1
    # tiles that do not overlap have no seam
    assert seam_stats(a, _grid(0.0, 8.0, (8, 8)), b, _grid(8.0, 8.0, (8, 8)))["n"] == 0


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 3), st.integers(1, 9), st.integers(0, 2 ** 31))
def test_a_mosaic_streamed_from_files_equals_the_one_in_memory(tmp_path_factory, nr, nc, overlap, block, seed):
    """TileStack reads the tiles' files by windows, a block of rows at a time; its mosaic is
    Mosaic's (holes, offsets and tiles reaching past the grid included), and so is a DEM written
    from it; the seams read from the overlaps are those of the whole tiles."""
    rng = np.random.default_rng(seed)
    folder = tmp_path_factory.mktemp("stack")
    core = 5
    g = _grid(0.0, 30.0, (nr * core, nc * core))
    mem, files, offsets, grids, arrays = Mosaic(g), {}, {}, {}, {}
    for r in range(nr):
        for c in range(nc):
            shape = (core + overlap + (r == nr - 1), core + overlap)  # the last row reaches past the grid
            sub = _grid(float(c * core), 30.0 - r * core, shape)
            v = rng.normal(100.0, 5.0, shape)
            v[rng.uniform(size=shape) < 0.15] = np.nan
            name = f"{r}_{c}"
            offsets[name] = float(rng.normal(0.0, 2.0))
            files[name] = write_raster(folder / f"{name}.tif", v, sub, kind="dem", units="metre")
            stored = read_dem(files[name]).heights.astype(np.float64)  # float32 on disk
            mem.add(stored + offsets[name], sub)
            grids[name], arrays[name] = sub, stored
    stack = TileStack(g, files, offsets)
    want = mem.values()
    got = np.concatenate([stack.rows(r0, r0 + block) for r0 in range(0, g.shape[0], block)])
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(stack[..., 2:4, :], want[2:4], rtol=1e-15, equal_nan=True)
    write_heights(folder / "mosaic.tif", stack, g)
    np.testing.assert_array_equal(read_dem(folder / "mosaic.tif").heights, want.astype(np.float32))
    if nc > 1:
        a, b = "0_0", "0_1"
        whole = seam_stats(arrays[a] + offsets[a], grids[a], arrays[b] + offsets[b], grids[b])
        part = seam_stats_files(files[a], files[b], offsets[a], offsets[b])
        assert part["n"] == whole["n"] and (whole["n"] == 0) == (overlap == 0)
        if whole["n"]:
            assert part["mean"] == pytest.approx(whole["mean"], rel=1e-12, abs=1e-12)
            assert part["rms"] == pytest.approx(whole["rms"], rel=1e-12)


@pytest.fixture(scope="module")
def shifted_ds(tmp_path_factory):
    """The tiny scene with two of three cameras looking aside (their principal point moved), and
    the bounds grown eastward past what any camera sees."""
    from lunar_satnerf.scene import simulate

    root = simulate("small", tmp_path_factory.mktemp("tiles") / "ds", views=3, size=24, seed=3)
    for name, dx in (("view_001", 14.0), ("view_002", -14.0)):
        p = root / "cameras" / f"{name}.json"
        d = json.loads(p.read_text())
        d["K"][0][2] += dx
        p.write_text(json.dumps(d))
    return root


def test_tile_manifest_keeps_the_cameras_that_see_it(shifted_ds):
    from lunar_satnerf.dataset import load_dataset

    ds = load_dataset(shifted_ds)
    seen = {t.name: tile_manifest(ds, t)[1]["images"] for t in tile_grid(SITE, 1.0)}
    counts = {len(v) for v in seen.values()}
    assert 1 in counts and 2 in counts, seen  # some tiles are seen by two cameras, some by view_000 only
    assert all("view_000" in v for v in seen.values())
    # a tile nobody sees: the site grown eastward
    m = json.loads((shifted_ds / "scene.json").read_text())
    wide = shifted_ds.parent / "wide"
    shutil.copytree(shifted_ds, wide)
    m["bounds"]["east"] = [-2.5, 40.0]
    (wide / "scene.json").write_text(json.dumps(m))
    ds = load_dataset(wide)
    far = [t for t in tile_grid(ds.local_bounds(), 5.0) if t.core[0] > 20.0]
    assert far and all(tile_manifest(ds, t)[0] is None for t in far)


def test_tile_seen_by_one_camera_builds(shifted_ds, tmp_path):
    """A tile seen by one camera only trains on that camera and writes its products."""
    from lunar_satnerf.dataset import load_dataset, write_manifest
    from lunar_satnerf.tiles import TileJob, run_tile

    ds = load_dataset(shifted_ds)
    tile = next(t for t in tile_grid(SITE, 1.0) if tile_manifest(ds, t)[1]["images"] == ["view_000"])
    manifest, _ = tile_manifest(ds, tile)
    (tmp_path / "d").mkdir()
    write_manifest(tmp_path / "d", manifest)
    opts = {"model": "snerf", "quality": "draft", "iters": 2, "progress": False, "posting_m": 0.2}
    res = run_tile(TileJob(tile.name, str(tmp_path / "d"), str(tmp_path / "out"), opts))
    assert res["status"] == "done" and res["iters"] == 2
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [s["name"] for s in report["images"]] == ["view_000"]
    assert (tmp_path / "out" / "dem.tif").is_file()


def test_solve_offsets_removes_datum_differences():
    """Three tiles in a row with datums +0.3, -0.2 and +0.5 m off, and a fourth tile apart."""
    true = {"a": 0.3, "b": -0.2, "c": 0.5}
    seams = [{"tiles": ["a", "b"], "n": 10, "mean": true["a"] - true["b"]},
             {"tiles": ["b", "c"], "n": 30, "mean": true["b"] - true["c"]},
             {"tiles": ["a", "c"], "n": 1, "mean": true["a"] - true["c"]},
             {"tiles": ["c", "d"], "n": 0, "mean": None}]
    off = solve_offsets(["a", "b", "c", "d"], seams)
    for x, y in (("a", "b"), ("b", "c"), ("a", "c")):
        assert (true[x] + off[x]) - (true[y] + off[y]) == pytest.approx(0.0, abs=1e-12)
    assert off["a"] + off["b"] + off["c"] == pytest.approx(0.0, abs=1e-12) and off["d"] == 0.0


@pytest.mark.parametrize("extra, word", [(["--workers", "2"], "--tile-size"), (["--scheduler", "tcp://x:1"], "--tile-size"),
                                         (["--tile-size", "-3"], "--tile-size"), (["--memory-gb", "0"], "--memory-gb"),
                                         (["--tile-size", "0.5"], "cells"), (["--tile-seams", "independent"], "--tile-size")])
def test_cli_refuses_bad_tile_and_memory_options(shifted_ds, tmp_path, capsys, extra, word):
    from cli.main import main

    rc = main(["build", str(shifted_ds), "--out", str(tmp_path / "b"), "--iters", "1", "-q", *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and word in err, err
    assert not (tmp_path / "b").exists()
