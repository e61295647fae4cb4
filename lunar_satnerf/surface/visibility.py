"""Geometric sun visibility of a height field: a march toward the Sun and a finite solar disc.

A surface point ``p`` sees the fraction ``V`` of the solar disc that rises above its horizon
in the Sun's azimuth. The horizon is found by marching the height field from ``p`` toward the
Sun (EO-NeRF renders shadows the same way, from the geometry rather than a learned head):

.. math::

    \\theta_h(p) = \\max_k \\operatorname{atan2}\\big(h(p_{xy} + d_k \\hat s_{xy}) - h(p_{xy}), d_k\\big),

with ``d_k`` geometrically spaced distances and ``\\hat s_{xy}`` the unit horizontal direction
toward the Sun. With the Sun's centre at elevation ``e`` and angular radius ``r``, a straight
horizon at ``theta_h`` hides the part of the disc below it; the visible fraction of a disc whose
centre stands ``u = (e - theta_h) / r`` radii above the line is the circular-segment area

.. math::

    V(u) = \\tfrac12 + \\tfrac1\\pi\\left(\\arcsin u + u\\sqrt{1 - u^2}\\right), \\quad u \\in [-1, 1],

0 below and 1 above, with ``dV/du = (2 / pi) sqrt(1 - u^2)`` (finite everywhere; the disc's
penumbra is where shadows carry gradients to the geometry, so training widens ``r`` early and
narrows it to the true Sun).

The frame is the scene's local ENU frame (through the isotropic normalisation, so angles are
the same in metres and in normalised units). Heights in that frame already include the
Moon's curvature (the ground drops ``d^2 / 2R`` below the tangent plane), so far horizons
come out right at the pole's grazing sun.

The search for the horizon sample is detached (and may use a :class:`HeightRaster`); the
returned visibility is differentiable with respect to the heights at ``p`` and at the
occluding sample, through the height field.
"""

from __future__ import annotations

import math

import torch

__all__ = ["SUN_ANGULAR_RADIUS_DEG", "disc_fraction", "horizon_distances", "find_horizon", "sun_visibility"]

#: mean angular radius of the solar disc seen from the Earth-Moon system (959.6 arcsec)
SUN_ANGULAR_RADIUS_DEG = 959.6 / 3600.0


class _DiscFraction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u):
        c = torch.clamp(u, -1.0, 1.0)
        ctx.save_for_backward(c)
        return 0.5 + (torch.asin(c) + c * torch.sqrt(torch.clamp(1.0 - c * c, min=0.0))) / math.pi

    @staticmethod
    def backward(ctx, grad):
        (c,) = ctx.saved_tensors
        return grad * (2.0 / math.pi) * torch.sqrt(torch.clamp(1.0 - c * c, min=0.0))


def disc_fraction(u: torch.Tensor) -> torch.Tensor:
    """Visible fraction of a disc whose centre is ``u`` radii above a straight horizon.

    0 for ``u <= -1``, 1/2 at ``u = 0``, 1 for ``u >= 1``; gradient ``(2/pi) sqrt(1 - u^2)``.

    >>> [round(float(v), 6) for v in disc_fraction(torch.tensor([-2.0, 0.0, 1.0], dtype=torch.float64))]
    [0.0, 0.5, 1.0]
    """
    return _DiscFraction.apply(u)


def horizon_distances(d_min: float, d_max: float, n: int) -> torch.Tensor:
    """``n`` distances from ``d_min`` to ``d_max``, geometrically spaced (``(n,)``, float64)."""
    return torch.logspace(math.log10(d_min), math.log10(d_max), n, dtype=torch.float64)


def _sun_azimuth_unit(sun: torch.Tensor):
    """Unit horizontal direction toward the Sun ``(..., 2)`` (east if the Sun is at the zenith)."""
    sxy = sun[..., :2]
    n = sxy.norm(dim=-1, keepdim=True)
    east = torch.zeros_like(sxy)
    east[..., 0] = 1.0
    return torch.where(n > 1e-9, sxy / n.clamp_min(1e-9), east)


@torch.no_grad()
def find_horizon(height_fn, p_xy: torch.Tensor, p_z: torch.Tensor, sun: torch.Tensor,
                 distances: torch.Tensor):
    """The horizon sample toward the Sun for each point (detached search).

    Parameters
    ----------
    height_fn:
        Callable mapping points ``(M, 2)`` to heights ``(M,)``.
    p_xy, p_z:
        ``(B, 2)`` and ``(B,)``: the points (on the surface).
    sun:
        ``(B, 3)`` or ``(3,)`` unit vectors toward the Sun.
    distances:
        ``(K,)`` horizontal march distances (same units as ``p_xy``).

    Returns
    -------
    ``(q_xy (B, 2), dist (B,))``: the march sample of highest elevation angle and its distance.
    """
    b = p_xy.shape[0]
    az = _sun_azimuth_unit(sun.expand(b, 3) if sun.ndim == 1 else sun)
    d = distances.to(p_xy.dtype)
    q = p_xy[:, None, :] + d[None, :, None] * az[:, None, :]  # (B, K, 2)
    hq = height_fn(q.reshape(-1, 2)).view(b, -1)
    tan = (hq - p_z[:, None]) / d[None, :]
    k = torch.argmax(tan, dim=-1)
    return q[torch.arange(b), k], d[k]


def sun_visibility(h_p: torch.Tensor, h_q: torch.Tensor, dist: torch.Tensor, sun: torch.Tensor,
                   radius_rad: float) -> torch.Tensor:
    """Visible fraction ``V`` of the solar disc, from a point's height and its horizon sample.

    Parameters
    ----------
    h_p, h_q:
        ``(B,)`` heights of the point and of its horizon sample (differentiable).
    dist:
        ``(B,)`` horizontal distance between them (same units as the heights).
    sun:
        ``(B, 3)`` or ``(3,)`` unit vectors toward the Sun.
    radius_rad:
        Angular radius of the disc, radians (:data:`SUN_ANGULAR_RADIUS_DEG`, widened in training).

    Returns
    -------
    ``V`` ``(B,)`` in [0, 1].
    """
    elev_sun = torch.asin(torch.clamp(sun[..., 2], -1.0, 1.0))
    elev_h = torch.atan2(h_q - h_p, dist)
    return disc_fraction((elev_sun - elev_h) / radius_rad)
