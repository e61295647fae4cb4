"""S-NeRF (Derksen & Izzo 2021): albedo, sun visibility and ambient light.

Per sample, with ``f`` the trunk features and ``omega`` the sun direction:

.. math::

    c(x, \\omega) = A(x) \\, \\big(L(x, \\omega) \\, s(x, \\omega) + (1 - s(x, \\omega)) \\, a(\\omega)\\big)

* albedo ``A = sigmoid(head(f))`` (``2 sigmoid`` when physically shaded);
* sun visibility ``s``, the share of the Sun seen from ``x``, where the dataset's effects call
  for it (declared ``cast_shadows``, or no declared effects; 1 otherwise): with physical shading
  by default *geometric*, the transmittance of the density itself toward the Sun from each ray's
  surface point (:meth:`~lunar_satnerf.models.density.DensityField.sun_transmittance`), so
  shadows are cast by the geometry; or S-NeRF's learned head ``s = sigmoid(head([f, gamma(omega)]))``
  (``sun_visibility="on"``, the default for learned radiance). A learned head is a per-view
  appearance code: measured on ``large``, it let the big crater's shadowed floor fill in by up to
  45 m (the seed paper's failure) where the geometric visibility keeps it;
* ambient ``a = sigmoid(head(gamma(omega)))``: on the Moon there is no sky, so this is the light
  scattered into shadows by sunlit terrain, a function of the sun direction only
  (``options.ambient``);
* ``L = 1`` with learned shading (the original S-NeRF: shading is in ``A``, which is what
  makes a sun-conditioned head a per-view appearance code), or the reflectance
  ``R(mu0, mu, alpha)`` from the density normal with a reflectance model.

``shadow_free`` renders set ``s = 1``; relit renders pass another ``omega``. Channels:
``radiance``, ``albedo``, ``visibility``, ``ambient``.
"""

from __future__ import annotations

import torch

from ..activations import MLP
from .base import SceneInfo
from .density import DensityField, encode_direction
from .nerf import ALBEDO_MAX

__all__ = ["SNeRF", "build_snerf"]


class SNeRF(DensityField):
    """S-NeRF on any encoding (see the module docstring)."""

    has_sun_terms = True
    shadow_aware = True

    def __init__(self, config, scene: SceneInfo):
        super().__init__(config, scene)
        net, opts = config.network, config.options
        act, gs = net.activation, net.gaussian_scale
        self.dir_frequencies = net.direction_frequencies
        sun_dim = 3 * (1 + 2 * net.direction_frequencies)
        self.albedo_max = ALBEDO_MAX if self.physical else 1.0
        self.albedo_head = MLP(net.feature_dim, net.head_hidden, 1, 1, act, gs)
        self.use_visibility = self.visibility_mode == "learned"
        if self.use_visibility:
            # starts mostly lit (bias 2: s = 0.88), as most of a scene is
            self.visibility_head = MLP(net.feature_dim + sun_dim, net.head_hidden, 2, 1, act, gs, out_bias=2.0)
        self.use_ambient = bool(opts.ambient)
        if self.use_ambient:
            # starts dim (bias -3: a = 0.05): scattered light is a few percent of direct light
            self.ambient_head = MLP(sun_dim, net.head_hidden, 1, 1, act, gs, out_bias=-3.0)

    def shade(self, feat, x, dirs, sun, image, normal, shadow_free):
        albedo = self.albedo_max * torch.sigmoid(self.albedo_head(feat)[:, 0])
        sun_enc = encode_direction(sun, self.dir_frequencies)
        if self.use_visibility:
            vis = torch.sigmoid(self.visibility_head(torch.cat([feat, sun_enc], dim=-1))[:, 0])
        else:
            vis = torch.ones_like(albedo)
        if self.use_ambient:
            amb = torch.sigmoid(self.ambient_head(sun_enc)[:, 0])
        else:
            amb = torch.zeros_like(albedo)
        lit = torch.ones_like(vis) if shadow_free else vis
        out = {"albedo": albedo, "ambient": amb}
        if self.use_visibility:
            out["visibility"] = vis
        if self.physical:
            if self.visibility_mode == "geometric":  # visibility per ray, in shade_composite
                out.update(direct=albedo, shadowed=albedo * amb, indirect=torch.zeros_like(albedo))
            else:
                out.update(direct=albedo * lit, indirect=albedo * (1.0 - lit) * amb)
            return self.physical_radiance(out, normal, dirs, sun)
        out["radiance"] = albedo * (lit + (1.0 - lit) * amb)
        return out


def build_snerf(config, scene: SceneInfo) -> SNeRF:
    """Builder of ``snerf`` (anchors: ``config.options.anchors``)."""
    return SNeRF(config, scene)
