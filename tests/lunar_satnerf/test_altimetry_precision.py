"""The altimetry's precision: the manifest key, its one reader, the anchors that use it, and the
simulator that declares what it simulated."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lunar_satnerf.anchors import altimetry_precision
from lunar_satnerf.dataset import absolute_manifest, load_dataset
from lunar_satnerf.depth import LOLA_SLOPE, anchor_rays
from lunar_satnerf.errors import DatasetError
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.surface.anchors import LOLA_FOOTPRINT_RADIUS_M, LOLA_RANGE_SIGMA_M

from tests.lunar_satnerf.synthetic import make_dataset, terrain, write_shots

EXTENT, RELIEF = 100.0, 12.0


def _with_precision(root, precision):
    m = json.loads((root / "scene.json").read_text())
    if precision is None:
        m.pop("altimetry_precision", None)
    else:
        m["altimetry_precision"] = precision
    (root / "scene.json").write_text(json.dumps(m))
    return root


@pytest.fixture(scope="module")
def shots_root(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("precision"), size=16, views=2)
    e = np.array([0.0, 10.0, -20.0, 30.0])
    n = np.array([0.0, -15.0, 5.0, 20.0])
    return write_shots(root, e, n, terrain(e, n, EXTENT, RELIEF))


def test_without_the_key_the_shots_are_lolas(shots_root):
    ds = load_dataset(_with_precision(shots_root, None))
    assert ds.altimetry_precision == {}
    assert altimetry_precision(ds) == (LOLA_RANGE_SIGMA_M, LOLA_FOOTPRINT_RADIUS_M) == (0.1, 2.5)


def test_declared_values_and_the_missing_one(shots_root):
    ds = load_dataset(_with_precision(shots_root, {"range_sigma_m": 0.002, "horizontal_sigma_m": 0}))
    assert altimetry_precision(ds) == (0.002, 0.0)
    ds = load_dataset(_with_precision(shots_root, {"horizontal_sigma_m": 7.5}))
    assert altimetry_precision(ds) == (LOLA_RANGE_SIGMA_M, 7.5)
    # a manifest written anywhere keeps it
    assert absolute_manifest(ds)["altimetry_precision"] == {"horizontal_sigma_m": 7.5}


@pytest.mark.parametrize("value, match", [
    ({"range_sigma_m": -0.1}, "range_sigma_m' must be a finite number of metres >= 0"),
    ({"range_sigma_m": "0.1"}, "range_sigma_m' must be a finite number"),
    ({"horizontal_sigma_m": True}, "horizontal_sigma_m' must be a finite number"),
    ({"horizontal_sigma_m": float("inf")}, "horizontal_sigma_m' must be a finite number"),
    ({"footprint": 2.5}, "unknown key 'footprint'"),
    ([0.1, 2.5], "'altimetry_precision' must be an object"),
])
def test_bad_precision_is_refused_naming_the_key(tmp_path, value, match):
    root = make_dataset(tmp_path / "ds", size=8, views=1)
    write_shots(root, np.array([0.0]), np.array([0.0]), np.array([0.0]))
    _with_precision(root, value)
    with pytest.raises(DatasetError, match=match):
        load_dataset(root)


def test_depth_anchors_take_the_declared_precision(shots_root):
    """sigma_t = max(hypot(range, slope x horizontal) / max(|d_z|, 0.2), floor) / scale: LOLA's
    default gives 0.27 m, a declared 1.5 m horizontal error 0.18 m, each above the 0.5-GSD floor."""
    out = {}
    for key, prec in (("lola", None), ("declared", {"range_sigma_m": 0.05, "horizontal_sigma_m": 1.5})):
        ds = load_dataset(_with_precision(shots_root, prec))
        norm = SceneNormalization.from_dataset(ds)
        rays = anchor_rays(ds, norm, ("lola",), ds.split_indices("train"), floor_gsd=1e-3)
        dz = np.maximum(np.abs(rays.dirs[:, 2].double().numpy()), 0.2)
        out[key] = rays.sigma.double().numpy() * norm.scale * dz
    np.testing.assert_allclose(out["lola"], math.hypot(0.1, LOLA_SLOPE * 2.5), rtol=1e-5)
    np.testing.assert_allclose(out["declared"], math.hypot(0.05, LOLA_SLOPE * 1.5), rtol=1e-5)


def test_surface_anchors_take_the_declared_precision(shots_root):
    from lunar_satnerf.models.surface import SurfaceOptions
    from lunar_satnerf.surface.preparation import lola_height_anchors

    got = {}
    declared = {"range_sigma_m": 0.3, "horizontal_sigma_m": 4.0}
    for key, prec, shift in (("lola", None, True), ("declared", declared, True), ("per shot", declared, False)):
        opts = SurfaceOptions(anchor_gsd_floor=0.0, lola_track_shift=shift)
        ds = load_dataset(_with_precision(shots_root, prec))
        norm = SceneNormalization.from_dataset(ds)
        anc, why = lola_height_anchors(ds, norm, opts)
        assert why is None and len(anc) == 4
        got[key] = (anc.sigma.double().numpy() * norm.scale, anc.sigma_xy.double().numpy() * norm.scale,
                    anc.shift_sigma * norm.scale)
    # undeclared: LOLA's range precision and footprint per shot, no track shift
    np.testing.assert_allclose(got["lola"][0], 0.1, rtol=1e-5)
    np.testing.assert_allclose(got["lola"][1], 2.5, rtol=1e-5)
    assert got["lola"][2] == 0.0
    # declared: the horizontal error is each track's (a shift learned under it), each shot keeps
    # its footprint; with the shifts off it is each shot's own
    np.testing.assert_allclose(got["declared"][0], 0.3, rtol=1e-5)
    np.testing.assert_allclose(got["declared"][1], 2.5, rtol=1e-5)
    assert got["declared"][2] == pytest.approx(4.0, rel=1e-9)
    np.testing.assert_allclose(got["per shot"][1], 4.0, rtol=1e-5)
    assert got["per shot"][2] == 0.0


@pytest.mark.parametrize("preset", ["small", "large"])
def test_the_simulator_declares_what_it_simulated(tmp_path, preset):
    from lunar_satnerf.scene import preset as scene_preset, simulate

    root = simulate(preset, tmp_path / preset, views=1, size=16, effects=())
    spec = scene_preset(preset).altimetry
    ds = load_dataset(root)
    assert ds.altimetry_precision == {"range_sigma_m": spec.noise_m, "horizontal_sigma_m": spec.geolocation_m}
    assert altimetry_precision(ds) == (spec.noise_m, spec.geolocation_m)
