"""Scene specs: validated dataclasses, read from TOML or JSON, with the names of every key.

A scene spec says everything the simulator needs: the site, the extent, the terrain, the albedo,
the reflectance model, the views (sensor, geometry, illumination) and which **effects** to
simulate, each with its parameters. Every field has a default except the site and the extent;
the presets (:mod:`.presets`) fill in realistic values.

A spec file is TOML (``.toml``) or JSON (``.json``) with the same nesting as the dataclasses,
optionally starting from a preset::

    preset = "large"
    seed = 7
    effects = ["cast_shadows", "sensor_noise"]

    [terrain]
    relief_m = 40.0

    [views]
    count = 4
    size_px = 128

Unknown keys, wrong types and out-of-range values raise :class:`~lunar_satnerf.errors.
SceneSpecError` naming the dotted key, e.g. ``views.count: must be >= 1, got 0``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SceneSpecError
from ..photometry import HAPKE_DEFAULTS, REFLECTANCE_MODELS

__all__ = [
    "EFFECTS", "SENSORS",
    "SiteSpec", "RoughnessSpec", "CraterPopulationSpec", "FeatureSpec", "TerrainSpec", "AlbedoSpec",
    "ReflectanceSpec", "SunSpec", "ViewSpec", "ViewsSpec", "ShadowSpec", "ScatteringSpec", "NoiseSpec",
    "PsfSpec", "JitterSpec", "PointingBiasSpec", "AltimetrySpec", "OutputSpec", "SceneSpec",
    "spec_from_dict", "spec_to_dict", "load_spec", "with_overrides",
]

#: the effects a scene may declare; each is simulated only if declared
EFFECTS = ("cast_shadows", "secondary_illumination", "sensor_noise", "psf_blur", "attitude_jitter", "pointing_bias")
#: the sensor models of the views
SENSORS = ("pinhole", "pushbroom", "rpc")
_EXPOSURES = ("auto", "psr")


def _fail(where: str, msg: str) -> SceneSpecError:
    return SceneSpecError(f"{where}: {msg}")


def _require(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise _fail(where, msg)


def _pair_ok(p, where, lo=-math.inf, hi=math.inf, ordered=True):
    _require(lo <= p[0] <= hi and lo <= p[1] <= hi, where, f"values must lie in [{lo}, {hi}], got {list(p)}")
    if ordered:
        _require(p[0] <= p[1], where, f"must be [min, max] with min <= max, got {list(p)}")


# ---- the dataclasses --------------------------------------------------------------------------

@dataclass(frozen=True)
class SiteSpec:
    """Where the scene is."""

    lon: float
    """Longitude of the scene centre, degrees east."""
    lat: float
    """Latitude of the scene centre, degrees (planetocentric)."""

    def check(self, where):
        _require(-90.0 <= self.lat <= 90.0, f"{where}.lat", f"must lie in [-90, 90] degrees, got {self.lat}")
        _require(-360.0 <= self.lon <= 360.0, f"{where}.lon", f"must lie in [-360, 360] degrees, got {self.lon}")


@dataclass(frozen=True)
class RoughnessSpec:
    """Fractal (fBm) roughness added to the craters."""

    rms_m: float = 0.0
    """RMS height of the fBm field over the terrain grid, metres (0 for none)."""
    hurst: float = 0.8
    """Hurst exponent in (0, 1) (lunar surface ~0.8-0.95 at metre scales)."""

    def check(self, where):
        _require(self.rms_m >= 0.0, f"{where}.rms_m", f"must be >= 0, got {self.rms_m}")
        _require(0.0 < self.hurst < 1.0, f"{where}.hurst", f"must lie in (0, 1), got {self.hurst}")


@dataclass(frozen=True)
class CraterPopulationSpec:
    """A random crater population with a power-law size-frequency distribution."""

    count: int = 0
    """Number of craters (D >= d_min_m) over the scene's extent; the terrain margin gets
    craters at the same density."""
    d_min_m: float = 1.0
    """Smallest diameter, metres."""
    d_max_m: float = 10.0
    """Largest diameter, metres."""
    sfd_slope: float = 2.8
    """Cumulative SFD slope s in N(>D) ~ D^-s (2.8 production, 2 equilibrium)."""
    depth_ratio: float = 0.2
    """Fresh depth / diameter (rim crest to floor), ~0.2."""
    rim_ratio: float = 0.036
    """Fresh rim height above the surroundings / diameter."""
    degradation: tuple[float, float] = (0.0, 0.9)
    """Range of the degradation state (0 fresh .. 1 ghost), drawn uniformly per crater."""

    def check(self, where):
        _require(self.count >= 0, f"{where}.count", f"must be >= 0, got {self.count}")
        _require(self.d_min_m > 0.0, f"{where}.d_min_m", f"must be positive, got {self.d_min_m}")
        _require(self.d_max_m >= self.d_min_m, f"{where}.d_max_m", f"must be >= d_min_m ({self.d_min_m}), got {self.d_max_m}")
        _require(0.5 <= self.sfd_slope <= 6.0, f"{where}.sfd_slope", f"must lie in [0.5, 6], got {self.sfd_slope}")
        _require(0.0 < self.depth_ratio <= 0.5, f"{where}.depth_ratio", f"must lie in (0, 0.5], got {self.depth_ratio}")
        _require(0.0 <= self.rim_ratio < self.depth_ratio, f"{where}.rim_ratio",
                 f"must lie in [0, depth_ratio), got {self.rim_ratio}")
        _pair_ok(self.degradation, f"{where}.degradation", 0.0, 1.0)


@dataclass(frozen=True)
class FeatureSpec:
    """One crater placed by hand (local east / north of its centre, metres)."""

    east_m: float = 0.0
    north_m: float = 0.0
    diameter_m: float = 100.0
    depth_ratio: float = 0.2
    rim_ratio: float = 0.036
    degradation: float = 0.0

    def check(self, where):
        _require(self.diameter_m > 0.0, f"{where}.diameter_m", f"must be positive, got {self.diameter_m}")
        _require(0.0 < self.depth_ratio <= 0.5, f"{where}.depth_ratio", f"must lie in (0, 0.5], got {self.depth_ratio}")
        _require(0.0 <= self.rim_ratio < self.depth_ratio, f"{where}.rim_ratio",
                 f"must lie in [0, depth_ratio), got {self.rim_ratio}")
        _require(0.0 <= self.degradation <= 1.0, f"{where}.degradation", f"must lie in [0, 1], got {self.degradation}")


@dataclass(frozen=True)
class TerrainSpec:
    """The height field."""

    resolution_m: float | None = None
    """Node spacing of the height field, metres (the truth DEM posting by default); default
    two thirds of the views' nadir ground sample distance (finer terrain would not be seen)."""
    margin_m: float | None = None
    """Terrain beyond the scene's extent on every side, metres; default: enough for every view's
    footprint (at least 10 % of the extent)."""
    relief_m: float | None = None
    """If set, heights are scaled so the truth DEM's max - min equals this exactly (metres)."""
    mean_height_m: float = 0.0
    """Mean height over the scene above the 1 737 400 m sphere, metres."""
    max_slope_deg: float = 35.0
    """Slopes steeper than this relax (angle of repose)."""
    roughness: RoughnessSpec = field(default_factory=RoughnessSpec)
    craters: CraterPopulationSpec = field(default_factory=CraterPopulationSpec)
    features: tuple[FeatureSpec, ...] = ()
    """Hand-placed craters, superposed after the population (youngest)."""

    def check(self, where):
        if self.resolution_m is not None:
            _require(self.resolution_m > 0.0, f"{where}.resolution_m", f"must be positive, got {self.resolution_m}")
        if self.margin_m is not None:
            _require(self.margin_m >= 0.0, f"{where}.margin_m", f"must be >= 0, got {self.margin_m}")
        if self.relief_m is not None:
            _require(self.relief_m > 0.0, f"{where}.relief_m", f"must be positive, got {self.relief_m}")
        _require(5.0 <= self.max_slope_deg <= 80.0, f"{where}.max_slope_deg", f"must lie in [5, 80], got {self.max_slope_deg}")
        _require(abs(self.mean_height_m) < 20000.0, f"{where}.mean_height_m", f"must lie within +-20 km, got {self.mean_height_m}")
        self.roughness.check(f"{where}.roughness")
        self.craters.check(f"{where}.craters")
        for i, f in enumerate(self.features):
            f.check(f"{where}.features[{i}]")


