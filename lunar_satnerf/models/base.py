"""The interface every field model implements, and what a model is built from.

A model is an :class:`torch.nn.Module` subclass of :class:`FieldModel`. The renderer, trainer,
evaluation and products only use this interface, so a new model (the ``surface`` model of the
height-field issue) is one class plus one line in :mod:`lunar_satnerf.models.registry`:

* :meth:`FieldModel.forward` - per-sample values at points ``x`` ``(P, 3)`` of the normalised
  frame, seen along ``dirs`` ``(P, 3)`` under a sun ``sun`` ``(P, 3)`` in image ``image``
  ``(P,)``: a dict with at least ``"sigma"`` ``(P,)`` (density per normalised unit length) and
  ``"radiance"`` ``(P,)`` (normalised I/F), plus any channel it likes (``"albedo"``,
  ``"visibility"``, ``"beta"``, ...; all are composited along rays);
* :meth:`FieldModel.density` - ``"sigma"`` alone (occupancy grids, coarse passes);
* :meth:`FieldModel.render_rays` - sample, evaluate and composite a :class:`RayBatch`;
  the default is :func:`lunar_satnerf.render.render_rays` (stratified + hierarchical or
  occupancy sampling); a model with its own sampling (a height field knows where its surface
  is) overrides it and returns the same :class:`~lunar_satnerf.render.Composite`;
* :meth:`FieldModel.photometric_loss` - the data term (default: mean squared error);
* :meth:`FieldModel.auxiliary_losses` - any other named loss terms (solar correction,
  anchors), given a :class:`LossContext`;
* :meth:`FieldModel.height_at` - for explicit height fields (:attr:`FieldModel.has_height_field`),
  heights ``(P,)`` of lateral points ``(P, 2)`` (products then skip depth rendering);
* :meth:`FieldModel.surface_depth` - for level-set models (:attr:`FieldModel.has_level_set`,
  the distance fields), where rays first meet the surface (products take the DEM from it);
* :meth:`FieldModel.proposal_sampler` / :meth:`FieldModel.shade_composite` - the model's own
  proposal sampler, and a pass after compositing (per-ray shading normals);
* :meth:`FieldModel.on_step` - ``on_step(step, progress)`` before each training step, with
  ``progress`` in [0, 1] the share of the budget used (steps or seconds, whichever is further):
  coarse-to-fine schedules.

Builders have the signature ``build(config, scene) -> FieldModel`` with ``config`` a
:class:`~lunar_satnerf.config.FieldConfig` and ``scene`` a :class:`SceneInfo`; what a model
anchors on is its option ``config.options.anchors`` (saved with the configuration). A model must be constructible from
``config`` and a :class:`SceneInfo` whose ``dataset`` is ``None`` (what :func:`load_field`
has); its state dict then restores everything learned.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError

__all__ = ["SceneInfo", "LossContext", "FieldModel"]


@dataclass
class SceneInfo:
    """What a model knows of its scene.

    Attributes
    ----------
    normalization:
        The :class:`~lunar_satnerf.rays.SceneNormalization` (local ENU <-> normalised frame).
    n_images:
        Number of images in the dataset (train and test; per-image terms are indexed by it).
    sun:
        ``(n_images, 3)`` float32 unit vectors toward the Sun in the normalised frame.
    effects:
        The dataset's declared effects (``"cast_shadows"``, ...), or ``None`` where the
        manifest declares none (real data).
    reflectance:
        The dataset's declared reflectance model, if any.
    image_names:
        Names of the images, in order.
    train_images:
        Indices of the training images.
    intensity_scale:
        I/F of a normalised intensity of 1.
    gsd_m:
        Ground sample distance of the images, metres (default DEM posting).
    dataset:
        The :class:`~lunar_satnerf.dataset.Dataset` while training (for anchors: tie points,
        altimetry); ``None`` when a model is rebuilt from a saved field.
    """

    normalization: object
    n_images: int
    sun: torch.Tensor
    effects: tuple | None = None
    reflectance: str | None = None
    image_names: tuple = ()
    train_images: tuple = ()
    intensity_scale: float = 1.0
    gsd_m: float | None = None
    dataset: object = None

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` normalised corners of the region encodings cover."""
        return self.normalization.box

    @property
    def slab_thickness(self) -> float:
        """Thickness of the altitude slab in normalised units."""
        h0, h1 = self.normalization.altitude
        return float((h1 - h0) / self.normalization.scale)

    @property
    def has_cast_shadows(self) -> bool:
        """Whether a sun-visibility term is called for: declared cast shadows, or no ``effects``
        key at all (real data, where shadows are the rule)."""
        return self.effects is None or "cast_shadows" in self.effects

    @property
    def has_scattered_light(self) -> bool:
        """Whether light scattered by the terrain into the shadows is called for: declared
        ``secondary_illumination``, or no ``effects`` key at all (real data)."""
        return self.effects is None or "secondary_illumination" in self.effects

    def to_dict(self) -> dict:
        """Plain values (the dataset itself is not kept)."""
        return {"normalization": self.normalization.to_dict(), "n_images": int(self.n_images),
                "sun": self.sun.detach().cpu().double().tolist(), "effects": None if self.effects is None else list(self.effects),
                "reflectance": self.reflectance, "image_names": list(self.image_names),
                "train_images": [int(i) for i in self.train_images],
                "intensity_scale": float(self.intensity_scale),
                "gsd_m": None if self.gsd_m is None else float(self.gsd_m)}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneInfo":
        from ..rays import SceneNormalization

        return cls(normalization=SceneNormalization.from_dict(d["normalization"]), n_images=int(d["n_images"]),
                   sun=torch.tensor(d["sun"], dtype=torch.float32), effects=None if d.get("effects") is None else tuple(d["effects"]),
                   reflectance=d.get("reflectance"), image_names=tuple(d.get("image_names", ())),
                   train_images=tuple(d.get("train_images", ())),
                   intensity_scale=float(d.get("intensity_scale", 1.0)),
                   gsd_m=None if d.get("gsd_m") is None else float(d["gsd_m"]))


