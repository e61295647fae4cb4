"""The dataset directory: ``scene.json`` manifest, images, cameras, altimetry, truth.

The schema is documented in ``docs/formats.md``; this module is its single implementation
(reading, validation, writing). Validation is strict: an unknown or missing key raises
:class:`~lunar_satnerf.errors.DatasetError` naming the key and the file.

Layout::

    DATASET/scene.json        the manifest (this module)
    DATASET/images/*.tif      single-band images, uint16 DN or float32 I/F
    DATASET/cameras/*.json    camera files (or *_rpc.txt), read by cameras.load_camera
    DATASET/altimetry/*.csv   LOLA shots (PDS ODE RDR CSV columns)
    DATASET/control/*.csv     control heights (optional, lunar_satnerf.control)
    DATASET/truth/            simulated datasets only
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DatasetError

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "ImageRecord", "Dataset", "load_dataset", "parse_manifest", "write_manifest",
    "absolute_manifest",
]

FORMAT_NAME = "lunar-satnerf/dataset"
FORMAT_VERSION = 1

_TOP_REQUIRED = {"site", "altitude_range", "gsd_m", "images"}
_TOP_OPTIONAL = {
    "format", "version", "body", "bounds", "effects", "effect_seconds", "reflectance",
    "altimetry", "altimetry_holdout", "altimetry_precision", "control_heights", "truth", "generator", "notes",
}
_HOLDOUT_KEYS = {"tracks", "every", "seed", "rule"}
_PRECISION_KEYS = {"range_sigma_m", "horizontal_sigma_m"}
_IMAGE_REQUIRED = {"image", "camera", "sun_direction"}
_IMAGE_OPTIONAL = {
    "name", "time", "units", "radiometric_scale", "radiometric_offset", "exposure_s", "split",
    "true_camera", "shadow_mask", "sensor", "sun_elevation_deg", "sun_azimuth_deg",
}
_TRUTH_KEYS = {"dem", "albedo", "points", "shadow_masks", "shadow_fraction", "cast_shadow_fraction", "spec"}
_UNITS = {"DN", "I/F"}
_SPLITS = {"train", "test"}


def _err(where: str, msg: str) -> DatasetError:
    return DatasetError(f"{where}: {msg}")


def _check_keys(obj, required, optional, where):
    if not isinstance(obj, dict):
        raise _err(where, f"expected a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - required - optional)
    if unknown:
        raise _err(where, f"unknown key {unknown[0]!r} (allowed: {', '.join(sorted(required | optional))})")
    missing = sorted(required - set(obj))
    if missing:
        raise _err(where, f"missing key {missing[0]!r}")


def _finite(value, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise _err(where, f"{key!r} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _err(where, f"{key!r} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise _err(where, f"{key!r} must be finite, got {value!r}")
    return v


def _pair(value, where: str, key: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise _err(where, f"{key!r} must be a [min, max] pair, got {value!r}")
    lo, hi = (_finite(v, where, key) for v in value)
    if not lo < hi:
        raise _err(where, f"{key!r} must have min < max, got {value!r}")
    return lo, hi


@dataclass
class ImageRecord:
    """One image of a dataset, with absolute paths and radiometry.

    ``I/F = radiometric_scale * pixel + radiometric_offset`` for ``units == "DN"``; for
    ``"I/F"`` images the pixels are I/F already (scale 1, offset 0 by default).
    ``sun_direction`` is the body-fixed unit vector from the scene toward the Sun.
    """

    name: str
    image: Path
    camera: Path
    sun_direction: np.ndarray
    time: str | None = None
    units: str = "DN"
    radiometric_scale: float = 1.0
    radiometric_offset: float = 0.0
    exposure_s: float | None = None
    split: str = "train"
    true_camera: Path | None = None
    shadow_mask: Path | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Dataset:
    """A loaded dataset directory (see the module docstring and ``docs/formats.md``)."""

    root: Path
    manifest: dict
    body: object
    site: tuple[float, float, float]
    altitude_range: tuple[float, float]
    gsd_m: float
    images: list[ImageRecord]
    bounds: dict | None = None
    effects: list[str] = field(default_factory=list)
    effect_seconds: dict = field(default_factory=dict)
    reflectance: str | None = None
    altimetry: list[Path] = field(default_factory=list)
    altimetry_holdout: dict = field(default_factory=dict)
    altimetry_precision: dict = field(default_factory=dict)
    #: the control-height CSV (:mod:`lunar_satnerf.control`), or None
    control_heights: Path | None = None
    truth: dict = field(default_factory=dict)

    # ---- geometry ---------------------------------------------------------------------------
    @property
    def frame(self):
        """The scene's local East-North-Up frame at the site (height 0 on the sphere)."""
        from cameras import LocalFrame

        lon, lat, _ = self.site
        return LocalFrame(lon, lat, 0.0, self.body)

    def local_bounds(self) -> tuple[float, float, float, float]:
        """``(east_min, east_max, north_min, north_max)`` in metres in :attr:`frame`.

        Without a ``bounds`` key the scene is taken as what the training cameras' image centres
        see, which a manifest should state instead.
        """
        if self.bounds is not None:
            (e0, e1), (n0, n1) = self.bounds["east"], self.bounds["north"]
            return e0, e1, n0, n1
        raise DatasetError(f"{self.root / 'scene.json'}: no 'bounds' key; add local bounds "
                           "{'east': [min, max], 'north': [min, max]} in metres")

    # ---- files ------------------------------------------------------------------------------
    def load_camera(self, i: int, true: bool = False):
        """The camera of image ``i`` (``true=True``: the unperturbed one, where written)."""
        from cameras import CameraError, load_camera

        rec = self.images[i]
        path = rec.true_camera if (true and rec.true_camera is not None) else rec.camera
        try:
            return load_camera(path, body=self.body)
        except CameraError as exc:
            raise DatasetError(f"image {rec.name!r}: camera file {path}: {exc}") from None

    def load_image(self, i: int, check_camera=None) -> np.ndarray:
        """Image ``i`` as float64 I/F ``(H, W)``; ``check_camera`` (a camera) checks the size."""
        from .imageio import read_image

        rec = self.images[i]
        raw = read_image(rec.image).astype(np.float64)
        if check_camera is not None:
            h, w = raw.shape
            if (w, h) != (check_camera.width, check_camera.height):
                raise DatasetError(
                    f"image {rec.name!r}: {rec.image.name} is {w} x {h} px but its camera "
                    f"{rec.camera.name} is {check_camera.width} x {check_camera.height}; "
                    "fix the camera file or the image")
        return raw * rec.radiometric_scale + rec.radiometric_offset

    def split_indices(self, split: str) -> list[int]:
        return [i for i, r in enumerate(self.images) if r.split == split]


