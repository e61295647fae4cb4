"""A dataset directory from a NeRF transforms file and its images (a Blender-rendered set).

:func:`import_nerf` reads the transforms file (:func:`cameras.nerf_transforms.read_nerf_frames`)
with its world laid on the Moon at ``site`` (east, north, up metres of the ``LocalFrame`` at
``(lon, lat, h)``), finds each frame's image under ``images_dir``, and writes the dataset
directory of ``docs/formats.md``:

* **images**: the image's first band (the red channel of an RGB render; lunar renders are
  grey) as a single-band TIFF. Integer images stay integers (units ``DN``) with
  ``radiometric_scale = 1 / max`` of their type, so ``I/F`` is the render's relative brightness in
  [0, 1] (a render has no absolute calibration); float images are written as ``I/F``.
* **cameras**: our pinhole JSON of each frame.
* **suns**: per frame from its ``sun_direction`` key (a unit vector toward the Sun in the file's
  east, north, up axes) or ``sun_azimuth_deg`` / ``sun_elevation_deg`` keys, else the one Sun
  given (azimuth clockwise from north, elevation, degrees at the site).
* **bounds**: given, or the part of the ground every training view sees (the intersection of
  the footprints of their image borders on the sphere at the middle of ``altitude_range``).
* **gsd_m**: the median, over the views, of the range to the footprint centre over the focal length.

Frames of a second file (``test_transforms``, e.g. Blender's ``transforms_test.json``) become
held-out ``test`` views. The folder is assembled under a temporary name and renamed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .staging import staged_folder

__all__ = ["import_nerf", "common_footprint", "IMAGE_SUFFIXES"]

#: suffixes tried, in order, for a ``file_path`` without one (Blender writes ``./train/r_0``)
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")


def _find_image(images_dir: Path, file_path: str, where: str) -> Path:
    rel = Path(file_path)
    bases = [images_dir / rel, images_dir / rel.name]
    candidates = []
    for base in bases:
        candidates.append(base)
        candidates += [base.with_name(base.name + s) for s in IMAGE_SUFFIXES]
    for c in candidates:
        if c.is_file():
            return c
    raise DatasetError(f"{where}: no image for file_path {file_path!r} under {images_dir} (tried {rel} and "
                       f"{rel.name} with {', '.join(IMAGE_SUFFIXES)}); pass --images the folder of the renders")


def _sun_of(extra: dict, frame, sun, where: str) -> np.ndarray:
    if "sun_direction" in extra:
        v = np.asarray(extra["sun_direction"], dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0.0:
            raise DatasetError(f"{where}: sun_direction must be a non-zero [east, north, up] vector, "
                               f"got {extra['sun_direction']!r}")
        return frame.dirs_to_body(v / np.linalg.norm(v))
    if "sun_azimuth_deg" in extra and "sun_elevation_deg" in extra:
        return frame.direction(float(extra["sun_azimuth_deg"]), float(extra["sun_elevation_deg"]))
    if sun is None:
        raise DatasetError(f"{where}: the frame gives no sun direction; pass --sun-azimuth and --sun-elevation")
    return frame.direction(*sun)


def _pixels(path: Path) -> tuple[np.ndarray, dict]:
    """The image's first band and its manifest radiometry."""
    from .imageio import read_image

    raw = read_image(path)
    if raw.dtype == np.uint8 or raw.dtype == np.uint16:
        return raw, {"units": "DN", "radiometric_scale": 1.0 / float(np.iinfo(raw.dtype).max)}
    return raw.astype(np.float32), {"units": "I/F"}


def common_footprint(cams, frame, height: float) -> tuple[float, float, float, float]:
    """``(e0, e1, n0, n1)``: the box every camera's image border encloses on the sphere ``height``
    metres up, in ``frame``'s local metres (the intersection of the footprints' bounding boxes).

    Raises :class:`DatasetError` where a border misses the ground or the footprints share nothing.
    """
    from .scene.sensors import footprint_local

    boxes = []
    for cam in cams:
        fp = footprint_local(cam, frame, (height,))
        if fp.shape[0] < 4:
            raise DatasetError("a view's image border does not meet the ground (a view above the horizon?); "
                               "pass --bounds E0,E1,N0,N1")
        boxes.append((fp[:, 0].min(), fp[:, 0].max(), fp[:, 1].min(), fp[:, 1].max()))
    b = np.array(boxes)
    e0, e1, n0, n1 = b[:, 0].max(), b[:, 1].min(), b[:, 2].max(), b[:, 3].min()
    if not (e0 < e1 and n0 < n1):
        raise DatasetError("the views share no ground: their footprints do not overlap; pass --bounds E0,E1,N0,N1")
    return float(e0), float(e1), float(n0), float(n1)


def _gsd(cams, frame, height: float) -> float:
    from cameras.triangulation import intersect_surface

    ranges = []
    for cam in cams:
        o, d = cam.rays(np.array([cam.K[0, 2], cam.K[1, 2]]))
        hit = intersect_surface(o[None], d[None], frame.body, height)[0]
        if np.all(np.isfinite(hit)):
            ranges.append(float(np.linalg.norm(hit - o)) / float(cam.K[0, 0]))
    if not ranges:
        raise DatasetError("no view's principal ray meets the ground; check the site and altitude range")
    return float(np.median(ranges))


