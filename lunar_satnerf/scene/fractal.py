"""Fractional Brownian (fBm) surfaces by spectral synthesis.

A 2-D fBm surface with Hurst exponent ``H`` (0 < H < 1) has a radially symmetric power spectrum
``P(k) ~ k^-(2H + 2)``, so the height difference over a baseline ``L`` grows as ``L^H``
(Voss 1988; Rosenburg et al. 2011 measure H ~ 0.8-0.95 for the lunar surface at metre to
hundred-metre baselines). The field is synthesised on the FFT grid by giving each frequency a
complex Gaussian amplitude ``~ k^-(H + 1)``, dropping the mean (``k = 0``) and transforming back;
it is then scaled to the requested RMS.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fbm_surface"]


def fbm_surface(shape, spacing: float, hurst: float, rms: float, rng: np.random.Generator,
                min_wavelength: float | None = None) -> np.ndarray:
    """A zero-mean fBm field of the given RMS on a regular grid.

    Parameters
    ----------
    shape:
        ``(rows, cols)`` of the grid.
    spacing:
        Grid spacing, metres (sets the frequency axis; the result does not depend on it except
        through ``min_wavelength``).
    hurst:
        Hurst exponent in (0, 1); larger is smoother.
    rms:
        RMS of the returned field (same unit as the output, metres for heights).
    rng:
        The random generator (the caller's seeded stream).
    min_wavelength:
        Wavelengths shorter than this (metres) are removed, default two grid cells (Nyquist).

    Returns
    -------
    ``(rows, cols)`` float64 array with mean 0 and RMS ``rms`` (0 everywhere if ``rms == 0``).
    """
    rows, cols = (int(v) for v in shape)
    ky = np.fft.fftfreq(rows, d=spacing)
    kx = np.fft.rfftfreq(cols, d=spacing)
    k = np.hypot(ky[:, None], kx[None, :])
    kmax = 1.0 / (min_wavelength if min_wavelength is not None else 2.0 * spacing)
    amp = np.zeros_like(k)
    ok = (k > 0) & (k <= kmax)
    amp[ok] = k[ok] ** (-(hurst + 1.0))
    spec = amp * (rng.standard_normal(k.shape) + 1j * rng.standard_normal(k.shape))
    field = np.fft.irfft2(spec, s=(rows, cols))
    field -= field.mean()
    std = float(np.sqrt(np.mean(field * field)))
    if rms == 0.0 or std == 0.0:
        return np.zeros((rows, cols))
    return field * (rms / std)