def _resolve(root: Path, rel, where: str, key: str, must_exist: bool = True, allow_outside: bool = True) -> Path:
    """``rel`` resolved against ``root`` (symlinks followed); it must be a regular file (never a
    FIFO or a device, which would hang or flood a reader) and, unless ``allow_outside``, inside
    ``root``."""
    if not isinstance(rel, str) or not rel or "\0" in rel:
        raise _err(where, f"{key!r} must be a relative path string, got {rel!r}")
    p = (root / rel).resolve() if not os.path.isabs(rel) else Path(rel).resolve()
    if not allow_outside:
        base = root.resolve()
        if p != base and base not in p.parents:
            raise _err(where, f"{key!r} names {rel!r}, which leaves the dataset folder {base} (paths are relative "
                              "to it, docs/formats.md); move the file into the dataset, or pass --allow-outside-paths")
    if must_exist and not p.exists():
        raise _err(where, f"{key!r} names {rel!r}, which does not exist under {root}")
    if must_exist and not p.is_file():
        raise _err(where, f"{key!r} names {rel!r}, which is not a regular file (a folder, FIFO or device); give "
                          "an image, camera or CSV file")
    return p


def _sun_vector(value):
    if not isinstance(value, list) or len(value) != 3 or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                                            for v in value):
        return None
    sun = np.asarray(value, dtype=np.float64)
    return sun if np.all(np.isfinite(sun)) and np.linalg.norm(sun) >= 1e-9 else None


