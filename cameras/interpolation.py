"""Interpolation of sampled spacecraft states: Lagrange polynomials as the USGS CSM line scanner.

A line-scan camera description samples the sensor position, velocity and attitude at a uniform
time step ``dt`` from ``t0``; the camera model needs them at every exposure time in between.

Positions and velocities
    are interpolated exactly as the USGS CSM line-scanner model (``usgscsm``,
    ``lagrangeInterp`` in ``src/Utilities.cpp``) does: with ``s = (t - t0) / dt``, interval
    ``i = clip(floor(s), 0, n - 2)`` and ``tau = s - i``, the value is the Lagrange polynomial
    through the samples ``i - o/2 + 1 ... i + o/2`` evaluated at ``tau``. The order ``o`` is 8
    where that many samples exist around the interval and drops to 6, 4 and finally 2 (linear)
    in the first and last intervals; outside ``[t0, t0 + (n - 1) dt]`` the end polynomial is
    extrapolated.

Attitude
    is interpolated by the same Lagrange polynomials applied to the four quaternion components,
    then normalised to unit length ("normalised Lagrange"), after flipping signs so that
    consecutive samples lie in the same hemisphere. We chose this over slerp because (1) it is
    what usgscsm does, so real descriptions give the attitude the reference implementation
    gives, to round-off; (2) it is eighth-order accurate and smooth across samples, where slerp
    is exact only to second order and has an angular-velocity kink at every sample, which
    would distort attitude jitter sampled a few times per period; (3) the interpolated 4-vector
    differs from unit length only by the interpolation error (``~1e-12`` for real attitude
    data), so normalising changes the rotation by far less than the interpolation error itself
    while keeping the result an exact rotation.

For speed the polynomial of each interval is precomputed once as monomial coefficients in
``tau`` (about the interval's own sample value, to keep full float64 precision for values of
order 1.7e6 m), so an evaluation is one gather and a Horner loop per point, vectorised over
any number of times.

>>> import numpy as np
>>> series = UniformLagrange(0.0, 1.0, np.arange(10.0)[:, None] ** 3)
>>> round(float(series(np.array([2.5]))[0, 0]), 9)  # a cubic is reproduced by order >= 4
15.625
"""

from __future__ import annotations

import numpy as np

from .errors import CameraError, ShapeError

__all__ = [
    "MAX_ORDER",
    "interval_orders",
    "UniformLagrange",
    "QuaternionLagrange",
    "align_quaternion_signs",
]

#: the highest Lagrange order used (the usgscsm line scanner uses 8 for orbital platforms)
MAX_ORDER = 8

# points evaluated per block: bounds temporaries to a few MB and keeps them in cache
_BLOCK = 32768


def interval_orders(n: int, max_order: int = MAX_ORDER) -> np.ndarray:
    """Lagrange order used on each of the ``n - 1`` sample intervals (usgscsm's rule).

    Interval ``i`` gets order 8 if ``3 <= i < n - 4``, else 6 if ``2 <= i < n - 3``, else 4 if
    ``1 <= i < n - 2``, else 2; never more than ``max_order``.

    >>> interval_orders(9).tolist()
    [2, 4, 6, 8, 8, 6, 4, 2]
    """
    i = np.arange(n - 1)
    order = np.full(n - 1, 2, dtype=np.intp)
    order[(i >= 1) & (i < n - 2)] = 4
    order[(i >= 2) & (i < n - 3)] = 6
    order[(i >= 3) & (i < n - 4)] = 8
    return np.minimum(order, max_order)