@dataclass(frozen=True)
class AlbedoSpec:
    """The albedo map (multiplies the reflectance: ``I/F = A R``)."""

    mean: float | None = None
    """Mean albedo; default 0.12 (a normal albedo of mare-highland mix), 1.0 with Hapke (whose
    ``w`` carries the absolute level, so the map is relative)."""
    variation: float = 0.04
    """Relative RMS of the smooth albedo field."""
    correlation_m: float | None = None
    """Shortest wavelength of the albedo field, metres; default an eighth of the extent."""
    fresh_crater_contrast: float = 0.12
    """Relative brightening of fresh craters' interiors and ejecta (fading with degradation)."""

    def check(self, where):
        if self.mean is not None:
            _require(0.0 < self.mean <= 2.0, f"{where}.mean", f"must lie in (0, 2], got {self.mean}")
        _require(0.0 <= self.variation < 0.5, f"{where}.variation", f"must lie in [0, 0.5), got {self.variation}")
        if self.correlation_m is not None:
            _require(self.correlation_m > 0.0, f"{where}.correlation_m", f"must be positive, got {self.correlation_m}")
        _require(0.0 <= self.fresh_crater_contrast < 1.0, f"{where}.fresh_crater_contrast",
                 f"must lie in [0, 1), got {self.fresh_crater_contrast}")