def _version(manifest: dict, where: str) -> None:
    if manifest.get("format", FORMAT_NAME) != FORMAT_NAME:
        raise _err(where, f"'format' is {manifest['format']!r}, expected {FORMAT_NAME!r}")
    v = manifest.get("version", FORMAT_VERSION)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(where, f"'version' must be an integer schema version such as {FORMAT_VERSION}, got {v!r}")
    if v > FORMAT_VERSION:
        raise _err(where, f"'version' {v} is newer than this software reads ({FORMAT_VERSION})")


def load_dataset(root, check_files: bool = True, *, allow_outside_paths: bool = True) -> Dataset:
    """Read and validate ``root/scene.json``.

    Raises :class:`DatasetError` naming the offending key for a malformed manifest (or one that
    is not UTF-8 JSON), and naming the file for a missing image or camera, or one that is not a
    regular file (``check_files=False`` skips the file checks). With
    ``allow_outside_paths=False`` (what ``lunar-dem build`` and ``bundle-adjust`` use unless
    ``--allow-outside-paths``) a path that leaves ``root`` (``../``, absolute, a symlink out) is
    refused too; manifests this tool writes for an adjusted copy of a dataset point outside.
    """
    root = Path(root)
    mpath = root / "scene.json"
    if not root.is_dir():
        raise DatasetError(f"dataset directory {root} does not exist; give the folder that holds scene.json")
    if not mpath.is_file():
        raise DatasetError(f"{root} has no scene.json; is it a dataset directory (see docs/formats.md)?")
    try:
        manifest = json.loads(mpath.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{mpath}: not UTF-8 text (byte {exc.start}); save scene.json as UTF-8 JSON") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{mpath}: not valid JSON ({exc})") from None
    return parse_manifest(root, manifest, check_files=check_files, where=str(mpath),
                          allow_outside_paths=allow_outside_paths)


def _image_record(entry, w: str, names: set, resolve) -> ImageRecord:
    """One validated image entry (its name added to ``names``)."""
    _check_keys(entry, _IMAGE_REQUIRED, _IMAGE_OPTIONAL, w)
    name = str(entry.get("name", Path(str(entry["image"])).stem))
    if name in names:
        raise _err(w, f"duplicate image name {name!r}")
    names.add(name)
    sun = _sun_vector(entry["sun_direction"])
    if sun is None:
        raise _err(w, f"'sun_direction' must be a non-zero [x, y, z] body-fixed vector, got {entry['sun_direction']!r}")
    units = entry.get("units", "DN")
    if units not in _UNITS:
        raise _err(w, f"'units' must be one of {sorted(_UNITS)}, got {units!r}")
    split = entry.get("split", "train")
    if split not in _SPLITS:
        raise _err(w, f"'split' must be one of {sorted(_SPLITS)}, got {split!r}")
    extra = {k2: entry[k2] for k2 in ("sensor", "sun_elevation_deg", "sun_azimuth_deg") if k2 in entry}
    return ImageRecord(
        name=name,
        image=resolve(entry["image"], w, "image"),
        camera=resolve(entry["camera"], w, "camera"),
        sun_direction=sun / np.linalg.norm(sun),
        time=entry.get("time"),
        units=units,
        radiometric_scale=_finite(entry.get("radiometric_scale", 1.0), w, "radiometric_scale"),
        radiometric_offset=_finite(entry.get("radiometric_offset", 0.0), w, "radiometric_offset"),
        exposure_s=None if entry.get("exposure_s") is None else _finite(entry["exposure_s"], w, "exposure_s"),
        split=split,
        true_camera=None if "true_camera" not in entry else resolve(entry["true_camera"], w, "true_camera"),
        shadow_mask=None if "shadow_mask" not in entry else resolve(entry["shadow_mask"], w, "shadow_mask"),
        extra=extra,
    )


