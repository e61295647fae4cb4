"""Control heights: the CSV, the manifest key, the anchors every model builds from them, and the
tiles' neighbour control (waves, points from the finished neighbours' DEMs)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import LocalFrame
from lunar_satnerf.control import ControlHeights, read_control_heights, write_control_heights
from lunar_satnerf.dataset import absolute_manifest, load_dataset
from lunar_satnerf.depth import anchor_rays
from lunar_satnerf.errors import ConfigError, DatasetError, SatNerfError
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.tileseams import attach_control, neighbour_control, tile_wave

from tests.lunar_satnerf.synthetic import make_dataset, terrain

EXTENT, RELIEF = 100.0, 12.0


def _frame(root):
    m = json.loads((root / "scene.json").read_text())
    return LocalFrame(m["site"]["lon"], m["site"]["lat"], 0.0)


def _with_control(root, e, n, u, sigma):
    """``root``'s manifest listing control heights at local ``(e, n, u)`` metres."""
    lon, lat, h = _frame(root).local_to_lonlat(np.c_[e, n, u])
    (root / "control").mkdir(exist_ok=True)
    write_control_heights(root / "control" / "c.csv", ControlHeights(lon, lat, h, np.full(len(lon), sigma)))
    m = json.loads((root / "scene.json").read_text())
    m["control_heights"] = "control/c.csv"
    (root / "scene.json").write_text(json.dumps(m))
    return root


@pytest.fixture(scope="module")
def control_root(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("control"), size=16, views=2)
    e = np.array([0.0, 10.0, -20.0, 30.0, 500.0])  # the last one outside the scene
    n = np.array([0.0, -15.0, 5.0, 20.0, 0.0])
    return _with_control(root, e, n, terrain(e, n, EXTENT, RELIEF), 0.2)


finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-180, 180), st.floats(-90, 90), finite, st.floats(1e-3, 1e3)), min_size=0,
                max_size=20))
