r"""The 2.5-D height field of the ``surface`` model: a multi-resolution cubic B-spline.

The terrain is the graph ``z = h(x, y)`` over the scene's local (east, north) plane, in the
field's normalised frame. ``h`` is a sum of uniform cubic B-spline levels whose resolutions
double from level to level (a hierarchical B-spline surface):

.. math::

    h(x, y) = h_0 + \sum_{l=0}^{L-1} w_l \, u_l \sum_{i,j=0}^{3} B_i(t_x) B_j(t_y) \, c^{(l)}_{k_y+j,\,k_x+i}

where ``k = floor(r_l (p - p_0) / (p_1 - p_0))`` is the cell of level ``l`` (``r_l = r_0 2^l``
cells per side), ``t`` the position inside it, ``B_0..B_3`` the uniform cubic B-spline basis
``(1-t)^3/6, (3t^3 - 6t^2 + 4)/6, (-3t^3 + 3t^2 + 3t + 1)/6, t^3/6``, ``w_l`` the coarse-to-fine
weight of the level (0 to 1, see :func:`coarse_to_fine_weights`) and ``u_l`` its step unit.

Evaluation is cheap because a cubic B-spline of ``r`` cells is *exactly* a cubic B-spline of
``2r`` cells whose control points come from knot insertion (Lane-Riesenfeld subdivision,
``c'_{2i} = (c_i + c_{i+1}) / 2``, ``c'_{2i+1} = (c_i + 6 c_{i+1} + c_{i+2}) / 8`` along each
axis). Each training step collapses the pyramid into the finest level's control points
(``O(r_{L-1}^2)`` work, differentiable), and every point query then reads 16 control points
instead of ``16 L``. The values at the knots (a free by-product) are the detached raster used
to march rays (:class:`HeightRaster`).

Why this form (and not grid features through an MLP): the cubic B-spline is C2, so the normal
``(-h_x, -h_y, 1)`` is continuous across cell boundaries and its derivatives are exact from the
kernel's own derivatives (no double backward, no finite differences); ``h`` is linear in its
coefficients, so the anchor and smoothness terms are well-conditioned least squares; and the
multi-resolution sum is a spectral preconditioner: the unit ``u_l`` of each level's coefficients
is that level's cell size, so one optimiser step moves a coarse level by metres and the finest
by centimetres. The small MLP of the model sits on the albedo grid (:class:`FeatureField`).

Shapes: points ``(..., 2)`` in, heights ``(...)`` out; derivatives are with respect to the
normalised ``x`` and ``y``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError

__all__ = ["bspline_weights", "subdivide", "BSplinePyramid", "evaluate_bspline", "knot_values",
           "HeightSample", "HeightField", "HeightEval", "FeatureField", "HeightRaster",
           "pyramid_resolutions", "coarse_to_fine_weights"]


def bspline_weights(t: torch.Tensor, order: int = 0) -> torch.Tensor:
    """Uniform cubic B-spline basis ``(..., 4)`` at cell positions ``t`` in ``[0, 1]``.

    ``order`` 0 gives the weights, 1 and 2 their derivatives with respect to ``t``. The four
    weights sum to 1 (order 0) or 0 (orders 1, 2) for every ``t``.

    >>> w = bspline_weights(torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64))
    >>> torch.allclose(w.sum(-1), torch.ones(3, dtype=torch.float64))
    True
    """
    t2 = t * t
    if order == 0:
        s = 1.0 - t
        w = (s * s * s, 3 * t2 * t - 6 * t2 + 4, -3 * t2 * t + 3 * t2 + 3 * t + 1, t2 * t)
        return torch.stack(w, dim=-1) / 6.0
    if order == 1:
        s = 1.0 - t
        w = (-3 * s * s, 9 * t2 - 12 * t, -9 * t2 + 6 * t + 3, 3 * t2)
        return torch.stack(w, dim=-1) / 6.0
    if order == 2:
        w = (1.0 - t, 3 * t - 2, -3 * t + 1, t)
        return torch.stack(w, dim=-1)
    raise ConfigError(f"bspline_weights: order must be 0, 1 or 2, got {order!r}")


def _refine_last(c: torch.Tensor) -> torch.Tensor:
    """Knot insertion along the last axis: ``n = r + 3`` control points -> ``2n - 3``."""
    n = c.shape[-1]
    out = c.new_empty(*c.shape[:-1], 2 * n - 3)
    out[..., 0::2] = 0.5 * (c[..., :-1] + c[..., 1:])
    out[..., 1::2] = 0.125 * (c[..., :-2] + 6.0 * c[..., 1:-1] + c[..., 2:])
    return out


def _refine_last_adjoint(g: torch.Tensor) -> torch.Tensor:
    """The transpose of :func:`_refine_last`: ``2n - 3`` gradients -> ``n``."""
    n = (g.shape[-1] + 3) // 2
    ge, go = g[..., 0::2], g[..., 1::2]
    out = g.new_zeros(*g.shape[:-1], n)
    out[..., :-1] += 0.5 * ge
    out[..., 1:] += 0.5 * ge
    out[..., :-2] += 0.125 * go
    out[..., 1:-1] += 0.75 * go
    out[..., 2:] += 0.125 * go
    return out


def _knot_last(c: torch.Tensor) -> torch.Tensor:
    """Knot averages ``(c_k + 4 c_{k+1} + c_{k+2}) / 6`` along the last axis: ``n -> n - 2``."""
    return (c[..., :-2] + 4.0 * c[..., 1:-1] + c[..., 2:]) / 6.0


def _knot_last_adjoint(g: torch.Tensor) -> torch.Tensor:
    n = g.shape[-1] + 2
    out = g.new_zeros(*g.shape[:-1], n)
    out[..., :-2] += g / 6.0
    out[..., 1:-1] += g * (4.0 / 6.0)
    out[..., 2:] += g / 6.0
    return out


class _Separable(torch.autograd.Function):
    """A separable linear map applied along the last two axes, with its exact adjoint.

    Written as one autograd node so that its backward does not allocate a zero-filled
    gradient per slice (what autograd does for sliced arithmetic on large grids).
    """

    @staticmethod
    def forward(ctx, c, forward_fn, adjoint_fn):
        ctx.adjoint_fn = adjoint_fn
        y = forward_fn(c)
        return forward_fn(y.transpose(-1, -2)).transpose(-1, -2).contiguous()

    @staticmethod
    def backward(ctx, g):
        adj = ctx.adjoint_fn
        x = adj(g.transpose(-1, -2)).transpose(-1, -2)
        return adj(x), None, None


def subdivide(c: torch.Tensor) -> torch.Tensor:
    """Control points ``(..., r + 3, r + 3)`` of a cubic B-spline of ``r x r`` cells -> the
    ``(..., 2r + 3, 2r + 3)`` control points of the same surface on ``2r x 2r`` cells (exact).

    Knot insertion (Lane-Riesenfeld) along each axis: new point ``2i`` is
    ``(c_i + c_{i+1}) / 2`` and new point ``2i + 1`` is ``(c_i + 6 c_{i+1} + c_{i+2}) / 8``.
    """
    return _Separable.apply(c, _refine_last, _refine_last_adjoint)


def knot_values(c: torch.Tensor) -> torch.Tensor:
    """Values ``(..., r + 1, r + 1)`` of the spline at its knots from control points ``(..., r + 3, r + 3)``.

    At a knot the basis is ``(1, 4, 1) / 6`` along each axis.
    """
    return _Separable.apply(c, _knot_last, _knot_last_adjoint)


def _locate(v: torch.Tensor, lo: float, hi: float, r: int):
    """Cell index, position in the cell and d(cell coordinate)/dv for coordinates ``v``."""
    u = (v - lo) / (hi - lo) * r
    inside = (u >= 0) & (u <= r)
    u = torch.clamp(u, 0.0, float(r))
    k = torch.clamp(torch.floor(u), max=r - 1)
    scale = torch.where(inside, torch.full_like(u, r / (hi - lo)), torch.zeros_like(u))
    return k.long(), u - k, scale


def evaluate_bspline(c: torch.Tensor, bounds: Sequence[float], xy: torch.Tensor, order: int = 0):
    """Evaluate a single-level cubic B-spline with control points ``c (C, r + 3, r + 3)``.

    ``c[ch, j, i]`` is the control point of column ``i`` (x) and row ``j`` (y); cell ``(kx, ky)``
    reads ``c[:, ky:ky + 4, kx:kx + 4]``. Points outside ``bounds`` take the value at the nearest
    edge point (derivatives zero there).

    Returns a tuple of ``(..., C)`` tensors: the values; with ``order >= 1`` also ``d/dx`` and
    ``d/dy``; with ``order == 2`` also ``d2/dx2``, ``d2/dxdy``, ``d2/dy2``.
    """
    if xy.shape[-1] != 2:
        raise ConfigError(f"B-spline points must have shape (..., 2), got {tuple(xy.shape)}")
    if order not in (0, 1, 2):
        raise ConfigError(f"B-spline derivative order must be 0, 1 or 2, got {order!r}")
    nc, n1, n2 = c.shape
    r = n2 - 3
    lead = xy.shape[:-1]
    flat = xy.reshape(-1, 2)
    x0, x1, y0, y1 = (float(b) for b in bounds)
    kx, tx, sx = _locate(flat[:, 0], x0, x1, r)
    ky, ty, sy = _locate(flat[:, 1], y0, y1, r)
    four = torch.arange(4, device=xy.device)
    idx = (ky[:, None, None] + four[None, :, None]) * n2 + kx[:, None, None] + four[None, None, :]  # (N, 4, 4)
    n = flat.shape[0]
    v = c.to(xy.dtype).reshape(nc, -1).index_select(1, idx.reshape(-1)).view(nc, n, 4, 4)
    wx = [bspline_weights(tx, 0)]
    wy = [bspline_weights(ty, 0)]
    if order >= 1:
        wx.append(bspline_weights(tx, 1) * sx[:, None])
        wy.append(bspline_weights(ty, 1) * sy[:, None])
    if order >= 2:
        wx.append(bspline_weights(tx, 2) * (sx * sx)[:, None])
        wy.append(bspline_weights(ty, 2) * (sy * sy)[:, None])
    # contract x first (rows), then y: separable, no 16-wide weight products
    rows = [(v * w[:, None, :]).sum(-1) for w in wx]  # each (C, N, 4) over j
    pairs = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)][: {0: 1, 1: 3, 2: 6}[order]]
    out = []
    for a, b in pairs:
        val = (rows[a] * wy[b]).sum(-1)  # (C, N)
        out.append(val.T.reshape(*lead, nc))
    return tuple(out)


def pyramid_resolutions(finest_target: float, coarsest_min: int = 4, max_finest: int = 2048) -> list[int]:
    """Doubling resolutions ``r_0 2^l`` whose finest is the least such value >= ``finest_target``.

    ``r_0`` lies in ``[coarsest_min, 2 coarsest_min)``; the finest level is capped at
    ``max_finest`` cells.

    >>> pyramid_resolutions(128)
    [4, 8, 16, 32, 64, 128]
    >>> pyramid_resolutions(700)
    [6, 12, 24, 48, 96, 192, 384, 768]
    >>> pyramid_resolutions(9)
    [5, 10]
    """
    target = max(float(min(finest_target, max_finest)), float(coarsest_min))
    levels = max(int(math.floor(math.log2(target / coarsest_min) + 1e-12)), 0)
    r0 = int(math.ceil(target / 2 ** levels - 1e-9))
    return [r0 * 2 ** k for k in range(levels + 1)]


def coarse_to_fine_weights(n_levels: int, progress: float, start: float = 0.0, end: float = 0.5,
                           first: int = 1) -> torch.Tensor:
    """Weights ``(n_levels,)`` in [0, 1] that switch levels on one after another.

    The first ``first`` levels are always on; the others ramp linearly, each over an equal share
    of the training progress between ``start`` and ``end`` (fractions of the budget), so by
    ``end`` every level is fully on (as in BARF / Neuralangelo's progressive levels).

    >>> coarse_to_fine_weights(3, 0.25, end=0.5).tolist()
    [1.0, 1.0, 0.0]
    """
    w = torch.ones(n_levels, dtype=torch.float64)
    rest = n_levels - first
    if rest <= 0:
        return w
    p = (float(progress) - start) / max(end - start, 1e-12) * rest
    for k in range(rest):
        w[first + k] = min(max(p - k, 0.0), 1.0)
    return w


class BSplinePyramid(nn.Module):
    """Cubic B-spline levels of doubling resolution over a rectangle, collapsible to one level.

    Level ``l`` has ``r_l = r_0 2^l`` cells per side and ``(C, r_l + 3, r_l + 3)`` control
    points (a parameter each). :meth:`collapse` returns the finest level's control points of
    ``sum_l s_l * level_l`` (exact, see the module docstring).

    Parameters
    ----------
    bounds:
        ``(x0, x1, y0, y1)`` of the rectangle.
    resolutions:
        Cells per side of each level; each must be twice the previous.
    channels:
        Values per control point.
    init_std, generator:
        Initial coefficients ~ N(0, init_std^2) (0: all zero).
    """

    def __init__(self, bounds: Sequence[float], resolutions: Sequence[int], channels: int = 1,
                 init_std: float = 0.0, generator: torch.Generator | None = None):
        super().__init__()
        x0, x1, y0, y1 = (float(b) for b in bounds)
        if not all(math.isfinite(v) for v in (x0, x1, y0, y1)) or not (x1 > x0 and y1 > y0):
            raise ConfigError(f"grid bounds must be finite with x0 < x1 and y0 < y1, got {tuple(bounds)}")
        res = [int(r) for r in resolutions]
        if not res or min(res) < 1 or any(b != 2 * a for a, b in zip(res, res[1:])):
            raise ConfigError(f"pyramid resolutions must be positive and double from level to level, got "
                              f"{list(resolutions)}; see pyramid_resolutions()")
        if channels < 1:
            raise ConfigError(f"grid channels must be >= 1, got {channels}")
        self.bounds = (x0, x1, y0, y1)
        self.resolutions = res
        self.channels = int(channels)
        levels = []
        for r in res:
            c = torch.zeros(self.channels, r + 3, r + 3)
            if init_std > 0:
                c.normal_(0.0, init_std, generator=generator)
            levels.append(nn.Parameter(c))
        self.levels = nn.ParameterList(levels)

    @property
    def n_levels(self) -> int:
        return len(self.resolutions)

    def cell_size(self) -> tuple[list[float], list[float]]:
        """Cell width along x and along y of each level, in the bounds' units."""
        x0, x1, y0, y1 = self.bounds
        return [(x1 - x0) / r for r in self.resolutions], [(y1 - y0) / r for r in self.resolutions]

    def collapse(self, scales: torch.Tensor) -> torch.Tensor:
        """Finest-level control points ``(C, R + 3, R + 3)`` of ``sum_l scales[l] * level_l``.

        Levels whose scale is 0 are skipped (no work, no gradient).
        """
        acc = None
        for level, p in enumerate(self.levels):
            if acc is not None:
                acc = subdivide(acc)
            s = scales[level]
            if float(s) != 0.0:
                term = p * s.to(p.dtype)
                acc = term if acc is None else acc + term
            elif acc is None:
                acc = torch.zeros_like(p)
        return acc


@dataclass
class HeightSample:
    """Heights and derivatives of a height field at some points (normalised units).

    ``h`` ``(...)``; ``hx``, ``hy`` the slopes ``dh/dx``, ``dh/dy`` (None unless asked);
    ``hxx``, ``hxy``, ``hyy`` the second derivatives (None unless asked).
    """

    h: torch.Tensor
    hx: torch.Tensor | None = None
    hy: torch.Tensor | None = None
    hxx: torch.Tensor | None = None
    hxy: torch.Tensor | None = None
    hyy: torch.Tensor | None = None


class HeightEval:
    """One evaluation state of a :class:`HeightField`: its collapsed control points.

    Made by :meth:`HeightField.evaluator` once per forward pass and queried many times (ray
    samples, horizon points, anchors) at the cost of one 16-tap lookup per point.
    """

    def __init__(self, coeffs: torch.Tensor, h0: torch.Tensor, bounds: Sequence[float]):
        self.coeffs = coeffs
        self.h0 = h0
        self.bounds = tuple(bounds)

    def __call__(self, xy: torch.Tensor, order: int = 0) -> HeightSample:
        """Height (and derivatives up to ``order``) at points ``xy (..., 2)``."""
        outs = [o[..., 0] for o in evaluate_bspline(self.coeffs, self.bounds, xy, order)]
        s = HeightSample(h=outs[0] + self.h0.to(xy.dtype))
        if order >= 1:
            s.hx, s.hy = outs[1], outs[2]
        if order >= 2:
            s.hxx, s.hxy, s.hyy = outs[3], outs[4], outs[5]
        return s

    def raster(self) -> "HeightRaster":
        """The detached heights at the finest level's knots, as a :class:`HeightRaster`."""
        with torch.no_grad():
            vals = knot_values(self.coeffs[0]) + self.h0
        return HeightRaster(vals, self.bounds)

    def curvature_penalty(self, xy: torch.Tensor) -> torch.Tensor:
        """Mean thin-plate energy ``h_xx^2 + 2 h_xy^2 + h_yy^2`` at points ``xy (N, 2)``."""
        s = self(xy, order=2)
        return (s.hxx ** 2 + 2 * s.hxy ** 2 + s.hyy ** 2).mean()


class HeightField(nn.Module):
    """The terrain height ``z = h(x, y)`` of the ``surface`` model (see the module docstring).

    Parameters
    ----------
    bounds:
        ``(x0, x1, y0, y1)``: the rectangle the spline covers, normalised units. Give it a margin
        beyond the scene's bounds: oblique rays meet the ground outside them.
    resolutions:
        Cells per side of each level, doubling (see :func:`pyramid_resolutions`).
    h0:
        Initial (datum) height, normalised z.

    >>> hf = HeightField((-1.0, 1.0, -1.0, 1.0), [4, 8], h0=0.25)
    >>> float(hf(torch.zeros(1, 2)).h[0])
    0.25
    """

    def __init__(self, bounds: Sequence[float], resolutions: Sequence[int], h0: float = 0.0):
        super().__init__()
        self.pyramid = BSplinePyramid(bounds, resolutions, channels=1)
        cx, cy = self.pyramid.cell_size()
        self.register_buffer("unit", torch.tensor([math.sqrt(a * b) for a, b in zip(cx, cy)], dtype=torch.float32))
        self.register_buffer("level_weight", torch.ones(len(cx), dtype=torch.float32))
        self.h0 = nn.Parameter(torch.tensor(float(h0)))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self.pyramid.bounds

    @property
    def resolutions(self) -> list[int]:
        return self.pyramid.resolutions

    @property
    def n_levels(self) -> int:
        return self.pyramid.n_levels

    def set_datum(self, h0: float) -> None:
        """Reset the constant term ``h_0`` (normalised z), e.g. to the median LOLA height."""
        with torch.no_grad():
            self.h0.fill_(float(h0))

    def set_level_weights(self, w) -> None:
        """Set the coarse-to-fine weights ``w_l`` (``(L,)``, each in [0, 1])."""
        w = torch.as_tensor(w, dtype=torch.float32)
        if w.shape != self.level_weight.shape or bool(((w < 0) | (w > 1)).any()):
            raise ConfigError(f"level weights must have shape {tuple(self.level_weight.shape)} and lie "
                              f"in [0, 1], got {w.tolist()}")
        self.level_weight.copy_(w)

    def evaluator(self) -> HeightEval:
        """Collapse the pyramid (differentiably) into a :class:`HeightEval`."""
        return HeightEval(self.pyramid.collapse(self.level_weight * self.unit), self.h0, self.bounds)

    def forward(self, xy: torch.Tensor, order: int = 0) -> HeightSample:
        """Height (and derivatives up to ``order``) at points ``xy (..., 2)``, normalised units."""
        return self.evaluator()(xy, order)

    def raster(self, xs: torch.Tensor, ys: torch.Tensor, order: int = 0, chunk: int = 65536) -> HeightSample:
        """Heights on the grid ``ys (H,) x xs (W,)``: fields of shape ``(H, W)``."""
        ev = self.evaluator()
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        pts = torch.stack([xx, yy], -1).reshape(-1, 2)
        parts = [ev(pts[i:i + chunk], order) for i in range(0, pts.shape[0], chunk)]
        fields = {}
        for name in ("h", "hx", "hy", "hxx", "hxy", "hyy"):
            vals = [getattr(p, name) for p in parts]
            fields[name] = None if vals[0] is None else torch.cat(vals).view(yy.shape)
        return HeightSample(**fields)


class FeatureField(nn.Module):
    """A multi-resolution bilinear feature grid read by a tiny MLP: ``out = MLP(sum_l w_l f_l(x, y))``.

    Level ``l`` is a table of ``(C, r_l + 1, r_l + 1)`` node values interpolated bilinearly
    (``grid_sample``; the albedo needs no smooth derivatives, and the lookups cost ``O(points)``
    rather than a full-grid pass); the levels are summed with the coarse-to-fine weights and
    fed to an MLP with softplus activations. Used for the albedo.

    Parameters
    ----------
    bounds, resolutions:
        As :class:`HeightField` (any increasing resolutions).
    features:
        Channels of the grid.
    hidden, layers:
        Width and number of hidden layers of the MLP.
    outputs:
        Output channels.
    seed:
        Seed of the initial grid values.
    """

    def __init__(self, bounds: Sequence[float], resolutions: Sequence[int], features: int = 4,
                 hidden: int = 32, layers: int = 1, outputs: int = 1, seed: int = 0):
        super().__init__()
        x0, x1, y0, y1 = (float(b) for b in bounds)
        if not all(math.isfinite(v) for v in (x0, x1, y0, y1)) or not (x1 > x0 and y1 > y0):
            raise ConfigError(f"grid bounds must be finite with x0 < x1 and y0 < y1, got {tuple(bounds)}")
        self.bounds = (x0, x1, y0, y1)
        self.resolutions = [int(r) for r in resolutions]
        gen = torch.Generator().manual_seed(int(seed))
        self.levels = nn.ParameterList(
            [nn.Parameter(torch.randn(features, r + 1, r + 1, generator=gen) * 1e-2) for r in self.resolutions])
        dims = [features] + [hidden] * layers + [outputs]
        mods: list[nn.Module] = []
        for k in range(len(dims) - 1):
            mods.append(nn.Linear(dims[k], dims[k + 1]))
            if k < len(dims) - 2:
                mods.append(nn.Softplus(beta=4.0))
        self.mlp = nn.Sequential(*mods)
        self.register_buffer("level_weight", torch.ones(len(self.resolutions), dtype=torch.float32))

    def set_level_weights(self, w) -> None:
        self.level_weight.copy_(torch.as_tensor(w, dtype=torch.float32))

    def features(self, xy: torch.Tensor) -> torch.Tensor:
        """Summed level features ``(..., C)`` at points ``xy (..., 2)``."""
        x0, x1, y0, y1 = self.bounds
        lead = xy.shape[:-1]
        g = torch.stack([(xy[..., 0] - x0) / (x1 - x0) * 2 - 1, (xy[..., 1] - y0) / (y1 - y0) * 2 - 1], -1)
        g = g.reshape(1, 1, -1, 2)
        acc = None
        for w, table in zip(self.level_weight.tolist(), self.levels):
            if w == 0.0:
                continue
            f = F.grid_sample(table[None].to(xy.dtype), g, mode="bilinear", padding_mode="border",
                              align_corners=True)[0, :, 0]
            acc = w * f if acc is None else acc + w * f
        if acc is None:
            acc = torch.zeros(self.levels[0].shape[0], g.shape[2], dtype=xy.dtype, device=xy.device)
        return acc.T.reshape(*lead, -1)

    def evaluator(self):
        """A callable ``xy (..., 2) -> outputs (..., outputs)`` (the interface of :class:`HeightField`)."""
        return self.forward

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        """MLP outputs ``(..., outputs)`` at points ``xy (..., 2)``."""
        return self.mlp(self.features(xy).to(self.mlp[0].weight.dtype))


class HeightRaster:
    """A detached snapshot of a height field on a regular grid, with fast bilinear lookups.

    Used where no gradient is wanted (finding where rays meet the ground, which cell shadows
    which): one ``grid_sample`` is far cheaper than a B-spline evaluation. Node ``(i, j)`` sits
    at ``x0 + i (x1 - x0) / (W - 1)``, ``y0 + j (y1 - y0) / (H - 1)``; lookups outside the
    rectangle take the border value.

    Parameters
    ----------
    values:
        ``(H, W)`` heights, rows along y.
    bounds:
        ``(x0, x1, y0, y1)`` of the node rectangle.
    """

    def __init__(self, values: torch.Tensor, bounds: Sequence[float]):
        if values.ndim != 2 or min(values.shape) < 2:
            raise ConfigError(f"HeightRaster needs an (H, W) array with H, W >= 2, got {tuple(values.shape)}")
        self.values = values.detach()
        self.bounds = tuple(float(b) for b in bounds)

    @property
    def spacing(self) -> tuple[float, float]:
        """Node spacing along x and y."""
        h, w = self.values.shape
        return (self.bounds[1] - self.bounds[0]) / (w - 1), (self.bounds[3] - self.bounds[2]) / (h - 1)

    def __call__(self, xy: torch.Tensor) -> torch.Tensor:
        """Heights ``(...)`` at points ``xy (..., 2)`` (bilinear, detached)."""
        x0, x1, y0, y1 = self.bounds
        lead = xy.shape[:-1]
        g = torch.stack([(xy[..., 0] - x0) / (x1 - x0) * 2 - 1, (xy[..., 1] - y0) / (y1 - y0) * 2 - 1], -1)
        g = g.reshape(1, 1, -1, 2).to(self.values.dtype)
        out = torch.nn.functional.grid_sample(self.values[None, None], g, mode="bilinear",
                                              padding_mode="border", align_corners=True)
        return out.view(lead).to(xy.dtype)
