"""The density trunk shared by the density models, and the physically shaded option.

:class:`DensityField` maps a normalised point ``x`` through the scene box to ``u`` in
``[0, 1]^3`` (:class:`~lunar_satnerf.encodings.UnitBox`), an encoding, and an MLP trunk to a raw
density ``r`` and a feature vector ``f``. Density is ``sigma = g(r) / thickness`` with ``g``
softplus or a clamped truncated exp, and ``thickness`` the altitude slab's thickness in
normalised units, so a raw output of 0 gives an optical depth of order 1 across the slab for
any scene size.

Flat-ground start (``options.ground_prior = g0``): the raw density gets a term
``g (z_0 - z) / thickness`` with a learnable gain ``g`` (initially ``g0``), ``z_0`` the middle
of the altitude slab, or the median height of the dataset's altimetry shots where it has any
(LOLA fixes the datum far better than the slab's middle, which is a margin choice). The term's
zero is raised by the depth ``d`` at which the prior alone reaches an optical depth of ln 2
(:func:`prior_median_depth`; 0.33 of the slab for ``g0 = 10``, 0.21 for 30, with softplus), so the
rendered (median) surface starts *at* that height, not ``d`` below it: training starts from a
soft ground at the datum, with upward
normals, instead of from a uniform fog that puts every ray's light on the slab's floor. It is
the terrain analogue of the sphere initialisation of SDF networks (Atzmon & Lipman 2020); the
MLP reshapes it from the first step.

Physically shaded option (``options.shading`` a reflectance model name): the surface normal is
``n = -grad r / |grad r|`` (density grows into the ground; ``r`` and ``sigma`` share their level
sets, and ``r`` has no vanishing softplus factor), taken by automatic differentiation in the
normalised frame (a similarity of the local frame, so angles are those in metres). With
``v = -d`` toward the camera and ``s`` toward the Sun, ``mu0 = n . s``, ``mu = n . v``, the
phase angle ``alpha = angle(s, v)``, and the reflectance ``R(mu0, mu, alpha)`` comes from
:mod:`lunar_satnerf.photometry` (McEwen's lunar-Lambert by default). While training the
gradient is taken with ``create_graph``, so the photometric loss shapes the geometry through
the normals (a second-order pass, about 2-3x the cost of a plain step).
"""

from __future__ import annotations

import abc
import math

import torch
import torch.nn.functional as F
from torch import nn

from ..activations import MLP
from ..encodings import UnitBox, frequency_encoding, make_encoding
from ..errors import ConfigError
from .base import FieldModel, SceneInfo

__all__ = ["DensityField", "TruncExp", "trunc_exp", "encode_direction"]

_EXP_MAX = 20.0   # forward clamp of the truncated exp: density stays below e^20 / thickness
_GRAD_MAX = 15.0  # backward clamp (Instant-NGP's trunc_exp clamps the gradient at 15)