def test_control_csv_round_trip(tmp_path_factory, rows):
    """Degrees to 1e-12 (3e-8 m on the Moon), metres to 1e-6."""
    path = tmp_path_factory.mktemp("rt") / "c.csv"
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    write_control_heights(path, ControlHeights(*arr.T))
    got = read_control_heights(path)
    assert len(got) == len(rows)
    np.testing.assert_allclose(got.lon, arr[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.lat, arr[:, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.height_m, arr[:, 2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(got.sigma_m, arr[:, 3], rtol=0, atol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("lon,lat,h,s\n1,2,3,4\n", "header"),
    ("lon_deg,lat_deg,height_m,sigma_m\n1,2,3\n", "line 2: 3 fields"),
    ("lon_deg,lat_deg,height_m,sigma_m\n1,2,x,4\n", "not four numbers"),
    ("lon_deg,lat_deg,height_m,sigma_m\n1,2,3,0\n", "sigma_m 0"),
    ("lon_deg,lat_deg,height_m,sigma_m\n1,95,3,1\n", "latitude 95"),
    ("lon_deg,lat_deg,height_m,sigma_m\n1,2,nan,1\n", "height_m that is not a finite"),
])
def test_bad_control_files_are_refused_naming_the_problem(tmp_path, text, match):
    (tmp_path / "c.csv").write_text(text)
    with pytest.raises(DatasetError, match=match):
        read_control_heights(tmp_path / "c.csv")
    assert issubclass(DatasetError, ValueError)


def test_the_manifest_key_resolves_and_survives_absolute_manifest(control_root, tmp_path):
    ds = load_dataset(control_root)
    assert ds.control_heights == (control_root / "control" / "c.csv").resolve()
    assert absolute_manifest(ds)["control_heights"] == str(ds.control_heights)
    m = json.loads((control_root / "scene.json").read_text())
    m["control_heights"] = "control/missing.csv"
    (tmp_path / "scene.json").write_text(json.dumps({**m, "images": [
        {**e, **{k: str((control_root / e[k]).resolve()) for k in ("image", "camera") if k in e}} for e in m["images"]]}))
    with pytest.raises(DatasetError, match="control_heights"):
        load_dataset(tmp_path)


def test_a_bad_control_file_stops_the_build_before_it_writes(control_root, tmp_path, capsys):
    """`lunar-dem build` on a dataset whose control file is broken: one line naming the file and
    the line, exit 2, no output folder."""
    import shutil

    from cli.main import main

    root = tmp_path / "d"
    shutil.copytree(control_root, root)
    (root / "control" / "c.csv").write_text("lon_deg,lat_deg,height_m,sigma_m\n3.5,26.1,-1850,-1\n")
    rc = main(["build", str(root), "--out", str(tmp_path / "out"), "--iters", "2", "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "c.csv" in err and "sigma_m -1" in err, err
    assert not (tmp_path / "out").exists()


def test_surface_anchors_take_each_points_height_and_sigma(control_root):
    from lunar_satnerf.surface.preparation import control_height_anchors

    ds = load_dataset(control_root)
    norm = SceneNormalization.from_dataset(ds)
    anc, why = control_height_anchors(ds, norm)
    assert why is None and anc.kind == "control" and len(anc) == 4
    assert anc.info["dropped_outside"] == 1
    e = np.array([0.0, 10.0, -20.0, 30.0])
    n = np.array([0.0, -15.0, 5.0, 20.0])
    want = norm.to_normalized(np.c_[e, n, terrain(e, n, EXTENT, RELIEF)])
    np.testing.assert_allclose(anc.z.double().numpy(), want[:, 2], atol=1e-6)   # float32 normalised heights
    np.testing.assert_allclose(anc.sigma.double().numpy() * norm.scale, 0.2, rtol=1e-6)
    assert float(anc.sigma_xy.abs().max()) == 0.0


def test_depth_anchors_of_control_heights(control_root):
    """One ray per camera and point, its depth the point's ray parameter, sigma the point's along the ray."""
    ds = load_dataset(control_root)
    norm = SceneNormalization.from_dataset(ds)
    rays = anchor_rays(ds, norm, ("control",), ds.split_indices("train"), floor_gsd=1e-3)
    assert rays.kinds == ("control",) and rays.info["control"]["points"] == 4
    assert len(rays) == 4 * len(ds.split_indices("train"))
    dz = np.maximum(np.abs(rays.dirs[:, 2].double().numpy()), 0.2)
    np.testing.assert_allclose(rays.sigma.double().numpy() * norm.scale * dz, 0.2, rtol=1e-5)


def test_without_the_key_no_control_anchor_is_built(tmp_path):
    from lunar_satnerf.surface.preparation import control_height_anchors

    ds = load_dataset(make_dataset(tmp_path / "d", size=16, views=2))
    norm = SceneNormalization.from_dataset(ds)
    assert control_height_anchors(ds, norm) == (None, "the dataset lists no control heights")
    assert len(anchor_rays(ds, norm, ("control",), ds.split_indices("train"))) == 0


def test_control_heights_pull_the_surface(tmp_path, tiny):
    """Control heights 3 m above the terrain on a grid, LOLA and tie points off: the trained
    surface moves up by most of the 3 m there (it stays near the terrain without them)."""
    from lunar_satnerf import train_field

    root = make_dataset(tmp_path / "d", size=24, views=3)
    g = np.linspace(-40.0, 40.0, 9)
    e, n = (v.ravel() for v in np.meshgrid(g, g))
    truth = terrain(e, n, EXTENT, RELIEF)
    base = dict(iters=150, seed=0, progress=False, quality="draft")
    plain = train_field(root, "surface", anchors=(), **base)
    _with_control(root, e, n, truth + 3.0, 0.1)
    pulled = train_field(root, "surface", anchors=("control",), **base)
    rep = pulled.model.anchor_report["control"]
    assert rep["used"] and rep["kept"] == 81 and abs(rep["residual_now"]["median_m"]) < 0.1
    assert plain.model.anchor_report == {}

    a = np.asarray(plain.extract_dem().heights, dtype=np.float64)
    b = np.asarray(pulled.extract_dem().heights, dtype=np.float64)
    lift = float(np.nanmedian(b - a))
    assert 2.0 < lift < 3.5, lift


def test_tile_waves_never_touch():
    """Two tiles of one wave are never neighbours, not even at a corner."""
    for r in range(5):
        for c in range(5):
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    if (dr, dc) != (0, 0):
                        assert tile_wave(r, c, "anchored") != tile_wave(r + dr, c + dc, "anchored")
    with pytest.raises(ConfigError, match="anchored, independent"):
        tile_wave(0, 0, "sequential")


def test_neighbour_control_takes_the_cells_inside_the_tile(control_root):
    from dem import MapGrid

    ds = load_dataset(control_root)
    lon, lat = ds.site[0], ds.site[1]
    grid = MapGrid.for_site(lon, lat, (-50.0, 50.0, -50.0, 50.0), 10.0, body=ds.body)
    values = np.arange(grid.shape[0] * grid.shape[1], dtype=np.float64).reshape(grid.shape)
    values[0, 0] = np.nan
    pts = neighbour_control(ds.frame, (0.0, 50.0, -50.0, 50.0), [(values, grid)], 0.3)
    enu = ds.frame.lonlat_to_local(pts.lon, pts.lat, np.zeros(len(pts)))
    glon, glat = grid.lonlat()
    genu = ds.frame.lonlat_to_local(glon.ravel(), glat.ravel(), np.zeros(glon.size))
    inside = (genu[:, 0] >= 0.0) & (genu[:, 0] <= 50.0) & (np.abs(genu[:, 1]) <= 50.0) & np.isfinite(values.ravel())
    assert 40 <= len(pts) == int(inside.sum()) < values.size // 2
    assert np.all(enu[:, 0] >= 0.0) and np.all(pts.sigma_m == 0.3)
    assert set(pts.height_m) <= set(values[np.isfinite(values)])
    with pytest.raises(ConfigError, match="positive"):
        neighbour_control(ds.frame, (0.0, 50.0, -50.0, 50.0), [(values, grid)], 0.0)


def test_attach_control_keeps_the_users_points(control_root, tmp_path):
    ds = load_dataset(control_root)
    folder = tmp_path / "tile"
    folder.mkdir()
    (folder / "scene.json").write_text(json.dumps(absolute_manifest(ds)))
    extra = ControlHeights([ds.site[0]], [ds.site[1]], [-1.0], [0.05])
    assert attach_control(folder, extra) == 6          # the user's 5 and the neighbour's one
    tile = load_dataset(folder)
    got = read_control_heights(tile.control_heights)
    assert len(got) == 6 and got.height_m[-1] == -1.0 and got.sigma_m[-1] == 0.05
    assert attach_control(folder, ControlHeights([], [], [], [])) == 0
    with pytest.raises(SatNerfError):
        read_control_heights(folder / "nothing.csv")
