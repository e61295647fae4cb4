"""The ``surface`` model: a learned height field with explicit lunar illumination.

The model of the reference paper's own proposal ("a learned distance function of the surface
geometry and an explicit illumination model"), built for the Moon:

**Geometry.** A height field ``z = h(x, y)`` over the scene's local (east, north) plane
(:class:`~lunar_satnerf.surface.heightfield.HeightField`: a multi-resolution cubic B-spline,
trained coarse to fine). The surface is the zero level of ``f = z - h``; density along a ray is
NeuS's logistic S-density of ``f`` (:mod:`lunar_satnerf.surface.density`) with a sharpness that
follows a schedule and can grow further by learning, composited by the field issue's renderer
(:func:`lunar_satnerf.render.composite`). Each ray gets a few samples in a band around its
first crossing of the surface (the height field says where that is), not a hundred across
the slab. Normals are exact, from the spline's derivatives.

**Illumination.** ``I = g_j A [R(mu0, mu, alpha) V + max(n . G_j, 0)] + o_j``
(:mod:`lunar_satnerf.surface.shading`): albedo ``A`` (a B-spline feature grid and a tiny MLP),
the reflectance ``R`` of :mod:`lunar_satnerf.photometry` (the dataset's declared model, else
lunar-Lambert) at the angles of the normal ``n``, the image's known sun and the ray; ``V`` the
visible fraction of the finite solar disc from marching the height field toward the Sun
(:mod:`lunar_satnerf.surface.visibility`); ``G_j`` the irradiance vector of the light scattered
by the sunlit terrain (times ``R(1, 1, 0)``), so that the scattered light a surface element
receives depends on its own (differentiable) normal; ``g_j``, ``o_j`` an optional per-image
gain and offset (exposure), the offset no brighter than the image's darkest pixels
(:func:`~lunar_satnerf.surface.preparation.dark_levels`), so that it cannot take the light
scattered into shadow for a constant. There is no sun-conditioned free shading head.

**Data term.** Squared error weighted per image by its inverse noise variance (relative to the
noisiest image, capped): a long exposure, whose shadows hold the faint scattered light, counts
accordingly; saturated pixels count only where the rendering is darker than they are.

**Priors.** A thin-plate curvature prior everywhere, and under a grazing Sun (lowest training
Sun below ``sparse_view_sun_deg``) a membrane prior on the ground that fewer training views
reach than the best-seen ground, weighted by the share of views it misses
(:meth:`SurfaceField.slope_prior_weight`): such ground has one slope component per image and no
parallax, and its height sets shadows tens of times longer than itself on the rest.

**Ambient choice: one bounce from the height field** (:mod:`lunar_satnerf.surface.ambient`),
not a learned low-frequency field. On the airless Moon scattered light is sunlight reflected by
nearby terrain; computing it from the model's own geometry, albedo and sun leaves it no free
parameters, so it cannot trade against the albedo or soak up shading and shadow signal (a
learned per-image field would), it vanishes on convex terrain, and it makes the albedo of a
permanently shadowed floor identifiable from the light its walls send it. It is on where the
dataset declares ``secondary_illumination`` (or declares no effects: real data).

**Absolute anchoring** (:mod:`lunar_satnerf.surface.anchors`): robust losses on the heights of
LOLA shots inside the scene and of tie points triangulated by the bundle-adjustment layer,
each optional (``anchors=("tiepoints", "lola")`` by default, ``()`` for none) and reported in
:attr:`SurfaceField.anchor_report`. With LOLA the height field also starts at the shots'
median height, so the DEM's datum comes out right without a post-hoc shift.

**Products.** The DEM is ``h`` itself (:meth:`SurfaceField.height_at`, used by
:func:`lunar_satnerf.products.extract_dem`); the albedo, shadow-free (``V = 1``, no scattered
light) and relit renders (any sun) come from the same terms; :meth:`SurfaceField.height_uncertainty`
is the uncertainty layer: the standard deviation of ``h`` from the diagonal of the
Gauss-Newton information of the photometric and anchor terms (a Laplace approximation,
estimated with random-sign probes), capped by the altitude slab.

Cost per step on 2 CPU cores: ``surface_samples`` (8) exact height-field evaluations per ray
(one 16-tap lookup each, after collapsing the pyramid once per step), two more for the sun
visibility, and detached lookups in a raster of the height field for the ray march and the
horizon search.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..config import option_field as _f
from ..errors import ConfigError
from ..photometry import REFLECTANCE_MODELS
from ..render import Composite, composite
from ..surface.ambient import AmbientRaster, patch_geometry, scattered_irradiance
from ..surface.density import band_sections, first_crossing, section_optical_depth
from ..surface.footprint import view_footprint
from ..surface.heightfield import FeatureField, HeightField, coarse_to_fine_weights, pyramid_resolutions
from ..surface.shading import direct_reflectance, surface_normal
from ..surface.visibility import SUN_ANGULAR_RADIUS_DEG, find_horizon, horizon_distances, sun_visibility
from ..anchors import ANCHOR_NAMES, check_anchor_names
from ..surface.preparation import (control_height_anchors, estimate_albedo, lola_height_anchors, median_phase, noise_weights,
                                   dark_levels, saturation_levels, tiepoint_height_anchors)
from .base import FieldModel, LossContext, SceneInfo

__all__ = ["SurfaceOptions", "SurfaceField", "build_surface", "ANCHOR_NAMES"]



def _increasing(v) -> str | None:
    """``None`` for a pair ``(a, b)`` with ``a < b``, else what it must be."""
    return None if float(v[0]) < float(v[1]) else "two angles, the first below the second"


@dataclass(frozen=True)
class SurfaceOptions:
    """Options of the ``surface`` model (``config.options``)."""

    anchors: tuple = _f(ANCHOR_NAMES, "absolute anchors: LOLA shots and / or triangulated tie points (their "
                                      "datum and tilt, or every point: tiepoint_mode); () for none", ANCHOR_NAMES)
    reflectance_model: str = _f("auto", "reflectance R: learned per scene (auto: lunar-Lambert with a fitted L(phase) "
                                        "and phase factor, literature priors), the dataset's declared model "
                                        "(declared; lunar-lambert when none is), or one of the photometry models",
                                ("auto", "declared") + tuple(REFLECTANCE_MODELS))
    photometry_prior_weight: float = _f(1e-6, "weight of the learned photometric parameters' prior (squared "
                                              "standardised deviations from the literature's values)", ge=0)
    height_lr_scale: float = _f(1.0, "learning rate of the height field's levels relative to the model's rate", gt=0)
    footprint_margin: float = _f(0.5, "how far the height field may reach beyond the scene's bounds to cover the "
                                      "ground the training views see, as a share of the bounds' extent (0: the "
                                      "bounds only)", ge=0)
    height_cell_gsd: float = _f(1.0, "cell size of the finest height-field level, in ground sample distances", gt=0)
    height_cells_max: int = _f(1024, "cap on the cells per side of the finest height-field level", ge=1)
    albedo_cell_gsd: float = _f(1.0, "cell size of the finest albedo-grid level, in ground sample distances", gt=0)
    albedo_features: int = _f(4, "channels of the albedo feature grid", ge=1)
    albedo_hidden: int = _f(32, "width of the albedo MLP's hidden layer", ge=1)
    coarsest_cells: int = _f(4, "cells per side of the coarsest level (at least; levels double)", ge=1)
    level_ramp: float = _f(0.5, "share of the budget over which the finer spline levels switch on, one after another", gt=0, le=1)
    surface_samples: int = _f(8, "samples (sections) per ray in the band around the surface", ge=1)
    band: float = _f(4.0, "half-width of the sampled band, in logistic widths 1/s of the S-density", gt=0)
    width_start_gsd: float = _f(3.0, "logistic width 1/s of the S-density at the start, in GSD", gt=0)
    width_end_gsd: float = _f(0.3, "logistic width 1/s at the end of its schedule, in GSD (learning may sharpen more)", gt=0)
    march_steps: int = _f(32, "steps of the detached ray march that finds each ray's first surface crossing", ge=1)
    horizon_steps: int = _f(48, "samples of the march toward the Sun (geometrically spaced)", ge=1)
    sun_widen: float = _f(6.0, "solar-disc radius multiplier at the start (soft shadows carry gradients); "
                               "it shrinks to the true disc with the coarse-to-fine schedule", ge=1)
    ambient_mode: str = _f("auto", "scattered light: one bounce from the height field (bounce), none (off), or "
                                   "auto (bounce where the dataset declares secondary_illumination or no effects)",
                           ("auto", "bounce", "off"))
    ambient_cells: int = _f(32, "cells per side of the raster the one-bounce sum runs on", ge=1)
    ambient_subsamples: int = _f(4, "points per side of the lattice over which each scattered-light patch's height, "
                                    "normal and sunlit share are averaged", ge=1)
    ambient_bounces: int = _f(1, "bounces of scattered light summed (each one more (patches x patches) product)",
                              ge=1)
    ambient_every: int = _f(50, "training steps between refreshes of the scattered-light rasters", ge=1)
    exposure: str = _f("auto", "per-image gain and offset: auto (on for real data, whose effects are not declared)",
                       ("auto", "on", "off"))
    lola_weight: float = _f(0.05, "weight of the LOLA anchor loss (mean pseudo-Huber of standardised residuals)", ge=0)
    control_weight: float = _f(0.05, "weight of the control-height anchor loss (mean pseudo-Huber of standardised "
                                     "residuals; the points' own sigma, no floor)", ge=0)
    lola_track_sigma_m: float = _f(1.0, "radial error of each LOLA track, metres: every track's shots share a "
                                        "height offset, learned under a Gaussian prior of this standard deviation "
                                        "(LOLA's orbits after crossover adjustment: 0.5-1 m, Mazarico et al. 2012; "
                                        "0: no per-track offsets)", ge=0)
    lola_track_shift: bool = _f(True, "learn a horizontal shift per LOLA track (its geolocation error, common to "
                                      "its shots: ~10 m for LOLA, Mazarico et al. 2012) under a Gaussian prior of "
                                      "the altimetry's declared horizontal sigma (altimetry_precision; declare "
                                      "~10 m for real LOLA files, which do not say: undeclared, no shift is "
                                      "learned), each shot keeping its footprint radius as its own; off: the "
                                      "declared sigma is each shot's own, on the local slope")
    tiepoint_weight: float = _f(0.02, "weight of the tie-point anchor loss", ge=0)
    tiepoint_mode: str = _f("plane", "what tie points anchor: the datum and tilt of the surface (plane) or every "
                                     "point's height (points)", ("plane", "points"))
    tiepoint_systematic_gsd: float = _f(0.5, "systematic error floor of the tie points' datum and tilt, in GSD "
                                             "(features matched under different suns shift together)", ge=0)
    curvature_weight: float = _f(0.1, "weight of the thin-plate curvature prior (keeps unobserved ground smooth)", ge=0)
    sparse_view_smoothing: float = _f(0.0, "extra weight of the curvature prior (multiple of curvature_weight) where "
                                           "fewer than two training views reach the ground", ge=0)
    slope_weight: float = _f(0.0, "weight of the membrane (slope) prior: ground no image informs continues level "
                                  "rather than along its boundary's tilt", ge=0)
    sparse_view_slope: float = _f(3.0, "weight of the membrane (slope) prior on ground that fewer training views "
                                       "reach than the best-seen ground, times the share of those views it misses "
                                       "(1 - n / n_max), under a grazing Sun (see sparse_view_sun_deg): such ground "
                                       "drifts with the long shadows it casts elsewhere (0: off)", ge=0)
    sparse_view_sun_deg: tuple[float, float] = _f((2.0, 5.0), "lowest training Sun elevations (deg) at and below "
                                                             "which sparse_view_slope applies in full, and at and "
                                                             "above which not at all (linear between): a shadow is "
                                                             "1 / tan(e) times its caster's height, 29x at 2 deg, "
                                                             "11x at 5 deg", ge=0, le=90, length=2,
                                                 check=_increasing)
    anchor_gsd_floor: float = _f(0.25, "floor of an anchor's height sigma, in GSD (what the height field resolves)", ge=0)
    albedo_headroom: float = _f(4.0, "upper bound of the albedo as a multiple of the initial albedo (at least 1)",
                                gt=1)
    albedo_init: float = _f(0.0, "initial albedo in normalised intensity units (0: estimated from the images)", ge=0)
    uncertainty_cell_gsd: float = _f(2.0, "cell size of the height level the uncertainty layer is computed on, in "
                                          "GSD (the finest level at least this coarse)", gt=0)
    uncertainty_knots_max: int = _f(2 ** 17, "cap on the control points of the uncertainty level (a coarser level "
                                             "beyond it): the sparse factorisation's memory grows faster than they "
                                             "do, ~0.7 GB at 2^17", ge=16)
    noise_weight_max: float = _f(3.0, "cap on the inverse-noise-variance weight of an image relative to the "
                                        "noisiest one (1: all images weigh the same)", ge=0)


def _height_extent(norm, footprint) -> tuple:
    """``(box, reach, reach_box)`` of the height field (normalised units): the encodings' box
    widened to the ground the views reach (``footprint``), the views reaching each node of the
    footprint's raster and that raster's box; without a footprint (no cameras known: a saved
    field being rebuilt) the encodings' box, and every node reached over the bounds plus 2 %,
    as the rays."""
    m = float(norm.scale)
    lo, hi = norm.box
    c = norm.centre

    def to_norm(b):
        return ((b[0] - c[0]) / m, (b[1] - c[0]) / m, (b[2] - c[1]) / m, (b[3] - c[1]) / m)

    box = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    if footprint is None:
        return box, torch.ones(2, 2, dtype=torch.uint8), to_norm((*norm.east_pad, *norm.north_pad))
    fb = to_norm(footprint.box)
    box = (min(box[0], fb[0]), max(box[1], fb[1]), min(box[2], fb[2]), max(box[3], fb[3]))
    return box, torch.as_tensor(footprint.counts, dtype=torch.uint8), fb


class SurfaceField(FieldModel):
    """The ``surface`` model (see the module docstring); built by :func:`build_surface`.

    Parameters
    ----------
    config:
        A :class:`~lunar_satnerf.config.FieldConfig` whose ``options`` is a
        :class:`SurfaceOptions`.
    scene:
        The :class:`~lunar_satnerf.models.base.SceneInfo`.
    gsd_m:
        Ground sample distance (m): sets the finest cell sizes and the sharpness schedule.
    anchors:
        :class:`~lunar_satnerf.surface.anchors.HeightAnchors` to train with.
    albedo_init:
        Initial albedo (normalised intensity units).
    anchor_info:
        What each requested anchor contributed or why it is absent (for the report).
    """

    has_sun_terms = True
    has_height_field = True

    def __init__(self, config, scene: SceneInfo, *, gsd_m: float, anchors=(), albedo_init: float = 0.3,
                 anchor_info: dict | None = None, footprint=None, phase_ref_deg: float = 30.0):
        super().__init__(config, scene)
        opts = config.options
        if not isinstance(opts, SurfaceOptions):
            raise ConfigError(f"model 'surface' needs SurfaceOptions, got {type(opts).__name__}")
        self.opts = opts
        norm = scene.normalization
        self.metres = float(norm.scale)  # metres per normalised unit
        lo, hi = norm.box
        box, reach, reach_box = _height_extent(norm, footprint)
        self.bounds = box
        # the height field's rectangle and the views reaching each node of a raster (holes where
        # none does): buffers, so that a saved field keeps them
        self.register_buffer("extent", torch.tensor(box, dtype=torch.float64))
        self.register_buffer("reach", reach)
        self.register_buffer("reach_box", torch.tensor(reach_box, dtype=torch.float64))
        self.register_buffer("gsd", torch.tensor(float(gsd_m), dtype=torch.float64))
        gsd_u = float(gsd_m) / self.metres
        extent = max(self.bounds[1] - self.bounds[0], self.bounds[3] - self.bounds[2])
        hres = pyramid_resolutions(extent / (opts.height_cell_gsd * gsd_u), opts.coarsest_cells, opts.height_cells_max)
        ares = pyramid_resolutions(extent / (opts.albedo_cell_gsd * gsd_u), opts.coarsest_cells, opts.height_cells_max)
        z0 = 0.5 * (float(lo[2]) + float(hi[2]))
        self.height = HeightField(self.bounds, hres, h0=z0)
        # the datum is set once (the LOLA median); the coarsest level carries any offset: a free
        # h0 would move the whole DEM by the optimiser's step times the scene's size
        self.height.h0.requires_grad_(False)
        # a height offset per LOLA track (normalised units; empty without tracks or with the option off)
        lola = next((a for a in anchors if a.kind == "lola"), None)
        n_tracks = lola.n_tracks if lola is not None and opts.lola_track_sigma_m > 0 else 0
        self.lola_track_offsets = nn.Parameter(torch.zeros(n_tracks))
        n_shift = lola.n_tracks if lola is not None and opts.lola_track_shift and lola.shift_sigma > 0 else 0
        self.lola_track_shifts = nn.Parameter(torch.zeros(n_shift, 2))
        self.albedo_net = FeatureField(self.bounds, ares, features=opts.albedo_features, hidden=opts.albedo_hidden,
                                       seed=config.seed)
        # the albedo's upper bound: a multiple of the starting albedo (a buffer, so a saved field
        # keeps it); the normalised albedo of a grazing-sun scene is several times 1
        self.register_buffer("albedo_max", torch.tensor(opts.albedo_headroom * max(float(albedo_init), 1.0)))
        a0 = min(max(float(albedo_init) / float(self.albedo_max), 1e-3), 1 - 1e-3)
        with torch.no_grad():
            self.albedo_net.mlp[-1].bias.fill_(math.log(a0 / (1 - a0)))
        # learned extra sharpness on top of the schedule: s = s_sched * (1 + softplus(beta))
        self.sharpness_extra = nn.Parameter(torch.tensor(-4.0))
        n = int(scene.n_images)
        self.use_exposure = opts.exposure == "on" or (opts.exposure == "auto" and scene.effects is None)
        self.log_gain = nn.Parameter(torch.zeros(n), requires_grad=self.use_exposure)
        self.offset = nn.Parameter(torch.zeros(n), requires_grad=self.use_exposure)
        # each image's offset is at most its dark level (surface.preparation.dark_levels; inf: free)
        self.register_buffer("offset_max", torch.full((n,), math.inf))
        self.use_ambient = opts.ambient_mode == "bounce" or (opts.ambient_mode == "auto" and scene.has_scattered_light)
        self.use_shadows = scene.has_cast_shadows
        train = list(scene.train_images) or list(range(n))
        elev = torch.asin(scene.sun[train, 2].double().clamp(-1, 1))
        self._min_sun_elevation = max(float(elev.min()), 0.0)
        self.reflectance = resolve_reflectance(opts.reflectance_model, scene)
        # the learned photometric function's parameters (l0, l1, f1) and its reference phase
        self.photometry_theta = nn.Parameter(torch.zeros(3), requires_grad=self.reflectance == "auto")
        self.register_buffer("phase_ref", torch.tensor(float(phase_ref_deg), dtype=torch.float64))
        self.anchors = list(anchors)
        self.anchor_info = dict(anchor_info or {})
        self.register_buffer("progress", torch.zeros((), dtype=torch.float64))
        # per-image saturation level (normalised intensity; inf: none) and loss weight
        self.register_buffer("saturation", torch.full((n,), math.inf), persistent=False)
        self.register_buffer("image_weight", torch.ones(n), persistent=False)
        # the scattered-light vectors of the training images and the step they were computed at:
        # buffers, so that a resumed run uses the same ones as an uninterrupted run
        c = opts.ambient_cells + 1
        self.register_buffer("ambient_vectors", torch.zeros(n if self.use_ambient else 0, c, c, 3))
        self.register_buffer("ambient_step", torch.tensor(-1, dtype=torch.long))
        # rendering (eval mode): one-bounce rasters per sun, valid while the weights do not change;
        # cleared whenever the mode is set (training changes the weights) and when a state is loaded
        self._ambient_cache: dict = {}
        # the height evaluator of the current training step, shared by the render and the anchors
        self._step_evaluator = None
        self._step = 0
        self._gsd_u = gsd_u
        self.set_progress(0.0)
        self._register_load_state_dict_pre_hook(self._resize_on_load)

    # ---- schedules ------------------------------------------------------------------------
    def set_progress(self, p: float) -> None:
        """Apply the schedules at training progress ``p`` in [0, 1]."""
        p = min(max(float(p), 0.0), 1.0)
        self.progress.fill_(p)
        end = self.opts.level_ramp
        self.height.set_level_weights(coarse_to_fine_weights(self.height.n_levels, p, 0.0, end))
        self.albedo_net.set_level_weights(coarse_to_fine_weights(len(self.albedo_net.resolutions), p, 0.0, end))

    def on_step(self, step: int, progress: float) -> None:
        """Before each training step: the step (refresh schedule) and the budget share used."""
        self._step = int(step)
        self.set_progress(progress)
        if self.use_exposure:  # projected: an offset pushed past its bound can come back
            with torch.no_grad():
                self.offset.copy_(torch.minimum(self.offset, self.offset_max.to(self.offset.dtype)))

    def _schedule(self) -> float:
        """Fraction of the annealing done (1 after the coarse-to-fine span)."""
        return min(float(self.progress) / max(self.opts.level_ramp, 1e-9), 1.0)

    def sharpness(self) -> torch.Tensor:
        """S-density sharpness ``s`` (1 / normalised units)."""
        q = self._schedule()
        w0, w1 = self.opts.width_start_gsd, self.opts.width_end_gsd
        width_gsd = w0 * (w1 / w0) ** q
        s_sched = 1.0 / (width_gsd * self._gsd_u)
        return s_sched * (1.0 + nn.functional.softplus(self.sharpness_extra))

    def sun_radius(self) -> float:
        """Angular radius (rad) of the solar disc used for shadows now.

        Widened by up to ``sun_widen`` early in training (softer shadow edges pass gradients
        to the occluders), but never beyond a quarter of the lowest training sun's elevation,
        so that the widened penumbra does not reach flat ground; it shrinks to the true disc
        with the coarse-to-fine schedule.
        """
        true = math.radians(SUN_ANGULAR_RADIUS_DEG)
        widen = 1.0 + (self.opts.sun_widen - 1.0) * (1.0 - self._schedule())
        return max(true, min(true * widen, 0.25 * self._min_sun_elevation))

    # ---- field values ---------------------------------------------------------------------
    def _albedo(self, aev, xy: torch.Tensor) -> torch.Tensor:
        return self.albedo_max * torch.sigmoid(aev(xy)[..., 0])

    def height_at(self, xy: torch.Tensor) -> torch.Tensor:
        """Heights ``(P,)`` (normalised local-ENU ``z``) at lateral points ``xy (P, 2)``.

        NaN where no training view reaches the ground (:meth:`reached`): no image constrains the
        height there. Everywhere else the height is defined, from the images where they say
        something and from the anchors and the smoothness prior where they do not (the
        uncertainty layer tells the two apart).
        """
        h = self.height(xy).h
        return torch.where(self.reached(xy), h, torch.full_like(h, math.nan))

    def reached(self, xy: torch.Tensor) -> torch.Tensor:
        """Whether some training view reaches the lateral points ``xy (P, 2)`` (bool ``(P,)``)."""
        return self.view_count(xy) > 0

    def view_count(self, xy: torch.Tensor) -> torch.Tensor:
        """Training views reaching the lateral points ``xy (P, 2)`` (long ``(P,)``): the nearest
        node of the :attr:`reach` raster (outside it: 0)."""
        x0, x1, y0, y1 = (float(v) for v in self.reach_box)
        rows, cols = self.reach.shape
        u = (xy[..., 0].double() - x0) / (x1 - x0) * (cols - 1)
        v = (xy[..., 1].double() - y0) / (y1 - y0) * (rows - 1)
        inside = (u >= -0.5) & (u <= cols - 0.5) & (v >= -0.5) & (v <= rows - 0.5)
        i = torch.clamp(torch.round(torch.nan_to_num(v)), 0, rows - 1).long()
        j = torch.clamp(torch.round(torch.nan_to_num(u)), 0, cols - 1).long()
        return torch.where(inside, self.reach[i, j].long(), torch.zeros_like(i))

    def prior_weight(self, xy: torch.Tensor) -> torch.Tensor:
        """Relative weight ``(P,)`` of the smoothness priors at ``xy (P, 2)``: ``1 +
        sparse_view_smoothing`` where fewer than two training views reach the ground (no stereo:
        at a grazing sun shading alone lets the height wander), else 1."""
        k = self.opts.sparse_view_smoothing
        one = torch.ones(xy.shape[:-1], dtype=xy.dtype, device=xy.device)
        return one if k <= 0 else torch.where(self.view_count(xy) < 2, one * (1.0 + k), one)

    def slope_prior_weight(self, xy: torch.Tensor) -> torch.Tensor:
        """Weight ``(P,)`` of the membrane (slope) prior at ``xy (P, 2)``: ``slope_weight +
        k (1 - n / n_max)`` with ``n`` the training views reaching the ground (:meth:`view_count`),
        ``n_max`` the most that reach any of it and ``k`` ``sparse_view_slope`` under a grazing Sun
        (ramped off between the elevations of ``sparse_view_sun_deg``).

        Measured on issue 15's polar scene (8 views of 256 px, Sun 0.7-1.5 deg, 240 s): without
        the sparse-view term the ground that 1-6 of the 7 training views reach sank 13-39 m
        below the truth (lit-cell MAE 40 m, DEM MAE 22 m); with it (3.0) lit MAE 1.7 m, DEM MAE
        2.3 m, and the permanently shadowed floor (reached by every view: no prior) 6.7 m. Under
        a higher Sun it hurts: on the Mitsuba scene of Hadley Rille at 5-12 deg, where the ground
        beyond the bounds that fewer views reach holds the rille's walls, the highest cast-shadow
        cell went from 3.4 to 7.6 GSD too high (45 cells over 2 GSD, 14 without), hence the ramp.
        """
        n = self.view_count(xy).to(xy.dtype)
        n_max = max(float(self.reach.max()), 1.0)
        return self.opts.slope_weight + self._sparse_slope_weight() * torch.clamp(1.0 - n / n_max, min=0.0)

    def _sparse_slope_weight(self) -> float:
        """``sparse_view_slope`` ramped by the lowest training Sun's elevation between the two
        angles of ``sparse_view_sun_deg`` (full at or below the first, none at or above the second)."""
        lo, hi = (math.radians(float(a)) for a in self.opts.sparse_view_sun_deg)
        e = self._min_sun_elevation
        ramp = 1.0 if e <= lo else (0.0 if e >= hi else (hi - e) / (hi - lo))
        return float(self.opts.sparse_view_slope) * ramp

    @property
    def has_slope_prior(self) -> bool:
        """Whether the membrane prior acts anywhere (a uniform weight, or ground fewer views reach)."""
        return self.opts.slope_weight > 0 or (self._sparse_slope_weight() > 0
                                              and int(self.reach.min()) < int(self.reach.max()))

    def albedo_at(self, xy: torch.Tensor) -> torch.Tensor:
        """Albedo ``(P,)`` (normalised intensity units) at lateral points ``xy (P, 2)``."""
        return self._albedo(self.albedo_net.evaluator(), xy)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Logistic density ``s sigmoid(-s f)`` at points ``x (P, 3)`` (a vertical ray's view).

        The S-density proper depends on the ray direction (``max(-df/dt, 0)``); this
        direction-free form serves callers that only know points (occupancy grids).
        """
        s = self.sharpness()
        f = x[..., 2] - self.height(x[..., :2]).h
        return s * torch.sigmoid(-s * f)

    def forward(self, x, dirs, sun, image, *, shadow_free: bool = False) -> dict:
        """Per-sample density (NeuS's continuous S-density) and radiance at points ``x (P, 3)``.

        Used by generic callers; :meth:`render_rays` is the fast path that samples near the
        surface. Visibility is marched from each point's vertical projection onto the surface.
        """
        hev = self.height.evaluator()
        aev = self.albedo_net.evaluator()
        s = self.sharpness()
        hs = hev(x[..., :2], order=1)
        f = x[..., 2] - hs.h
        dfdt = dirs[..., 2] - hs.hx * dirs[..., 0] - hs.hy * dirs[..., 1]
        sigma = s * torch.sigmoid(-s * f) * torch.clamp(-dfdt, min=0.0)
        p_xy = x[..., :2]
        vis = self._visibility(hev, hev.raster(), p_xy, sun, shadow_free)
        amb = None if shadow_free else self._ambient_for(image, sun, p_xy)
        rad, alb = self._radiance(aev, p_xy, hs, sun, -dirs, vis, amb, image)
        return {"sigma": sigma, "radiance": rad, "albedo": alb, "visibility": vis}

    # ---- rendering ------------------------------------------------------------------------
    def _visibility(self, hev, raster, p_xy, sun, shadow_free: bool) -> torch.Tensor:
        if shadow_free or not self.use_shadows:
            return torch.ones(p_xy.shape[:-1], dtype=p_xy.dtype, device=p_xy.device)
        h_p = hev(p_xy).h
        dmin = 0.5 * (self.bounds[1] - self.bounds[0]) / self.height.resolutions[-1]
        dmax = math.hypot(self.bounds[1] - self.bounds[0], self.bounds[3] - self.bounds[2])
        dist = horizon_distances(dmin, dmax, self.opts.horizon_steps)
        q, dq = find_horizon(raster, p_xy.detach(), h_p.detach(), sun, dist)
        h_q = hev(q).h
        return sun_visibility(h_p, h_q, dq, sun, self.sun_radius())

    def _radiance(self, aev, xy, hs, sun, view, vis, amb, image):
        """Radiance and albedo; ``amb`` holds irradiance vectors ``G`` (``(..., 3)``) or None.

        The scattered light received is ``max(n . G, 0)`` with the differentiable normal ``n``,
        so light from the terrain carries shape information where the Sun never shines.
        """
        albedo = self._albedo(aev, xy)
        normal = surface_normal(hs.hx, hs.hy)
        refl = direct_reflectance(normal, sun, view, self.photometric_function())
        light = refl * vis
        if amb is not None:
            light = light + torch.clamp((normal * amb).sum(-1), min=0.0)
        rad = albedo * light
        if self.use_exposure:
            g = self.log_gain - self.log_gain.mean()
            rad = rad * torch.exp(g)[image] + self.exposure_offsets()[image]
        return rad, albedo

    def render_rays(self, rays, sampling=None, *, train: bool = False, generator=None, occupancy=None,
                    shadow_free: bool = False, **kw) -> Composite:
        """Render a :class:`~lunar_satnerf.render.RayBatch` with samples near the surface.

        Each ray's first crossing ``t*`` of the surface is found on a detached raster of the
        height field; ``surface_samples`` sections span ``|f| <= band / s`` around it (jittered
        in training), the S-density's optical depths are composited by
        :func:`~lunar_satnerf.render.composite` with an opaque end. Channels: ``radiance``,
        ``albedo``, ``visibility`` (of the Sun at the crossing) and ``ambient`` (the scattered
        light received, ``max(n . G, 0)``).

        The density renderer's overrides (``n_coarse``, ``extra_edges``, ``opaque_floor``, an
        occupancy grid, ...) have no meaning for a model that samples its own band: any that is
        given (not ``None``) is refused with :class:`ConfigError`.
        """
        given = sorted(k for k, v in {**kw, "occupancy": occupancy}.items() if v is not None)
        if given:
            raise ConfigError(f"the surface model samples its own band around the height field; it takes no "
                              f"renderer override ({', '.join(given)})")
        perturb = bool(train and (sampling is None or getattr(sampling, "perturb", True)))
        return self._render(rays, perturb=perturb, generator=generator, shadow_free=shadow_free)

    def _render(self, rays, *, perturb: bool = False, generator=None, shadow_free: bool = False,
                hev=None) -> Composite:
        o, d = rays.origins, rays.dirs
        hev = self.height.evaluator() if hev is None else hev
        if self.training:
            self._step_evaluator = hev  # reused by auxiliary_losses of the same step
        raster = hev.raster()
        aev = self.albedo_net.evaluator()
        s = self.sharpness()
        t_star, _ = first_crossing(raster, o, d, rays.near, rays.far, steps=self.opts.march_steps)
        slope = torch.clamp(d[:, 2].abs(), min=0.2)
        half_t = (self.opts.band / s).detach() / slope
        edges, t = band_sections(t_star, half_t, self.opts.surface_samples, jitter=perturb, generator=generator)
        delta = edges[:, 1:] - edges[:, :-1]
        pts = o[:, None, :] + t[..., None] * d[:, None, :]
        hs = hev(pts[..., :2], order=1)
        f = pts[..., 2] - hs.h
        dfdt = d[:, None, 2] - hs.hx * d[:, None, 0] - hs.hy * d[:, None, 1]
        sigma = section_optical_depth(f, dfdt, delta, s) / delta
        p_star = (o + t_star[:, None] * d)[:, :2]
        sun = rays.sun
        vis = self._visibility(hev, raster, p_star, sun, shadow_free)
        amb = None if shadow_free else self._ambient_for(rays.image, sun, p_star, hev=hev, aev=aev, raster=raster)
        n = t.shape[1]
        rad, alb = self._radiance(aev, pts[..., :2], hs, sun[:, None, :], -d[:, None, :], vis[:, None],
                                  None if amb is None else amb[:, None, :], rays.image[:, None])
        channels = {"radiance": rad, "albedo": alb, "visibility": vis[:, None].expand(-1, n)}
        if amb is not None:
            normal = surface_normal(hs.hx, hs.hy)
            channels["ambient"] = torch.clamp((normal * amb[:, None, :]).sum(-1), min=0.0).detach()
        comp = composite(sigma, edges, t, channels, opaque_floor=True)
        comp.samples["image"] = rays.image
        return comp

    # ---- scattered light ------------------------------------------------------------------
    @torch.no_grad()
    def ambient_rasters(self, suns: torch.Tensor, hev=None, aev=None, raster=None) -> torch.Tensor:
        """Scattered-light irradiance vectors ``R(1, 1, 0) G`` ``(J, c + 1, c + 1, 3)`` for suns ``(J, 3)``.

        The patches are the cells of a ``c x c`` raster (``ambient_cells``) about its nodes over
        the height field's rectangle; each patch's height, normal and direct illumination
        (``max(mu0, 0) V``) are means over a ``k x k`` lattice of the current height field
        (``ambient_subsamples``), so that a patch whose top alone is sunlit sends light in
        proportion; ``ambient_bounces`` bounces are summed
        (:func:`lunar_satnerf.surface.ambient.scattered_irradiance`).
        """
        hev = self.height.evaluator() if hev is None else hev
        aev = self.albedo_net.evaluator() if aev is None else aev
        raster = hev.raster() if raster is None else raster
        c, k = self.opts.ambient_cells, self.opts.ambient_subsamples
        x0, x1, y0, y1 = self.bounds
        dx, dy = (x1 - x0) / c, (y1 - y0) / c
        yy, xx = torch.meshgrid(torch.linspace(y0, y1, c + 1), torch.linspace(x0, x1, c + 1), indexing="ij")
        xy = torch.stack([xx, yy], -1).reshape(-1, 2)
        off = (torch.arange(k, dtype=xy.dtype) + 0.5) / k - 0.5
        oy, ox = torch.meshgrid(off * dy, off * dx, indexing="ij")
        sub = xy[:, None, :] + torch.stack([ox, oy], -1).reshape(1, -1, 2)  # (M, k^2, 2)
        hs = hev(sub.reshape(-1, 2), order=1)
        sub_n = surface_normal(hs.hx, hs.hy).view(xy.shape[0], -1, 3)
        normal = torch.nn.functional.normalize(sub_n.mean(1), dim=-1)
        pts = torch.cat([xy, hs.h.view(xy.shape[0], -1).mean(1, keepdim=True)], -1)
        area = dx * dy / normal[:, 2].clamp_min(0.05)
        geom = patch_geometry(pts, normal, area, raster, azimuths=16, step=min(dx, dy),
                              steps=int(math.ceil(math.hypot(c, c))) + 1)
        albedo = self._albedo(aev, xy) * float(self.scene.intensity_scale)  # physical albedo
        one = torch.ones(())
        func = self.photometric_function(detached=True)
        r110 = float(func(one, one, torch.zeros(()))) if self.reflectance != "auto" else 1.0
        out = []
        for sun in suns:
            sun = sun.to(xy.dtype)
            vis = self._visibility(hev, raster, sub.reshape(-1, 2), sun.expand(sub.shape[0] * sub.shape[1], 3), False)
            mu0 = torch.clamp((sub_n.reshape(-1, 3) * sun).sum(-1), min=0.0)
            direct = (mu0 * vis).view(xy.shape[0], -1).mean(1)
            out.append(r110 * scattered_irradiance(geom, albedo, normal, sun, direct, func, vector=True,
                                                   bounces=self.opts.ambient_bounces, diffuse=r110))
        return torch.stack(out).view(len(suns), c + 1, c + 1, 3)

    def _ambient_for(self, image, sun, xy, hev=None, aev=None, raster=None):
        """Irradiance vectors ``(..., 3)`` at ``xy`` for each ray's image (training) or sun
        (rendering), or None without scattered light."""
        if not self.use_ambient:
            return None
        suns_img = self.scene.sun.to(sun.dtype)
        if self.training:
            every = self.opts.ambient_every
            due = self._step - self._step % every  # refreshed at steps 0, every, 2 every, ...
            if int(self.ambient_step) != due:
                self.ambient_vectors.copy_(self.ambient_rasters(suns_img, hev, aev, raster))
                self.ambient_step.fill_(due)
            return AmbientRaster(self.ambient_vectors, self.bounds)(image.expand(xy.shape[:-1]), xy)
        # rendering: one raster per distinct sun of the batch, cached until the weights change
        uniq, inverse = torch.unique(sun.reshape(-1, 3).detach(), dim=0, return_inverse=True)
        rasters = []
        for u in uniq:
            key = tuple(round(float(v), 7) for v in u)
            if key not in self._ambient_cache:
                if len(self._ambient_cache) > 16:
                    self._ambient_cache.clear()
                self._ambient_cache[key] = self.ambient_rasters(u[None], hev, aev, raster)[0]
            rasters.append(self._ambient_cache[key])
        amb = AmbientRaster(torch.stack(rasters), self.bounds)
        flat_xy = xy.reshape(-1, 2)
        idx = inverse.reshape(-1)
        if idx.numel() != flat_xy.shape[0]:
            idx = idx.expand(flat_xy.shape[0])
        return amb(idx, flat_xy).reshape(*xy.shape[:-1], 3)

    # ---- losses ---------------------------------------------------------------------------
    def photometric_loss(self, result, target: torch.Tensor):
        """Noise-weighted squared error, one-sided where the pixel is saturated.

        ``loss = mean_r w_j(r) (I_r - I_obs,r)^2`` with ``w_j`` the image's inverse noise
        variance relative to the noisiest image (:attr:`image_weight`, which weighs 1; capped at
        ``noise_weight_max``): a long exposure, whose I/F per DN is small, weighs more, which
        lets the faint scattered light of its shadows count. A saturated pixel (at its image's
        :attr:`saturation` level) says only that the scene is at least that bright: its residual
        counts only where the rendering is darker (long exposures saturate on sunlit ground).
        The reported ``mse`` is unweighted (for PSNR).
        """
        pred = result.channels["radiance"]
        resid = pred - target
        image = result.samples.get("image")
        if image is not None and bool(torch.isfinite(self.saturation).any()):
            over = target >= self.saturation[image] * (1.0 - 1e-6)
            resid = torch.where(over, torch.clamp(resid, max=0.0), resid)
        sq = resid * resid
        mse = torch.mean(sq)
        loss = mse if image is None else torch.mean(sq * self.image_weight[image])
        return loss, {"mse": mse.detach()}

    def auxiliary_losses(self, ctx: LossContext) -> dict:
        """Anchor losses (``anchor_lola``, ``anchor_tiepoints``, ``anchor_control``) and the curvature prior."""
        out = {}
        hev = self._step_evaluator if self._step_evaluator is not None else self.height.evaluator()
        self._step_evaluator = None
        weights = {"lola": self.opts.lola_weight, "tiepoints": self.opts.tiepoint_weight,
                   "control": self.opts.control_weight}
        for a in self.anchors:
            w = weights.get(a.kind, 0.0)
            if w > 0 and len(a):
                out[f"anchor_{a.kind}"] = w * a.loss(hev, **self._track_terms(a))
        if self.reflectance == "auto" and self.opts.photometry_prior_weight > 0:
            fam = self.photometric_function()
            z = (self.photometry_theta - torch.tensor(fam.prior_mean)) / torch.tensor(fam.prior_sigma)
            out["photometry_prior"] = self.opts.photometry_prior_weight * (z * z).sum()
        slope_prior = self.has_slope_prior
        if self.opts.curvature_weight > 0 or slope_prior:
            g = ctx.generator
            xy = torch.rand(1024, 2, generator=g, device=self.height.h0.device)
            x0, x1, y0, y1 = self.bounds
            xy = torch.stack([x0 + (x1 - x0) * xy[:, 0], y0 + (y1 - y0) * xy[:, 1]], -1)
            hs = hev(xy, order=2)
            if self.opts.curvature_weight > 0:
                # second derivatives times the GSD: the change of slope across one ground sample
                bend = ((hs.hxx ** 2 + 2 * hs.hxy ** 2 + hs.hyy ** 2) * self.prior_weight(xy)).mean()
                out["curvature"] = self.opts.curvature_weight * bend * self._gsd_u ** 2
            if slope_prior:
                out["slope"] = ((hs.hx ** 2 + hs.hy ** 2) * self.slope_prior_weight(xy)).mean()
        return out

    def param_groups(self, lr: float, grid_lr_scale: float) -> list[dict]:
        """Two groups: the height field's levels at ``height_lr_scale`` times the rate, the rest
        at the rate (the spline units already precondition the levels among themselves)."""
        height = [p for p in self.height.pyramid.parameters() if p.requires_grad]
        ids = {id(p) for p in height}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        return [{"params": height, "lr": lr * self.opts.height_lr_scale, "lr_scale": self.opts.height_lr_scale},
                {"params": rest, "lr": lr, "lr_scale": 1.0}]

    @property
    def lateral_bounds(self):
        """The height field's rectangle in local metres: the training rays of all the ground the
        views reach (:mod:`lunar_satnerf.surface.footprint`) train it."""
        c = self.scene.normalization.centre
        x0, x1, y0, y1 = self.bounds
        return (x0 * self.metres + c[0], x1 * self.metres + c[0], y0 * self.metres + c[1], y1 * self.metres + c[1])

    def photometric_function(self, detached: bool = False):
        """The reflectance ``R(mu0, mu, alpha_deg)`` the model renders with: the learned
        :class:`~lunar_satnerf.photometry.LunarLambertFamily` (``reflectance_model="auto"``) or
        the named model (with its default parameters)."""
        from .. import photometry

        if self.reflectance == "auto":
            theta = self.photometry_theta.detach() if detached else self.photometry_theta
            return photometry.LunarLambertFamily(theta, float(self.phase_ref))
        name = self.reflectance
        return lambda mu0, mu, alpha: photometry.reflectance(name, mu0, mu, alpha)

    @property
    def photometry_report(self) -> dict:
        """The reflectance model in use and its parameters: for the learned function (the
        default), lunar-Lambert with its fitted ``L`` offset and slope, phase slope and reference
        phase; for a named model its fixed parameters (Hapke's defaults)."""
        from .. import photometry

        if self.reflectance == "auto":
            fam = self.photometric_function(detached=True)
            return {"model": "lunar-lambert", "learned": True, "parameters": fam.parameters(),
                    "prior_mean": dict(zip(fam.NAMES, fam.prior_mean))}
        params = dict(photometry.HAPKE_DEFAULTS) if self.reflectance == "hapke" else {}
        return {"model": self.reflectance, "learned": False, "parameters": params}

    def exposure_offsets(self) -> torch.Tensor:
        """Each image's exposure offset ``(n,)`` (normalised intensity), at most its dark level."""
        return torch.minimum(self.offset, self.offset_max.to(self.offset.dtype))

    @property
    def exposure_report(self) -> dict:
        """Whether per-image gain and offset are learned and, if so, their values: gain, offset
        and its bound (the image's dark level) in I/F."""
        if not self.use_exposure:
            return {"learned": False}
        scale = float(self.scene.intensity_scale)
        g = (self.log_gain - self.log_gain.mean()).detach().exp().double().numpy()
        off = self.exposure_offsets().detach().double().numpy() * scale
        cap = self.offset_max.detach().double().numpy() * scale
        return {"learned": True, "gain": [float(v) for v in g], "offset_if": [float(v) for v in off],
                "offset_max_if": [float(v) if math.isfinite(v) else None for v in cap]}

    # ---- anchors and products -------------------------------------------------------------
    def _track_terms(self, anchors) -> dict:
        """The per-track offsets and their prior for :meth:`HeightAnchors.loss` of ``anchors``."""
        if anchors.kind != "lola" or anchors.track is None:
            return {}
        out = {}
        if self.lola_track_offsets.numel():
            out.update(track_offsets=self.lola_track_offsets, track_sigma=self.opts.lola_track_sigma_m / self.metres)
        if self.lola_track_shifts.numel():
            out.update(track_shifts=self.lola_track_shifts, shift_sigma=float(anchors.shift_sigma))
        return out

    @property
    def anchor_report(self) -> dict:
        """Per requested anchor: points used, residual statistics now (m), or why it is absent."""
        rep = {}
        hev = self.height.evaluator()
        for name, info in self.anchor_info.items():
            rep[name] = dict(info)
        for a in self.anchors:
            entry = rep.setdefault(a.kind, {})
            entry.update(a.info)
            terms = self._track_terms(a)
            entry["residual_now"] = a.residual_stats(hev, self.metres, terms.get("track_shifts"))
            if "track_offsets" in terms:
                off = self.lola_track_offsets.detach().double().numpy() * self.metres
                entry["track_offsets_m"] = {"tracks": int(off.size), "rms": float(np.sqrt(np.mean(off ** 2))),
                                            "max_abs": float(np.max(np.abs(off)))}
            if "track_shifts" in terms:
                sh = self.lola_track_shifts.detach().double().numpy() * self.metres
                entry["track_shifts_m"] = {"tracks": int(sh.shape[0]), "prior_sigma": float(a.shift_sigma * self.metres),
                                           "rms_east": float(np.sqrt(np.mean(sh[:, 0] ** 2))),
                                           "rms_north": float(np.sqrt(np.mean(sh[:, 1] ** 2))),
                                           "max_abs": float(np.max(np.abs(sh)))}
        return rep

    def uncertainty_level(self) -> int:
        """The height level the uncertainty is computed on: the finest whose cells are at least
        ``uncertainty_cell_gsd`` GSD and whose control points are at most
        ``uncertainty_knots_max`` (the coarsest when none is)."""
        res = self.height.resolutions
        cells = [(self.bounds[1] - self.bounds[0]) / r for r in res]
        ok = [k for k, c in enumerate(cells) if c >= self.opts.uncertainty_cell_gsd * self._gsd_u * (1 - 1e-9)
              and (res[k] + 3) ** 2 <= self.opts.uncertainty_knots_max]
        return ok[-1] if ok else 0

    @torch.no_grad()
    def height_uncertainty(self, rays, target: torch.Tensor, *, n_rays: int | None = None, batch: int = 4096,
                           probes: int = 4, samples: int = 64, generator: torch.Generator | None = None) -> np.ndarray:
        """Standard deviation (m) of ``h`` at the knots of :meth:`uncertainty_level`, ``(r + 1, r + 1)``.

        The Laplace approximation of the training objective as a sparse Gaussian field
        (:mod:`lunar_satnerf.surface.laplace`): the data term's diagonal from ``probes``
        random-sign probes over ``rays``, exact curvature / slope priors and anchors, marginal
        variances from ``samples`` perturbation draws. Capped at the altitude slab's thickness.

        Parameters
        ----------
        rays:
            A :class:`~lunar_satnerf.render.RayBatch` of training rays (a sample of them).
        target:
            ``(R,)`` their observed normalised intensities.
        n_rays:
            How many training rays the model trained on (the sample's information is scaled up
            to them; default: the sample's size).
        """
        import scipy.sparse as sp

        from ..surface.laplace import GaussianHeights, bspline_design, curvature_operator, slope_operator

        level = self.uncertainty_level()
        param = self.height.pyramid.levels[level]
        unit = float(self.height.level_weight[level] * self.height.unit[level])
        cells = self.height.resolutions[level]
        weight = self.image_weight
        was = self.training
        self.eval()
        try:
            sq = []
            for a in range(0, len(rays), batch):
                sel = rays.select(slice(a, a + batch))
                r = self._render(sel).channels["radiance"] - target[a:a + batch]
                sq.append(weight[sel.image] * r * r)
            sigma_i2 = max(float(torch.cat(sq).mean()), 1e-12)
            info = torch.zeros_like(param[0], dtype=torch.float64)
            for _ in range(probes):
                for a in range(0, len(rays), batch):
                    sel = rays.select(slice(a, a + batch))
                    with torch.enable_grad():
                        val = self._render(sel).channels["radiance"] * torch.sqrt(weight[sel.image])
                        v = torch.randint(0, 2, val.shape, generator=generator).to(val.dtype) * 2 - 1
                        (g,) = torch.autograd.grad((val * v).sum(), param, allow_unused=True)
                    if g is not None:
                        info += (g[0].double() / unit) ** 2 / probes
        finally:
            self.train(was)
        n_all = float(n_rays or len(rays))
        data = info.numpy() * (n_all / max(len(rays), 1)) / sigma_i2
        ny, nx = data.shape
        x0, x1, y0, y1 = self.bounds
        dx, dy = (x1 - x0) / cells, (y1 - y0) / cells
        knots = (ny - 2) * (nx - 2)
        yy, xx = torch.meshgrid(torch.linspace(y0, y1, ny - 2, dtype=torch.float64),
                                torch.linspace(x0, x1, nx - 2, dtype=torch.float64), indexing="ij")
        kxy = torch.stack([xx, yy], -1).reshape(-1, 2)
        pw = self.prior_weight(kxy).double().numpy()
        curv = sp.diags(np.sqrt(np.tile(pw, 3))) @ curvature_operator(ny, nx, dx, dy)  # as trained, per knot
        sw = self.slope_prior_weight(kxy).double().numpy()
        slope = sp.diags(np.sqrt(np.tile(sw, 2))) @ slope_operator(ny, nx, dx, dy)
        terms = [(curv, n_all * self.opts.curvature_weight * self._gsd_u ** 2 /
                  (sigma_i2 * knots)),
                 (slope, n_all / (sigma_i2 * knots))]
        weights = {"lola": self.opts.lola_weight, "tiepoints": self.opts.tiepoint_weight,
                   "control": self.opts.control_weight}
        for anc in self.anchors:
            if len(anc) and anc.mode == "points" and weights.get(anc.kind, 0.0) > 0:
                shifts = self._track_terms(anc).get("track_shifts")
                axy = anc.positions(None if shifts is None else shifts.detach())
                hs = self.height.evaluator()(axy, order=1)
                sig = torch.sqrt(anc.sigma ** 2 + (hs.hx ** 2 + hs.hy ** 2) * anc.sigma_xy ** 2).double().numpy()
                design = bspline_design(axy.double().numpy(), self.bounds, cells).multiply(1.0 / sig[:, None])
                terms.append((design.tocsr(), n_all * weights[anc.kind] / (sigma_i2 * len(anc))))
        seed = int(torch.randint(0, 2 ** 31 - 1, (1,), generator=generator)) if generator is not None else 0
        post = GaussianHeights((ny, nx), data, terms)
        sig = post.knot_std(samples, np.random.default_rng(seed))
        return np.minimum(sig, self.scene.slab_thickness) * self.metres

    def uncertainty_layer(self, field_, grid):
        """The Laplace height uncertainty (:meth:`height_uncertainty`) sampled on ``grid``, metres,
        calibrated on the held-out LOLA shots where the dataset has some
        (:func:`lunar_satnerf.surface.products.uncertainty_layer`); ``None`` without a dataset."""
        from ..surface.products import uncertainty_layer

        if field_.dataset_dir is None:
            return None
        return uncertainty_layer(field_, grid)

    # ---- loading --------------------------------------------------------------------------
    def train(self, mode: bool = True):
        """Set the training mode; the rendering caches are dropped (the weights may change)."""
        self._ambient_cache.clear()
        return super().train(mode)

    def _resize_on_load(self, state_dict, prefix, *args, **kwargs):
        """Rebuild the pyramids to the saved shapes and rectangle (a saved field's GSD and
        footprint are not in its SceneInfo)."""
        self._ambient_cache.clear()
        for name in ("extent", "reach", "reach_box"):  # fields saved before the footprint: the bounds
            state_dict.setdefault(f"{prefix}{name}", getattr(self, name))
        saved = tuple(float(v) for v in state_dict[f"{prefix}extent"])
        if saved != self.bounds:
            self.bounds = saved
            self.extent = torch.tensor(saved, dtype=torch.float64)
            self.height = HeightField(saved, self.height.resolutions, h0=float(self.height.h0.detach()))
            self.albedo_net = FeatureField(saved, self.albedo_net.resolutions, features=self.opts.albedo_features,
                                           hidden=self.opts.albedo_hidden, seed=self.config.seed)
        self.reach = torch.zeros_like(state_dict[f"{prefix}reach"])
        tkey = f"{prefix}lola_track_offsets"  # as many tracks as the saved field had (none before them)
        state_dict.setdefault(tkey, torch.zeros(0))
        if state_dict[tkey].shape != self.lola_track_offsets.shape:
            self.lola_track_offsets = nn.Parameter(torch.zeros_like(state_dict[tkey]))
        skey = f"{prefix}lola_track_shifts"  # likewise (none before them)
        state_dict.setdefault(skey, torch.zeros(0, 2))
        if state_dict[skey].shape != self.lola_track_shifts.shape:
            self.lola_track_shifts = nn.Parameter(torch.zeros_like(state_dict[skey]))
        for attr, key, extra in (("height", "height.pyramid.levels", 3), ("albedo_net", "albedo_net.levels", 1)):
            shapes = []
            i = 0
            while f"{prefix}{key}.{i}" in state_dict:
                shapes.append(int(state_dict[f"{prefix}{key}.{i}"].shape[-1]) - extra)
                i += 1
            if not shapes:
                continue
            current = getattr(self, attr).resolutions
            if shapes != list(current):
                if attr == "height":
                    self.height = HeightField(self.bounds, shapes, h0=float(self.height.h0.detach()))
                else:
                    self.albedo_net = FeatureField(self.bounds, shapes, features=self.opts.albedo_features,
                                                   hidden=self.opts.albedo_hidden, seed=self.config.seed)
        state_dict.setdefault(f"{prefix}offset_max", torch.full_like(self.offset_max, math.inf))  # saved before the bound
        akey = f"{prefix}albedo_max"
        if akey not in state_dict:  # saved before the bound was a buffer: the fixed bound of then
            state_dict[akey] = torch.tensor(4.0)
        gkey = f"{prefix}gsd"
        if gkey in state_dict:
            self._gsd_u = float(state_dict[gkey]) / self.metres


