"""Field models: the base interface, the registry, and the density models.

============= ======================================================================
``nerf``      density + view-dependent radiance, positional encoding
``rff``       the same on Gaussian random Fourier features
``gaussnerf`` no encoding, Gaussian activations
``snerf``     S-NeRF: albedo, sun visibility, ambient (:mod:`.snerf`)
``satnerf``   Sat-NeRF: S-NeRF + uncertainty + solar correction (:mod:`.satnerf`)
============= ======================================================================

Every model can sit on any encoding (``kind=...``) and can take its shading from the density
gradient's normal (``shading="lunar-lambert"``). See :mod:`.base` for the interface a new
model implements and :mod:`.registry` for the name -> builder mapping.
"""

from .base import FieldModel, LossContext, SceneInfo
from .registry import MODELS, ModelSpec, build_model, get_spec, model_names

__all__ = ["FieldModel", "LossContext", "SceneInfo", "MODELS", "ModelSpec", "build_model", "get_spec",
           "model_names"]
