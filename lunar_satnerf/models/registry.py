"""The model names :func:`lunar_satnerf.train_field` accepts, and how each is built.

:data:`MODELS` is a constant (read-only) mapping from a model name to its :class:`ModelSpec`:
where its builder and options class live (as ``"module:name"`` strings, imported on first
use, so listing models imports no model code), and the flat configuration changes that define
it on the base configuration (:func:`lunar_satnerf.config.make_config` applies them before the
quality preset and the caller's overrides). Adding a model is adding one entry here.

>>> sorted(MODELS)
['gaussnerf', 'nerf', 'neudf', 'neus', 'rff', 'satnerf', 'snerf', 'surface']
>>> MODELS["gaussnerf"].defaults["activation"]
'gaussian'
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from ..errors import ConfigError

__all__ = ["ModelSpec", "MODELS", "FAST_DENSITY", "SEED_ARCHITECTURE", "DEFAULT_MODEL", "get_spec", "build_model",
           "model_names"]

_DENSITY_OPTIONS = "lunar_satnerf.config:DensityOptions"


@dataclass(frozen=True)
class ModelSpec:
    """How to build one model.

    Attributes
    ----------
    builder:
        ``"module:function"`` of ``build(config, scene) -> FieldModel``.
    options:
        ``"module:Class"`` of the model's options dataclass (``config.options``).
    defaults:
        Flat configuration changes that define the model.
    quality:
        Extra flat changes per quality preset, applied after :data:`~lunar_satnerf.config.QUALITY_CHANGES`.
    description:
        One line for listings and ``--help``.
    """

    builder: str
    options: str = _DENSITY_OPTIONS
    defaults: Mapping = field(default_factory=dict)
    quality: Mapping = field(default_factory=dict)
    description: str = ""

    def options_class(self):
        return _resolve(self.options)

    def build_function(self):
        return _resolve(self.builder)


def _resolve(path: str):
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"model component {path!r} cannot be imported ({exc})") from None


#: model name -> :class:`ModelSpec`; a constant, never changed at run time
#: the configuration every density and distance model starts from on this project's CPUs:
#: a planar (east, north) grid + the model's own point encoding into a 2 x 64 MLP, the proposal
#: sampler with 16 samples per ray, lunar-Lambert shading from one density normal per ray, and
#: a light distortion loss (docs/benchmarks/field.md measures it against the seed's architectures,
#: :data:`SEED_ARCHITECTURE`). The distortion weight is 0.003: at 0.01 the DEM sank below the
#: truth as training went on (NeRF-RFF on `large`, bias -2.7 m and 0.51 GSD MAE at 600 CPU-s;
#: 0.37 GSD at 0.003), and without it the density spreads above the surface (NeRF-PE at 120 s:
#: bias +1.25 m, NMAD 1.70 m, against 1.01 m at 0.003 and 1.06 m at 0.01)
FAST_DENSITY = MappingProxyType({
    "kind": "planar", "planar_levels": 8, "planar_base_resolution": 4, "planar_max_resolution": 512,
    "grid_lr_scale": 1.0, "ground_cells": 8, "hidden": 64, "layers": 2,
    "feature_dim": 16, "head_hidden": 32, "batch_rays": 1024, "sampler": "proposal", "n_samples": 16,
    "shading": "lunar-lambert", "normal_step_gsd": 0.5, "lr": 1e-2, "lr_final": 1e-3, "distortion_weight": 0.003,
    "ground_prior": 100.0,
})

#: the seed paper's architectures (NeRF: PE with an 8 x 256 MLP and a skip, 64 + 64 hierarchical
#: samples, learned radiance): ``make_config(model, **SEED_ARCHITECTURE)`` or
#: ``train_field(..., architecture="seed")``
SEED_ARCHITECTURE = MappingProxyType({
    "kind": "pe", "planar_point_encoding": "height", "hidden": 256, "layers": 8, "skips": (4,),
    "feature_dim": 256, "head_hidden": 128, "batch_rays": 1024, "sampler": "hierarchical", "n_coarse": 64,
    "n_fine": 64, "shading": "learned", "normal_step_gsd": 0.0, "lr": 5e-4, "lr_final": 5e-5, "distortion_weight": 0.0,
    "planar_base_resolution": 16, "grid_lr_scale": 4.0, "ground_cells": 0, "photometric_loss": "mse", "rff_sigma": 6.0,
})


def _density(point_encoding: str, **extra) -> dict:
    return {**FAST_DENSITY, "planar_point_encoding": point_encoding, **extra}


_DISTANCE_OPTIONS = "lunar_satnerf.models.neus:DistanceOptions"

#: model name -> :class:`ModelSpec`; a constant, never changed at run time
MODELS: Mapping[str, ModelSpec] = MappingProxyType({
    # the NeRF family has no shadow term, so a cast shadow is an outlier it can only explain with
    # dark albedo or bent geometry: Cauchy's robust loss (c = 0.1) discounts it, as Sat-NeRF's
    # uncertainty does. Measured on `large`, 120 CPU-s (docs/benchmarks/field.md): nerf NMAD
    # 1.19-1.31 m over three runs against 1.77-1.84 m with the squared error; rff with sigma 1
    # (the planar grid carries the detail) 1.01 / 1.05 m (two seeds) against 2.28 m with sigma 6
    # and the squared error, 1.47 m with sigma 2
    "nerf": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults=_density("pe", pe_frequencies=6, photometric_loss="cauchy", cauchy_scale=0.1),
        description="NeRF: density + radiance, positional encoding (of the point, beside a planar grid)"),
    "rff": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults=_density("rff", rff_features=32, rff_sigma=1.0, photometric_loss="cauchy", cauchy_scale=0.1),
        description="NeRF with Gaussian random Fourier features (sigma = 1) of the point, beside a planar grid"),
    # Gaussian activations keep the stronger distortion loss: on `large` (120 CPU-s) NMAD 0.87 m
    # at 0.01 against 1.46 m at the family's 0.003. They also want a third of the family's
    # learning rate: at 1e-2 -> 1e-3 the field diverged past two minutes (NMAD 1.00 m at 60 s,
    # 3.99 m at 300 s, 6.23 m at 600 s of one 600-s run); at 3e-3 -> 3e-4 its NMAD stays at
    # 0.95-1.05 m from 60 to 600 s (docs/benchmarks/field.md)
    "gaussnerf": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults=_density("none", activation="gaussian", distortion_weight=0.01, lr=3e-3, lr_final=3e-4),
        description="NeRF without a frequency encoding of the point, Gaussian activations (GARF)"),
    "snerf": ModelSpec(
        "lunar_satnerf.models.snerf:build_snerf", defaults=_density("pe", pe_frequencies=6, solar_weight=0.0),
        description="S-NeRF: albedo x (sun visibility + (1 - visibility) x ambient)"),
    "satnerf": ModelSpec(
        "lunar_satnerf.models.satnerf:build_satnerf", defaults=_density("pe", pe_frequencies=6, solar_weight=0.05),
        description="Sat-NeRF: S-NeRF + per-ray uncertainty beta and the solar-correction loss"),
    "neus": ModelSpec(
        "lunar_satnerf.models.neus:build_neus", options=_DISTANCE_OPTIONS,
        # the logistic width starts at 2 GSD (the distance options' 4 GSD soften the plane start
        # too long for a 2-minute budget: on `large`, 120 CPU-s, 1.28 m / NMAD 1.05 m against
        # 2.6-3.4 m / 1.9-2.6 m; docs/benchmarks/field.md)
        defaults=_density("pe", pe_frequencies=6, solar_weight=0.0, width_start_gsd=2.0),
        description="NeuS: signed distance, logistic S-density, eikonal, plane start at the LOLA datum"),
    # NeUDF keeps the family's learning rate although it degrades past two minutes on `large`
    # (NMAD 1.53 / 2.91 / 3.62 m at 60 / 300 / 600 s of one 600-s run): at 3e-3 -> 3e-4 a 600-s
    # run ended at 0.21 GSD (NMAD 1.48 m), but a 120-s run on `small` at 1.18 GSD (0.39 at 1e-2),
    # and 5e-3 gave 1.07 GSD there (one-off runs of benchmarks/bench_field.py's run_one)
    "neudf": ModelSpec(
        "lunar_satnerf.models.neus:build_neudf", options=_DISTANCE_OPTIONS,
        defaults=_density("pe", pe_frequencies=6, solar_weight=0.0, depth_weight=0.0, width_end_gsd=0.2),
        description="NeUDF: unsigned distance, inverse-proportional density, normal consistency"),
    "surface": ModelSpec("lunar_satnerf.models.surface:build_surface", options="lunar_satnerf.models.surface:SurfaceOptions", defaults={"lr": 1e-2, "lr_final": 1e-3, "lr_warmup": 20}, description="height field + explicit lunar illumination, geometric shadows, LOLA / tie-point anchors"),
})


#: the model ``lunar-dem build`` and :func:`lunar_satnerf.train_field` train unless told otherwise
#: (the accuracy benchmark's winner, docs/benchmarks/accuracy-vs-time.md)
DEFAULT_MODEL = "surface"


def model_names() -> tuple[str, ...]:
    """The registered model names, sorted."""
    return tuple(sorted(MODELS))


def get_spec(name: str) -> ModelSpec:
    """The :class:`ModelSpec` of ``name``; :class:`ConfigError` naming the choices otherwise."""
    spec = MODELS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise ConfigError(f"unknown model {name!r}; use one of {', '.join(model_names())}")
    return spec


def build_model(config, scene, anchors=None):
    """Build the :class:`~lunar_satnerf.models.base.FieldModel` of ``config.model``.

    The anchors a model uses are one of its options (``config.options.anchors``, saved with the
    configuration and so restored on resume); ``anchors`` (a tuple of names, ``()`` for none)
    replaces that option, ``None`` keeps it.
    """
    if anchors is not None:
        config = config.with_changes(anchors=tuple(anchors))
    return get_spec(config.model).build_function()(config, scene)