def _monomial_basis(order: int) -> np.ndarray:
    """``(order, order)`` matrix ``B`` with ``coef = B @ y``: monomial coefficients of the
    interpolating polynomial through nodes ``-(order/2 - 1), ..., order/2`` (in ``tau``)."""
    nodes = np.arange(order, dtype=np.float64) - (order // 2 - 1)
    vander = nodes[:, None] ** np.arange(order)[None, :]
    return np.linalg.inv(vander)


class UniformLagrange:
    """Lagrange interpolation of uniformly sampled vectors, usgscsm style (see module doc).

    Parameters
    ----------
    t0:
        Time of the first sample (seconds, any origin; keep ``|t|`` small, e.g. relative to the
        image centre, so times keep sub-microsecond precision).
    dt:
        Sample spacing in seconds, ``> 0``.
    values:
        ``(n, k)`` float64 samples, ``n >= 2``.
    max_order:
        Highest polynomial order, one of 2, 4, 6, 8.

    Calling the object with times ``(...)`` returns values ``(..., k)``; :meth:`derivative`
    returns their time derivative (units per second). Non-finite times give NaN.
    """

    def __init__(self, t0: float, dt: float, values, max_order: int = MAX_ORDER):
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2:
            raise ShapeError(f"samples must have shape (n, k), got {values.shape}")
        n = values.shape[0]
        if n < 2:
            raise CameraError(f"Lagrange interpolation needs at least 2 samples, got {n}")
        if not np.all(np.isfinite(values)):
            raise CameraError("interpolation samples hold NaN or infinite values; pass finite samples")
        t0, dt = float(t0), float(dt)
        if not (np.isfinite(t0) and np.isfinite(dt) and dt > 0.0):
            raise CameraError(f"sample start and step must be finite with step > 0, got t0={t0!r}, dt={dt!r}")
        if max_order not in (2, 4, 6, 8):
            raise CameraError(f"max_order must be 2, 4, 6 or 8, got {max_order!r}")
        self.t0 = t0
        self.dt = dt
        self.values = values
        self.max_order = int(max_order)
        self.orders = interval_orders(n, self.max_order)
        k = values.shape[1]
        # coef[p, i, :] is the tau**p coefficient of interval i (constant term holds y_i)
        coef = np.zeros((MAX_ORDER, n - 1, k))
        for order in np.unique(self.orders):
            basis = _monomial_basis(int(order))
            rows = np.nonzero(self.orders == order)[0]
            first = rows - (order // 2 - 1)
            window = values[first[:, None] + np.arange(order)[None, :]]  # (m, order, k)
            centred = window - values[rows][:, None, :]
            c = np.einsum("pm,imk->pik", basis, centred)
            coef[:order, rows, :] = c
            coef[0, rows, :] += values[rows]
        # per component, per power: contiguous 1-D tables, so that an evaluation is a few
        # 1-D gathers (np.take on a 1-D table is several times faster than on rows)
        self._coef = np.ascontiguousarray(coef.transpose(2, 0, 1))  # (k, 8, n - 1)
        powers = np.arange(1, MAX_ORDER, dtype=np.float64)[None, :, None]
        self._dcoef = np.ascontiguousarray(self._coef[:, 1:] * powers)  # (k, 7, n - 1)

    @property
    def n(self) -> int:
        return self.values.shape[0]

    @property
    def k(self) -> int:
        return self.values.shape[1]

    @property
    def t_first(self) -> float:
        return self.t0

    @property
    def t_last(self) -> float:
        return self.t0 + (self.n - 1) * self.dt

    def __call__(self, t) -> np.ndarray:
        """Interpolated values ``(..., k)`` at times ``t (...)``."""
        return self._evaluate(t, self._coef, 1.0)

    def derivative(self, t) -> np.ndarray:
        """Time derivative ``(..., k)`` of the interpolating polynomial at ``t``, per second."""
        return self._evaluate(t, self._dcoef, 1.0 / self.dt)

    def components(self, t: np.ndarray) -> list:
        """Interpolated values at 1-D times ``t (n,)`` as ``k`` separate ``(n,)`` arrays.

        The fast path used by the cameras (no blocking: pass blocks of a few 10^4 times).
        """
        idx, tau = self._locate(np.asarray(t, dtype=np.float64))
        return [self._horner(self._coef[c], idx, tau) for c in range(self.k)]

    def _locate(self, t: np.ndarray):
        s = (t - self.t0) / self.dt
        finite = np.isfinite(s)
        idx = np.clip(np.floor(np.where(finite, s, 0.0)), 0, self.n - 2).astype(np.intp)
        return idx, s - idx  # tau is NaN where t is not finite

    @staticmethod
    def _horner(table: np.ndarray, idx: np.ndarray, tau: np.ndarray) -> np.ndarray:
        acc = np.take(table[-1], idx)
        for p in range(table.shape[0] - 2, -1, -1):
            acc *= tau
            acc += np.take(table[p], idx)
        return acc

    def _evaluate(self, t, coef: np.ndarray, scale: float) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        shape = t.shape
        flat = t.reshape(-1)
        out = np.empty((flat.size, self.k))
        for start in range(0, flat.size, _BLOCK):
            idx, tau = self._locate(flat[start:start + _BLOCK])
            for c in range(self.k):
                out[start:start + _BLOCK, c] = self._horner(coef[c], idx, tau)
        if scale != 1.0:
            out *= scale
        return out.reshape(shape + (self.k,))


def align_quaternion_signs(q) -> np.ndarray:
    """Flip signs of quaternions ``(n, 4)`` so that consecutive ones have a non-negative dot product.

    ``q`` and ``-q`` are the same rotation; interpolating componentwise needs a continuous
    choice. The first sample's sign is kept.
    """
    q = np.array(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ShapeError(f"quaternions must have shape (n, 4), got {q.shape}")
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=1)
        flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
        q *= flips[:, None]
    return q


class QuaternionLagrange:
    """Normalised Lagrange interpolation of uniformly sampled unit quaternions (scalar last).

    Parameters are those of :class:`UniformLagrange` with ``quaternions (n, 4)`` as
    ``(x, y, z, w)``. Calling returns unit quaternions ``(..., 4)``. See the module docstring
    for why this is preferred to slerp.
    """

    def __init__(self, t0: float, dt: float, quaternions, max_order: int = MAX_ORDER):
        q = align_quaternion_signs(quaternions)
        norms = np.linalg.norm(q, axis=1)
        if not np.all(np.isfinite(norms)) or np.any(norms < 1e-6):
            raise CameraError("attitude quaternions must be finite and non-zero")
        self.series = UniformLagrange(t0, dt, q / norms[:, None], max_order)

    @property
    def t0(self) -> float:
        return self.series.t0

    @property
    def dt(self) -> float:
        return self.series.dt

    @property
    def quaternions(self) -> np.ndarray:
        return self.series.values

    def __call__(self, t) -> np.ndarray:
        q = self.series(t)
        return q / np.linalg.norm(q, axis=-1, keepdims=True)