@dataclass(frozen=True)
class ReflectanceSpec:
    """The reflectance model of :mod:`lunar_satnerf.photometry` and Hapke's parameters."""

    model: str = "lunar-lambert"
    """One of lambert, lommel-seeliger, lunar-lambert, hapke."""
    w: float = HAPKE_DEFAULTS["w"]
    b: float = HAPKE_DEFAULTS["b"]
    c: float = HAPKE_DEFAULTS["c"]
    B0: float = HAPKE_DEFAULTS["B0"]
    h: float = HAPKE_DEFAULTS["h"]

    def check(self, where):
        _require(self.model in REFLECTANCE_MODELS, f"{where}.model",
                 f"unknown reflectance model {self.model!r}; use one of {', '.join(REFLECTANCE_MODELS)}")
        _require(0.0 < self.w < 1.0, f"{where}.w", f"must lie in (0, 1), got {self.w}")
        _require(0.0 <= self.b < 1.0, f"{where}.b", f"must lie in [0, 1), got {self.b}")
        _require(0.0 <= self.c <= 1.0, f"{where}.c", f"must lie in [0, 1], got {self.c}")
        _require(self.B0 >= 0.0, f"{where}.B0", f"must be >= 0, got {self.B0}")
        _require(self.h > 0.0, f"{where}.h", f"must be positive, got {self.h}")

    def params(self) -> dict:
        """Keyword parameters for :func:`lunar_satnerf.photometry.reflectance`."""
        if self.model == "hapke":
            return {"w": self.w, "b": self.b, "c": self.c, "B0": self.B0, "h": self.h}
        return {}


@dataclass(frozen=True)
class SunSpec:
    """Ranges the per-view Sun elevation and azimuth are drawn from."""

    elevation_deg: tuple[float, float] = (20.0, 50.0)
    """Sun elevation above the local horizon at the scene centre, degrees."""
    azimuth_deg: tuple[float, float] = (60.0, 300.0)
    """Sun azimuth, degrees clockwise from north."""

    def check(self, where):
        _pair_ok(self.elevation_deg, f"{where}.elevation_deg", 0.0, 90.0)
        _pair_ok(self.azimuth_deg, f"{where}.azimuth_deg", -360.0, 720.0)


