"""Rays: float64 normalisation, the altitude slab, sun directions, heights."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import MOON, LocalFrame, PinholeCamera, ShapeError, lonlat_to_xyz, xyz_to_lonlat
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.rays import SceneNormalization, camera_rays, dataset_rays, slab_interval
from tests.lunar_satnerf.synthetic import make_dataset


def _norm(extent=700.0, alt=(-60.0, 40.0), lon=3.0, lat=26.0, **kw):
    h = extent / 2
    return SceneNormalization(lon=lon, lat=lat, east=(-h, h), north=(-h, h), altitude=alt, **kw)


def test_5m_and_700m_scenes_give_the_same_normalised_rays(tmp_path):
    """The same scene at 5 m and at 700 m (cameras, bounds and slab scaled by 140)."""
    small = load_dataset(make_dataset(tmp_path / "s", size=16, views=2, extent=5.0, relief=0.6))
    large = load_dataset(make_dataset(tmp_path / "l", size=16, views=2, extent=700.0, relief=84.0))
    ns, nl = SceneNormalization.from_dataset(small), SceneNormalization.from_dataset(large)
    assert nl.scale == pytest.approx(140.0 * ns.scale, rel=1e-12)
    for i in range(2):
        bs, _ = camera_rays(small.load_camera(i), ns)
        bl, _ = camera_rays(large.load_camera(i), nl)
        ts, tl = bs.to_torch(), bl.to_torch()  # what the field sees: float32
        assert torch.equal(ts["valid"], tl["valid"])
        np.testing.assert_allclose(ts["origins"].numpy(), tl["origins"].numpy(), atol=1e-6, rtol=0)
        np.testing.assert_allclose(ts["dirs"].numpy(), tl["dirs"].numpy(), atol=1e-6, rtol=0)
        # near / far differ only by the sphere's curvature, which does not scale: at most the
        # drop of the sphere over the scene, (r^2 / 2R) / scale, in normalised units
        drop = (2 * 350.0**2) / (2 * MOON.radius) / nl.scale
        v = ts["valid"].numpy()
        assert np.max(np.abs(bs.near[v] - bl.near[v])) < 4 * drop + 1e-7
        assert np.max(np.abs(bs.far[v] - bl.far[v])) < 4 * drop + 1e-7


def test_cast_after_recentring_keeps_millimetres():
    """Our chain (float64, then cast) vs a cast-first chain at lunar radius."""
    norm = _norm()
    frame = norm.frame
    rng = np.random.default_rng(1)
    local = rng.uniform(-300, 300, (500, 3)) * [1, 1, 0.1]
    body = frame.to_body(local)
    ours = torch.as_tensor(norm.to_normalized(frame.to_local(body)), dtype=torch.float32).double().numpy()
    exact = norm.to_normalized(local)
    assert np.max(np.abs(ours - exact)) * norm.scale < 1e-4  # < 0.1 mm
    cast_first = norm.to_normalized(frame.to_local(body.astype(np.float32).astype(np.float64)))
    assert np.max(np.abs(cast_first - exact)) * norm.scale > 0.01  # the pitfall: centimetres and more


def test_vertical_ray_near_far_are_the_slab_heights():
    norm = _norm()
    lon, lat = np.array([3.0, 3.004, 2.997]), np.array([26.0, 25.996, 26.003])
    b = norm.vertical_rays(lon, lat)
    assert b.valid.all() and b.floor.all()
    top = norm.heights(b.origins + b.near[:, None] * b.dirs)
    bot = norm.heights(b.origins + b.far[:, None] * b.dirs)
    np.testing.assert_allclose(top, 40.0, atol=1e-6)
    np.testing.assert_allclose(bot, -60.0, atol=1e-6)
    # the ray stays on its vertical: all its points have the cell's lon / lat
    mid = norm.points_to_lonlat(b.origins + 0.5 * (b.near + b.far)[:, None] * b.dirs)
    np.testing.assert_allclose(mid[0], lon, atol=1e-9)
    np.testing.assert_allclose(mid[1], lat, atol=1e-9)


def test_slab_interval_matches_brute_force_on_a_10km_scene():
    """Spherical shells vs marching exact heights along oblique rays (curvature matters here)."""
    norm = _norm(extent=10_000.0, alt=(-500.0, 500.0), lat=-45.0)
    frame = norm.frame
    rng = np.random.default_rng(2)
    n = 64
    az = rng.uniform(0, 2 * np.pi, n)
    off = np.radians(rng.uniform(0, 60, n))
    d = -np.stack([np.sin(off) * np.sin(az), np.sin(off) * np.cos(az), np.cos(off)], -1)
    o = np.stack([rng.uniform(-3000, 3000, n), rng.uniform(-3000, 3000, n), np.full(n, 40_000.0)], -1)
    near, far, valid, floor = slab_interval(torch.from_numpy(o), torch.from_numpy(d), MOON.radius,
                                            norm.altitude)
    t = np.linspace(0, 120_000, 240_001)  # 0.5 m steps
    for k in range(0, n, 8):
        p = o[k] + t[:, None] * d[k]
        h = xyz_to_lonlat(frame.to_body(p))[2]
        inside = (h <= 500.0) & (h >= -500.0)
        first = np.argmax(inside)
        last = first + np.argmax(~inside[first:]) - 1
        assert valid[k] and floor[k]
        assert abs(float(near[k]) - t[first]) < 0.6 and abs(float(far[k]) - t[last]) < 0.6


def test_rays_parallel_to_the_slab():
    """Horizontal rays: inside the slab a finite segment bounded by the scene; above it none."""
    norm = _norm()
    o = np.array([[-1000.0, 0.0, 0.0], [-1000.0, 0.0, 45.0], [0.0, 0.0, -20.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = norm.normalize_rays_local(o, d)
    assert b.valid.tolist() == [True, False, True]
    assert not b.floor.any()  # they never see the ground
    length = (b.far - b.near) * norm.scale
    assert np.all(np.isfinite(length))
    assert length[0] == pytest.approx(700.0 * 1.04, rel=1e-6)  # the lateral bounds + 2 % each side
    assert length[2] == pytest.approx(700.0 * 1.04 / 2, rel=1e-6)  # from its origin at the centre on


def test_camera_inside_the_slab_never_samples_behind_itself():
    norm = _norm()
    b = norm.normalize_rays_local([[0.0, 0.0, 10.0]], [[0.0, 0.6, -0.8]])
    cam = (np.array([0.0, 0.0, 10.0]) - norm.centre) / norm.scale
    t_cam = float(np.dot(cam - b.origins[0], b.dirs[0]))
    assert b.valid[0] and b.near[0] == pytest.approx(t_cam, abs=1e-12)


def test_sun_direction_goes_through_the_same_rotation():
    norm = _norm(lat=-89.5, lon=120.0)
    frame = norm.frame
    sun = frame.direction(35.0, 0.5)  # azimuth 35 deg, elevation 0.5 deg
    s = norm.sun_to_normalized(sun[None, :])[0]
    assert math.degrees(math.asin(s[2])) == pytest.approx(0.5, abs=1e-9)
    assert math.degrees(math.atan2(s[0], s[1])) == pytest.approx(35.0, abs=1e-9)
    np.testing.assert_allclose(norm.sun_from_normalized(s[None, :])[0], sun, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(-300, 300), st.floats(-300, 300), st.floats(-80, 60), st.floats(-89.9, 89.9))
def test_heights_agree_with_geographic_conversion(e, n, h, lat):
    norm = _norm(lat=lat, lon=-170.0)
    frame = norm.frame
    lon_, lat_, _ = frame.local_to_lonlat([e, n, 0.0])
    p_local = frame.to_local(lonlat_to_xyz(lon_, lat_, h))
    got = norm.heights(norm.to_normalized(p_local))
    assert got == pytest.approx(h, abs=1e-7)


def test_dataset_rays_keep_ground_rays_and_scale_intensities(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    norm = SceneNormalization.from_dataset(ds)
    rays = dataset_rays(ds, norm, ds.split_indices("train"))
    assert rays.origins.dtype == torch.float32 and len(rays) > 0.5 * 3 * 24 * 24
    assert torch.all(rays.far > rays.near)
    assert np.percentile(rays.target.numpy(), 99.9) == pytest.approx(1.0, rel=1e-5)
    assert rays.sun.shape == (len(ds.images), 3)
    np.testing.assert_allclose(rays.sun.norm(dim=-1).numpy(), 1.0, atol=1e-6)
    sub = dataset_rays(ds, norm, [0], max_rays_per_image=50)
    assert len(sub) <= 50
    # what a thinned set stands for: the image's kept rays, estimated from its sample
    assert rays.population == len(rays)
    whole = len(dataset_rays(ds, norm, [0]))
    thinned = dataset_rays(ds, norm, [0], max_rays_per_image=300, seed=4)
    assert len(thinned) <= 300 and thinned.population == pytest.approx(whole, rel=0.08)


def test_bad_inputs_raise_package_errors():
    with pytest.raises(ConfigError, match="east range"):
        SceneNormalization(lon=0, lat=0, east=(5.0, -5.0), north=(-1, 1), altitude=(0, 1))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        _norm().normalize_rays_local(np.zeros((4, 2)), np.zeros((4, 2)))
    b = _norm().normalize_rays_local([[np.nan, 0, 0], [0, 0, 100]], [[0, 0, -1], [0, 0, 0]])
    assert not b.valid.any()  # NaN origins and zero directions are invalid, not errors


def test_round_trip_to_dict():
    norm = _norm(lat=-88.0)
    back = SceneNormalization.from_dict(norm.to_dict())
    assert back == norm
    np.testing.assert_array_equal(back.box[0], norm.box[0])


def test_pinhole_rays_see_the_scene_centre():
    norm = _norm()
    frame = norm.frame
    cam = PinholeCamera.look_at(frame.to_body([100.0, -50.0, 3000.0]), frame.to_body([0.0, 0.0, 0.0]),
                                width=9, height=9, fov_deg=5.0)
    b, shape = camera_rays(cam, norm)
    assert shape == (9, 9) and b.valid.all() and b.floor.all()
    centre = b.origins[40] + 0.5 * (b.near[40] + b.far[40]) * b.dirs[40]
    # the central pixel's ray passes through the frame origin (local 0, 0, 0)
    d = b.dirs[40]
    origin_n = norm.to_normalized(np.zeros(3))
    off = (origin_n - centre) - np.dot(origin_n - centre, d) * d
    assert np.linalg.norm(off) * norm.scale < 1e-6
    assert LocalFrame(3.0, 26.0).lat == 26.0
