"""Scene specs: validated dataclasses with the names of every key, and their dict form.

A scene spec says everything the simulator needs: the site, the extent, the terrain, the albedo,
the reflectance model, the views (sensor, rig, geometry, illumination) and which **effects** to
simulate, each with its parameters. Every field has a default except the site and the extent;
the presets (:mod:`.presets`) fill in realistic values, and :mod:`.specfile` reads TOML / JSON
files and dicts that start from a preset::

    preset = "large"
    seed = 7
    effects = ["cast_shadows", "sensor_noise"]

    [terrain]
    relief_m = 40.0

    [views]
    count = 4
    size_px = 128

Each field is declared with :func:`spec_field`, which records its documentation (``doc``), its
allowed values (``choices``) and its interval (``bounds``) as field metadata, the style of
:func:`lunar_satnerf.config.option_field`. One function, :func:`validate`, reads that metadata
for every field of every section; the few rules that relate two fields (a maximum diameter at
least the minimum, a rim lower than the depth) are each class's ``_relations``. Unknown keys,
wrong types and out-of-range values raise :class:`~lunar_satnerf.errors.SceneSpecError` naming
the dotted key, e.g. ``views.count: must lie in [1, 500], got 0``.

>>> describe_spec(ViewsSpec)["count"]["bounds"]
'[1, 500]'
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass

from ..errors import SceneSpecError
from ..photometry import HAPKE_DEFAULTS, REFLECTANCE_MODELS

__all__ = [
    "EFFECTS", "SENSORS", "RIGS",
    "SiteSpec", "RoughnessSpec", "CraterPopulationSpec", "FeatureSpec", "TerrainSpec", "AlbedoSpec",
    "ReflectanceSpec", "SunSpec", "ViewSpec", "ViewsSpec", "ShadowSpec", "ScatteringSpec", "NoiseSpec",
    "PsfSpec", "JitterSpec", "PointingBiasSpec", "AltimetrySpec", "OutputSpec", "SceneSpec",
    "spec_field", "validate", "describe_spec", "spec_from_plain_dict", "spec_to_dict", "with_overrides",
]

#: the effects a scene may declare; each is simulated only if declared
EFFECTS = ("cast_shadows", "secondary_illumination", "sensor_noise", "psf_blur", "attitude_jitter", "pointing_bias")
#: the sensor models of the views
SENSORS = ("pinhole", "pushbroom", "rpc")
#: how the views' geometry is laid out (:mod:`.sensors`)
RIGS = ("stratified", "orbital-ring", "hemisphere")
_EXPOSURES = ("auto", "psr")


def _fail(where: str, msg: str) -> SceneSpecError:
    return SceneSpecError(f"{where}: {msg}")


def _require(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise _fail(where, msg)


# ---- fields that carry their rules --------------------------------------------------------------

_INTERVAL = re.compile(r"^\s*([\[(])\s*([^,]+?)\s*,\s*([^\])]+?)\s*([\])])\s*$")


def _bound(text: str) -> float:
    base, _, power = text.partition("^")
    return float(base) ** float(power) if power else float(base)


@dataclass(frozen=True)
class Interval:
    """An interval of allowed numbers, written as in mathematics: ``"(0, 0.5]"``, ``"[0, inf)"``."""

    text: str
    lo: float
    hi: float
    lo_closed: bool
    hi_closed: bool

    @classmethod
    def parse(cls, text: str) -> "Interval":
        m = _INTERVAL.match(text)
        if m is None:
            raise ValueError(f"not an interval: {text!r}; write e.g. '[0, 90]' or '(0, inf)'")
        return cls(f"{m[1]}{m[2]}, {m[3]}{m[4]}", _bound(m[2]), _bound(m[3]), m[1] == "[", m[4] == "]")

    def contains(self, v) -> bool:
        above = v >= self.lo if self.lo_closed else v > self.lo
        below = v <= self.hi if self.hi_closed else v < self.hi
        return bool(above and below)

    def requirement(self) -> str:
        """``"must be positive"``, ``"must be >= 0"`` or ``"must lie in [a, b]"``."""
        if self.hi == math.inf:
            if self.lo == 0.0 and not self.lo_closed:
                return "must be positive"
            return f"must be {'>=' if self.lo_closed else '>'} {self.text[1:].split(',')[0]}"
        return f"must lie in {self.text}"


def spec_field(default=dataclasses.MISSING, doc: str = "", *, bounds: str | None = None, choices=None,
               ordered: bool = False, factory=None):
    """A scene-spec dataclass field whose documentation and rules are its metadata.

    ``doc`` documents the field (as :func:`lunar_satnerf.config.option_field` does);
    ``choices`` lists the allowed strings or numbers; ``bounds`` is the interval every number of
    the value must lie in (``"[5, 80]"``, ``"(0, inf)"``, ``"[0, 2^63)"``); ``ordered`` asks a
    ``(min, max)`` pair to have ``min <= max``; ``factory`` makes the default (a nested section).
    A ``None`` value (an optional field left to its default) is not checked.
    """
    meta = {"doc": doc}
    if choices is not None:
        meta["choices"] = tuple(choices)
    if bounds is not None:
        meta["bounds"] = Interval.parse(bounds)
    if ordered:
        meta["ordered"] = True
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


_f = spec_field


def _unknown(v, choices) -> str:
    return f"unknown value {v!r}; use one of {', '.join(map(str, choices or ()))}"


def _check_scalar(v, meta, where: str) -> None:
    choices = meta.get("choices")
    if isinstance(v, bool):
        return
    if isinstance(v, str):
        _require(choices is None or v in choices, where, _unknown(v, choices))
        return
    if choices and v in choices:
        return
    if choices and "bounds" not in meta:
        raise _fail(where, _unknown(v, choices))
    interval = meta.get("bounds")
    if interval is not None and not interval.contains(v):
        raise _fail(where, f"{interval.requirement()}, got {v}")


def _check_field(v, meta, where: str) -> None:
    if v is None:
        return
    if isinstance(v, (tuple, list)):
        for x in v:
            _check_scalar(x, meta, where)
        if meta.get("ordered") and len(v) == 2:
            _require(v[0] <= v[1], where, f"must be [min, max] with min <= max, got {list(v)}")
        return
    _check_scalar(v, meta, where)


def validate(spec, where: str = "") -> None:
    """Check every field of a spec dataclass (and of its sections) against its metadata.

    ``where`` is the dotted key of ``spec`` (``""`` for a whole :class:`SceneSpec`). Raises
    :class:`SceneSpecError` naming the first offending key.
    """
    for f in dataclasses.fields(spec):
        v = getattr(spec, f.name)
        key = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(v):
            validate(v, key)
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            for i, item in enumerate(v):
                validate(item, f"{key}[{i}]")
        else:
            _check_field(v, f.metadata, key)
    relations = getattr(spec, "_relations", None)
    if relations is not None:
        relations(where)


def describe_spec(cls) -> dict[str, dict]:
    """``{field: {"doc", "default", "bounds", "choices"}}`` of a spec dataclass (for help texts)."""
    out = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory.__name__
        interval = f.metadata.get("bounds")
        out[f.name] = {"doc": f.metadata.get("doc", ""), "default": default,
                       "bounds": None if interval is None else interval.text,
                       "choices": list(f.metadata.get("choices", ()))}
    return out


def _sub(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


# ---- the dataclasses --------------------------------------------------------------------------

@dataclass(frozen=True)
class SiteSpec:
    """Where the scene is."""

    lon: float = _f(doc="longitude of the scene centre, degrees east", bounds="[-360, 360]")
    lat: float = _f(doc="latitude of the scene centre, degrees (planetocentric)", bounds="[-90, 90]")


@dataclass(frozen=True)
class RoughnessSpec:
    """Fractal (fBm) roughness added to the craters."""

    rms_m: float = _f(0.0, "RMS height of the fBm field over the terrain grid, metres (0 for none)", bounds="[0, inf)")
    hurst: float = _f(0.8, "Hurst exponent (lunar surface ~0.8-0.95 at metre scales)", bounds="(0, 1)")


def _rim_below_depth(spec, where: str) -> None:
    _require(spec.rim_ratio < spec.depth_ratio, _sub(where, "rim_ratio"),
             f"must lie in [0, depth_ratio), got {spec.rim_ratio}")


@dataclass(frozen=True)
class CraterPopulationSpec:
    """A random crater population with a power-law size-frequency distribution."""

    count: int = _f(0, "number of craters (D >= d_min_m) over the scene's extent; the terrain margin gets craters "
                       "at the same density", bounds="[0, inf)")
    d_min_m: float = _f(1.0, "smallest diameter, metres", bounds="(0, inf)")
    d_max_m: float = _f(10.0, "largest diameter, metres (at least d_min_m)", bounds="(0, inf)")
    sfd_slope: float = _f(2.8, "cumulative SFD slope s in N(>D) ~ D^-s (2.8 production, 2 equilibrium)",
                          bounds="[0.5, 6]")
    depth_ratio: float = _f(0.2, "fresh depth / diameter (rim crest to floor), ~0.2", bounds="(0, 0.5]")
    rim_ratio: float = _f(0.036, "fresh rim height above the surroundings / diameter (below depth_ratio)",
                          bounds="[0, inf)")
    degradation: tuple[float, float] = _f((0.0, 0.9), "range of the degradation state (0 fresh .. 1 ghost), drawn "
                                                      "uniformly per crater", bounds="[0, 1]", ordered=True)

    def _relations(self, where):
        _require(self.d_max_m >= self.d_min_m, _sub(where, "d_max_m"),
                 f"must be >= d_min_m ({self.d_min_m}), got {self.d_max_m}")
        _rim_below_depth(self, where)


@dataclass(frozen=True)
class FeatureSpec:
    """One crater placed by hand (local east / north of its centre, metres)."""

    east_m: float = _f(0.0, "centre, metres east of the scene centre")
    north_m: float = _f(0.0, "centre, metres north of the scene centre")
    diameter_m: float = _f(100.0, "rim-to-rim diameter, metres", bounds="(0, inf)")
    depth_ratio: float = _f(0.2, "fresh depth / diameter", bounds="(0, 0.5]")
    rim_ratio: float = _f(0.036, "fresh rim height / diameter (below depth_ratio)", bounds="[0, inf)")
    degradation: float = _f(0.0, "degradation state, 0 fresh .. 1 ghost", bounds="[0, 1]")

    def _relations(self, where):
        _rim_below_depth(self, where)


@dataclass(frozen=True)
class TerrainSpec:
    """The height field."""

    resolution_m: float | None = _f(None, "node spacing of the height field, metres (the truth DEM posting by "
                                          "default); default two thirds of the views' nadir ground sample "
                                          "distance (finer terrain would not be seen)", bounds="(0, inf)")
    margin_m: float | None = _f(None, "terrain beyond the scene's extent on every side, metres; default: enough "
                                      "for every view's footprint (at least 10 % of the extent)", bounds="[0, inf)")
    relief_m: float | None = _f(None, "if set, heights are scaled so the truth DEM's max - min equals this "
                                      "exactly (metres)", bounds="(0, inf)")
    mean_height_m: float = _f(0.0, "mean height over the scene above the 1 737 400 m sphere, metres",
                              bounds="(-20000, 20000)")
    max_slope_deg: float = _f(35.0, "slopes steeper than this relax (angle of repose)", bounds="[5, 80]")
    roughness: RoughnessSpec = _f(doc="fractal roughness", factory=RoughnessSpec)
    craters: CraterPopulationSpec = _f(doc="the random crater population", factory=CraterPopulationSpec)
    features: tuple[FeatureSpec, ...] = _f((), "hand-placed craters, superposed after the population (youngest)")


@dataclass(frozen=True)
class AlbedoSpec:
    """The albedo map (multiplies the reflectance: ``I/F = A R``)."""

    mean: float | None = _f(None, "mean albedo; default 0.12 (a normal albedo of mare-highland mix), 1.0 with "
                                  "Hapke (whose w carries the absolute level, so the map is relative)",
                            bounds="(0, 2]")
    variation: float = _f(0.04, "relative RMS of the smooth albedo field", bounds="[0, 0.5)")
    correlation_m: float | None = _f(None, "shortest wavelength of the albedo field, metres; default an eighth "
                                           "of the extent", bounds="(0, inf)")
    fresh_crater_contrast: float = _f(0.12, "relative brightening of fresh craters' interiors and ejecta (fading "
                                            "with degradation)", bounds="[0, 1)")


@dataclass(frozen=True)
class ReflectanceSpec:
    """The reflectance model of :mod:`lunar_satnerf.photometry` and Hapke's parameters."""

    model: str = _f("lunar-lambert", "reflectance model", choices=REFLECTANCE_MODELS)
    w: float = _f(HAPKE_DEFAULTS["w"], "Hapke single-scattering albedo", bounds="(0, 1)")
    b: float = _f(HAPKE_DEFAULTS["b"], "Hapke phase-function asymmetry", bounds="[0, 1)")
    c: float = _f(HAPKE_DEFAULTS["c"], "Hapke back/forward-scattering fraction", bounds="[0, 1]")
    B0: float = _f(HAPKE_DEFAULTS["B0"], "Hapke opposition-surge amplitude", bounds="[0, inf)")
    h: float = _f(HAPKE_DEFAULTS["h"], "Hapke opposition-surge width", bounds="(0, inf)")

    def params(self) -> dict:
        """Keyword parameters for :func:`lunar_satnerf.photometry.reflectance`."""
        if self.model == "hapke":
            return {"w": self.w, "b": self.b, "c": self.c, "B0": self.B0, "h": self.h}
        return {}