@dataclass(frozen=True)
class ViewSpec:
    """One view given explicitly (instead of being drawn from the ranges of :class:`ViewsSpec`)."""

    emission_deg: float = 0.0
    """Angle between the local vertical at the aim point and the direction to the camera."""
    azimuth_deg: float = 0.0
    """Azimuth of the camera seen from the aim point, degrees clockwise from north."""
    sun_elevation_deg: float = 30.0
    sun_azimuth_deg: float = 90.0
    target_east_m: float = 0.0
    """Aim point, local east of the scene centre (metres)."""
    target_north_m: float = 0.0
    exposure: float | str = "auto"
    """Exposure time in seconds, or "auto" (brightest terrain near full well) or "psr" (long:
    the shadowed terrain is exposed, sunlit terrain saturates)."""
    split: str = "train"

    def check(self, where):
        _require(0.0 <= self.emission_deg < 85.0, f"{where}.emission_deg", f"must lie in [0, 85), got {self.emission_deg}")
        _require(0.0 <= self.sun_elevation_deg <= 90.0, f"{where}.sun_elevation_deg",
                 f"must lie in [0, 90], got {self.sun_elevation_deg}")
        _check_exposure(self.exposure, f"{where}.exposure")
        _require(self.split in ("train", "test"), f"{where}.split", f"must be 'train' or 'test', got {self.split!r}")


def _check_exposure(value, where):
    if isinstance(value, str):
        _require(value in _EXPOSURES, where, f"must be a number of seconds or one of {list(_EXPOSURES)}, got {value!r}")
    else:
        _require(math.isfinite(value) and value > 0.0, where, f"must be positive seconds, got {value}")


@dataclass(frozen=True)
class ViewsSpec:
    """The set of views: sensor, count, size, geometry ranges and illumination."""

    count: int = 5
    """Number of views (ignored when ``explicit`` is given)."""
    size_px: int = 256
    """Image width = height in pixels (lines x samples for pushbroom)."""
    sensor: str = "pushbroom"
    """pinhole (frame camera), pushbroom (orbital line scanner) or rpc (RPC fitted to it)."""
    emission_deg: tuple[float, float] = (0.0, 30.0)
    """Range of emission (off-nadir seen from the ground) angles, spread over the views."""
    distance_m: float = 50000.0
    """Pinhole: camera distance from the aim point; pushbroom / rpc: orbit altitude."""
    coverage: float = 1.15
    """Nadir footprint width / scene width (> 1 leaves a margin around the scene)."""
    test_views: int | None = None
    """Views held out (split "test"); default 1 from 5 views, 2 from 10."""
    exposure: str = "auto"
    """auto, psr, or alternate (even views auto, odd views psr)."""
    sun: SunSpec = field(default_factory=SunSpec)
    explicit: tuple[ViewSpec, ...] = ()
    rpc_degree: int = 3
    """Degree of the fitted RPCs (sensor rpc)."""

    def check(self, where):
        _require(1 <= self.count <= 500, f"{where}.count", f"must lie in [1, 500], got {self.count}")
        _require(8 <= self.size_px <= 8192, f"{where}.size_px", f"must lie in [8, 8192], got {self.size_px}")
        _require(self.sensor in SENSORS, f"{where}.sensor", f"must be one of {list(SENSORS)}, got {self.sensor!r}")
        _pair_ok(self.emission_deg, f"{where}.emission_deg", 0.0, 80.0)
        _require(self.distance_m > 0.0, f"{where}.distance_m", f"must be positive, got {self.distance_m}")
        _require(0.2 <= self.coverage <= 10.0, f"{where}.coverage", f"must lie in [0.2, 10], got {self.coverage}")
        n = len(self.explicit) or self.count
        if self.test_views is not None:
            _require(0 <= self.test_views < n, f"{where}.test_views", f"must lie in [0, {n - 1}] for {n} views, got {self.test_views}")
        _require(self.exposure in _EXPOSURES + ("alternate",), f"{where}.exposure",
                 f"must be one of auto, psr, alternate, got {self.exposure!r}")
        _require(self.rpc_degree in (1, 2, 3), f"{where}.rpc_degree", f"must be 1, 2 or 3, got {self.rpc_degree}")
        self.sun.check(f"{where}.sun")
        for i, v in enumerate(self.explicit):
            v.check(f"{where}.explicit[{i}]")

    @property
    def n_views(self) -> int:
        return len(self.explicit) or self.count


