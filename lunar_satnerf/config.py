"""Configuration of a field: what to build and how to train it.

A :class:`FieldConfig` groups five frozen dataclasses, each documented field by field (the
``doc`` metadata of each field; :func:`describe_fields` lists them for ``--help``):

* :class:`EncodingConfig` - the input encoding (``pe``, ``rff``, ``hash``, ``planar``, ``none``);
* :class:`NetworkConfig` - MLP widths, depths, activations, density activation;
* :class:`SamplingConfig` - samples per ray, hierarchical or occupancy-grid sampling;
* :class:`TrainConfig` - iterations, batch, learning-rate schedule, logging, checkpoints;
* ``options`` - the model's own options dataclass (:class:`DensityOptions` for the density
  models; a model registered in :mod:`lunar_satnerf.models.registry` names its own class).

A configuration is derived, never copied: :func:`make_config` starts from the defaults of these
classes (the one base configuration), applies the model's defaults from the registry, then the
quality preset's changes (:data:`QUALITY_CHANGES`), then the caller's overrides. Every change is
a flat ``name=value``; each name belongs to exactly one section, so
``make_config("snerf", "draft", hidden=64, kind="hash")`` needs no nesting.

>>> cfg = make_config("snerf", "draft", hidden=32)
>>> cfg.network.hidden, cfg.quality
(32, 'draft')
>>> make_config("snerf", colour=3)
Traceback (most recent call last):
...
lunar_satnerf.errors.ConfigError: unknown option 'colour' for model 'snerf' (see describe_fields())
>>> make_config("snerf", batch_rays=0)
Traceback (most recent call last):
...
lunar_satnerf.errors.ConfigError: option 'batch_rays' must be >= 1, got 0
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import math
from dataclasses import dataclass, field
from typing import Any

from cameras.options import option_field, validate

from .errors import ConfigError

__all__ = [
    "EncodingConfig",
    "NetworkConfig",
    "SamplingConfig",
    "TrainConfig",
    "DensityOptions",
    "FieldConfig",
    "QUALITIES",
    "QUALITY_CHANGES",
    "ARCHITECTURES",
    "make_config",
    "describe_fields",
    "SECTIONS",
    "option_field",
]


_f = option_field


@dataclass(frozen=True)
class EncodingConfig:
    """Input encoding of scene points (see :mod:`lunar_satnerf.encodings`)."""

    kind: str = _f("pe", "encoding of points: NeRF positional encoding, Gaussian random Fourier features, "
                          "multi-resolution hash grid, planar (east, north) grid + height encoding, or none",
                   ("pe", "rff", "hash", "planar", "none"))
    pe_frequencies: int = _f(10, "octaves L of the positional encoding", ge=0)
    rff_features: int = _f(128, "number of Gaussian random Fourier features (output is twice this)", ge=1)
    rff_sigma: float = _f(6.0, "standard deviation of the random Fourier frequencies, cycles per box size", gt=0)
    hash_levels: int = _f(16, "levels of the hash grid")
    hash_features: int = _f(2, "features per hash-grid level")
    hash_log2_size: int = _f(19, "log2 of the hash-table entries per level")
    hash_base_resolution: int = _f(16, "cells per box side of the coarsest hash-grid level")
    hash_max_resolution: int = _f(2048, "cells per box side of the finest hash-grid level")
    planar_levels: int = _f(8, "levels of the planar grid")
    planar_features: int = _f(4, "features per planar-grid level")
    planar_base_resolution: int = _f(16, "cells per box side of the coarsest planar level")
    planar_max_resolution: int = _f(512, "cells per box side of the finest planar level")
    planar_cell_gsd: float = _f(0.5, "finest planar cell, in ground sample distances of the scene's images: "
                                     "caps planar_max_resolution where the GSD is known (0: no cap)", ge=0)
    height_frequencies: int = _f(6, "octaves of the positional encoding of height beside the planar grid")
    planar_point_encoding: str = _f("height", "what the planar grid's features are concatenated with: the "
                                              "positional encoding of height alone (height), or the model's "
                                              "encoding of the whole point: NeRF PE with pe_frequencies octaves "
                                              "(pe), Gaussian random Fourier features (rff), the point itself "
                                              "(none)", ("height", "pe", "rff", "none"))
    coarse_to_fine: float = _f(0.0, "share of the training budget over which the encoding's frequencies / grid "
                                    "levels open, coarsest first (BARF-style); 0 opens them all at once", ge=0, le=1)


@dataclass(frozen=True)
class NetworkConfig:
    """The MLPs: a density trunk and the model's heads (see :mod:`lunar_satnerf.activations`)."""

    hidden: int = _f(128, "width of the trunk's hidden layers", ge=1)
    layers: int = _f(4, "hidden layers of the trunk", ge=0)
    skips: tuple = _f((4,), "trunk layers that see the encoded input again (NeRF's skip connection)")
    feature_dim: int = _f(32, "width of the feature vector the trunk passes to the heads", ge=1)
    head_hidden: int = _f(64, "width of the heads' hidden layer", ge=1)
    activation: str = _f("relu", "hidden-layer activation", ("relu", "gaussian"))
    gaussian_scale: float = _f(0.1, "scale s of the Gaussian activation exp(-x^2 / (2 s^2))", gt=0)
    density_activation: str = _f("softplus", "map from the trunk's output to density: softplus or a clamped "
                                              "truncated exp", ("softplus", "trunc_exp"))
    direction_frequencies: int = _f(4, "octaves of the encoding of view and sun directions in the heads")