@dataclass(frozen=True)
class SunSpec:
    """Ranges the per-view Sun elevation and azimuth are drawn from (``[a, a]``: one Sun for all views)."""

    elevation_deg: tuple[float, float] = _f((20.0, 50.0), "Sun elevation above the local horizon at the scene "
                                                          "centre, degrees", bounds="[0, 90]", ordered=True)
    azimuth_deg: tuple[float, float] = _f((60.0, 300.0), "Sun azimuth, degrees clockwise from north",
                                          bounds="[-360, 720]", ordered=True)


@dataclass(frozen=True)
class ViewSpec:
    """One view given explicitly (instead of being laid out by the rig of :class:`ViewsSpec`)."""

    emission_deg: float = _f(0.0, "angle between the local vertical at the aim point and the direction to the "
                                  "camera, degrees", bounds="[0, 85)")
    azimuth_deg: float = _f(0.0, "azimuth of the camera seen from the aim point, degrees clockwise from north")
    sun_elevation_deg: float = _f(30.0, "Sun elevation, degrees", bounds="[0, 90]")
    sun_azimuth_deg: float = _f(90.0, "Sun azimuth, degrees clockwise from north")
    target_east_m: float = _f(0.0, "aim point, metres east of the scene centre")
    target_north_m: float = _f(0.0, "aim point, metres north of the scene centre")
    exposure: float | str = _f("auto", "exposure time in seconds, or auto (brightest terrain near full well) or "
                                       "psr (long: the shadowed terrain is exposed, sunlit terrain saturates)",
                               choices=_EXPOSURES, bounds="(0, inf)")
    split: str = _f("train", "train or test (held out)", choices=("train", "test"))


