"""The uncertainty layer's scale from held-out altimetry: the quantile rule and its hard cases,
and the surface model's layer scaled on a dataset that holds out a LOLA track."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lunar_satnerf.errors import ConfigError
from lunar_satnerf.surface.calibration import ONE_SIGMA_SHARE, calibration_scale


def test_the_one_sigma_share_is_the_normal_distributions():
    assert ONE_SIGMA_SHARE == pytest.approx(0.682689492137, abs=1e-12)


def test_a_layer_three_times_too_small_is_scaled_by_three():
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.5, 5.0, 20000)
    resid = 3.0 * sigma * rng.standard_normal(sigma.size)
    cal = calibration_scale(resid, sigma, 0.0)
    assert cal.determined and cal.reason is None
    assert cal.scale == pytest.approx(3.0, rel=0.03)           # 20000 draws: the quantile to ~1 %
    assert cal.share_before == pytest.approx(math.erf(1 / 3 / math.sqrt(2)), abs=0.01)
    assert cal.share_after == pytest.approx(ONE_SIGMA_SHARE, abs=1e-3)


def test_the_shots_own_error_is_taken_out_in_quadrature():
    """Residuals of variance (2 sigma)^2 + 4^2 with the 4 m declared as the shots' error: the
    layer needs a factor 2, not the larger one that ignoring the shots' error would give."""
    rng = np.random.default_rng(1)
    sigma = np.full(20000, 3.0)
    resid = np.hypot(2.0 * sigma, 4.0) * rng.standard_normal(sigma.size)
    with_noise = calibration_scale(resid, sigma, 4.0)
    without = calibration_scale(resid, sigma, 0.0)
    assert with_noise.scale == pytest.approx(2.0, rel=0.03)
    assert without.scale == pytest.approx(math.hypot(6.0, 4.0) / 3.0, rel=0.03)


def test_a_shot_kilometres_off_moves_the_scale_by_one_shots_weight():
    rng = np.random.default_rng(2)
    sigma = np.ones(400)
    resid = 2.0 * rng.standard_normal(400)
    base = calibration_scale(resid, sigma, 0.0).scale
    resid[7] = 5000.0
    off = calibration_scale(resid, sigma, 0.0).scale
    assert np.isfinite(off) and abs(off - base) < 0.05 * base


def test_non_finite_and_zero_sigmas_are_left_out():
    rng = np.random.default_rng(3)
    sigma = np.ones(100)
    resid = 2.0 * rng.standard_normal(100)
    ref = calibration_scale(resid, sigma, 0.0)
    r2 = np.r_[resid, np.nan, 1.0, 3.0, np.inf]
    s2 = np.r_[sigma, 1.0, 0.0, np.nan, 1.0]
    cal = calibration_scale(r2, s2, 0.0)
    assert cal.n == 100 and cal.scale == pytest.approx(ref.scale, rel=1e-12)


def test_too_few_shots_leave_the_layer_as_it_is():
    cal = calibration_scale(np.ones(29), np.ones(29), 0.0)
    assert not cal.determined and cal.scale == 1.0 and cal.n == 29 and "fewer than the 30" in cal.reason


def test_shots_whose_own_error_covers_the_residuals_leave_the_layer_as_it_is():
    rng = np.random.default_rng(4)
    resid = 0.5 * rng.standard_normal(200)
    cal = calibration_scale(resid, np.ones(200), 1.0)
    assert not cal.determined and cal.scale == 1.0 and "own errors" in cal.reason


def test_a_layer_of_vanishing_sigma_reaches_the_cap_and_says_so():
    cal = calibration_scale(np.full(50, 10.0), np.full(50, 1e-9), 0.0)
    assert cal.determined and cal.scale == pytest.approx(1e4) and "cap" in cal.reason


def test_bad_arguments_are_refused():
    with pytest.raises(ConfigError, match="differ in length"):
        calibration_scale(np.ones(40), np.ones(39), 0.0)
    with pytest.raises(ConfigError, match="target share"):
        calibration_scale(np.ones(40), np.ones(40), 0.0, target=1.0)