@dataclass(frozen=True)
class SamplingConfig:
    """Where rays are sampled (see :mod:`lunar_satnerf.sampling`)."""

    sampler: str = _f("auto", "hierarchical (stratified + importance), occupancy-grid skipping, or proposal "
                               "(terrain band prior + proposal density fields, mip-NeRF 360); auto picks "
                               "occupancy for hash-grid models, hierarchical otherwise",
                      ("auto", "hierarchical", "occupancy", "proposal"))
    n_samples: int = _f(16, "samples per ray of the main field with the proposal sampler", ge=1)
    proposal_samples: tuple = _f((32, 24), "samples per ray of each proposal level (proposal sampler)", ge=2,
                                 check=lambda v: None if len(v) >= 1 else "at least one proposal level")
    band_floor: float = _f(0.1, "share of the first proposal level's samples spread over the whole slab "
                                "instead of the anchors' terrain band (proposal sampler)", gt=0, le=1)
    n_coarse: int = _f(48, "stratified samples per ray", ge=1)
    n_fine: int = _f(32, "importance samples per ray (hierarchical sampler)", ge=0)
    perturb: bool = _f(True, "jitter samples inside their intervals while training")
    opaque_floor: bool = _f(False, "give the light left at the bottom of the altitude slab the last sample's "
                                   "radiance; off: such a floor lets the field paint the images on the slab's "
                                   "bottom instead of building a surface (depth always counts it at the bottom)")
    occupancy_resolution: tuple = _f((64, 64, 32), "cells (east, north, up) of the occupancy grid", length=3, ge=1)
    occupancy_threshold: float = _f(0.01, "opacity per sample step below which a cell counts as empty")
    occupancy_update_every: int = _f(16, "training steps between occupancy-grid refreshes", ge=1)
    solar_samples: int = _f(32, "samples on each solar-correction ray", ge=1)
    eval_rays: int = _f(4096, "rays per chunk when rendering without gradients", ge=1)


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation (see :mod:`lunar_satnerf.train`)."""

    iters: int = _f(3000, "training steps (the learning-rate schedule spans them)", ge=1)
    batch_rays: int = _f(1024, "rays per step, drawn uniformly across all training images", ge=1)
    lr: float = _f(5e-3, "peak learning rate of Adam", gt=0)
    lr_final: float = _f(5e-4, "learning rate at the last step (exponential decay from lr)", gt=0)
    lr_warmup: int = _f(50, "steps of linear learning-rate warm-up", ge=0)
    lr_decay_steps: int = _f(0, "steps over which the learning rate decays from lr to lr_final, then on at the "
                                "same rate to lr_final^2 / lr at twice as many (0: over the budget)", ge=0)
    grid_lr_scale: float = _f(4.0, "learning-rate multiplier of grid-encoding tables", gt=0)
    adam_eps: float = _f(1e-12, "epsilon of Adam (small, as grid tables need)", gt=0)
    grad_clip: float = _f(0.0, "clip the gradient norm to this value (0: off)", ge=0)
    distortion_weight: float = _f(0.0, "weight of the mip-NeRF 360 distortion loss, which gathers each ray's "
                                        "rendering weights into one compact interval (0: off)", ge=0)
    checkpoint_every: int = _f(500, "steps between checkpoints (when a checkpoint path is given)", ge=1)
    max_rays_per_image: int = _f(0, "use at most this many random pixels of each image (0: all)", ge=0)


#: options older checkpoints carry that no longer exist, per section; reading one ignores them
#: (``log_every``: history records follow the budget, :data:`lunar_satnerf.train.HISTORY_RECORDS`)
RETIRED_OPTIONS = {"train": ("log_every",)}


@dataclass(frozen=True)
class DensityOptions:
    """Options of the density models (``nerf``, ``rff``, ``gaussnerf``, ``snerf``, ``satnerf``)."""

    shading: str = _f("learned", "learned: radiance is the heads' output; or a reflectance model "
                                 "(lunar-lambert, lommel-seeliger, lambert) whose angles come from the density "
                                 "gradient's normal, times a learned albedo",
                      ("learned", "lunar-lambert", "lommel-seeliger", "lambert"))
    sun_visibility: str = _f("auto", "sun visibility: geometric (the transmittance of the density toward the Sun "
                                     "from each ray's surface point: shadows cast by the geometry), on (S-NeRF's "
                                     "learned head s(x, sun)), off; auto: for the shadow-aware models (snerf, "
                                     "satnerf, neus, neudf) geometric when physically shaded and the learned head "
                                     "for learned radiance, where the dataset declares cast shadows (or declares no "
                                     "effects); off for the NeRF family, which has no shadow term", ("auto", "geometric", "on", "off"))
    shadow_samples: int = _f(16, "samples on each ray toward the Sun (geometric sun visibility)", ge=2)
    shadow_offset_gsd: float = _f(2.0, "where a shadow ray starts: this many GSDs from the surface point toward "
                                       "the Sun (a soft surface would otherwise shadow itself)", ge=0)
    shadow_clearance_gsd: float = _f(0.5, "least height (GSDs) above the surface point a shadow ray starts at: "
                                          "where the offset toward a low Sun rises less, the start is lifted "
                                          "straight up by the rest (at 1 deg elevation a ray from 2 GSDs along "
                                          "the Sun rises 0.03 GSD, inside any soft surface)", ge=0)
    shadow_haze_per_gsd: float = _f(2.0, "optical depth per GSD of path that does not shadow: the density below "
                                         "it (the haze a soft field leaves above its surface, which a ray grazing "
                                         "under a low Sun crosses for ~100 GSDs) is left out of the sun "
                                         "visibility; opaque terrain (>> 1 per GSD) still casts its shadow", ge=0)
    ambient: bool = _f(True, "ambient term a(sun) (light scattered by the terrain) in shadows")
    solar_weight: float = _f(0.05, "weight of the solar-correction loss (satnerf; 0 turns it off)")
    solar_fraction: float = _f(0.25, "share of the batch whose surface points cast a solar-correction ray")
    beta_min: float = _f(0.05, "floor of the per-ray uncertainty beta (satnerf)")
    beta_start: float = _f(0.25, "share of the budget trained on the plain squared error before the uncertainty "
                                 "weighting starts (satnerf; Sat-NeRF too starts it after its first epochs: a "
                                 "beta learned on an unformed surface would down-weight the pixels that form "
                                 "it)", ge=0, le=1)
    beta_nll_power: float = _f(0.5, "p of the beta-NLL weight (beta / beta_min)^(2p) of each pixel's uncertainty "
                                     "loss (satnerf; Seitzer et al. 2022 recommend 0.5; 0: Sat-NeRF's own loss, "
                                     "1: the images pull on the geometry as in the squared error)", ge=0, le=1)
    photometric_loss: str = _f("mse", "the images' loss: squared error (mse) or Cauchy's c^2 log(1 + (r / c)^2) "
                                      "(cauchy, robust: pixels the model cannot explain, such as cast shadows "
                                      "for a model without a shadow term, pull less)", ("mse", "cauchy"))
    cauchy_scale: float = _f(0.05, "scale c of the Cauchy loss, in the normalised intensity of the training rays",
                             gt=0)
    image_embedding: int = _f(4, "size of the per-image embedding of the uncertainty head (satnerf)")
    normal_eps: float = _f(1e-6, "floor of the density-gradient norm when a normal is taken from it")
    shading_normal: str = _f("surface", "where a physically shaded model takes its normal: at each ray's "
                                        "expected surface point (surface: one density gradient per ray) or at "
                                        "every sample (samples: NeRF-style, about 3x the cost of a step)",
                             ("surface", "samples"))
    normal_step_gsd: float = _f(0.0, "shading normal by central differences of the density over this step, in "
                                     "GSD (the pixel's footprint; first-order, no double backward), or by "
                                     "automatic differentiation at the point (0)", ge=0)
    raw_scale: float = _f(1.0, "multiplier of the MLP's raw-density output: with the ground term's gain g, a scale "
                               "of g makes the MLP's output a height offset in slab thicknesses (less stiff relief)",
                          gt=0)
    ground_cells: int = _f(0, "cells per side of the learnable coarse ground the ground term starts from "
                              "(lunar_satnerf.ground; 0: the anchors' plane, fixed)", ge=0)
    anchors: tuple = _f(("lola", "tiepoints", "control"), "absolute anchors of depth supervision (DS-NeRF): LOLA "
                                                          "shots, triangulated tie points (only where no LOLA shot "
                                                          "anchors, unless tiepoints_with_lola) and / or the "
                                                          "dataset's control heights; () for none",
                        ("lola", "tiepoints", "control"))
    tiepoints_with_lola: bool = _f(False, "supervise the depth with triangulated tie points also where LOLA shots "
                                          "anchor the scene (off: tie points only without LOLA; matched across "
                                          "different Suns they follow the moving shadow edges)")
    depth_weight: float = _f(0.05, "weight of the depth-supervision loss on anchor rays (0: off)", ge=0)
    depth_rays: int = _f(256, "anchor rays rendered per step for depth supervision", ge=1)
    depth_sigma_gsd: float = _f(0.5, "floor of an anchor ray's depth standard deviation, in GSD", gt=0)
    proposal_weight: float = _f(1.0, "weight of the interlevel loss that trains the proposal fields", ge=0)
    ground_prior: float = _f(30.0, "initial gain g of the learnable flat-ground term g (z_0 - z) / thickness "
                                   "added to the raw density, so training starts from a soft ground at the "
                                   "altimetry datum (mid-slab without altimetry); 30 gave 6.5 m DEM MAE on "
                                   "large where 10 gave 9.8 m (plane 7.9 m) in the same 240 s (0: off)")


#: the sections of a configuration, in order
SECTIONS = ("encoding", "network", "sampling", "train", "options")
_SECTION_CLASSES = {"encoding": EncodingConfig, "network": NetworkConfig, "sampling": SamplingConfig,
                    "train": TrainConfig}

QUALITIES = ("draft", "standard", "fine")

#: each quality preset as flat changes to the base configuration (``standard`` is the base)
QUALITY_CHANGES = {
    "draft": {"iters": 1000, "n_coarse": 32, "n_fine": 16, "batch_rays": 512},
    "standard": {},
    "fine": {"iters": 12000, "n_coarse": 96, "n_fine": 64, "batch_rays": 2048, "lr_final": 2e-4},
}


@dataclass(frozen=True)
class FieldConfig:
    """Everything that defines a field and its training.

    Attributes
    ----------
    model:
        A name of :data:`lunar_satnerf.models.registry.MODELS`.
    quality:
        The preset it was derived with (``draft``, ``standard``, ``fine``).
    encoding, network, sampling, train:
        The sections (see their classes).
    options:
        The model's options dataclass instance.
    seed:
        Seed of parameter initialisation, ray batching and sample jitter.
    """

    model: str
    quality: str = "standard"
    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    options: Any = field(default_factory=DensityOptions)
    seed: int = 0

    # ---- derived values -------------------------------------------------------------------
    @property
    def sampler(self) -> str:
        """The sampler in use (``auto`` resolved: occupancy for hash-grid encodings)."""
        s = self.sampling.sampler
        if s == "auto":
            return "occupancy" if self.encoding.kind == "hash" else "hierarchical"
        return s

    def with_changes(self, **changes) -> "FieldConfig":
        """A copy with flat ``name=value`` changes applied (see :func:`make_config`)."""
        return _apply(self, changes)

    # ---- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Nested plain values (JSON- and ``torch.load(weights_only=True)``-safe)."""
        out = {"model": self.model, "quality": self.quality, "seed": self.seed}
        for name in SECTIONS:
            sec = getattr(self, name)
            out[name] = {f.name: _plain(getattr(sec, f.name)) for f in dataclasses.fields(sec)}
        out["options_class"] = f"{type(self.options).__module__}:{type(self.options).__qualname__}"
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "FieldConfig":
        """Inverse of :meth:`to_dict` (unknown keys raise :class:`ConfigError`)."""
        try:
            opts_cls = _import(d["options_class"])
            kwargs = {}
            for name in SECTIONS:
                sec_cls = opts_cls if name == "options" else _SECTION_CLASSES[name]
                vals = {k: v for k, v in dict(d.get(name, {})).items() if k not in RETIRED_OPTIONS.get(name, ())}
                known = {f.name: f for f in dataclasses.fields(sec_cls)}
                unknown = sorted(set(vals) - set(known))
                if unknown:
                    raise ConfigError(f"configuration section {name!r} has unknown key {unknown[0]!r}; "
                                      "was it written by a newer version?")
                kwargs[name] = sec_cls(**{k: _coerce(known[k], v) for k, v in vals.items()})
            return cls(model=str(d["model"]), quality=str(d.get("quality", "standard")), seed=int(d.get("seed", 0)),
                       **kwargs)
        except KeyError as exc:
            raise ConfigError(f"configuration dict lacks key {exc.args[0]!r}") from None