@dataclass(frozen=True)
class ViewsSpec:
    """The set of views: sensor, rig, count, size, geometry ranges and illumination."""

    count: int = _f(5, "number of views (ignored when explicit is given)", bounds="[1, 500]")
    size_px: int = _f(256, "image width in pixels (samples per line for pushbroom), and its height unless "
                           "lines_px is given", bounds="[8, 8192]")
    lines_px: int | None = _f(None, "pushbroom / rpc: image height in lines, when it differs from size_px (an "
                                    "LROC NAC frame is 5064 samples x up to 52224 lines); the view's long side "
                                    "spans coverage x the scene's long side", bounds="[8, 65536]")
    sensor: str = _f("pushbroom", "pinhole (frame camera), pushbroom (orbital line scanner) or rpc (RPC fitted "
                                  "to it)", choices=SENSORS)
    rig: str = _f("stratified", "layout of the views: stratified (emission spread over emission_deg, azimuths "
                                "around the circle, jittered), orbital-ring (every view off_nadir_deg from the "
                                "vertical, azimuths evenly around a ring: the seed paper's orbital rig) or "
                                "hemisphere (an even golden-angle spiral over the cap of emission_deg)",
                  choices=RIGS)
    emission_deg: tuple[float, float] = _f((0.0, 30.0), "range of emission (off-nadir seen from the ground) "
                                                        "angles, degrees (stratified and hemisphere rigs)",
                                           bounds="[0, 80]", ordered=True)
    off_nadir_deg: float = _f(30.0, "orbital-ring rig: the ring's emission angle at the aim point, degrees",
                              bounds="[0, 80]")
    distance_m: float = _f(50000.0, "pinhole: camera distance from the aim point; pushbroom / rpc: orbit altitude",
                           bounds="(0, inf)")
    coverage: float = _f(1.15, "nadir footprint width / scene width (> 1 leaves a margin around the scene)",
                         bounds="[0.2, 10]")
    focal_px: float | None = _f(None, "pinhole: focal length in pixels (square pixels), instead of the one "
                                      "coverage gives", bounds="(0, inf)")
    test_views: int | None = _f(None, "views held out (split test); default 1 from 5 views, 2 from 10",
                                bounds="[0, inf)")
    exposure: str = _f("auto", "auto, psr, or alternate (even views auto, odd views psr)",
                       choices=_EXPOSURES + ("alternate",))
    sun: SunSpec = _f(doc="the Sun's ranges", factory=SunSpec)
    explicit: tuple[ViewSpec, ...] = _f((), "views given one by one (replace the rig)")
    rpc_degree: int = _f(3, "degree of the fitted RPCs (sensor rpc)", choices=(1, 2, 3))

    def _relations(self, where):
        if self.lines_px is not None:
            _require(self.sensor in ("pushbroom", "rpc"), _sub(where, "lines_px"),
                     f"is for pushbroom and rpc views (a line scanner's lines); views.sensor is {self.sensor!r}: "
                     "remove lines_px, pinhole images are size_px square")
        n = self.n_views
        if self.test_views is not None:
            _require(self.test_views < n, _sub(where, "test_views"),
                     f"must lie in [0, {n - 1}] for {n} views, got {self.test_views}")

    @property
    def n_views(self) -> int:
        return len(self.explicit) or self.count