@dataclass(frozen=True)
class ShadowSpec:
    """Parameters of ``cast_shadows``."""

    solar_disc_deg: float = 0.53
    """Apparent solar diameter (penumbra width); 0 for hard shadows."""

    def check(self, where):
        _require(0.0 <= self.solar_disc_deg <= 5.0, f"{where}.solar_disc_deg", f"must lie in [0, 5], got {self.solar_disc_deg}")


@dataclass(frozen=True)
class ScatteringSpec:
    """Parameters of ``secondary_illumination`` (one bounce on a coarse grid of patches)."""

    patches: int = 32
    """Patches per side of the coarse grid (form factors are patches^4 pairs)."""
    azimuths: int = 32
    """Azimuth sectors of the patch horizons that decide mutual visibility."""

    def check(self, where):
        _require(4 <= self.patches <= 48, f"{where}.patches", f"must lie in [4, 48], got {self.patches}")
        _require(8 <= self.azimuths <= 128, f"{where}.azimuths", f"must lie in [8, 128], got {self.azimuths}")


@dataclass(frozen=True)
class NoiseSpec:
    """Parameters of ``sensor_noise``: a CCD-like detector and ADC."""

    full_well_e: float = 60000.0
    """Full-well capacity, electrons (mapped to the top of the ADC range)."""
    read_noise_e: float = 40.0
    """Read noise, electrons RMS."""
    bits: int = 12
    """ADC bits."""
    bias_dn: float = 32.0
    """Electronic offset (pedestal) added before quantisation, DN."""
    sensitivity_e_per_s: float = 6.4e8
    """Electrons per second of exposure from a surface of I/F = 1."""
    fill: float = 0.8
    """'auto' exposure: the 99.5th percentile of the view's I/F reaches this fraction of full well."""
    psr_fill: float = 0.5
    """'psr' exposure: the 99th percentile of the shadowed terrain's I/F reaches this fraction."""
    max_exposure_s: float = 0.2
    """Longest exposure allowed, seconds."""

    def check(self, where):
        _require(self.full_well_e > 0.0, f"{where}.full_well_e", f"must be positive, got {self.full_well_e}")
        _require(self.read_noise_e >= 0.0, f"{where}.read_noise_e", f"must be >= 0, got {self.read_noise_e}")
        _require(8 <= self.bits <= 16, f"{where}.bits", f"must lie in [8, 16], got {self.bits}")
        _require(0.0 <= self.bias_dn < 2 ** self.bits / 4, f"{where}.bias_dn", f"must lie in [0, 2^bits / 4), got {self.bias_dn}")
        _require(self.sensitivity_e_per_s > 0.0, f"{where}.sensitivity_e_per_s", f"must be positive, got {self.sensitivity_e_per_s}")
        _require(0.0 < self.fill <= 1.0, f"{where}.fill", f"must lie in (0, 1], got {self.fill}")
        _require(0.0 < self.psr_fill <= 1.0, f"{where}.psr_fill", f"must lie in (0, 1], got {self.psr_fill}")
        _require(self.max_exposure_s > 0.0, f"{where}.max_exposure_s", f"must be positive, got {self.max_exposure_s}")


@dataclass(frozen=True)
class PsfSpec:
    """Parameters of ``psf_blur``: a Gaussian point-spread function."""

    sigma_px: float = 0.6
    """Standard deviation, pixels."""

    def check(self, where):
        _require(0.0 < self.sigma_px <= 10.0, f"{where}.sigma_px", f"must lie in (0, 10], got {self.sigma_px}")


@dataclass(frozen=True)
class JitterSpec:
    """Parameters of ``attitude_jitter`` (pushbroom): sinusoids on roll and pitch."""

    amplitude_px: float = 0.4
    """Amplitude of each sinusoid in pixels of instantaneous field of view."""
    frequencies_hz: tuple[float, float] = (4.7, 11.3)
    """Frequencies of the roll and the pitch sinusoid, Hz."""

    def check(self, where):
        _require(0.0 < self.amplitude_px <= 50.0, f"{where}.amplitude_px", f"must lie in (0, 50], got {self.amplitude_px}")
        _pair_ok(self.frequencies_hz, f"{where}.frequencies_hz", 1e-3, 1e4, ordered=False)