def _plain(v):
    if isinstance(v, tuple):
        return list(v)
    return v


def _coerce(f: dataclasses.Field, value):
    """Bring ``value`` to the type of field ``f``'s default (lists -> tuples, ints -> floats)."""
    default = f.default
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"option {f.name!r} wants a list of numbers, got {value!r}")
        return tuple(value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"option {f.name!r} wants true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or int(value) != value:
            raise ConfigError(f"option {f.name!r} wants an integer, got {value!r}")
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"option {f.name!r} wants a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"option {f.name!r} wants a string, got {value!r}")
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"option {f.name!r} must be one of {', '.join(choices)}; got {value!r}")
        return value
    return value


def _import(path: str):
    module, _, name = path.partition(":")
    try:
        obj = importlib.import_module(module)
        for part in name.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"cannot import {path!r} ({exc})") from None
    return obj


def _owners(cfg: FieldConfig) -> dict[str, tuple[str, dataclasses.Field]]:
    owners = {}
    for name in SECTIONS:
        for f in dataclasses.fields(getattr(cfg, name)):
            if f.name in owners:
                raise ConfigError(f"option name {f.name!r} is defined in both {owners[f.name][0]!r} and {name!r}; "
                                  "option names must be unique across sections")
            owners[f.name] = (name, f)
    return owners


