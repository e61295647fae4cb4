"""Cast shadows with a finite solar disc: hard geometry, penumbra, agreement with brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunar_satnerf.scene.shadows import ShadowCaster, disc_fraction
from lunar_satnerf.scene.terrain import HeightField

R_SUN = math.radians(0.265)


def _sun(el_deg, az_deg):
    el, az = math.radians(el_deg), math.radians(az_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def _wall(height=20.0, n=301, dx=1.0):
    """Flat ground with a north-south ridge (a smooth wall) at east = 0, sun from the east."""
    e0 = -0.5 * (n - 1) * dx
    ee, nn = np.meshgrid(e0 + dx * np.arange(n), e0 + dx * np.arange(n))
    h = height * np.exp(-0.5 * (ee / 2.0) ** 2)
    return HeightField(h, e0, e0, dx)


def test_disc_fraction_limits_and_symmetry():
    x = np.linspace(-2, 2, 41) * R_SUN
    f = disc_fraction(x, R_SUN)
    assert f[0] == 1.0 and f[-1] == 0.0
    np.testing.assert_allclose(f + f[::-1], 1.0, atol=1e-12)
    assert np.all(np.diff(f) <= 0.0)


def test_ridge_shadow_geometry_and_penumbra():
    hf = _wall()
    sc = ShadowCaster(hf)
    el = 10.0
    # points west of the ridge (sun in the east): shadow length ~ H / tan(el) = 113 m
    e = -np.array([10.0, 60.0, 100.0, 130.0, 160.0])
    pts = hf.surface_points(e, np.zeros_like(e))
    v = sc.visibility(pts, _sun(el, 90.0))
    assert v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0
    assert v[4] == 1.0
    # the penumbra: where the ridge top is seen within a solar radius of the Sun's centre
    x = np.linspace(-125.0, -100.0, 400)
    pts = hf.surface_points(x, np.zeros_like(x))
    vis = sc.visibility(pts, _sun(el, 90.0))
    assert vis.min() == 0.0 and vis.max() == 1.0
    pen = x[(vis > 0.02) & (vis < 0.98)]
    want = 20.0 / math.tan(math.radians(el - 0.265)) - 20.0 / math.tan(math.radians(el + 0.265))
    assert (pen.max() - pen.min()) == pytest.approx(want, rel=0.25)
    # hard shadows (a point Sun) have no penumbra
    hard = sc.visibility(pts, _sun(el, 90.0), disc_deg=0.0)
    assert set(np.unique(hard)) <= {0.0, 1.0}


def test_agrees_with_a_brute_force_march():
    rng = np.random.default_rng(3)
    n, dx = 121, 1.0
    e0 = -60.0
    h = np.zeros((n, n))
    from lunar_satnerf.scene.craters import add_craters, sample_population

    add_craters(h, e0, e0, dx, sample_population(rng, 25, (-60, 60), (-60, 60), 6, 40, 2.0, 0.2, 0.036))
    hf = HeightField(h, e0, e0, dx)
    sc = ShadowCaster(hf)
    s = _sun(8.0, 40.0)
    e, nn = rng.uniform(-50, 50, (2, 300))
    pts = hf.surface_points(e, nn)
    normals = hf.normals(pts)
    v = sc.visibility(pts, s, normals=normals)
    # brute force: dense cubic samples every 5 cm
    cos_el, sin_el = math.cos(math.radians(8.0)), math.sin(math.radians(8.0))
    dmax = -np.arcsin(np.clip(normals @ s, -1, 1))
    for x in np.arange(0.25, 180.0, 0.05):
        q = pts + x * s
        ok = hf.contains(q[:, 0], q[:, 1])
        if not ok.any():
            break
        gap = hf.up(q[:, 0], q[:, 1]) - q[:, 2]
        dmax = np.where(ok, np.maximum(dmax, np.arctan2(gap * cos_el, x + gap * sin_el)), dmax)
    want = disc_fraction(dmax, R_SUN)
    err = np.abs(v - want)
    assert err.mean() < 0.01 and np.quantile(err, 0.98) < 0.1


def test_grazing_sun_on_flat_ground_is_lit_and_finite():
    """0.5 deg sun over flat ground: the Sun is fully up (its disc is 0.265 deg in radius)."""
    hf = HeightField(np.zeros((81, 81)), -400.0, -400.0, 10.0)
    sc = ShadowCaster(hf)
    pts = hf.surface_points(np.linspace(-300, 300, 7), np.zeros(7))
    v = sc.visibility(pts, _sun(0.5, 10.0), normals=hf.normals(pts))
    assert np.all(np.isfinite(v)) and np.all(v == 1.0)
    # at 0.1 deg the lower part of the disc is below the local horizontal plane
    v = sc.visibility(pts, _sun(0.1, 10.0), normals=hf.normals(pts))
    assert np.all((v > 0.6) & (v < 0.9))