@dataclass
class LossContext:
    """What :meth:`FieldModel.auxiliary_losses` may use.

    Attributes
    ----------
    step, total:
        The current step (0-based) and the planned number of steps.
    rays:
        The batch's :class:`~lunar_satnerf.render.RayBatch`.
    result:
        Its :class:`~lunar_satnerf.render.Composite`.
    target:
        ``(R,)`` normalised observed intensities.
    scene:
        The :class:`SceneInfo`.
    render:
        ``render(rays, **kw) -> Composite``: render more rays with the training renderer
        (e.g. ``opaque_floor=False``, ``n_coarse=...``).
    generator:
        The training's random generator (draws from it are part of exact resume).
    """

    step: int
    total: int
    rays: object
    result: object
    target: torch.Tensor
    scene: SceneInfo
    render: Callable
    generator: torch.Generator | None = None
    extra: dict = field(default_factory=dict)


class FieldModel(nn.Module, abc.ABC):
    """Base class of field models (see the module docstring for the contract).

    Class attributes
    ----------------
    has_sun_terms:
        The model's radiance depends on the sun direction through explicit terms, so relit and
        shadow-free renders mean something.
    """

    has_sun_terms: bool = False
    #: the model has an explicit height field: :meth:`height_at` gives the DEM directly
    has_height_field: bool = False
    #: the model's surface is the level set of a distance: :meth:`surface_depth` finds it on rays
    has_level_set: bool = False
    #: how heights come from rendered depth when neither of the above holds: the expected depth
    #: (``"expected"``) or the depth at accumulated weight 0.5 (``"median"``)
    dem_method: str = "expected"

    def __init__(self, config, scene: SceneInfo):
        super().__init__()
        self.config = config
        self.scene = scene

    # ---- required -------------------------------------------------------------------------
    @abc.abstractmethod
    def forward(self, x: torch.Tensor, dirs: torch.Tensor, sun: torch.Tensor, image: torch.Tensor, *,
                shadow_free: bool = False) -> dict:
        """Per-sample ``{"sigma": (P,), "radiance": (P,), ...}`` (see the module docstring).

        ``shadow_free`` renders every point as if the Sun reached it (sun visibility 1)."""

    @abc.abstractmethod
    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Density ``(P,)`` per normalised unit length at points ``x`` ``(P, 3)``."""

    # ---- with defaults --------------------------------------------------------------------
    def render_rays(self, rays, sampling, *, train: bool = False, generator=None, occupancy=None,
                    shadow_free: bool = False, **kw):
        """Sample, evaluate and composite ``rays`` (a :class:`~lunar_satnerf.render.RayBatch`)."""
        from ..render import render_rays

        return render_rays(self, rays, sampling, train=train, generator=generator, occupancy=occupancy,
                           shadow_free=shadow_free, **kw)

    def photometric_loss(self, result, target: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``(loss, {name: value})``: mean squared error of the rendered radiance."""
        mse = torch.mean((result.channels["radiance"] - target) ** 2)
        return mse, {"mse": mse.detach()}

    def auxiliary_losses(self, ctx: LossContext) -> dict:
        """Named extra loss terms (already weighted); none by default."""
        return {}

    def height_at(self, xy: torch.Tensor):
        """Heights ``(P,)`` (normalised ``z``) of lateral points ``xy`` ``(P, 2)``
        (models with :attr:`has_height_field`)."""
        raise NotImplementedError(f"{type(self).__name__} has no explicit height field")

    @property
    def anchor_report(self) -> dict:
        """Per anchor name the model was asked for: ``{"used": bool, ...}`` with counts, or the
        reason it is absent (``{}``: the model takes no anchors)."""
        return {}

    @property
    def photometry_report(self) -> dict:
        """The reflectance model the field renders with and its parameters, for the build report
        (``{}``: learned radiance, no reflectance model)."""
        return {}

    @property
    def lateral_bounds(self):
        """``(e_min, e_max, n_min, n_max)`` (local metres) the training rays are clipped to, or
        ``None``: the scene's bounds plus 2 % (what encodings of the scene box cover). A 2.5-D
        height field can learn all the ground its views see, beyond the bounds."""
        return None

    def uncertainty_layer(self, field_, grid):
        """The model's own height uncertainty on ``grid``
        (:class:`lunar_satnerf.surface.products.UncertaintyLayer`: metres ``(rows, cols)`` and its
        calibration), or ``None``: then the products' uncertainty is the depth spread of the
        rendering weights."""
        return None

    def surface_depth(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor, far: torch.Tensor):
        """``(t, hit)``: the ray parameter ``(R,)`` of each ray's first surface point and whether
        it has one (models with :attr:`has_level_set`)."""
        raise NotImplementedError(f"{type(self).__name__} has no level-set surface")

    def on_step(self, step: int, progress: float) -> None:
        """Called before each training step with the share of the budget used."""

    def proposal_sampler(self):
        """The model's :class:`~lunar_satnerf.proposal.ProposalSampler` when it samples with one
        (``sampler="proposal"``), else ``None`` (the renderer's own samplers are used)."""
        return None

    def shade_composite(self, comp, rays, *, shadow_free: bool = False, generator=None):
        """Finish a :class:`~lunar_satnerf.render.Composite` after compositing (default: as is).

        A model whose radiance needs a per-ray quantity (the shading normal at each ray's
        expected surface point) composites its per-sample terms and forms ``radiance`` here;
        what it draws at random it draws from ``generator`` (the training run's)."""
        return comp

    def uses_occupancy(self) -> bool:
        """Whether the default renderer should keep an occupancy grid for this model."""
        return self.config.sampler == "occupancy"

    def param_groups(self, lr: float, grid_lr_scale: float) -> list[dict]:
        """Optimiser parameter groups: encoding grid tables at ``lr * grid_lr_scale``."""
        grid, rest = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            (grid if name.endswith("table") or ".tables." in name else rest).append(p)
        groups = []
        if rest:
            groups.append({"params": rest, "lr": lr, "lr_scale": 1.0})
        if grid:
            groups.append({"params": grid, "lr": lr * grid_lr_scale, "lr_scale": grid_lr_scale})
        return groups
