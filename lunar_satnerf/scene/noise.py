"""The detector: exposure, photon (shot) noise, read noise and ADC quantisation (``sensor_noise``).

A surface of radiance factor ``I/F`` delivers ``S = (I/F) k t`` electrons in an exposure ``t``
(``k`` = :attr:`~.spec.NoiseSpec.sensitivity_e_per_s`, electrons per second at I/F = 1). The
detector counts ``N ~ Poisson(S)`` electrons plus Gaussian read noise ``sigma_r``; the ADC
converts with a gain ``g = full_well / (2^bits - 1 - bias)`` electrons per DN, adds the
pedestal ``bias`` and rounds:

    ``DN = clip(round(N / g + bias + eps), 0, 2^bits - 1)``, ``eps ~ N(0, (sigma_r / g)^2)``,

stored as uint16. The calibration written to the manifest inverts the mean:
``I/F = scale DN + offset`` with ``scale = g / (k t)`` and ``offset = -bias scale``.

Exposure per view (:func:`choose_exposure`): ``"auto"`` puts the 99.5th percentile of the
noise-free I/F at ``fill`` of full well; ``"psr"`` (the long exposures LROC NAC and ShadowCam
take of permanently shadowed regions) puts the 99th percentile of the *shadowed* terrain at
``psr_fill``, so sunlit terrain saturates; a number is used as given. All are capped at
``max_exposure_s``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["choose_exposure", "apply_sensor_noise", "adc_gain"]


def adc_gain(noise) -> float:
    """Electrons per DN of a :class:`~.spec.NoiseSpec`."""
    return noise.full_well_e / (2 ** noise.bits - 1 - noise.bias_dn)


def choose_exposure(noise, mode, i_over_f: np.ndarray, shadowed: np.ndarray | None = None) -> float:
    """Exposure time (s) for a view: ``mode`` is ``"auto"``, ``"psr"`` or a number of seconds.

    ``i_over_f`` is the noise-free image, ``shadowed`` its mask of terrain in shadow.
    """
    if not isinstance(mode, str):
        return float(min(mode, noise.max_exposure_s))
    k = noise.sensitivity_e_per_s
    if mode == "psr" and shadowed is not None and shadowed.any():
        level = float(np.percentile(i_over_f[shadowed], 99.0))
        fill = noise.psr_fill
    else:
        level = float(np.percentile(i_over_f, 99.5))
        fill = noise.fill
    if mode == "psr" and (shadowed is None or not shadowed.any()):
        return float(noise.max_exposure_s)
    if level <= 0.0:
        return float(noise.max_exposure_s)
    return float(min(fill * noise.full_well_e / (k * level), noise.max_exposure_s))


def apply_sensor_noise(noise, i_over_f: np.ndarray, exposure_s: float, rng: np.random.Generator):
    """Simulate the detector: returns ``(dn uint16 (H, W), scale, offset)`` (see the module doc)."""
    k = noise.sensitivity_e_per_s
    gain = adc_gain(noise)
    signal = np.maximum(np.asarray(i_over_f, dtype=np.float64), 0.0) * (k * exposure_s)
    electrons = rng.poisson(np.minimum(signal, 1e12)).astype(np.float64)
    read = rng.normal(0.0, noise.read_noise_e, signal.shape) if noise.read_noise_e > 0 else 0.0
    dn = np.rint((electrons + read) / gain + noise.bias_dn)
    dn = np.clip(dn, 0, 2 ** noise.bits - 1).astype(np.uint16)
    scale = gain / (k * exposure_s)
    return dn, float(scale), float(-noise.bias_dn * scale)