@dataclass(frozen=True)
class PointingBiasSpec:
    """Parameters of ``pointing_bias``: a constant error of each delivered camera."""

    attitude_px: float = 3.0
    """RMS attitude error per axis, in pixels of instantaneous field of view."""
    position_gsd: float = 2.0
    """RMS position error per axis, in ground sample distances."""

    def check(self, where):
        _require(self.attitude_px >= 0.0, f"{where}.attitude_px", f"must be >= 0, got {self.attitude_px}")
        _require(self.position_gsd >= 0.0, f"{where}.position_gsd", f"must be >= 0, got {self.position_gsd}")


@dataclass(frozen=True)
class AltimetrySpec:
    """LOLA-like laser altimetry along ground tracks crossing the scene."""

    enabled: bool = True
    tracks: int = 4
    """Number of ground tracks."""
    along_track_m: float = 57.0
    """Distance between shots along track (28 Hz at ~1.6 km/s)."""
    spot_offset_m: float = 25.0
    """Distance of the four outer spots from the central one (a ~50 m cross)."""
    pattern_rotation_deg: float = 26.0
    """Rotation of the cross against the track (LOLA: 26 deg, five parallel profiles)."""
    rate_hz: float = 28.0
    noise_m: float = 0.1
    """Gaussian range noise, metres RMS."""
    bias_m: float = 0.0
    """Constant radial bias of all shots, metres."""
    heading_deg: tuple[float, float] = (-10.0, 10.0)
    """Range of track azimuths (near north-south for a polar orbiter)."""
    altitude_m: float = 50000.0
    """Spacecraft altitude (for the range column)."""

    def check(self, where):
        _require(1 <= self.tracks <= 100, f"{where}.tracks", f"must lie in [1, 100], got {self.tracks}")
        _require(self.along_track_m > 0.0, f"{where}.along_track_m", f"must be positive, got {self.along_track_m}")
        _require(self.spot_offset_m >= 0.0, f"{where}.spot_offset_m", f"must be >= 0, got {self.spot_offset_m}")
        _require(self.rate_hz > 0.0, f"{where}.rate_hz", f"must be positive, got {self.rate_hz}")
        _require(self.noise_m >= 0.0, f"{where}.noise_m", f"must be >= 0, got {self.noise_m}")
        _require(abs(self.bias_m) <= 100.0, f"{where}.bias_m", f"must lie within +-100 m, got {self.bias_m}")
        _pair_ok(self.heading_deg, f"{where}.heading_deg", -360.0, 360.0)
        _require(self.altitude_m > 0.0, f"{where}.altitude_m", f"must be positive, got {self.altitude_m}")