def _truth(truth_in, where: str, resolve) -> dict:
    """The validated ``truth`` object: paths resolved, ``spec`` as given."""
    if not isinstance(truth_in, dict):
        raise _err(where, "'truth' must be an object")
    unknown = sorted(set(truth_in) - _TRUTH_KEYS)
    if unknown:
        raise _err(where, f"unknown key 'truth.{unknown[0]}' (allowed: {', '.join(sorted(_TRUTH_KEYS))})")
    truth = {}
    for key, val in truth_in.items():
        if key == "shadow_masks":
            if not isinstance(val, list):
                raise _err(where, f"'truth.shadow_masks' must be a list of paths, got {val!r}")
            truth[key] = [resolve(v, where, "truth.shadow_masks") for v in val]
        elif key == "spec":
            truth[key] = val
        else:
            truth[key] = resolve(val, where, f"truth.{key}")
    return truth


def _holdout(value, listed: list, resolved: list, where: str) -> dict:
    """The validated ``altimetry_holdout``: ``{resolved altimetry path: frozenset(track numbers)}``."""
    if value is None:
        return {}
    _check_keys(value, {"tracks"}, _HOLDOUT_KEYS - {"tracks"}, f"{where} 'altimetry_holdout'")
    tracks = value["tracks"]
    if not isinstance(tracks, dict):
        raise _err(where, "'altimetry_holdout.tracks' must be an object {altimetry path: [track numbers]}")
    out = {}
    for key, ids in tracks.items():
        if key not in listed:
            raise _err(where, f"'altimetry_holdout.tracks' names {key!r}, which 'altimetry' does not list "
                              f"(it lists {listed!r}); use the same path string")
        if not isinstance(ids, list) or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0
                                                for t in ids):
            raise _err(where, f"'altimetry_holdout.tracks[{key!r}]' must be a list of track numbers (integers "
                              f">= 0), got {ids!r}")
        out[resolved[listed.index(key)]] = frozenset(ids)
    return out