@dataclass(frozen=True)
class ShadowSpec:
    """Parameters of ``cast_shadows``."""

    solar_disc_deg: float = _f(0.53, "apparent solar diameter (penumbra width); 0 for hard shadows", bounds="[0, 5]")


@dataclass(frozen=True)
class ScatteringSpec:
    """Parameters of ``secondary_illumination`` (bounces of sunlight between patches of a coarse grid)."""

    patches: int = _f(32, "patches per side of the coarse grid (form factors are patches^4 pairs)", bounds="[4, 48]")
    azimuths: int = _f(32, "azimuth sectors of the patch horizons that decide mutual visibility", bounds="[8, 128]")
    bounces: int = _f(1, "times sunlight is scattered by the terrain before it lights a surface point: 1 (light "
                         "from sunlit terrain), 2 adds light from terrain lit by that light, ...", bounds="[1, 20]")


@dataclass(frozen=True)
class NoiseSpec:
    """Parameters of ``sensor_noise``: a CCD-like detector and ADC."""

    full_well_e: float = _f(60000.0, "full-well capacity, electrons (mapped to the top of the ADC range)",
                            bounds="(0, inf)")
    read_noise_e: float = _f(40.0, "read noise, electrons RMS", bounds="[0, inf)")
    bits: int = _f(12, "ADC bits", bounds="[8, 16]")
    bias_dn: float = _f(32.0, "electronic offset (pedestal) added before quantisation, DN (below 2^bits / 4)",
                        bounds="[0, inf)")
    sensitivity_e_per_s: float = _f(6.4e8, "electrons per second of exposure from a surface of I/F = 1",
                                    bounds="(0, inf)")
    fill: float = _f(0.8, "auto exposure: the 99.5th percentile of the view's I/F reaches this fraction of full "
                          "well", bounds="(0, 1]")
    psr_fill: float = _f(0.5, "psr exposure: the 99th percentile of the shadowed terrain's I/F reaches this "
                              "fraction", bounds="(0, 1]")
    max_exposure_s: float = _f(0.2, "longest exposure allowed, seconds", bounds="(0, inf)")

    def _relations(self, where):
        _require(self.bias_dn < 2 ** self.bits / 4, _sub(where, "bias_dn"),
                 f"must lie in [0, 2^bits / 4), got {self.bias_dn}")


