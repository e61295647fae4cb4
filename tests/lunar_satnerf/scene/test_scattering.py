"""One-bounce secondary illumination: light reaches a floor no direct light reaches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunar_satnerf.scene.albedo import AlbedoMap
from lunar_satnerf.scene.craters import crater_profile
from lunar_satnerf.scene.scattering import FormFactors
from lunar_satnerf.scene.shadows import ShadowCaster
from lunar_satnerf.scene.terrain import TerrainHeights


def _sun(el_deg, az_deg):
    el, az = math.radians(el_deg), math.radians(az_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@pytest.fixture(scope="module")
def crater():
    n, dx = 121, 10.0
    e0 = -600.0
    ee, nn = np.meshgrid(e0 + dx * np.arange(n), e0 + dx * np.arange(n))
    hf = TerrainHeights(crater_profile(np.hypot(ee, nn) / 300.0, 600.0), e0, e0, dx)
    alb = AlbedoMap(np.full(hf.shape, 0.12), e0, e0, dx)
    return hf, alb, FormFactors(hf, alb, patches=24, azimuths=32), ShadowCaster(hf)


def test_flat_ground_exchanges_nothing():
    hf = TerrainHeights(np.zeros((41, 41)), -200.0, -200.0, 10.0)
    ff = FormFactors(hf, AlbedoMap(np.full(hf.shape, 0.12), -200.0, -200.0, 10.0), patches=10)
    e = ff.irradiance(_sun(30.0, 90.0), "lambert", {})
    # on the sphere, patches see each other only at grazing angles below 1e-4 of the sky
    assert np.all(e >= 0.0) and e.max() < 1e-5


def test_form_factors_are_reciprocal_and_bounded(crater):
    _, _, ff, _ = crater
    A = ff.area
    lhs = A[:, None] * ff.form
    # A_i F_ij = A_j F_ji up to the disc regularisation of unequal areas
    np.testing.assert_allclose(lhs, lhs.T, rtol=0.2, atol=1e-9 * lhs.max())
    assert (ff.form >= 0).all()
    # nothing sees more than the hemisphere
    assert ff.form.sum(axis=1).max() < 1.0


def test_shadowed_floor_is_lit_by_the_walls(crater):
    hf, alb, ff, sc = crater
    s = _sun(3.0, 90.0)
    floor = hf.surface_points(np.array([0.0, -40.0, 30.0]), np.array([0.0, 20.0, -35.0]))
    # no direct light reaches the floor at a 3 deg Sun
    assert np.all(sc.visibility(floor, s, normals=hf.normals(floor)) == 0.0)
    e = ff.irradiance(s, "lunar-lambert", {}, lambda p, n: sc.visibility(p, s, normals=n))
    e_floor = ff.sample(e, floor[:, 0], floor[:, 1])
    assert np.all(np.isfinite(e_floor)) and np.all(e_floor > 1e-4)
    # the sunlit wall faces the Sun at ~40 deg; the floor sees it over a fraction of its sky,
    # so the scattered light is a small fraction of the direct light on the wall
    assert e_floor.max() < 0.05
    # with the Sun below the horizon there is nothing to scatter
    s_down = _sun(-5.0, 90.0)
    e_none = ff.irradiance(s_down, "lunar-lambert", {}, lambda p, n: sc.visibility(p, s_down, normals=n))
    assert np.all(e_none == 0.0)


def test_more_bounces_add_ever_less_light(crater):
    """Bounce k + 1 is F (a R(1,1,0) E^(k)): two routes (the loop and the explicit matrix series)
    agree; each bounce adds light everywhere, less than the one before."""
    from lunar_satnerf.scene.scattering import multiple_bounces

    hf, alb, ff, sc = crater
    s = _sun(3.0, 90.0)

    def vis(p, n):
        return sc.visibility(p, s, normals=n)

    e = [ff.irradiance(s, "lunar-lambert", {}, vis, bounces=k) for k in (1, 2, 3)]
    gain2, gain3 = e[1] - e[0], e[2] - e[1]
    assert np.all(gain2 >= 0.0) and np.all(gain3 >= 0.0)
    floor = hf.surface_points(np.array([0.0, -40.0, 30.0]), np.array([0.0, 20.0, -35.0]))
    g2, g3 = (ff.sample(g, floor[:, 0], floor[:, 1]) for g in (gain2, gain3))
    assert np.all(g2 > 0.0) and np.all(g3 < g2)
    assert gain3.sum() < 0.5 * gain2.sum()
    f = ff.form.astype(np.float64)
    response = ff.albedo * 1.0                  # R(1, 1, 0) = 1 for lunar-Lambert
    step = f * response[None, :]
    e1 = e[0].ravel()
    np.testing.assert_allclose(e[2].ravel(), e1 + step @ e1 + step @ step @ e1, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(multiple_bounces(f, response, e1, 1), 0.0)


def test_bounces_is_a_validated_spec_field():
    from lunar_satnerf.errors import SceneSpecError
    from lunar_satnerf.scene import preset, with_overrides

    spec = with_overrides(preset("polar"), scattering__bounces=3)
    assert spec.scattering.bounces == 3 and preset("polar").scattering.bounces == 1
    for bad in (0, 21):
        with pytest.raises(SceneSpecError, match=r"scattering\.bounces: must lie in \[1, 20\]"):
            with_overrides(preset("polar"), scattering__bounces=bad)
    with pytest.raises(SceneSpecError, match=r"scattering\.bounces: must be an integer"):
        with_overrides(preset("polar"), scattering__bounces=1.5)
