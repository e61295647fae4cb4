"""NeRF-family density models: ``nerf``, ``rff`` and ``gaussnerf``.

One class, :class:`NeRF`, on any encoding: density and a one-band radiance. The three
registered names differ only in their configuration (registry defaults): ``nerf`` uses the
positional encoding, ``rff`` Gaussian random Fourier features (sigma = 1), ``gaussnerf`` no
encoding and Gaussian activations.

Radiance (``options.shading``):

* ``learned``: ``c(x, d) = sigmoid(head([f(x), gamma(d)]))``, view dependent as in NeRF (one
  band: lunar images are panchromatic). There is no sun term: such a model cannot relight.
* a reflectance model: ``c = A(x) R(mu0, mu, alpha)`` with the learned albedo
  ``A = 2 sigmoid(head(f))`` and the angles from the density normal
  (:class:`~lunar_satnerf.models.density.DensityField`); then it can relight (but casts no
  shadows).
"""

from __future__ import annotations

import torch

from ..activations import MLP
from .base import SceneInfo
from .density import DensityField, encode_direction

__all__ = ["NeRF", "build_nerf", "ALBEDO_MAX"]

#: upper bound of a physically shaded model's albedo, in normalised intensity units: images are
#: scaled so their 99.9th percentile is 1, and R is below 1 under oblique light
ALBEDO_MAX = 2.0


class NeRF(DensityField):
    """Density + radiance (see the module docstring). Channels: ``radiance`` (+ ``albedo``)."""

    def __init__(self, config, scene: SceneInfo):
        super().__init__(config, scene)
        net = config.network
        self.dir_frequencies = net.direction_frequencies
        dir_dim = 3 * (1 + 2 * net.direction_frequencies)
        self.has_sun_terms = self.physical
        if self.physical:
            self.albedo_head = MLP(net.feature_dim, net.head_hidden, 1, 1, net.activation, net.gaussian_scale)
        else:
            self.radiance_head = MLP(net.feature_dim + dir_dim, net.head_hidden, 1, 1, net.activation,
                                     net.gaussian_scale)

    def shade(self, feat, x, dirs, sun, image, normal, shadow_free):
        if self.physical:
            albedo = ALBEDO_MAX * torch.sigmoid(self.albedo_head(feat)[:, 0])
            terms = {"direct": albedo, "indirect": torch.zeros_like(albedo), "albedo": albedo}
            return self.physical_radiance(terms, normal, dirs, sun)
        h = torch.cat([feat, encode_direction(dirs, self.dir_frequencies)], dim=-1)
        return {"radiance": torch.sigmoid(self.radiance_head(h)[:, 0])}


def build_nerf(config, scene: SceneInfo) -> NeRF:
    """Builder of ``nerf``, ``rff`` and ``gaussnerf`` (anchors: ``config.options.anchors``)."""
    return NeRF(config, scene)