@settings(max_examples=40, deadline=None)
@given(c=st.floats(0.01, 100.0), seed=st.integers(0, 2 ** 16))
def test_scaling_the_residuals_scales_the_factor(c, seed):
    """Without shot noise the rule is scale-free: residuals c times larger need c times the factor."""
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(0.1, 2.0, 300)
    resid = sigma * rng.standard_normal(300) * 3.0
    a = calibration_scale(resid, sigma, 0.0)
    b = calibration_scale(c * resid, sigma, 0.0)
    assert b.scale == pytest.approx(c * a.scale, rel=1e-9)


# ---- the surface model's layer ----------------------------------------------------------


@pytest.fixture(scope="module")
def holdout_scene(tmp_path_factory):
    """The tiny synthetic scene with LOLA-like shots on 4 tracks of 40, one of them held out."""
    from lunar_satnerf.dataset import load_dataset, write_manifest
    from tests.lunar_satnerf.synthetic import make_dataset, terrain, write_shots

    root = make_dataset(tmp_path_factory.mktemp("calib") / "ds", size=32, views=3, test_views=1)
    rng = np.random.default_rng(0)
    track = np.repeat(np.arange(4), 40)
    e = -40.0 + 25.0 * track + rng.uniform(-3, 3, track.size)
    n = np.tile(np.linspace(-42, 42, 40), 4)
    write_shots(root, e, n, terrain(e, n, 100.0, 12.0), track=track)
    ds = load_dataset(root)
    from lunar_satnerf.dataset import absolute_manifest

    m = absolute_manifest(ds)
    m["altimetry_holdout"] = {"tracks": {m["altimetry"][0]: [2]}, "every": 4, "seed": 0}
    write_manifest(root, m)
    return root


@pytest.fixture(scope="module")
def holdout_field(holdout_scene):
    from lunar_satnerf import train_field

    return train_field(holdout_scene, model="surface", iters=120, progress=False, anchors=("lola",),
                       batch_rays=256, surface_samples=6, march_steps=16, horizon_steps=24, ambient_cells=8)


@pytest.mark.usefixtures("one_thread")
def test_the_layer_is_scaled_on_the_held_out_track(holdout_field):
    from lunar_satnerf.surface.products import uncertainty_layer

    raw = uncertainty_layer(holdout_field, max_rays=2048, calibrate=False)
    cal = uncertainty_layer(holdout_field, max_rays=2048)
    info = cal.calibration
    assert not raw.calibration["determined"] and raw.calibration["scale"] == 1.0
    assert info["determined"] and info["n_shots"] == 40, info
    assert abs(info["within_1sigma_after"] - ONE_SIGMA_SHARE) <= 1.0 / 40 + 1e-12, info
    ok = np.isfinite(raw.sigma)
    assert ok.all()
    np.testing.assert_allclose(cal.sigma[ok], info["scale"] * raw.sigma[ok], rtol=1e-12)


@pytest.mark.usefixtures("one_thread")
def test_without_a_holdout_the_layer_says_it_is_uncalibrated(tmp_path):
    from lunar_satnerf import train_field
    from lunar_satnerf.surface.products import uncertainty_layer
    from tests.lunar_satnerf.synthetic import make_dataset

    root = make_dataset(tmp_path / "ds", size=24, views=2)
    f = train_field(root, model="surface", iters=8, progress=False, batch_rays=128, surface_samples=4,
                    march_steps=8, horizon_steps=8, ambient_cells=4)
    layer = uncertainty_layer(f, max_rays=512, samples=8)
    assert layer.calibration["scale"] == 1.0 and not layer.calibration["determined"]
    assert "holds out no altimetry" in layer.calibration["reason"]
    prods = f.ortho_products()
    assert prods.uncertainty_calibration == layer.calibration