@dataclass(frozen=True)
class OutputSpec:
    """What is written besides images and cameras."""

    quicklook: bool = True
    """Write quicklook.png (views mosaic and truth hillshade)."""
    dem_posting_m: float | None = None
    """Truth DEM posting, metres; default the terrain resolution."""
    points_spacing_m: float | None = None
    """Spacing of the truth point cloud (points.ply); default twice the DEM posting."""

    def check(self, where):
        for key in ("dem_posting_m", "points_spacing_m"):
            v = getattr(self, key)
            if v is not None:
                _require(v > 0.0, f"{where}.{key}", f"must be positive, got {v}")


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene. Only ``site`` and ``extent_m`` have no default."""

    site: SiteSpec
    extent_m: tuple[float, float]
    """Scene width east and north, metres (centred on the site)."""
    name: str = "scene"
    seed: int = 0
    """Seed of every random choice; the same seed gives the same files."""
    effects: tuple[str, ...] = ()
    """Effects to simulate (see EFFECTS); none by default."""
    terrain: TerrainSpec = field(default_factory=TerrainSpec)
    albedo: AlbedoSpec = field(default_factory=AlbedoSpec)
    reflectance: ReflectanceSpec = field(default_factory=ReflectanceSpec)
    views: ViewsSpec = field(default_factory=ViewsSpec)
    shadows: ShadowSpec = field(default_factory=ShadowSpec)
    scattering: ScatteringSpec = field(default_factory=ScatteringSpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    psf: PsfSpec = field(default_factory=PsfSpec)
    jitter: JitterSpec = field(default_factory=JitterSpec)
    pointing_bias: PointingBiasSpec = field(default_factory=PointingBiasSpec)
    altimetry: AltimetrySpec = field(default_factory=AltimetrySpec)
    output: OutputSpec = field(default_factory=OutputSpec)

    def __post_init__(self):
        self.check()

    def check(self, where: str = "spec") -> None:
        """Validate every field; raises :class:`SceneSpecError` naming the dotted key."""
        self.site.check("site")
        _require(len(self.extent_m) == 2, "extent_m", f"must be [east, north] metres, got {list(self.extent_m)}")
        for k, v in zip(("east", "north"), self.extent_m):
            _require(v > 0.0 and math.isfinite(v), "extent_m", f"{k} extent must be positive metres, got {v}")
            _require(v <= 200000.0, "extent_m", f"{k} extent must be at most 200 km, got {v}")
        _require(bool(self.name) and all(ch.isalnum() or ch in "-_." for ch in self.name), "name",
                 f"must be a non-empty file-name-safe string, got {self.name!r}")
        _require(0 <= self.seed < 2 ** 63, "seed", f"must be an integer in [0, 2^63), got {self.seed}")
        seen = set()
        for e in self.effects:
            _require(e in EFFECTS, "effects", f"unknown effect {e!r}; use any of {', '.join(EFFECTS)}")
            _require(e not in seen, "effects", f"effect {e!r} is listed twice")
            seen.add(e)
        for key in ("terrain", "albedo", "reflectance", "views", "shadows", "scattering", "noise", "psf",
                    "jitter", "pointing_bias", "altimetry", "output"):
            getattr(self, key).check(key)
        min_extent = min(self.extent_m)
        _require(self.resolution <= min_extent / 8.0, "terrain.resolution_m",
                 f"must be at most an eighth of the smallest extent ({min_extent / 8.0} m), got {self.resolution}")
        if "attitude_jitter" in self.effects:
            _require(self.views.sensor in ("pushbroom", "rpc"), "effects",
                     f"attitude_jitter needs pushbroom or rpc views, but views.sensor is {self.views.sensor!r}")

    @property
    def nominal_gsd_m(self) -> float:
        """Nadir ground sample distance of the views: ``coverage * max(extent) / size_px``."""
        return self.views.coverage * max(self.extent_m) / self.views.size_px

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


def spec_from_dict(d: dict) -> SceneSpec:
    """Build and validate a :class:`SceneSpec` from nested dicts (``preset`` key allowed)."""
    if not isinstance(d, dict):
        raise SceneSpecError(f"a scene spec must be a table / object, got {type(d).__name__}")
    if "preset" in d:
        from .presets import preset

        d = dict(d)
        base = spec_to_dict(preset(d.pop("preset")))
        d = _deep_merge(base, d)
    return _from_dict(SceneSpec, d, "")


def _plain(v):
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def spec_to_dict(spec) -> dict:
    """The spec as nested JSON-ready dicts (tuples become lists); inverse of :func:`spec_from_dict`."""
    return _plain(spec)


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_spec(path) -> SceneSpec:
    """Read a scene spec from a ``.toml`` or ``.json`` file and validate it.

    Raises :class:`SceneSpecError` for an unreadable file, bad syntax, or an invalid key (named).
    """
    path = Path(path)
    if not path.is_file():
        raise SceneSpecError(f"scene spec {path} does not exist; give a .toml or .json file")
    text = path.read_text()
    suffix = path.suffix.lower()
    if suffix == ".toml":
        import tomllib

        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SceneSpecError(f"{path}: not valid TOML ({exc})") from None
    elif suffix == ".json":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SceneSpecError(f"{path}: not valid JSON ({exc})") from None
    else:
        raise SceneSpecError(f"{path}: unknown spec format {suffix!r}; use .toml or .json")
    try:
        return spec_from_dict(d)
    except SceneSpecError as exc:
        raise SceneSpecError(f"{path}: {exc}") from None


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
