"""Cast shadows: how much of the solar disc each surface point sees over the terrain.

For a surface point ``P`` and the unit vector ``s`` toward the Sun (local ENU, elevation
``el``), the shadow ray ``q(x) = P + x s`` is marched outward. At each sample the terrain lies
``D = u_surf(q_e, q_n) - q_u`` above the ray; seen from ``P`` that terrain point is
``delta = atan2(D cos(el), x + D sin(el))`` above the ray's direction (exact in the frame: the
vertical offset's component across ``s`` is ``D cos(el)``). The horizon on the Sun's side is the
largest ``delta`` met, ``delta_max``.

The Sun is a disc of angular radius ``r`` (0.265 deg, a 0.53 deg disc). Treating the horizon as
a straight edge across the disc, the visible fraction is the area of the circular segment above
it: with ``x = clip(delta_max / r, -1, 1)``,

    ``V = (acos(x) - x sqrt(1 - x^2)) / pi``,

1 for a clear horizon (``delta_max <= -r``), 0 behind a ridge (``delta_max >= r``), and a
penumbra in between, so shadow edges are soft over ``2 r / tan(slope)`` of ground.

Samples are a quarter cell apart. The cubic surface is used within four cells, beyond that a
bilinear interpolant of the spline sampled every half cell. Where the highest terrain of the
surrounding blocks (4 x 4 cells) cannot rise above the horizon found so far (or 1.5 solar radii
below the Sun's centre), the ray skips a block at a time without sampling. A point's march
stops when its ray leaves the grid, is fully occluded, or rises so far above the highest terrain
that nothing can come within a solar radius of the Sun's centre.
Attached shadows (the Sun below the local tangent plane, ``mu0 <= 0``) are left to the
photometry, which gives them zero light.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .terrain import HeightField

__all__ = ["SOLAR_DISC_DEG", "ShadowCaster", "sun_visibility", "disc_fraction"]

#: apparent diameter of the Sun from the Moon, degrees
SOLAR_DISC_DEG = 0.53


def disc_fraction(delta_max, radius_rad: float) -> np.ndarray:
    """Visible fraction of a uniform disc of angular radius ``radius_rad`` above a straight
    horizon ``delta_max`` radians above its centre (see the module docstring).

    >>> disc_fraction(np.array([-1.0, 0.0, 1.0]), 0.01).tolist()
    [1.0, 0.5, 0.0]
    """
    x = np.clip(np.asarray(delta_max, dtype=np.float64) / radius_rad, -1.0, 1.0)
    return (np.arccos(x) - x * np.sqrt(1.0 - x * x)) / math.pi


class ShadowCaster:
    """Precomputed terrain lookups for shadow rays (build once per scene, query per view).

    Holds the surface up coordinate on a grid twice as fine as the height field (sampled from the
    cubic spline; bilinear interpolation of it differs from the spline by a sixteenth of what a
    bilinear interpolant of the nodes would) and, for skipping empty space, the highest surface
    point over every ``tile x tile`` block of cells dilated by one block each way.
    """

    def __init__(self, hf: HeightField, tile: int = 4, cubic_cells: float = 4.0):
        self.cubic_cells = float(cubic_cells)
        self.step_cells = 0.25
        self.hf = hf
        self.tile = int(tile)
        rows, cols = hf.shape
        self.fine_step = 0.5 * hf.spacing
        ee = hf.east0 + self.fine_step * np.arange(2 * cols - 1)
        nn = hf.north0 + self.fine_step * np.arange(2 * rows - 1)
        self.fine_up = np.empty((nn.size, ee.size))
        for i0 in range(0, nn.size, 256):  # in row blocks, to bound memory
            blk = nn[i0:i0 + 256]
            self.fine_up[i0:i0 + blk.size] = hf.up(ee[None, :], blk[:, None])
        self.u_top = float(self.fine_up.max()) + max(1e-3, 1e-3 * (hf.h_max - hf.h_min))
        t = self.tile * 2  # tiles in fine cells
        r_t = -(-self.fine_up.shape[0] // t)
        c_t = -(-self.fine_up.shape[1] // t)
        pad = np.full((r_t * t, c_t * t), -np.inf)
        pad[: self.fine_up.shape[0], : self.fine_up.shape[1]] = self.fine_up
        tmax = pad.reshape(r_t, t, c_t, t).max(axis=(1, 3))
        self.tile_max = ndimage.maximum_filter(tmax, size=3, mode="nearest")

    def _fine(self, e, n):
        idx = np.stack([(n - self.hf.north0) / self.fine_step, (e - self.hf.east0) / self.fine_step])
        return ndimage.map_coordinates(self.fine_up, idx, order=1, mode="nearest", prefilter=False)

    def _tile_max(self, e, n):
        t = self.tile * self.hf.spacing
        i = np.clip(((n - self.hf.north0) // t).astype(np.intp), 0, self.tile_max.shape[0] - 1)
        j = np.clip(((e - self.hf.east0) // t).astype(np.intp), 0, self.tile_max.shape[1] - 1)
        return self.tile_max[i, j]

    def visibility(self, points, sun_local, disc_deg: float = SOLAR_DISC_DEG, growth: float = 0.0,
                   normals=None) -> np.ndarray:
        """Fraction of the solar disc visible from each surface point.

        Parameters
        ----------
        points:
            ``(N, 3)`` local ENU points on the surface (metres).
        sun_local:
            ``(3,)`` unit vector toward the Sun in the local frame.
        disc_deg:
            Apparent solar diameter in degrees (0.53); 0 gives a point source (hard shadows).
        growth:
            Relative growth of the sample spacing with distance (0: a quarter cell throughout;
            a growth misses narrow peaks far away, 0.03 makes low-Sun marches ~2x faster).
        normals:
            Optional ``(N, 3)`` unit surface normals: the local tangent plane then starts the
            horizon at ``-asin(n . s)``, so a Sun partly below the tangent plane is partly hidden
            (the horizon within half a cell of the point is the tangent plane).

        Returns
        -------
        ``(N,)`` float64 fractions in [0, 1].

        A sample is evaluated only where the block maximum says the terrain could rise above
        ``max(delta_max, -1.5 r)`` (the horizon found so far, or 1.5 solar radii below the Sun's
        centre); elsewhere the ray skips a whole block.
        """
        hf = self.hf
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(sun_local, dtype=np.float64).reshape(3)
        s = s / np.linalg.norm(s)
        r = 0.5 * math.radians(disc_deg)
        sin_el = float(s[2])
        cos_el = max(math.sqrt(max(1.0 - sin_el * sin_el, 0.0)), 1e-12)
        e0, e1, n0, n1 = hf.extent
        if normals is None:
            dmax = np.full(p.shape[0], -np.inf)
        else:
            nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
            dmax = -np.arcsin(np.clip(nrm @ s, -1.0, 1.0))
        idx = np.flatnonzero(dmax < r) if r > 0.0 else np.flatnonzero(dmax <= 0.0)
        x = np.full(p.shape[0], 0.5 * hf.spacing)
        skip = self.tile * hf.spacing
        fine_step = self.step_cells * hf.spacing
        cubic_reach = self.cubic_cells * hf.spacing
        while idx.size:
            xi = x[idx]
            q = p[idx] + xi[:, None] * s
            # done once the ray is so high that even the highest terrain is r below the Sun's centre
            ok = ((q[:, 0] >= e0) & (q[:, 0] <= e1) & (q[:, 1] >= n0) & (q[:, 1] <= n1)
                  & (q[:, 2] - self.u_top <= r * xi / cos_el))
            if not ok.all():
                idx, q, xi = idx[ok], q[ok], xi[ok]
                if idx.size == 0:
                    break
            ang = np.maximum(dmax[idx], -1.5 * max(r, 1e-4))
            thr = np.where(ang >= 0.0, ang * xi, ang * (xi + skip)) / cos_el
            near = (self._tile_max(q[:, 0], q[:, 1]) - q[:, 2]) > thr
            step = np.full(idx.size, skip)
            if near.any():
                k = np.flatnonzero(near)
                qk = q[k]
                gap = np.empty(k.size)
                cub = xi[k] < cubic_reach
                if cub.any():
                    gap[cub] = hf.up(qk[cub, 0], qk[cub, 1]) - qk[cub, 2]
                if (~cub).any():
                    gap[~cub] = self._fine(qk[~cub, 0], qk[~cub, 1]) - qk[~cub, 2]
                delta = np.arctan2(gap * cos_el, xi[k] + gap * sin_el)
                sel = idx[k]
                dmax[sel] = np.maximum(dmax[sel], delta)
                step[k] = np.maximum(fine_step, growth * xi[k])
            x[idx] = xi + step
            go = dmax[idx] < r if r > 0.0 else dmax[idx] <= 0.0
            idx = idx[go]
        if r == 0.0:
            return (dmax <= 0.0).astype(np.float64)
        return disc_fraction(dmax, r)


def sun_visibility(hf: HeightField, points, sun_local, disc_deg: float = SOLAR_DISC_DEG, normals=None) -> np.ndarray:
    """One-off :meth:`ShadowCaster.visibility` (builds the caster; reuse one for many views)."""
    return ShadowCaster(hf).visibility(points, sun_local, disc_deg, normals=normals)