def _precision(value, where: str) -> dict:
    """The validated ``altimetry_precision``: ``{key: metres}`` for the keys it gives (each a
    finite number >= 0); ``{}`` when absent (the readers then assume LOLA's own values)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _err(where, "'altimetry_precision' must be an object {\"range_sigma_m\": m, \"horizontal_sigma_m\": m}")
    _check_keys(value, set(), _PRECISION_KEYS, f"{where} 'altimetry_precision'")
    out = {}
    for key, val in value.items():
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val < 0:
            raise _err(where, f"'altimetry_precision.{key}' must be a finite number of metres >= 0, got {val!r}")
        out[key] = float(val)
    return out


def parse_manifest(root, manifest: dict, check_files: bool = True, where: str | None = None, *,
                   allow_outside_paths: bool = True) -> Dataset:
    """Validate a manifest dict whose relative paths are relative to ``root`` (see :func:`load_dataset`)."""
    from cameras import body_from_name
    from cameras.errors import CameraError

    root = Path(root)
    where = where or str(root / "scene.json")
    _check_keys(manifest, _TOP_REQUIRED, _TOP_OPTIONAL, where)
    _version(manifest, where)

    def resolve(rel, w, key):
        return _resolve(root, rel, w, key, check_files, allow_outside_paths)

    try:
        body = body_from_name(manifest.get("body", "moon"))
    except CameraError as exc:
        raise _err(where, f"'body': {exc}") from None

    site = manifest["site"]
    _check_keys(site, {"lon", "lat"}, {"h"}, f"{where} 'site'")
    lon = _finite(site["lon"], where, "site.lon")
    lat = _finite(site["lat"], where, "site.lat")
    if not -90.0 <= lat <= 90.0:
        raise _err(where, f"'site.lat' must be in [-90, 90], got {lat}")
    h0 = _finite(site.get("h", 0.0), where, "site.h")
    if h0 != 0.0:
        raise _err(where, f"'site.h' is {h0:g} m, but the scene frame's origin lies on the reference sphere "
                          "(h = 0): bounds, altitude_range and every height are measured from it, so a site "
                          "height would be ignored; remove 'site.h' (or set it to 0)")
    alt = _pair(manifest["altitude_range"], where, "altitude_range")
    gsd = _finite(manifest["gsd_m"], where, "gsd_m")
    if gsd <= 0:
        raise _err(where, f"'gsd_m' must be positive, got {gsd}")

    bounds = manifest.get("bounds")
    if bounds is not None:
        _check_keys(bounds, {"east", "north"}, set(), f"{where} 'bounds'")
        bounds = {"east": _pair(bounds["east"], where, "bounds.east"),
                  "north": _pair(bounds["north"], where, "bounds.north")}

    effects = manifest.get("effects", [])
    if not isinstance(effects, list) or not all(isinstance(e, str) for e in effects):
        raise _err(where, f"'effects' must be a list of names, got {effects!r}")
    effect_seconds = manifest.get("effect_seconds", {})
    if not isinstance(effect_seconds, dict):
        raise _err(where, "'effect_seconds' must be an object {effect: seconds}")

    imgs = manifest["images"]
    if not isinstance(imgs, list) or not imgs:
        raise _err(where, "'images' must be a non-empty list")
    names: set = set()
    records = [_image_record(entry, f"{where} images[{k}]", names, resolve) for k, entry in enumerate(imgs)]

    alt_files = manifest.get("altimetry", [])
    if not isinstance(alt_files, list):
        raise _err(where, "'altimetry' must be a list of CSV paths")
    altimetry = [resolve(a, where, "altimetry") for a in alt_files]

    holdout = _holdout(manifest.get("altimetry_holdout"), alt_files, altimetry, where)
    precision = _precision(manifest.get("altimetry_precision"), where)
    control = manifest.get("control_heights")
    control = None if control is None else resolve(control, where, "control_heights")
    if control is not None and check_files:  # a bad file is refused before any build starts
        from .control import read_control_heights

        read_control_heights(control)
    truth = _truth(manifest.get("truth", {}), where, resolve)

    return Dataset(
        root=root, manifest=manifest, body=body, site=(lon, lat, h0), altitude_range=alt, gsd_m=gsd,
        images=records, bounds=bounds, effects=list(effects), effect_seconds=dict(effect_seconds),
        reflectance=manifest.get("reflectance"), altimetry=altimetry, altimetry_holdout=holdout,
        altimetry_precision=precision, control_heights=control, truth=truth,
    )


def absolute_manifest(ds: Dataset, cameras=None) -> dict:
    """``ds``'s manifest with every path made absolute (and, where ``cameras`` gives one per
    image, that image's camera replaced), valid wherever it is written.

    The records already hold the paths resolved against the dataset root (``parse_manifest``
    keeps absolute paths as they are). ``cameras`` is a list with a path or ``None`` per image.
    """
    m = json.loads(json.dumps(ds.manifest, default=str))
    cameras = list(cameras) if cameras is not None else [None] * len(ds.images)
    for entry, rec, new in zip(m["images"], ds.images, cameras):
        entry["image"] = str(rec.image)
        entry["camera"] = str(new if new is not None else rec.camera)
        if rec.true_camera is not None:
            entry["true_camera"] = str(rec.true_camera)
        if rec.shadow_mask is not None:
            entry["shadow_mask"] = str(rec.shadow_mask)
    if "altimetry" in m:
        m["altimetry"] = [str(p) for p in ds.altimetry]
    if ds.control_heights is not None:
        m["control_heights"] = str(ds.control_heights)
    if "altimetry_holdout" in m:
        m["altimetry_holdout"] = dict(m["altimetry_holdout"])
        m["altimetry_holdout"]["tracks"] = {str(p): sorted(t) for p, t in ds.altimetry_holdout.items()}
    if "truth" in m:
        truth = dict(m["truth"])
        for key, val in ds.truth.items():
            if key == "spec":
                continue
            truth[key] = [str(p) for p in val] if isinstance(val, list) else str(val)
        m["truth"] = truth
    return m


def write_manifest(root, manifest: dict) -> Path:
    """Write ``root/scene.json`` atomically (:func:`cameras.files.atomic_write`) and validate it.

    ``format`` and ``version`` are filled in; numpy values and paths become JSON values
    (:func:`cameras.files.json_ready`), anything else is a :class:`TypeError`. Returns the path.
    """
    from cameras.files import atomic_write, json_ready

    root = Path(root)
    full = json_ready({"format": FORMAT_NAME, "version": FORMAT_VERSION, **manifest}, default=None)
    text = json.dumps(full, indent=2) + "\n"
    parse_manifest(root, json.loads(text), check_files=False)
    return atomic_write(root / "scene.json", text, error_type=DatasetError)
