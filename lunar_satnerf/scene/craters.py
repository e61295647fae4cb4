"""Impact craters: the simple-crater profile, its degradation, and power-law populations.

Profile of a fresh simple crater of diameter ``D`` (radius ``Rc = D / 2``, ``x = r / Rc``), as a
height change added to the pre-existing surface:

* inside (``x < 1``), a parabolic bowl whose wall steepens to the angle of repose ``s = tan(a)``
  and then runs straight up to the rim: with ``d = depth_ratio * D`` the depth from rim crest
  to floor (~0.2 for fresh lunar simple craters, Pike 1974) and ``H = rim_ratio * D`` the rim
  height above the surroundings (~0.036 D, Pike 1977), the wall is the line
  ``H - s Rc (1 - x)`` for ``x >= x_b`` and the floor the parabola ``H - d + s Rc x^2 / (2 x_b)``
  inside, with ``x_b = 2 (1 - d / (s Rc))`` so that height and slope are continuous. A bowl
  shallow enough (``d <= s Rc / 2``) is the plain parabola ``H - d (1 - x^2)``; one too deep
  for its walls (``d >= s Rc``) keeps the parabola and is left to slope relaxation;
* outside, the ejecta blanket thinning as ``H x^-3`` (McGetchin et al. 1973), tapered smoothly
  to zero at ``x = 3``.

Degradation ``k`` in [0, 1] (0 fresh, 1 a ghost crater) blends the fresh profile with a smooth,
rimless cosine bowl of a third of the fresh floor depth: ``(1 - k) fresh + k old``. Old craters
are therefore shallower, their rims lower and their walls gentler, as diffusive erosion leaves
them (Fassett & Thomson 2014).

Populations follow a cumulative size-frequency distribution ``N(>D) ~ D^-s`` between
``d_min`` and ``d_max``: ``s ~ 2.8`` for a young production population and ``s ~ 2`` at
equilibrium (Moore et al. 1980; DESIGN.md). Diameters are drawn by inverting the truncated
cumulative distribution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Crater", "crater_profile", "sample_population", "add_craters"]

#: outer radius of the ejecta blanket, in crater radii
EJECTA_EXTENT = 3.0


@dataclass(frozen=True)
class Crater:
    """One crater: centre (local east / north, metres), diameter (m), shape ratios, degradation."""

    east: float
    north: float
    diameter: float
    depth_ratio: float = 0.2
    rim_ratio: float = 0.036
    degradation: float = 0.0


def crater_profile(x, diameter: float, depth_ratio: float = 0.2, rim_ratio: float = 0.036,
                   degradation: float = 0.0, max_slope_deg: float = 35.0) -> np.ndarray:
    """Height change (m) at normalised radius ``x = r / (D / 2)`` (any shape) for one crater.

    >>> float(crater_profile(0.0, 100.0))         # floor: H - d = (0.036 - 0.2) * 100
    -16.4
    >>> round(float(crater_profile(1.0, 100.0)), 9)  # rim crest
    3.6
    >>> float(crater_profile(3.5, 100.0))
    0.0
    """
    x = np.abs(np.asarray(x, dtype=np.float64))
    d = depth_ratio * diameter
    rim = rim_ratio * diameter
    rc = 0.5 * diameter
    s = math.tan(math.radians(max_slope_deg))
    ratio = d / (s * rc)
    if 0.5 < ratio < 1.0:
        xb = 2.0 * (1.0 - ratio)
        inside = np.where(x >= xb, rim - s * rc * (1.0 - x), rim - d + s * rc * x * x / (2.0 * xb))
    else:
        inside = rim - d * (1.0 - x * x)
    xo = np.maximum(x, 1.0)
    taper = np.clip(1.0 - ((xo - 1.0) / (EJECTA_EXTENT - 1.0)) ** 2, 0.0, 1.0) ** 2
    outside = rim * xo ** -3 * taper
    fresh = np.where(x < 1.0, inside, outside)
    if degradation <= 0.0:
        return fresh
    old_depth = (d - rim) / 3.0
    reach = 1.3
    old = np.where(x < reach, -0.5 * old_depth * (1.0 + np.cos(np.pi * np.minimum(x, reach) / reach)), 0.0)
    k = float(min(max(degradation, 0.0), 1.0))
    return (1.0 - k) * fresh + k * old


def sample_population(rng: np.random.Generator, count: int, east_range, north_range, d_min: float,
                      d_max: float, sfd_slope: float, depth_ratio: float, rim_ratio: float,
                      degradation_range=(0.0, 0.9)) -> list[Crater]:
    """``count`` craters placed uniformly in a box, diameters from the truncated power law.

    Diameters: ``D = (d_min^-s - u (d_min^-s - d_max^-s))^(-1/s)`` with ``u ~ U(0, 1)`` inverts
    ``N(>D) ~ D^-s`` on ``[d_min, d_max]``. Degradation is uniform in ``degradation_range``;
    depth and rim ratios get a +-10 % scatter. Returned oldest (most degraded) first, the order
    in which they are superposed.
    """
    if count <= 0:
        return []
    s = float(sfd_slope)
    u = rng.uniform(0.0, 1.0, count)
    a, b = d_min ** -s, d_max ** -s
    diam = (a - u * (a - b)) ** (-1.0 / s)
    east = rng.uniform(east_range[0], east_range[1], count)
    north = rng.uniform(north_range[0], north_range[1], count)
    lo, hi = degradation_range
    degr = rng.uniform(lo, hi, count)
    dr = depth_ratio * rng.uniform(0.9, 1.1, count)
    rr = rim_ratio * rng.uniform(0.9, 1.1, count)
    order = np.argsort(-degr, kind="stable")
    return [Crater(float(east[i]), float(north[i]), float(diam[i]), float(dr[i]), float(rr[i]), float(degr[i]))
            for i in order]


def add_craters(heights: np.ndarray, east0: float, north0: float, spacing: float, craters,
                max_slope_deg: float = 35.0) -> np.ndarray:
    """Superpose crater profiles on a height grid (in place; also returned).

    ``heights[i, j]`` is the node at ``east0 + j * spacing``, ``north0 + i * spacing``. Each
    crater touches only the nodes within its ejecta extent; ``max_slope_deg`` is the walls'
    angle of repose.
    """
    rows, cols = heights.shape
    for c in craters:
        reach = EJECTA_EXTENT * 0.5 * c.diameter
        j0 = max(int(np.floor((c.east - reach - east0) / spacing)), 0)
        j1 = min(int(np.ceil((c.east + reach - east0) / spacing)) + 1, cols)
        i0 = max(int(np.floor((c.north - reach - north0) / spacing)), 0)
        i1 = min(int(np.ceil((c.north + reach - north0) / spacing)) + 1, rows)
        if j0 >= j1 or i0 >= i1:
            continue
        ee = east0 + spacing * np.arange(j0, j1) - c.east
        nn = north0 + spacing * np.arange(i0, i1) - c.north
        x = np.hypot(nn[:, None], ee[None, :]) / (0.5 * c.diameter)
        heights[i0:i1, j0:j1] += crater_profile(x, c.diameter, c.depth_ratio, c.rim_ratio, c.degradation,
                                                max_slope_deg)
    return heights
