"""The model names :func:`lunar_satnerf.train_field` accepts, and how each is built.

:data:`MODELS` is a constant (read-only) mapping from a model name to its :class:`ModelSpec`:
where its builder and options class live (as ``"module:name"`` strings, imported on first
use, so listing models imports no model code), and the flat configuration changes that define
it on the base configuration (:func:`lunar_satnerf.config.make_config` applies them before the
quality preset and the caller's overrides). Adding a model is adding one entry here.

>>> sorted(MODELS)[:5]
['gaussnerf', 'nerf', 'rff', 'satnerf', 'snerf']
>>> MODELS["gaussnerf"].defaults["activation"]
'gaussian'
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from ..errors import ConfigError

__all__ = ["ModelSpec", "MODELS", "get_spec", "build_model", "model_names"]

_DENSITY_OPTIONS = "lunar_satnerf.config:DensityOptions"


@dataclass(frozen=True)
class ModelSpec:
    """How to build one model.

    Attributes
    ----------
    builder:
        ``"module:function"`` of ``build(config, scene, anchors) -> FieldModel``.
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
MODELS: Mapping[str, ModelSpec] = MappingProxyType({
    "nerf": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults={"kind": "pe", "lr": 1e-3, "lr_final": 1e-4},
        description="NeRF: density + view-dependent radiance, positional encoding"),
    "rff": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults={"kind": "rff", "lr": 1e-3, "lr_final": 1e-4},
        description="NeRF with Gaussian random Fourier features (sigma = 6)"),
    "gaussnerf": ModelSpec(
        "lunar_satnerf.models.nerf:build_nerf",
        defaults={"kind": "none", "activation": "gaussian", "lr": 1e-3, "lr_final": 1e-4},
        description="NeRF without encoding, Gaussian activations (GARF)"),
    "snerf": ModelSpec(
        "lunar_satnerf.models.snerf:build_snerf",
        defaults={"kind": "pe", "lr": 1e-3, "lr_final": 1e-4, "solar_weight": 0.0},
        description="S-NeRF: albedo x (sun visibility + (1 - visibility) x ambient)"),
    "satnerf": ModelSpec(
        "lunar_satnerf.models.satnerf:build_satnerf",
        defaults={"kind": "pe", "lr": 1e-3, "lr_final": 1e-4, "solar_weight": 0.05},
        description="Sat-NeRF: S-NeRF + per-ray uncertainty beta and the solar-correction loss"),
    "surface": ModelSpec("lunar_satnerf.models.surface:build_surface", options="lunar_satnerf.models.surface:SurfaceOptions", defaults={"lr": 1e-2, "lr_final": 1e-3, "lr_warmup": 20}, description="height field + explicit lunar illumination, geometric shadows, LOLA / tie-point anchors"),
})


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

    ``anchors`` is passed on as ``None`` (the model's default) or a tuple of names (``()``:
    none).
    """
    return get_spec(config.model).build_function()(config, scene, None if anchors is None else tuple(anchors))
