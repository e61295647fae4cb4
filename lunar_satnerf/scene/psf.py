"""The optics' point-spread function (``psf_blur``): a Gaussian of ``sigma_px`` pixels.

Applied to the noise-free I/F image before the detector, as a real camera blurs before it
counts photons. The image edge is extended by its nearest values (``mode="nearest"``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["apply_psf"]


def apply_psf(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Blur ``(H, W)`` ``image`` with a Gaussian PSF (standard deviation ``sigma_px`` pixels).

    The kernel is normalised, so a uniform image is unchanged.

    >>> import numpy as np
    >>> round(float(apply_psf(np.full((8, 8), 0.1), 1.0).max()), 12)
    0.1
    """
    return ndimage.gaussian_filter(np.asarray(image, dtype=np.float64), float(sigma_px), mode="nearest")