@dataclass(frozen=True)
class PsfSpec:
    """Parameters of ``psf_blur``: a Gaussian point-spread function."""

    sigma_px: float = _f(0.6, "standard deviation, pixels", bounds="(0, 10]")


@dataclass(frozen=True)
class JitterSpec:
    """Parameters of ``attitude_jitter`` (pushbroom): sinusoids on roll and pitch."""

    amplitude_px: float = _f(0.4, "amplitude of each sinusoid in pixels of instantaneous field of view",
                             bounds="(0, 50]")
    frequencies_hz: tuple[float, float] = _f((4.7, 11.3), "frequencies of the roll and the pitch sinusoid, Hz",
                                             bounds="[1e-3, 1e4]")


@dataclass(frozen=True)
class PointingBiasSpec:
    """Parameters of ``pointing_bias``: a constant error of each delivered camera."""

    attitude_px: float = _f(3.0, "RMS attitude error per axis, in pixels of instantaneous field of view",
                            bounds="[0, inf)")
    position_gsd: float = _f(2.0, "RMS position error per axis, in ground sample distances", bounds="[0, inf)")


@dataclass(frozen=True)
class AltimetrySpec:
    """LOLA-like laser altimetry along ground tracks crossing the scene, with LOLA's error budget.

    By default (``tracks`` unset) the tracks are the passes of a near-polar orbit of inclination
    ``inclination_deg`` over ``orbits`` orbits: each orbit crosses the site's latitude once
    ascending and once descending, so each set of passes is spaced ``2 pi R cos(lat) / orbits``
    along the parallel (330 m at 26 deg over 30 000 orbits, LRO's first seven years: about 160 m
    between neighbouring tracks of both directions), with the heading the orbit has there. Each track is misplaced by a horizontal geolocation error and
    a radial orbit error of its own (Neumann et al. 2016: ~10 m total position error, 0.5-1 m
    radial after crossover analysis), each shot has range noise, and a few shots are noise returns
    kilometres off. ``tracks = N`` lays N tracks evenly across the scene instead (headings drawn
    from ``heading_deg``), for scaled-down laboratory scenes.
    """

    enabled: bool = _f(True, "simulate altimetry")
    tracks: int | None = _f(None, "number of tracks laid evenly across the scene (headings from heading_deg); "
                                  "default: the orbit's passes (orbits, inclination_deg)", bounds="[1, 100]")
    orbits: int = _f(30000, "orbits whose passes over the site the data holds (LRO: ~31 500 by 2016); sets the "
                            "track spacing, 2 pi R cos(lat) / orbits along the parallel per pass direction",
                     bounds="[1, 10^7]")
    inclination_deg: float = _f(90.0, "orbit inclination (LRO's mapping orbit is polar); a site poleward of it has "
                                      "no passes", bounds="(0, 180)")
    along_track_m: float = _f(57.0, "distance between shots along track (28 Hz at ~1.6 km/s)", bounds="(0, inf)")
    spot_offset_m: float = _f(25.0, "distance of the four outer spots from the central one (a ~50 m cross)",
                              bounds="[0, inf)")
    pattern_rotation_deg: float = _f(26.0, "rotation of the cross against the track (LOLA: 26 deg, five parallel "
                                           "profiles)")
    rate_hz: float = _f(28.0, "shot rate, Hz", bounds="(0, inf)")
    noise_m: float = _f(0.1, "Gaussian range noise of each shot, metres RMS", bounds="[0, inf)")
    geolocation_m: float = _f(10.0, "horizontal geolocation error of each track, metres RMS per axis (a "
                                    "constant shift of its shots; ~14 m total)", bounds="[0, 1000]")
    radial_error_m: float = _f(1.0, "radial orbit error of each track, metres RMS (a constant height offset of "
                                    "its shots)", bounds="[0, 100]")
    outlier_rate: float = _f(1e-3, "share of shots that are noise returns the editor missed (flag 0), their "
                                   "heights off by outlier_m", bounds="[0, 0.1]")
    outlier_m: tuple[float, float] = _f((1000.0, 5000.0), "range of the outliers' height error (either sign), "
                                                          "metres", bounds="[0, 1e5]", ordered=True)
    bias_m: float = _f(0.0, "constant radial bias of all shots, metres", bounds="[-100, 100]")
    heading_deg: tuple[float, float] = _f((-10.0, 10.0), "range of track azimuths when tracks is given (near "
                                                         "north-south for a polar orbiter)", bounds="[-360, 360]",
                                          ordered=True)
    altitude_m: float = _f(50000.0, "spacecraft altitude (for the range column)", bounds="(0, inf)")