class TruncExp(torch.autograd.Function):
    """``exp(min(x, 20))`` whose gradient is ``exp(clamp(x, -15, 15))`` (no overflow, no NaN)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=_EXP_MAX))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-_GRAD_MAX, _GRAD_MAX))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """Clamped truncated exponential (see :class:`TruncExp`)."""
    return TruncExp.apply(x)


def encode_direction(d: torch.Tensor, n_frequencies: int) -> torch.Tensor:
    """Unit directions ``(P, 3)`` -> ``(P, 3 (1 + 2 n_frequencies))`` frequency encoding."""
    return frequency_encoding(d, n_frequencies, include_input=True)


def prior_median_depth(gain: float, activation: str = "softplus") -> float:
    """Depth ``U`` below the ground term's zero, in slab thicknesses, where the flat-ground prior
    ``sigma(u) = act(gain u) / thickness`` alone reaches an optical depth of ln 2 from above.

    ``tau(U) = (1/gain) int_{-inf}^{gain U} act(v) dv``: for ``trunc_exp`` ``exp(gain U) / gain``,
    solved in closed form; for softplus the integral is the dilogarithm ``-Li2(-e^V)`` (scipy's
    ``spence``), inverted by bisection on [-40, 50] / gain.
    """
    target = math.log(2.0) * gain
    if activation == "trunc_exp":
        return math.log(target) / gain
    from scipy.special import spence

    def integral(v_hi: float) -> float:
        # int_{-inf}^{V} log(1 + e^v) dv = -Li2(-e^V), and Li2(z) = spence(1 - z)
        return float(-spence(1.0 + math.exp(v_hi)))

    lo, hi = -40.0, 50.0
    for _ in range(80):
        m = 0.5 * (lo + hi)
        lo, hi = (m, hi) if integral(m) < target else (lo, m)
    return 0.5 * (lo + hi) / gain


class DensityField(FieldModel):
    """Encoding + MLP trunk -> density and features; subclasses add heads in :meth:`shade`.

    Subclasses implement ``shade(feat, x, dirs, sun, image, normal, shadow_free) -> dict`` of
    per-sample channels including ``"radiance"``; ``normal`` is ``None`` unless the model is
    physically shaded (``self.physical``).
    """

    def __init__(self, config, scene: SceneInfo):
        super().__init__(config, scene)
        net, opts = config.network, config.options
        lo, hi = scene.box
        self.box = UnitBox(lo, hi)
        self.encoding = make_encoding(config.encoding, seed=config.seed)
        if config.encoding.coarse_to_fine > 0:
            self.encoding.set_progress(0.0)
        self.trunk = MLP(self.encoding.out_dim, net.hidden, net.layers, 1 + net.feature_dim, net.activation,
                         net.gaussian_scale, skips=net.skips)
        if net.density_activation not in ("softplus", "trunc_exp"):
            raise ConfigError(f"density_activation must be softplus or trunc_exp, got {net.density_activation!r}")
        self.density_activation = net.density_activation
        self.register_buffer("inv_thickness", torch.tensor(1.0 / max(scene.slab_thickness, 1e-9)))
        lo_h, hi_h = scene.normalization.altitude
        mid = 0.5 * (lo_h + hi_h)
        z_ground = float((mid - scene.normalization.centre[2]) / scene.normalization.scale)
        if float(opts.ground_prior) != 0.0 and scene.dataset is not None:
            from ..surface.anchors import dataset_altimetry_datum

            lola = dataset_altimetry_datum(scene.dataset, scene.normalization)
            z_ground = z_ground if lola is None else lola
        if float(opts.ground_prior) != 0.0:
            z_ground += prior_median_depth(float(opts.ground_prior), net.density_activation) * scene.slab_thickness
        # a buffer: a field rebuilt from its state dict gets the trained run's ground back
        self.register_buffer("z_mid", torch.tensor(z_ground))
        self.use_ground_prior = float(opts.ground_prior) != 0.0
        if self.use_ground_prior:
            self.ground_gain = nn.Parameter(torch.tensor(float(opts.ground_prior)))
        self.shading = opts.shading
        self.physical = opts.shading != "learned"
        if self.physical:
            from ..photometry import check_model

            check_model(opts.shading)
        self.normal_eps = float(opts.normal_eps)

    def on_step(self, step: int, progress: float) -> None:
        """Coarse to fine: open the encoding's bands over ``coarse_to_fine`` of the budget."""
        c2f = self.config.encoding.coarse_to_fine
        if c2f > 0:
            self.encoding.set_progress(progress / c2f)

    # ---- density -------------------------------------------------------------------------
    def _trunk(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.trunk(self.encoding(self.box(x)))
        raw = out[:, 0]
        if self.use_ground_prior:
            raw = raw + self.ground_gain * (self.z_mid - x[:, 2]) * self.inv_thickness
        return raw, out[:, 1:]

    def _activate(self, raw: torch.Tensor) -> torch.Tensor:
        g = F.softplus(raw) if self.density_activation == "softplus" else trunc_exp(raw)
        return g * self.inv_thickness

    def density(self, x: torch.Tensor) -> torch.Tensor:
        raw, _ = self._trunk(x)
        return self._activate(raw)

    def _trunk_with_normal(self, x: torch.Tensor):
        """``(raw, feat, normal)``; the normal ``-grad raw / |grad raw|`` by autograd.

        Under ``torch.no_grad`` (rendering) the gradient is still taken, then everything is
        detached; while training it keeps its graph (``create_graph``)."""
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            raw, feat = self._trunk(xg)
            (grad,) = torch.autograd.grad(raw.sum(), xg, create_graph=keep_graph)
            norm = grad.norm(dim=-1, keepdim=True).clamp_min(self.normal_eps)
            normal = -grad / norm
        if not keep_graph:
            raw, feat, normal = raw.detach(), feat.detach(), normal.detach()
        return raw, feat, normal

    def reflectance(self, normal: torch.Tensor, dirs: torch.Tensor, sun: torch.Tensor) -> torch.Tensor:
        """``R(mu0, mu, alpha)`` ``(P,)`` of the configured model for unit ``normal``, ``dirs``, ``sun``."""
        from ..photometry import photometric_angles, reflectance

        mu0, mu, alpha = photometric_angles(normal, sun, -dirs)
        return reflectance(self.shading, mu0, mu, alpha)

    # ---- the per-sample pass -------------------------------------------------------------
    def forward(self, x, dirs, sun, image, *, shadow_free: bool = False) -> dict:
        if self.physical:
            grad_on = torch.is_grad_enabled()
            raw, feat, normal = self._trunk_with_normal(x)
            with torch.set_grad_enabled(grad_on):
                out = self.shade(feat, x, dirs, sun, image, normal, shadow_free)
            out["normal_z"] = normal[:, 2]
        else:
            raw, feat = self._trunk(x)
            out = self.shade(feat, x, dirs, sun, image, None, shadow_free)
        out["sigma"] = self._activate(raw)
        return out

    @abc.abstractmethod
    def shade(self, feat, x, dirs, sun, image, normal, shadow_free) -> dict:
        """Per-sample channels (``"radiance"`` and the model's others) from trunk features."""
