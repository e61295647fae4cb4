"""Photometric functions: hand-worked values, numpy/torch agreement, NaN-free gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lunar_satnerf import photometry as ph
from lunar_satnerf.errors import ConfigError
from tests.conftest import TOLERANCES

TOL64 = TOLERANCES[np.float64]


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_model_names():
    assert ph.REFLECTANCE_MODELS == ("lambert", "lommel-seeliger", "lunar-lambert", "hapke")
    for m in ph.REFLECTANCE_MODELS:
        assert ph.check_model(m) == m
    with pytest.raises(ConfigError, match="lunar-lambert"):
        ph.reflectance("lunar_lambert", 0.5, 0.5, 10.0)
    with pytest.raises(ConfigError, match="no parameters"):
        ph.reflectance("lambert", 0.5, 0.5, 10.0, w=0.3)


def test_mcewen_polynomial_hand_values():
    # L(0) = 1, L(30) = 1 - 0.57 + 0.2178 - 0.03942, L(60) = 0.41584
    np.testing.assert_allclose(ph.mcewen_L(0.0), 1.0, **TOL64)
    np.testing.assert_allclose(ph.mcewen_L(30.0), 1 - 0.57 + 0.2178 - 0.03942, **TOL64)
    np.testing.assert_allclose(ph.mcewen_L(60.0), 0.41584, **TOL64)
    # clamped to [0, 1] beyond the polynomial's range
    assert float(ph.mcewen_L(150.0)) == 0.0


def test_lunar_lambert_limits_and_hand_value():
    mu0, mu, a = 0.8, 0.6, 30.0
    L = 1 - 0.57 + 0.2178 - 0.03942
    want = 2 * L * mu0 / (mu0 + mu) + (1 - L) * mu0
    np.testing.assert_allclose(ph.lunar_lambert(mu0, mu, a), want, **TOL64)
    # L = 1: Lommel-Seeliger; L = 0: Lambert
    np.testing.assert_allclose(ph.lunar_lambert(mu0, mu, a, L=1.0), ph.lommel_seeliger(mu0, mu), **TOL64)
    np.testing.assert_allclose(ph.lunar_lambert(mu0, mu, a, L=0.0), ph.lambert(mu0), **TOL64)
    # normalisation R(1, 1, 0) = 1 for the three simple models
    for m in ("lambert", "lommel-seeliger", "lunar-lambert"):
        np.testing.assert_allclose(ph.reflectance(m, 1.0, 1.0, 0.0), 1.0, **TOL64)


def test_no_light_below_horizon():
    mu0 = np.array([-0.3, 0.0, 0.0])
    mu = np.array([0.5, 0.5, 0.0])
    for m in ph.REFLECTANCE_MODELS:
        r = ph.reflectance(m, mu0, mu, np.array([40.0, 40.0, 90.0]))
        assert np.all(np.isfinite(r)) and np.all(r == 0.0), m


def test_hapke_hand_value():
    # mu0 = mu = 1, g = 0: P = (1-c)(1-b^2)/(1+b)^3 + c(1-b^2)/(1-b)^3, B = B0, H(1) = 3/(1+2 sqrt(1-w))
    w, b, c, B0 = 0.68, 0.17, 0.62, 0.52
    P = (1 - c) * (1 - b * b) / (1 + b) ** 3 + c * (1 - b * b) / (1 - b) ** 3
    H = 3.0 / (1.0 + 2.0 * math.sqrt(1 - w))
    want = w / 4 * 0.5 * ((1 + B0) * P + H * H - 1)
    np.testing.assert_allclose(ph.hapke(1.0, 1.0, 0.0), want, **TOL64)
    # the opposition surge halves at tan(g/2) = h
    g = math.degrees(2 * math.atan(0.52))
    P_g = ((1 - c) * (1 - b * b) / (1 + 2 * b * math.cos(math.radians(g)) + b * b) ** 1.5
           + c * (1 - b * b) / (1 - 2 * b * math.cos(math.radians(g)) + b * b) ** 1.5)
    want_g = w / 4 * 0.5 * ((1 + B0 / 2) * P_g + H * H - 1)
    np.testing.assert_allclose(ph.hapke(1.0, 1.0, g), want_g, **TOL64)
    # a realistic lunar I/F at 30 deg incidence, nadir view
    r = float(ph.hapke(math.cos(math.radians(30)), 1.0, 30.0))
    assert 0.05 < r < 0.4


def test_photometric_angles_hand_worked():
    n = np.array([0.0, 0.0, 1.0])
    s = _unit([1.0, 0.0, 1.0])          # 45 deg incidence
    v = _unit([0.0, 1.0, math.sqrt(3)])  # 30 deg emission
    mu0, mu, a = ph.photometric_angles(n, s, v)
    np.testing.assert_allclose(mu0, math.cos(math.radians(45)), **TOL64)
    np.testing.assert_allclose(mu, math.cos(math.radians(30)), **TOL64)
    np.testing.assert_allclose(a, math.degrees(math.acos(float(s @ v))), atol=1e-9)
    # zero phase is exact, 180 deg too
    assert float(ph.photometric_angles(n, s, s)[2]) == 0.0
    np.testing.assert_allclose(ph.photometric_angles(n, s, -s)[2], 180.0, atol=1e-12)


def test_numpy_and_torch_agree_and_keep_dtype():
    rng = np.random.default_rng(3)
    n = _unit(rng.normal(size=(50, 3)) + [0, 0, 3])
    s = _unit(rng.normal(size=(50, 3)) + [0, 0, 2])
    v = _unit(rng.normal(size=(50, 3)) + [0, 0, 2])
    mu0, mu, a = ph.photometric_angles(n, s, v)
    tmu0, tmu, ta = ph.photometric_angles(torch.from_numpy(n), torch.from_numpy(s), torch.from_numpy(v))
    assert tmu0.dtype == torch.float64 and isinstance(mu0, np.ndarray)
    np.testing.assert_allclose(ta.numpy(), a, atol=1e-10)
    for m in ph.REFLECTANCE_MODELS:
        r_np = ph.reflectance(m, mu0, mu, a)
        r_t = ph.reflectance(m, tmu0, tmu, ta)
        assert r_t.dtype == torch.float64
        np.testing.assert_allclose(r_t.numpy(), r_np, **TOL64)
    # float32 stays float32 in both backends
    r32 = ph.lunar_lambert(mu0.astype(np.float32), mu.astype(np.float32), a.astype(np.float32))
    assert r32.dtype == np.float32
    rt32 = ph.hapke(torch.tensor([0.5], dtype=torch.float32), 0.7, 20.0)
    assert rt32.dtype == torch.float32


@pytest.mark.parametrize("model", ph.REFLECTANCE_MODELS)
def test_gradients_are_finite_at_the_edges(model):
    # mu0 = 0, mu = 0, mu0 = mu = 0, grazing, zero phase
    n = torch.tensor([[0.0, 0.0, 1.0]] * 5, dtype=torch.float64, requires_grad=True)
    s = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.9999, 0.0, 0.01414],
                      [0.0, 0.6, 0.8]], dtype=torch.float64, requires_grad=True)
    v = torch.tensor([[0.0, 0.6, 0.8], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.6, 0.8],
                      [0.0, 0.6, 0.8]], dtype=torch.float64, requires_grad=True)
    mu0, mu, a = ph.photometric_angles(n, s, v)
    r = ph.reflectance(model, mu0, mu, a)
    r.sum().backward()
    for t in (n, s) if model == "lambert" else (n, s, v):  # Lambert does not depend on the view
        assert torch.all(torch.isfinite(t.grad)), (model, t.grad)
    assert torch.all(torch.isfinite(r))


@pytest.mark.parametrize("model", ph.REFLECTANCE_MODELS)
def test_gradcheck_float64(model):
    mu0 = torch.tensor([0.3, 0.7, 0.95], dtype=torch.float64, requires_grad=True)
    mu = torch.tensor([0.9, 0.5, 0.2], dtype=torch.float64, requires_grad=True)
    a = torch.tensor([15.0, 40.0, 70.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y, z: ph.reflectance(model, x, y, z), (mu0, mu, a))


def test_phase_gradient_at_zero_phase_is_finite():
    s = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64, requires_grad=True)
    v = s.detach().clone().requires_grad_(True)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    _, _, a = ph.photometric_angles(n, s, v)
    a.backward()
    assert float(a.detach()) == 0.0
    assert torch.all(torch.isfinite(s.grad)) and torch.all(torch.isfinite(v.grad))


# ---- the learned photometric function ---------------------------------------------------------


def test_learned_family_holds_the_named_models():
    """theta = 0 is McEwen's lunar-Lambert; an L offset clipped to 1 or 0 gives Lommel-Seeliger or
    Lambert, at every phase; the phase factor is 1 at the reference phase."""
    mu0, mu = np.array([0.9, 0.3, 0.6]), np.array([0.8, 0.95, 0.4])
    alpha = np.array([20.0, 60.0, 95.0])
    fam = ph.LunarLambertFamily(np.zeros(3), 40.0)
    np.testing.assert_allclose(fam(mu0, mu, alpha), ph.lunar_lambert(mu0, mu, alpha), **TOL64)
    ls = ph.LunarLambertFamily(np.array([2.0, 0.0, 0.0]), 40.0)
    np.testing.assert_allclose(ls(mu0, mu, alpha), ph.lommel_seeliger(mu0, mu, alpha), **TOL64)
    lam = ph.LunarLambertFamily(np.array([-2.0, 0.0, 0.0]), 40.0)
    np.testing.assert_allclose(lam(mu0, mu, alpha), ph.lambert(mu0, mu, alpha), **TOL64)
    tilt = ph.LunarLambertFamily(np.array([0.0, 0.0, -0.6]), 40.0)
    np.testing.assert_allclose(tilt(0.7, 0.8, 40.0), ph.lunar_lambert(0.7, 0.8, 40.0), **TOL64)
    np.testing.assert_allclose(tilt(0.7, 0.8, 100.0), np.exp(-0.6) * ph.lunar_lambert(0.7, 0.8, 100.0), **TOL64)


def test_learned_family_gradients_reach_its_parameters():
    theta = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64, requires_grad=True)
    fam = ph.LunarLambertFamily(theta, 35.0)
    mu0 = torch.tensor([0.9, 0.4], dtype=torch.float64)
    mu = torch.tensor([0.7, 0.99], dtype=torch.float64)
    alpha = torch.tensor([10.0, 70.0], dtype=torch.float64)
    fam(mu0, mu, alpha).sum().backward()
    assert torch.isfinite(theta.grad).all() and (theta.grad.abs() > 0).all()
    assert torch.autograd.gradcheck(lambda t: ph.LunarLambertFamily(t, 35.0)(mu0, mu, alpha), (theta.detach()
                                                                                                .requires_grad_(),))


def test_hapke_phase_prior_is_the_slope_of_the_ratio():
    """The phase-slope prior is d ln(R_hapke / R_lunar-lambert) / d alpha (per 60 deg) at the
    mirror geometry: checked against a wide finite difference of the two functions."""
    def ratio(a):
        m = math.cos(math.radians(a / 2))
        return math.log(float(ph.hapke(m, m, a)) / float(ph.lunar_lambert(m, m, a)))

    for a in (30.0, 60.0):
        slope = (ratio(a + 1.0) - ratio(a - 1.0)) / 2.0 * 60.0
        assert abs(ph.hapke_phase_slope(a) - slope) < 0.02