# ---------------------------------------------------------------------------------------------
# building


def resolve_reflectance(name: str, scene: SceneInfo) -> str:
    """The reflectance a model option names: ``"auto"`` (learned) as is, ``"declared"`` the
    dataset's declared model (lunar-Lambert where none is), else the name."""
    if name == "declared":
        return scene.reflectance if scene.reflectance in REFLECTANCE_MODELS else "lunar-lambert"
    return name


def build_surface(config, scene: SceneInfo) -> SurfaceField:
    """Build the ``surface`` model (registry builder).

    The anchors are the option ``config.options.anchors`` (default: all of
    :data:`ANCHOR_NAMES`; ``()`` turns anchoring off). Each requested anchor that the dataset
    cannot provide is reported in :attr:`SurfaceField.anchor_report` with the reason, not an
    error. Without a dataset (a saved field being rebuilt) no anchors are built and the shapes
    come from the state dict.
    """
    names = check_anchor_names("surface", config.options.anchors)
    ds = scene.dataset
    norm = scene.normalization
    opts = config.options
    if ds is None:
        extent = max(norm.east[1] - norm.east[0], norm.north[1] - norm.north[0])
        return SurfaceField(config, scene, gsd_m=extent / 256.0)
    built, info = [], {}
    for name in names:
        if name == "lola":
            anc, why = lola_height_anchors(ds, norm, opts)
        elif name == "control":
            anc, why = control_height_anchors(ds, norm)
        else:
            anc, why = tiepoint_height_anchors(ds, norm, opts, scene.train_images)
        if anc is None:
            info[name] = {"used": False, "reason": why}
        else:
            info[name] = {"used": True}
            built.append(anc)
    refl = resolve_reflectance(opts.reflectance_model, scene)
    a0 = opts.albedo_init if opts.albedo_init > 0 else estimate_albedo(ds, scene, "lunar-lambert" if refl == "auto"
                                                                       else refl)
    # the ground the training views reach: a user's DEM has no holes where the images are
    fp = view_footprint(ds, norm, list(scene.train_images) or list(range(scene.n_images)),
                        margin=opts.footprint_margin)
    model = SurfaceField(config, scene, gsd_m=float(ds.gsd_m), anchors=built, albedo_init=a0, anchor_info=info,
                         footprint=fp, phase_ref_deg=median_phase(ds, scene))
    model.saturation.copy_(torch.as_tensor(saturation_levels(ds, scene), dtype=torch.float32))
    if model.use_exposure:
        model.offset_max.copy_(torch.as_tensor(dark_levels(ds, scene), dtype=torch.float32))
    model.image_weight.copy_(torch.as_tensor(noise_weights(ds, scene, max(opts.noise_weight_max, 1.0)),
                                             dtype=torch.float32))
    # the datum: LOLA's median height where present, else the tie points', else the slab's middle
    for kind in ("lola", "tiepoints"):
        anc = next((a for a in built if a.kind == kind), None)
        if anc is not None:
            model.height.set_datum(anc.median_height())
            info[kind]["datum_from_median_m"] = anc.median_height() * norm.scale + float(norm.centre[2])
            break
    return model
