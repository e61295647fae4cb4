"""Brown radial-tangential lens distortion on normalised image coordinates (float64).

A pinhole camera maps a camera-frame point ``(x, y, z)`` to normalised coordinates
``(u, v) = (x / z, y / z)``. The Brown model with two radial and two tangential terms (the
"plumb bob" model, the first four coefficients of OpenCV's ``distCoeffs``) moves them to

.. math::

    r^2 = u^2 + v^2, \\qquad \\rho = 1 + k_1 r^2 + k_2 r^4

    u_d = u \\rho + 2 p_1 u v + p_2 (r^2 + 2 u^2)

    v_d = v \\rho + p_1 (r^2 + 2 v^2) + 2 p_2 u v

before the intrinsic matrix turns them into pixels. Undistortion has no closed form; it is
solved here by a vectorised Newton iteration on the 2 x 2 system, per point.

Beyond the radius where the radial factor folds over (``d u_d / d u`` changes sign for a
negative ``k1``), several undistorted points share one distorted position; both
:meth:`BrownDistortion.distort` and :meth:`BrownDistortion.undistort` flag such points with
NaN instead of returning a point on the wrong branch.

>>> d = BrownDistortion(-0.1, 0.01, 1e-3, -2e-3)
>>> import numpy as np
>>> uv = np.array([[0.1, -0.2], [0.0, 0.0]])
>>> bool(np.allclose(d.undistort(d.distort(uv)), uv, atol=1e-12))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import as_points, require_finite
from .errors import CameraError

__all__ = ["BrownDistortion"]


@dataclass(frozen=True)
class BrownDistortion:
    """Brown radial (``k1``, ``k2``) and tangential (``p1``, ``p2``) distortion coefficients.

    The coefficients act on normalised coordinates (dimensionless, ``x / z`` and ``y / z``);
    they equal OpenCV's ``(k1, k2, p1, p2)`` for the same camera.
    """

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self):
        vals = np.array([self.k1, self.k2, self.p1, self.p2], dtype=np.float64)
        require_finite(vals, "distortion coefficients (k1, k2, p1, p2)")
        for name, v in zip(("k1", "k2", "p1", "p2"), vals):
            object.__setattr__(self, name, float(v))

    @classmethod
    def from_value(cls, value) -> "BrownDistortion | None":
        """``None``, a :class:`BrownDistortion`, a sequence ``(k1, k2, p1, p2)`` or a dict."""
        if value is None or isinstance(value, BrownDistortion):
            return value
        if isinstance(value, dict):
            unknown = set(value) - {"k1", "k2", "p1", "p2"}
            if unknown:
                raise CameraError(f"unknown distortion keys {sorted(unknown)}; use k1, k2, p1, p2")
            return cls(**{k: float(v) for k, v in value.items()})
        arr = np.asarray(value, dtype=np.float64).ravel()
        if arr.shape != (4,):
            raise CameraError(
                f"distortion must be (k1, k2, p1, p2), got {arr.size} values; "
                "pass four numbers or None"
            )
        return cls(*arr.tolist())

    @property
    def is_identity(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0 and self.p1 == 0.0 and self.p2 == 0.0

    def to_list(self) -> list[float]:
        return [self.k1, self.k2, self.p1, self.p2]

    # ---- the model and its Jacobian ------------------------------------------------------

    def _apply(self, u, v):
        r2 = u * u + v * v
        rho = 1.0 + r2 * (self.k1 + self.k2 * r2)
        ud = u * rho + 2.0 * self.p1 * u * v + self.p2 * (r2 + 2.0 * u * u)
        vd = v * rho + self.p1 * (r2 + 2.0 * v * v) + 2.0 * self.p2 * u * v
        return ud, vd

    def _jac(self, u, v):
        """Entries ``(a, b, c, d)`` of ``[[dud/du, dud/dv], [dvd/du, dvd/dv]]``."""
        r2 = u * u + v * v
        rho = 1.0 + r2 * (self.k1 + self.k2 * r2)
        drho = 2.0 * (self.k1 + 2.0 * self.k2 * r2)  # d rho / d(r^2) times 2
        a = rho + u * u * drho + 2.0 * self.p1 * v + 6.0 * self.p2 * u
        b = u * v * drho + 2.0 * self.p1 * u + 2.0 * self.p2 * v
        c = u * v * drho + 2.0 * self.p1 * u + 2.0 * self.p2 * v
        d = rho + v * v * drho + 6.0 * self.p1 * v + 2.0 * self.p2 * u
        return a, b, c, d

    def distort(self, uv) -> np.ndarray:
        """Distorted normalised coordinates ``(..., 2)`` of undistorted ones ``(..., 2)``.

        NaN where the model has folded over (non-positive Jacobian determinant).
        """
        uv = as_points(uv, name="uv", last=2)
        u, v = uv[..., 0], uv[..., 1]
        ud, vd = self._apply(u, v)
        a, b, c, d = self._jac(u, v)
        with np.errstate(invalid="ignore"):
            bad = ~(a * d - b * c > 0.0)
        out = np.stack([ud, vd], axis=-1)
        out[bad] = np.nan
        return out

    def jacobian(self, uv) -> np.ndarray:
        """``(..., 2, 2)`` derivative of :meth:`distort` with respect to ``(u, v)``."""
        uv = as_points(uv, name="uv", last=2)
        a, b, c, d = self._jac(uv[..., 0], uv[..., 1])
        return np.stack([np.stack([a, b], -1), np.stack([c, d], -1)], -2)

    def undistort(self, uvd, tol: float = 1e-14, max_iter: int = 30) -> np.ndarray:
        """Undistorted normalised coordinates ``(..., 2)`` of distorted ones ``(..., 2)``.

        Newton's method on ``distort(uv) = uvd`` starting from ``uv = uvd``, per point, until
        the residual is below ``tol`` (normalised units; 1e-14 is ~1e-11 px for a 1000 px focal
        length). Points that do not converge, or converge beyond the fold of the model, are NaN.
        """
        uvd = as_points(uvd, name="uvd", last=2)
        shape = uvd.shape
        flat = uvd.reshape(-1, 2)
        tu, tv = flat[:, 0].copy(), flat[:, 1].copy()
        u, v = tu.copy(), tv.copy()
        out = np.full(flat.shape, np.nan)
        active = np.flatnonzero(np.isfinite(tu) & np.isfinite(tv))
        tol2 = tol * tol
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for _ in range(max_iter):
                if active.size == 0:
                    break
                ua, va = u[active], v[active]
                ud, vd = self._apply(ua, va)
                ru, rv = ud - tu[active], vd - tv[active]
                a, b, c, d = self._jac(ua, va)
                det = a * d - b * c
                done = (ru * ru + rv * rv <= tol2) & (det > 0.0)
                idx = active[done]
                out[idx, 0], out[idx, 1] = ua[done], va[done]
                keep = ~done & np.isfinite(det) & (det != 0.0)
                active = active[keep]
                ru, rv, a, b, c, d, det = ru[keep], rv[keep], a[keep], b[keep], c[keep], d[keep], det[keep]
                u[active] = ua[keep] - (d * ru - b * rv) / det
                v[active] = va[keep] - (a * rv - c * ru) / det
        return out.reshape(shape)
