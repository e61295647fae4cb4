"""Robust error statistics of a DEM against a reference (errors = DEM minus reference, metres).

The keys follow the usual DEM-assessment practice (Höhle & Höhle 2009, "Accuracy assessment of
digital elevation models by means of robust statistical methods"):

========  ===================================================================================
``n``      number of errors used
``mean``   mean error (the bias)
``median`` median error (robust bias)
``std``    sample standard deviation (``ddof = 1``; 0 for a single value)
``rmse``   root mean square error ``sqrt(mean(e^2))``
``mae``    mean absolute error
``nmad``   normalised median absolute deviation ``1.4826 median(|e - median(e)|)``, the
           standard deviation of a normal distribution robust to outliers
``le90``   90th percentile of ``|e|`` (the linear error at 90 % confidence)
``max``    largest absolute error ``max(|e|)``
========  ===================================================================================
"""

from __future__ import annotations

import numpy as np

from .errors import DEMError

__all__ = ["error_stats", "STAT_KEYS", "NMAD_SCALE"]

#: the statistics every comparison reports, in this order
STAT_KEYS = ("n", "mean", "median", "std", "rmse", "mae", "nmad", "le90", "max")

#: 1 / Phi^-1(3/4): makes the median absolute deviation a standard deviation for normal errors
NMAD_SCALE = 1.4826


def error_stats(errors) -> dict:
    """Statistics of the finite values of ``errors`` (any shape; NaN are ignored).

    Returns a dict with the :data:`STAT_KEYS` (floats, ``n`` an int). Raises
    :class:`~dem.errors.DEMError` when no finite error remains.

    >>> s = error_stats([1.0, -1.0, 2.0, np.nan])
    >>> s["n"], s["mean"], s["median"], s["max"]
    (3, 0.6666666666666666, 1.0, 2.0)
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise DEMError("no valid error values to summarise: the DEM and the reference do not overlap on valid data")
    med = float(np.median(e))
    a = np.abs(e)
    return {
        "n": int(e.size),
        "mean": float(np.mean(e)),
        "median": med,
        "std": float(np.std(e, ddof=1)) if e.size > 1 else 0.0,
        "rmse": float(np.sqrt(np.mean(e * e))),
        "mae": float(np.mean(a)),
        "nmad": float(NMAD_SCALE * np.median(np.abs(e - med))),
        "le90": float(np.percentile(a, 90.0)),
        "max": float(np.max(a)),
    }
