"""Rendering a view: rays, exact terrain hits, photometry, shadows and scattered light.

For every pixel centre the camera's ray (body-fixed, float64) is moved into the scene frame
(``LocalFrame.to_local`` / ``dirs_to_local``, float64) and intersected exactly with the terrain
(:func:`.raytrace.intersect`). At the hit ``P`` with true normal ``n``, Sun ``s`` and view
direction ``v = -d``:

    ``I/F = A(P) [ R(mu0, mu, alpha) V(P) + R(1, 1, 0) E(P) ]``

with ``A`` the albedo map, ``R`` the scene's reflectance model (:mod:`lunar_satnerf.photometry`),
``V`` the visible fraction of the solar disc (``cast_shadows``; 1 otherwise) and ``E`` the
irradiance scattered by the terrain (``secondary_illumination``, ``scattering.bounces`` times;
0 otherwise). A pixel whose ray misses
the terrain (beyond the simulated grid) is 0.

The per-view shadow mask is 1 where the hit point receives less than half of the solar disc
(cast shadow) or faces away from the Sun (``mu0 <= 0``, attached shadow), else 0
(:func:`.shadows.in_shadow`, the rule of the map-space ``truth/shadow_fraction.tif`` too).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..photometry import photometric_angles, reflectance
from . import scattering as _scattering
from . import shadows as _shadows
from .raytrace import intersect

__all__ = ["SceneModel", "RenderResult", "ViewRenderer", "render_view"]


@dataclass
class SceneModel:
    """Everything a view is rendered from (built once per scene)."""

    hf: object
    albedo: object
    frame: object
    model: str
    params: dict
    solar_disc_deg: float = 0.53
    caster: object = None          # shadows.ShadowCaster when cast_shadows is declared
    form_factors: object = None    # scattering.FormFactors when secondary_illumination is declared
    bounces: int = 1               # scatterings of secondary_illumination
    timings: dict = field(default_factory=dict)

    def add_time(self, effect: str, seconds: float) -> None:
        self.timings[effect] = self.timings.get(effect, 0.0) + float(seconds)

    def timed(self, effect: str, fn, *args):
        """``fn(*args)``, its wall time added to the timing of ``effect``."""
        t0 = time.perf_counter()
        out = fn(*args)
        self.add_time(effect, time.perf_counter() - t0)
        return out

    @property
    def normal_albedo(self) -> float:
        """``R(1, 1, 0)`` of the model: the response to diffuse light (1 except Hapke)."""
        return float(reflectance(self.model, 1.0, 1.0, 0.0, **self.params))


@dataclass
class RenderResult:
    """A rendered view: I/F image, shadow mask, the hit mask and the hit points (local)."""

    i_over_f: np.ndarray
    shadow_mask: np.ndarray
    hit: np.ndarray
    visible_fraction: np.ndarray


class ViewRenderer:
    """One view's renderer: the Sun in the scene frame and, for ``secondary_illumination``, the
    view's scattered-irradiance grid, computed once; then any set of pixels, rows or the whole
    image (:meth:`pixels`, :meth:`rows`), with the same value for a pixel whichever way it is
    asked for (the pixels are independent)."""

    def __init__(self, scene: SceneModel, camera, sun_body):
        self.scene, self.camera = scene, camera
        s = scene.frame.dirs_to_local(np.asarray(sun_body, dtype=np.float64))
        self.sun = s / np.linalg.norm(s)
        self._e_grid = None
        if scene.form_factors is not None:
            t0 = time.perf_counter()
            vis_fn = None
            if scene.caster is not None:
                def vis_fn(pts, nrm):
                    return scene.caster.visibility(pts, self.sun, scene.solar_disc_deg, normals=nrm)
            self._e_grid = scene.form_factors.irradiance(self.sun, scene.model, scene.params, vis_fn,
                                                         bounces=scene.bounces)
            scene.add_time("secondary_illumination", time.perf_counter() - t0)

    def pixels(self, pix: np.ndarray) -> RenderResult:
        """I/F, shadow mask, hit mask and visible solar fraction at image points ``pix`` ``(N, 2)``
        (column, row; pixel centres at half-integers), as flat ``(N,)`` arrays."""
        scene, s = self.scene, self.sun
        n = pix.shape[0]
        o_b, d_b = self.camera.rays(pix)
        o = scene.frame.to_local(o_b)
        d = scene.frame.dirs_to_local(d_b)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        t, hit = intersect(scene.hf, o, d)
        p = o[hit] + t[hit, None] * d[hit]
        normals = scene.hf.normals(p)
        mu0, mu, alpha = photometric_angles(normals, s[None, :], -d[hit])
        r = reflectance(scene.model, mu0, mu, alpha, **scene.params)
        vis = np.ones(p.shape[0])
        if scene.caster is not None:
            t0 = time.perf_counter()
            vis = scene.caster.visibility(p, s, scene.solar_disc_deg, normals=normals)
            scene.add_time("cast_shadows", time.perf_counter() - t0)
        radiance = r * vis
        if self._e_grid is not None:
            t0 = time.perf_counter()
            radiance = radiance + scene.normal_albedo * scene.form_factors.sample(self._e_grid, p[:, 0], p[:, 1])
            scene.add_time("secondary_illumination", time.perf_counter() - t0)
        img = np.zeros(n)
        img[hit] = scene.albedo(p[:, 0], p[:, 1]) * radiance
        mask = np.zeros(n, dtype=np.uint8)
        mask[hit] = _shadows.in_shadow(vis, mu0).astype(np.uint8)
        vfull = np.zeros(n)
        vfull[hit] = vis
        return RenderResult(img, mask, hit, vfull)

    def rows(self, r0: int, r1: int, step: int = 1) -> RenderResult:
        """The image rows ``r0, r0 + step, ... < r1``, every ``step``-th column, as ``(rows, cols)``
        arrays (``step`` > 1: a decimated image, for statistics of a view too large to hold)."""
        cols = np.arange(0.5, self.camera.width, step)
        rows = np.arange(r0 + 0.5, r1, step)
        cc, rr = np.meshgrid(cols, rows)
        flat = self.pixels(np.stack([cc.ravel(), rr.ravel()], axis=-1))
        shape = rr.shape
        return RenderResult(flat.i_over_f.reshape(shape), flat.shadow_mask.reshape(shape), flat.hit.reshape(shape),
                            flat.visible_fraction.reshape(shape))


def render_view(scene: SceneModel, camera, sun_body) -> RenderResult:
    """Render ``camera``'s whole image of the scene under the Sun direction ``sun_body`` (body-fixed)."""
    return ViewRenderer(scene, camera, sun_body).rows(0, camera.height)


def build_effects(scene: SceneModel, spec, bounds=None) -> None:
    """Precompute the declared terrain effects (shadow lookups, form factors), timed.

    ``bounds`` (the scene's local box) limits the scattering patches to it plus a quarter of its
    width on each side."""
    if spec.has("cast_shadows"):
        t0 = time.perf_counter()
        scene.caster = _shadows.ShadowCaster(scene.hf)
        scene.add_time("cast_shadows", time.perf_counter() - t0)
    if spec.has("secondary_illumination"):
        t0 = time.perf_counter()
        region = None
        if bounds is not None:
            e0, e1, n0, n1 = bounds
            m = 0.25 * max(e1 - e0, n1 - n0)
            region = (e0 - m, e1 + m, n0 - m, n1 + m)
        scene.form_factors = _scattering.FormFactors(scene.hf, scene.albedo, spec.scattering.patches,
                                                     spec.scattering.azimuths, region=region)
        scene.bounces = spec.scattering.bounces
        scene.add_time("secondary_illumination", time.perf_counter() - t0)