def _write_frame(tmp: Path, f, split: str, source: Path, images_dir: Path, place, sun) -> dict:
    """Write one frame's image and camera into ``tmp``; its manifest entry."""
    from cameras import save_camera

    from .imageio import write_image

    where = f"{source}: frame {f.index} ({f.file_path!r})"
    name = f"{split}_{f.index:04d}_{Path(f.file_path).stem}"
    pixels, radiometry = _pixels(_find_image(images_dir, f.file_path, where))
    write_image(tmp / "images" / f"{name}.tif", pixels)
    save_camera(f.camera, tmp / "cameras" / f"{name}.json")
    return {"name": name, "image": f"images/{name}.tif", "camera": f"cameras/{name}.json",
            "sun_direction": _sun_of(f.extra, place, sun, where), "split": split, "sensor": "pinhole", **radiometry}


def _frames(transforms, test_transforms, images_dir: Path, place):
    from cameras.nerf_transforms import read_nerf_frames

    from .imageio import image_size

    out = []
    for path, split in ((transforms, "train"), (test_transforms, "test")):
        if path is None:
            continue

        def size(file_path, _path=path):
            return image_size(_find_image(images_dir, file_path, str(_path)))

        out += [(f, split, Path(path)) for f in read_nerf_frames(path, place, image_size=size)]
    return out


def import_nerf(transforms, images_dir, out_dir, *, site, altitude_range, sun=None, bounds=None,
                test_transforms=None, overwrite: bool = False) -> Path:
    """Write a dataset directory from a NeRF transforms file and its images; returns the directory.

    Parameters
    ----------
    transforms:
        The transforms file (train views); ``test_transforms`` an optional second one (test views).
    images_dir:
        Folder the frames' ``file_path`` values are relative to.
    site:
        ``(lon, lat)`` or ``(lon, lat, h)``: where the file's origin is (degrees, metres above the
        sphere); the file's x, y, z are east, north, up metres there.
    altitude_range:
        ``(min, max)`` heights above the 1 737 400 m sphere bracketing the terrain (the file's
        z plus ``h``).
    sun:
        ``(azimuth, elevation)`` degrees, for frames that give no sun of their own.
    bounds:
        ``(e0, e1, n0, n1)`` metres in the site's frame; default what every training view sees.

    Raises :class:`DatasetError` (a missing image, no sun, bad numbers) or
    :class:`OutputError` (``out_dir`` exists without ``overwrite``); camera-file problems raise
    :class:`cameras.CameraFileError` naming the frame.
    """
    from cameras import LocalFrame

    from .dataset import load_dataset, write_manifest

    site = tuple(float(v) for v in site)
    if len(site) not in (2, 3):
        raise DatasetError(f"site must be (lon, lat) or (lon, lat, h), got {site!r}")
    lon, lat, h0 = (*site, 0.0)[:3]
    lo, hi = (float(v) for v in altitude_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise DatasetError(f"altitude_range must be finite (min, max) with min < max, got {altitude_range!r}")
    place = LocalFrame(lon, lat, h0)          # the file's world
    frame = LocalFrame(lon, lat, 0.0)         # the dataset's frame (docs/formats.md: site on the sphere)
    images_dir = Path(images_dir)
    frames = _frames(transforms, test_transforms, images_dir, place)
    train = [f.camera for f, split, _ in frames if split == "train"]
    mid = 0.5 * (lo + hi)
    if bounds is None:
        bounds = common_footprint(train, frame, mid)
    e0, e1, n0, n1 = (float(v) for v in bounds)
    if not (e0 < e1 and n0 < n1):
        raise DatasetError(f"bounds must be E0,E1,N0,N1 with E0 < E1 and N0 < N1, got {bounds!r}")
    out = Path(out_dir)
    with staged_folder(out, overwrite, subcommand="import-nerf", inputs=[transforms, images_dir]) as tmp:
        (tmp / "images").mkdir()
        (tmp / "cameras").mkdir()
        entries = [_write_frame(tmp, f, split, source, images_dir, place, sun) for f, split, source in frames]
        # the transforms' world sits at h0; the dataset's frame is on the sphere (site.h is 0)
        manifest = {"body": frame.body.name, "site": {"lon": lon if -180.0 <= lon < 180.0 else frame.lon, "lat": lat},
                    "bounds": {"east": [e0, e1], "north": [n0, n1]}, "altitude_range": [lo, hi],
                    "gsd_m": _gsd(train, frame, mid), "images": entries,
                    "generator": {"software": "lunar-satnerf", "command": "import-nerf",
                                  "transforms": str(Path(transforms).resolve()),
                                  "test_transforms": None if test_transforms is None else
                                  str(Path(test_transforms).resolve()),
                                  "transforms_origin": {"lon": lon, "lat": lat, "h": h0}}}
        write_manifest(tmp, manifest)
        load_dataset(tmp)
    return out
