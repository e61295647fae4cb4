r"""The height field's uncertainty: a Laplace approximation solved as a sparse Gaussian field.

The training objective of the ``surface`` model is, per step, the mean weighted photometric
residual plus the anchor losses and the smoothness priors. Read as a negative log posterior
with photometric noise variance :math:`\sigma_I^2` over the ``N`` training rays, it is
:math:`N L(\theta) / (2 \sigma_I^2)`, and its Gauss-Newton Hessian with respect to the height
coefficients ``a`` of one B-spline level (cells of about ``uncertainty_cell_gsd``) is the
posterior precision

.. math::

    Q = \frac{1}{\sigma_I^2} \Big[ \operatorname{diag}\big(\tfrac{N}{n} \sum_{r \le n} w_r J_{rk}^2\big)
        + \frac{N \lambda_c g^2}{n_k} D^\top D + \frac{N \lambda_a}{K} \sum_k \nabla r_k \nabla r_k^\top
        + \frac{N \lambda_s}{n_k} G^\top G \Big],

* the **data** term is diagonal: ``J_rk = dI_r / da_k`` of ``n`` sampled rays (weights ``w_r``,
  the images' noise weights), estimated without per-ray gradients by random-sign probes
  (``E[(sum_r v_r J_rk)^2] = sum_r J_rk^2`` for independent signs ``v_r = +-1``), scaled to the
  ``N`` rays trained on;
* the **curvature** prior (weight ``lambda_c``, times the GSD ``g`` squared, as trained) is exact:
  ``D`` stacks the second derivatives ``h_xx``, ``sqrt(2) h_xy``, ``h_yy`` at the level's ``n_k``
  knots, which for a cubic B-spline are the separable stencils ``(1, -2, 1) / dx^2`` and
  ``(1, 4, 1) / 6`` (and ``(-1, 0, 1) / (2 dx)`` for the first derivatives ``G`` of the slope
  prior, weight ``lambda_s``);
* each **anchor** ``k`` (weight ``lambda_a`` over ``K`` points; its pseudo-Huber loss is
  quadratic at the optimum) contributes the outer product of its standardised residual's
  gradient: the spline's basis at the point over the anchor's sigma.

So ground that no image informs (a permanently shadowed floor that no scattered light reveals,
ground seen by one view under one sun) borrows its height from the anchors and from its
neighbours through the prior, and its variance grows with the distance to what is informed,
instead of being a constant cap. The marginal variances of ``Q^{-1}`` come from perturbation
samples: with ``b = Q_d^{1/2} e_1 + c_c^{1/2} D^T e_2 + c_a^{1/2} A^T e_3`` (independent standard
normal ``e``) the solution of ``Q x = b`` has covariance ``Q^{-1}``; ``Q`` is factorised once
(sparse LU in symmetric mode: diagonal pivots, stable for a positive definite matrix, and
columns ordered by minimum degree on ``Q^T + Q``. With SuperLU's defaults -- partial pivoting,
column ordering -- 1400 LOLA anchors on a 259 x 259 level made it exchange rows and fill in:
77-257 s and 3-5x the factor's entries, against 2.7 s; 6 s and 0.7 GB on a 363 x 363 level). The height at a knot is ``(1, 4, 1) / 6`` of the control points along each axis.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .heightfield import bspline_weights

__all__ = ["knot_stencils", "curvature_operator", "slope_operator", "bspline_design", "GaussianHeights"]


def _stencil(n: int, taps) -> sp.csr_matrix:
    """``(n - 2, n)`` banded matrix applying the 3-tap stencil ``taps`` along one axis."""
    rows = n - 2
    data = np.concatenate([np.full(rows, float(t)) for t in taps])
    i = np.concatenate([np.arange(rows)] * 3)
    j = np.concatenate([np.arange(rows) + o for o in range(3)])
    return sp.csr_matrix((data, (i, j)), shape=(rows, n))


def knot_stencils(n: int, spacing: float) -> dict:
    """The 1-D knot operators of a cubic B-spline of ``n`` control points and cell ``spacing``:
    value ``(1, 4, 1) / 6``, first derivative ``(-1, 0, 1) / (2 spacing)``, second
    ``(1, -2, 1) / spacing^2``, each ``(n - 2, n)``."""
    return {"value": _stencil(n, (1 / 6, 4 / 6, 1 / 6)),
            "d1": _stencil(n, (-0.5 / spacing, 0.0, 0.5 / spacing)),
            "d2": _stencil(n, (1 / spacing ** 2, -2 / spacing ** 2, 1 / spacing ** 2))}


def curvature_operator(ny: int, nx: int, dx: float, dy: float) -> sp.csr_matrix:
    """``D``: ``h_xx``, ``sqrt(2) h_xy`` and ``h_yy`` at the knots, stacked, of a spline with
    ``(ny, nx)`` control points (row-major, rows along y) and cells ``dx`` by ``dy``."""
    kx, ky = knot_stencils(nx, dx), knot_stencils(ny, dy)
    return sp.vstack([sp.kron(ky["value"], kx["d2"]), np.sqrt(2.0) * sp.kron(ky["d1"], kx["d1"]),
                      sp.kron(ky["d2"], kx["value"])]).tocsr()


def slope_operator(ny: int, nx: int, dx: float, dy: float) -> sp.csr_matrix:
    """``G``: ``h_x`` and ``h_y`` at the knots, stacked (layout of :func:`curvature_operator`)."""
    kx, ky = knot_stencils(nx, dx), knot_stencils(ny, dy)
    return sp.vstack([sp.kron(ky["value"], kx["d1"]), sp.kron(ky["d1"], kx["value"])]).tocsr()


def bspline_design(xy: np.ndarray, bounds, cells: int) -> sp.csr_matrix:
    """``(P, (cells + 3)^2)``: the spline's value at points ``xy (P, 2)`` as a linear map of its
    control points (16 basis weights per row; points outside take the nearest edge's)."""
    import torch

    x0, x1, y0, y1 = (float(b) for b in bounds)
    n = cells + 3
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    u = np.clip((xy[:, 0] - x0) / (x1 - x0) * cells, 0.0, cells)
    v = np.clip((xy[:, 1] - y0) / (y1 - y0) * cells, 0.0, cells)
    ku = np.minimum(np.floor(u), cells - 1).astype(int)
    kv = np.minimum(np.floor(v), cells - 1).astype(int)
    wu = bspline_weights(torch.as_tensor(u - ku)).numpy()
    wv = bspline_weights(torch.as_tensor(v - kv)).numpy()
    p = xy.shape[0]
    rows = np.repeat(np.arange(p), 16)
    cols = ((kv[:, None, None] + np.arange(4)[None, :, None]) * n + ku[:, None, None] + np.arange(4)[None, None, :])
    vals = wv[:, :, None] * wu[:, None, :]
    return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(p, n * n))