def _apply(cfg: FieldConfig, changes: dict) -> FieldConfig:
    if not changes:
        return cfg
    owners = _owners(cfg)
    per_section: dict[str, dict] = {}
    top = {}
    for key, value in changes.items():
        if key == "seed":
            top["seed"] = _coerce(dataclasses.field(default=0), value) if not isinstance(value, bool) else value
            if isinstance(top["seed"], bool):
                raise ConfigError(f"seed must be an integer, got {value!r}")
            continue
        if key not in owners:
            close = difflib.get_close_matches(key, list(owners) + ["seed"], n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"unknown option {key!r} for model {cfg.model!r}{hint} (see describe_fields())")
        section, f = owners[key]
        per_section.setdefault(section, {})[key] = _coerce(f, value)
    kwargs = {name: dataclasses.replace(getattr(cfg, name), **vals) for name, vals in per_section.items()}
    out = dataclasses.replace(cfg, **kwargs, **top)
    _validate(out)
    return out


def _validate(cfg: FieldConfig) -> None:
    """Every section against its fields' declared bounds and choices (:func:`cameras.options.validate`)."""
    for name in SECTIONS:
        validate(getattr(cfg, name), ConfigError)


#: the architectures :func:`make_config` knows: the model's registry defaults, or the seed
#: paper's (:data:`lunar_satnerf.models.registry.SEED_ARCHITECTURE`; density models only)
ARCHITECTURES = ("default", "seed")


