r"""Calibration of the height uncertainty layer against altimetry the build did not anchor on.

The Laplace layer (:mod:`lunar_satnerf.surface.laplace`) reads the training objective as a
likelihood of independent pixels with the residuals' variance. Neighbouring pixels are not
independent (each height cell is seen by hundreds of them, their residuals are the model's own
systematic error, not noise), so its sigma ranks the ground well -- larger on a shadowed floor
than on lit slopes -- but is too small by a factor the objective cannot know: measured on the
polar scene of issue 15, 6.5 % of the errors lay inside one sigma.

The held-out LOLA tracks (``altimetry_holdout``, :func:`lunar_satnerf.anchors.holdout_tracks`)
measure that factor on the build's own ground. At each held-out shot ``i`` the DEM's residual
``r_i`` has, for a layer scaled by ``k``, the standard deviation

.. math::

    s_i(k) = \sqrt{k^2 \sigma_i^2 + \sigma_{r}^2 + |\nabla h_i|^2 \sigma_{xy}^2}

(the layer's sigma at the shot, the shot's range error, its horizontal geolocation error on the
local slope). The scale is the ``k`` at which the share of shots with ``|r_i| <= s_i(k)`` is the
normal distribution's one-sigma share, 68.27 %: a quantile rule, so that the odd shot kilometres
off moves it by one shot's weight, not by its size. The share grows with ``k``, and the root is
found by bisection on ``log k``. Where the shots' own errors already cover 68.27 % of the
residuals (``k = 0`` would do), or where too few held-out shots fall on the DEM, no scale is
determined and the layer is left as the Laplace approximation gives it; the report says which.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ["ONE_SIGMA_SHARE", "MIN_CALIBRATION_SHOTS", "ScaleCalibration", "calibration_scale"]

#: share of a normal distribution within one standard deviation of its mean
ONE_SIGMA_SHARE = math.erf(1.0 / math.sqrt(2.0))
#: fewest held-out shots a scale is determined from (the share's quantile then moves by at most
#: 1 / 30 of the shots per shot)
MIN_CALIBRATION_SHOTS = 30
#: the search range of the scale (the layer's sigma times 1e-3 to 1e4)
_SCALE_RANGE = (1e-3, 1e4)


@dataclass(frozen=True)
class ScaleCalibration:
    """The scale of a sigma layer found from independent residuals.

    Attributes
    ----------
    scale:
        The factor applied to the layer (1.0 where none was determined).
    determined:
        Whether :attr:`scale` was measured (else it is 1.0 and :attr:`reason` says why).
    n:
        Residuals it was measured on.
    share_before, share_after:
        Share of residuals within their one-sigma interval with the layer as given and as scaled.
    reason:
        Why no scale was determined (``None`` where one was).
    """

    scale: float
    determined: bool
    n: int
    share_before: float | None
    share_after: float | None
    reason: str | None = None

    def to_dict(self) -> dict:
        return {"scale": self.scale, "determined": self.determined, "n_shots": self.n,
                "within_1sigma_before": self.share_before, "within_1sigma_after": self.share_after,
                "target_within_1sigma": ONE_SIGMA_SHARE, "reason": self.reason}


def _share(resid: np.ndarray, sigma: np.ndarray, noise: np.ndarray, k: float) -> float:
    return float(np.mean(np.abs(resid) <= np.sqrt((k * sigma) ** 2 + noise ** 2)))


def calibration_scale(residual, sigma, noise, *, target: float = ONE_SIGMA_SHARE,
                      min_points: int = MIN_CALIBRATION_SHOTS, iters: int = 60) -> ScaleCalibration:
    """The factor ``k`` for ``sigma`` that puts ``target`` of ``residual`` inside
    ``sqrt((k sigma)^2 + noise^2)`` (module docstring).

    Parameters
    ----------
    residual:
        ``(n,)`` independent residuals (DEM minus held-out altimetry), metres.
    sigma:
        ``(n,)`` the layer's sigma at them, metres (positive).
    noise:
        ``(n,)`` or scalar: the residuals' own standard deviation (the shots' errors), metres.
    target:
        Share within one sigma to reach, in (0, 1).
    min_points:
        Fewest finite residuals a scale is determined from.
    iters:
        Bisection steps on ``log k`` (60 halvings of a 1e7 range: far below float64 resolution).

    Residuals, sigmas or noise that are not finite, and sigmas that are not positive, are left
    out (a shot off the DEM, a cell the layer does not cover).
    """
    r = np.asarray(residual, dtype=np.float64).reshape(-1)
    s = np.asarray(sigma, dtype=np.float64).reshape(-1)
    e = np.broadcast_to(np.asarray(noise, dtype=np.float64), r.shape).reshape(-1)
    if s.shape != r.shape:
        raise ConfigError(f"residual and sigma differ in length: {r.shape[0]} and {s.shape[0]}")
    if not 0.0 < float(target) < 1.0:
        raise ConfigError(f"the target share must be in (0, 1), got {target}")
    ok = np.isfinite(r) & np.isfinite(s) & np.isfinite(e) & (s > 0)
    r, s, e = r[ok], s[ok], np.abs(e[ok])
    n = int(r.size)
    if n < int(min_points):
        return ScaleCalibration(1.0, False, n, None, None,
                                f"{n} held-out shots fall on the DEM, fewer than the {int(min_points)} a scale is "
                                "measured from")
    before = _share(r, s, e, 1.0)
    lo, hi = (math.log(v) for v in _SCALE_RANGE)
    if _share(r, s, e, 0.0) >= target:
        return ScaleCalibration(1.0, False, n, before, before,
                                "the held-out shots' own errors explain the residuals: the layer's scale cannot "
                                "be measured from them")
    if _share(r, s, e, math.exp(hi)) < target:   # shots the layer gives no sigma to speak of
        k = math.exp(hi)
        return ScaleCalibration(k, True, n, before, _share(r, s, e, k),
                                f"the scale reached its cap {k:g} before {100 * target:.1f} % of the shots")
    else:
        for _ in range(int(iters)):
            mid = 0.5 * (lo + hi)
            if _share(r, s, e, math.exp(mid)) >= target:
                hi = mid
            else:
                lo = mid
        k = math.exp(hi)  # the smallest scale found that reaches the target
    return ScaleCalibration(float(k), True, n, before, _share(r, s, e, k))