class GaussianHeights:
    """The sparse Gaussian posterior of one spline level's coefficients (module docstring).

    Parameters
    ----------
    shape:
        ``(ny, nx)`` control points.
    data_diag:
        ``(ny * nx,)`` diagonal data precision.
    terms:
        ``(operator, weight)`` pairs: each adds ``weight * operator^T operator`` to the
        precision (curvature, slope, anchors).
    ridge:
        Added to the diagonal (relative to its mean) so that ground no term reaches stays finite.
    """

    def __init__(self, shape, data_diag: np.ndarray, terms, ridge: float = 1e-9):
        self.shape = tuple(int(v) for v in shape)
        n = self.shape[0] * self.shape[1]
        d = np.asarray(data_diag, dtype=np.float64).reshape(n)
        self.terms = [(op.tocsr(), float(w)) for op, w in terms if w > 0 and op.shape[0] > 0]
        q = sp.diags(d)
        for op, w in self.terms:
            q = q + w * (op.T @ op)
        scale = max(float(q.diagonal().mean()), 1e-300)
        self.ridge = ridge * scale
        self.data_diag = d
        # Q is symmetric positive definite: pivots on the diagonal (no row exchanges, which strong
        # anchors otherwise provoke and which destroy the ordering's sparsity), columns ordered by
        # minimum degree on Q^T + Q
        self._lu = splu((q + self.ridge * sp.identity(n)).tocsc(), permc_spec="MMD_AT_PLUS_A",
                        diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def samples(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """``(count, ny, nx)`` draws of the coefficients' deviation from the mean."""
        n = self.shape[0] * self.shape[1]
        out = np.empty((count, n))
        for s in range(count):
            b = np.sqrt(self.data_diag + self.ridge) * rng.standard_normal(n)
            for op, w in self.terms:
                b += np.sqrt(w) * (op.T @ rng.standard_normal(op.shape[0]))
            out[s] = self._lu.solve(b)
        return out.reshape(count, *self.shape)

    def knot_std(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """Standard deviation ``(ny - 2, nx - 2)`` of the spline's value at its knots, from
        ``count`` samples."""
        x = self.samples(count, rng)
        # the knot value stencil (1, 4, 1) / 6 along rows, then columns (knot_stencils' "value",
        # applied as slices: a dense (n - 2, n) matrix product per axis costs n times more)
        h = (x[:, :-2] + 4.0 * x[:, 1:-1] + x[:, 2:]) / 6.0
        h = (h[:, :, :-2] + 4.0 * h[:, :, 1:-1] + h[:, :, 2:]) / 6.0
        return np.sqrt(np.mean(h * h, axis=0))
