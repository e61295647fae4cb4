"""The detector: exposure choice, shot and read noise, 12-bit quantisation, calibration; the PSF."""

from __future__ import annotations

import numpy as np
import pytest

from lunar_satnerf.scene.noise import adc_gain, apply_sensor_noise, choose_exposure
from lunar_satnerf.scene.psf import apply_psf
from lunar_satnerf.scene.spec import NoiseSpec


def test_auto_and_psr_exposures():
    ns = NoiseSpec()
    rng = np.random.default_rng(0)
    img = rng.uniform(0.02, 0.1, (64, 64))
    t = choose_exposure(ns, "auto", img)
    assert np.percentile(img, 99.5) * ns.sensitivity_e_per_s * t == pytest.approx(ns.fill * ns.full_well_e)
    shadow = np.zeros(img.shape, bool)
    shadow[:10] = True
    img[shadow] = 1e-4
    t_psr = choose_exposure(ns, "psr", img, shadow)
    assert t_psr > 50 * t or t_psr == ns.max_exposure_s
    assert choose_exposure(ns, 0.003, img) == 0.003
    assert choose_exposure(ns, "auto", np.zeros((4, 4))) == ns.max_exposure_s


def test_calibrated_mean_and_noise_levels():
    ns = NoiseSpec()
    img = np.full((200, 200), 0.08)
    t = choose_exposure(ns, "auto", img)
    dn, scale, offset = apply_sensor_noise(ns, img, t, np.random.default_rng(1))
    assert dn.dtype == np.uint16 and dn.max() <= 4095
    i_f = dn * scale + offset
    assert i_f.mean() == pytest.approx(0.08, rel=2e-3)
    # shot noise dominates: sigma_e = sqrt(S + read^2)
    s_e = 0.08 * ns.sensitivity_e_per_s * t
    want = np.sqrt(s_e + ns.read_noise_e ** 2) * scale / adc_gain(ns)
    assert i_f.std() == pytest.approx(want, rel=0.05)


def test_dark_pixels_are_the_noise_floor_and_bright_ones_saturate():
    ns = NoiseSpec()
    dark = np.zeros((100, 100))
    dn, scale, offset = apply_sensor_noise(ns, dark, 0.01, np.random.default_rng(2))
    assert dn.mean() == pytest.approx(ns.bias_dn, abs=0.05)
    assert dn.std() == pytest.approx(np.hypot(ns.read_noise_e / adc_gain(ns), 1 / np.sqrt(12)), rel=0.1)
    bright = np.full((10, 10), 10.0)
    dn, _, _ = apply_sensor_noise(ns, bright, 0.1, np.random.default_rng(3))
    assert np.all(dn == 4095)


def test_psf_blurs_but_keeps_the_mean():
    img = np.zeros((32, 32))
    img[16, 16] = 1.0
    out = apply_psf(img, 1.0)
    assert out.sum() == pytest.approx(1.0)
    assert out.max() == pytest.approx(1.0 / (2 * np.pi), rel=0.05)