def make_config(model: str = "snerf", quality: str = "standard", architecture: str = "default",
                **overrides) -> FieldConfig:
    """The configuration of ``model`` at ``quality``, with ``overrides`` applied last.

    Order: base defaults -> the model's registry defaults -> the seed architecture's changes
    (``architecture="seed"``) -> :data:`QUALITY_CHANGES` of ``quality`` -> ``overrides``.
    Raises :class:`ConfigError` for an unknown model, quality, architecture or option name (with
    the closest names), or a value of the wrong type or range.
    """
    from .models.registry import SEED_ARCHITECTURE, get_spec

    if quality not in QUALITY_CHANGES:
        raise ConfigError(f"unknown quality {quality!r}; use one of {', '.join(QUALITIES)}")
    if architecture not in ARCHITECTURES:
        raise ConfigError(f"unknown architecture {architecture!r}; use one of {', '.join(ARCHITECTURES)}")
    spec = get_spec(model)
    base = FieldConfig(model=model, quality=quality, options=spec.options_class()())
    cfg = _apply(base, dict(spec.defaults))
    if architecture == "seed":
        if model == "surface":
            raise ConfigError("architecture 'seed' is the seed paper's NeRF; the surface model has none")
        cfg = _apply(cfg, dict(SEED_ARCHITECTURE))
    cfg = _apply(cfg, {k: v for k, v in QUALITY_CHANGES[quality].items() if k in _owners(cfg)})
    cfg = _apply(cfg, dict(spec.quality.get(quality, {})))
    return _apply(cfg, overrides)


def describe_fields(model: str = "snerf") -> dict[str, dict]:
    """``{name: {"section", "default", "doc", "choices"}}`` for every option of ``model``.

    What a command-line ``--help`` or a configuration file reference prints.
    """
    cfg = make_config(model)
    out = {}
    for name, (section, f) in _owners(cfg).items():
        out[name] = {"section": section, "default": _plain(getattr(getattr(cfg, section), name)),
                     "doc": f.metadata.get("doc", ""), "choices": list(f.metadata.get("choices", ()))}
    return out