@dataclass(frozen=True)
class OutputSpec:
    """What is written besides images and cameras."""

    quicklook: bool = _f(True, "write quicklook.png (views mosaic and truth hillshade)")
    dem_posting_m: float | None = _f(None, "truth DEM posting, metres; default the terrain resolution",
                                     bounds="(0, inf)")
    points_spacing_m: float | None = _f(None, "spacing of the truth point cloud (points.ply); default twice the "
                                              "DEM posting", bounds="(0, inf)")


_SECTIONS = ("terrain", "albedo", "reflectance", "views", "shadows", "scattering", "noise", "psf", "jitter",
             "pointing_bias", "altimetry", "output")


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene. Only ``site`` and ``extent_m`` have no default."""

    site: SiteSpec = _f(doc="where the scene is")
    extent_m: tuple[float, float] = _f(doc="scene width east and north, metres (centred on the site)",
                                       bounds="(0, 200000]")
    name: str = _f("scene", "a file-name-safe name")
    seed: int = _f(0, "seed of every random choice; the same seed gives the same files", bounds="[0, 2^63)")
    effects: tuple[str, ...] = _f((), "effects to simulate; none by default", choices=EFFECTS)
    terrain: TerrainSpec = _f(doc="the height field", factory=TerrainSpec)
    albedo: AlbedoSpec = _f(doc="the albedo map", factory=AlbedoSpec)
    reflectance: ReflectanceSpec = _f(doc="the reflectance model", factory=ReflectanceSpec)
    views: ViewsSpec = _f(doc="the views", factory=ViewsSpec)
    shadows: ShadowSpec = _f(doc="cast_shadows parameters", factory=ShadowSpec)
    scattering: ScatteringSpec = _f(doc="secondary_illumination parameters", factory=ScatteringSpec)
    noise: NoiseSpec = _f(doc="sensor_noise parameters", factory=NoiseSpec)
    psf: PsfSpec = _f(doc="psf_blur parameters", factory=PsfSpec)
    jitter: JitterSpec = _f(doc="attitude_jitter parameters", factory=JitterSpec)
    pointing_bias: PointingBiasSpec = _f(doc="pointing_bias parameters", factory=PointingBiasSpec)
    altimetry: AltimetrySpec = _f(doc="simulated laser altimetry", factory=AltimetrySpec)
    output: OutputSpec = _f(doc="extra outputs", factory=OutputSpec)

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        """Validate every field; raises :class:`SceneSpecError` naming the dotted key."""
        validate(self)

    def _relations(self, where):
        _require(len(self.extent_m) == 2, "extent_m", f"must be [east, north] metres, got {list(self.extent_m)}")
        _require(bool(self.name) and all(ch.isalnum() or ch in "-_." for ch in self.name), "name",
                 f"must be a non-empty file-name-safe string, got {self.name!r}")
        _require(len(set(self.effects)) == len(self.effects), "effects",
                 f"an effect is listed twice in {list(self.effects)}")
        min_extent = min(self.extent_m)
        _require(self.resolution <= min_extent / 8.0, "terrain.resolution_m",
                 f"must be at most an eighth of the smallest extent ({min_extent / 8.0} m), got {self.resolution}")
        if "attitude_jitter" in self.effects:
            _require(self.views.sensor in ("pushbroom", "rpc"), "effects",
                     f"attitude_jitter needs pushbroom or rpc views, but views.sensor is {self.views.sensor!r}")

    @property
    def nominal_gsd_m(self) -> float:
        """Nadir ground sample distance of the views: ``distance / focal_px`` for pinhole views
        with a given focal length, else ``coverage * max(extent) / max(size_px, lines_px)``."""
        vs = self.views
        if vs.sensor == "pinhole" and vs.focal_px is not None:
            return vs.distance_m / vs.focal_px
        return vs.coverage * max(self.extent_m) / max(vs.size_px, vs.lines_px or 0)

    @property
    def resolution(self) -> float:
        """The terrain node spacing in metres (``terrain.resolution_m`` or its default)."""
        if self.terrain.resolution_m is not None:
            return self.terrain.resolution_m
        return self.nominal_gsd_m * 2.0 / 3.0

    def has(self, effect: str) -> bool:
        """True if ``effect`` is declared."""
        return effect in self.effects


# ---- dict <-> dataclass ---------------------------------------------------------------------

def _hints(cls):
    return typing.get_type_hints(cls)


def _convert(value, tp, where):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if str in non_none and isinstance(value, str):
            return value
        num = [a for a in non_none if a is not str]
        return _convert(value, num[0], where)
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _fail(where, f"must be a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _fail(where, f"must be a list of {len(args)} values, got {list(value)!r}")
        return tuple(_convert(v, a, where) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(where, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise _fail(where, f"must be an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(where, f"must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise _fail(where, f"must be finite, got {value!r}")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise _fail(where, f"must be a string, got {value!r}")
        return value
    raise _fail(where, f"unsupported type {tp!r}")


def _from_dict(cls, d, where):
    if isinstance(d, cls):
        return d
    if not isinstance(d, dict):
        raise _fail(where or cls.__name__, f"must be a table / object, got {type(d).__name__} {d!r}")
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise _fail(key, f"unknown key (allowed here: {', '.join(names)})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = f"{where}.{f.name}" if where else f.name
        if f.name in d:
            kwargs[f.name] = _convert(d[f.name], hints[f.name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _fail(key, "missing (required)")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise _fail(where or cls.__name__, str(exc)) from None


def spec_from_plain_dict(d: dict) -> SceneSpec:
    """Build and validate a :class:`SceneSpec` from nested dicts naming every section it changes.

    A dict that starts from a preset (a ``preset`` key) is read by
    :func:`lunar_satnerf.scene.spec_from_dict` instead.
    """
    if not isinstance(d, dict):
        raise SceneSpecError(f"a scene spec must be a table / object, got {type(d).__name__}")
    return _from_dict(SceneSpec, d, "")


def _plain(v):
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def spec_to_dict(spec) -> dict:
    """The spec as nested JSON-ready dicts (tuples become lists); inverse of :func:`spec_from_plain_dict`."""
    return _plain(spec)


def with_overrides(spec: SceneSpec, *, views: int | None = None, size: int | None = None,
                   seed: int | None = None, effects=None, **fields) -> SceneSpec:
    """A copy of ``spec`` with common options replaced, validated again.

    ``views`` (count), ``size`` (pixels), ``seed``, ``effects`` (a list, or a comma-separated
    string; ``""`` for none) and any field by its path with ``__`` between levels, e.g.
    ``terrain__relief_m=40.0`` or ``views__sensor="rpc"``.
    """
    d = spec_to_dict(spec)
    if views is not None:
        d["views"]["count"] = views
        if d["views"]["explicit"]:
            d["views"]["explicit"] = d["views"]["explicit"][: int(views)]
        tv = d["views"]["test_views"]
        if tv is not None and tv >= int(views):
            d["views"]["test_views"] = None
    if size is not None:
        d["views"]["size_px"] = size
    if seed is not None:
        d["seed"] = seed
    if effects is not None:
        if isinstance(effects, str):
            effects = [e.strip() for e in effects.split(",") if e.strip()]
        d["effects"] = list(effects)
    for key, value in fields.items():
        parts = key.split("__")
        node = d
        for i, p in enumerate(parts[:-1]):
            if not isinstance(node, dict) or p not in node:
                raise SceneSpecError(f"{'.'.join(parts[: i + 1])}: unknown key in override {key!r}")
            node = node[p]
        if not isinstance(node, dict) or parts[-1] not in node:
            raise SceneSpecError(f"{'.'.join(parts)}: unknown key in override {key!r}")
        node[parts[-1]] = _plain(value)
    return _from_dict(SceneSpec, d, "")
