"""Absolute anchors of every field model: LOLA shots and triangulated tie points.

Anchors are points of the scene whose position is known independently of the field: laser
altimetry shots (``"lola"``), features matched between the training images and triangulated
by the camera layer (``"tiepoints"``) and the dataset's control heights (``"control"``,
:mod:`lunar_satnerf.control`). Each model uses them its own way (the ``surface`` model
as height anchors, :mod:`lunar_satnerf.surface.anchors`; the density and distance models as
depth supervision along camera rays, :mod:`lunar_satnerf.depth`), but they are read here, once,
from the dataset:

* :func:`altimetry_shots` - ``(lon, lat, height)`` of the usable shots of every altimetry file,
  without the tracks the dataset holds out (``altimetry_holdout`` in ``scene.json``: the build's
  independent check, :func:`holdout_tracks`); the one place every model reads its LOLA shots;
* :func:`altimetry_precision` - the shots' range precision and horizontal position error: what
  the dataset declares (``altimetry_precision`` in ``scene.json``; the simulator writes its
  own), else LOLA's (10 cm, its 2.5 m spot radius), so a laboratory scene's anchors are as
  precise as its shots, not as LOLA's;
* :func:`triangulated_tiepoints` - tracks matched by :func:`cameras.tiepoints.match_images`
  between the training images (the :data:`TIEPOINT_MAX_IMAGES` nearest nadir where there are
  more), triangulated by :func:`cameras.triangulation.triangulate`, with each point's RMS
  reprojection error, its largest triangulation angle and the observations.

The names a model accepts are :data:`ANCHOR_NAMES`; :func:`check_anchor_names` refuses others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError

__all__ = ["ANCHOR_NAMES", "check_anchor_names", "altimetry_shots", "altimetry_shot_tracks", "altimetry_split",
           "altimetry_precision", "LOLA_RANGE_SIGMA_M", "LOLA_FOOTPRINT_RADIUS_M", "holdout_tracks",
           "HOLDOUT_SUBSETS", "LOLA_HOLDOUT_EVERY", "holdout_manifest", "write_holdout_dataset", "TiePoints", "triangulated_tiepoints", "tiepoint_images",
           "view_emission_deg", "TIEPOINT_MAX_IMAGES"]

#: the anchors the models know, in their default order (``control``: the dataset's control
#: heights, :mod:`lunar_satnerf.control`; used only where the dataset lists them)
ANCHOR_NAMES = ("tiepoints", "lola", "control")

#: triangulation: rays meeting at less than this angle (degrees) give no point
MIN_TRIANGULATION_ANGLE_DEG = 0.5


def check_anchor_names(model: str, names) -> tuple[str, ...]:
    """``names`` as a tuple, or :class:`ConfigError` naming the unknown one and the choices."""
    names = tuple(names)
    unknown = [a for a in names if a not in ANCHOR_NAMES]
    if unknown:
        raise ConfigError(f"unknown anchor {unknown[0]!r} for model {model!r}; use any of "
                          f"{', '.join(ANCHOR_NAMES)} or () for none")
    return names


#: default of ``lunar-dem build --lola-holdout``: every 4th LOLA track is held out from anchoring
LOLA_HOLDOUT_EVERY = 4

#: which shots :func:`altimetry_shots` returns
HOLDOUT_SUBSETS = ("anchor", "holdout", "all")


def _file_tracks(shots) -> np.ndarray:
    """Track number of each shot of one file: :func:`dem.tracks.assign_tracks` (0, 1, ... in time
    order; the file's track column, else 30 s time gaps, else 2 km jumps)."""
    from dem.tracks import assign_tracks

    return assign_tracks(shots)


#: LOLA range precision, metres (DESIGN.md: 10 cm; Smith et al. 2010)
LOLA_RANGE_SIGMA_M = 0.1
#: LOLA spot radius, metres (5 m footprints)
LOLA_FOOTPRINT_RADIUS_M = 2.5


def altimetry_precision(dataset) -> tuple[float, float]:
    """``(range_sigma_m, horizontal_sigma_m)`` of the dataset's altimetry shots: the RMS error of
    a shot's height along the range and of its recorded position across it, as its manifest
    declares them (``altimetry_precision``, docs/formats.md), each missing one LOLA's own
    (:data:`LOLA_RANGE_SIGMA_M`, 10 cm; :data:`LOLA_FOOTPRINT_RADIUS_M`, the 2.5 m spot radius):
    real LOLA files do not say, and these are right for them. The models turn the horizontal
    error into a height error on the local slope."""
    given = getattr(dataset, "altimetry_precision", None) or {}
    return (float(given.get("range_sigma_m", LOLA_RANGE_SIGMA_M)),
            float(given.get("horizontal_sigma_m", LOLA_FOOTPRINT_RADIUS_M)))


def altimetry_split(dataset) -> list:
    """Per altimetry file of the dataset, ``(path, shots, held_out)``: its shots
    (:class:`dem.altimetry.AltimetryShots`, every row) and the boolean mask of the shots on the
    tracks the dataset holds out (all False without ``altimetry_holdout``)."""
    from dem.altimetry import read_altimetry

    holdout = getattr(dataset, "altimetry_holdout", None) or {}
    out = []
    for path in getattr(dataset, "altimetry", None) or ():
        shots = read_altimetry(path, body=dataset.body)
        held = holdout.get(Path(path))
        mask = np.zeros(len(shots), dtype=bool)
        if held and len(shots):
            mask = np.isin(_file_tracks(shots), np.fromiter(held, dtype=np.int64))
        out.append((Path(path), shots, mask))
    return out


def altimetry_shots(dataset, subset: str = "anchor") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lon, lat, height_m)`` of the usable shots of every altimetry file the dataset lists.

    ``subset``: ``"anchor"`` (default, what models anchor on) leaves out the tracks the dataset
    holds out (``altimetry_holdout``, docs/formats.md), ``"holdout"`` gives only those,
    ``"all"`` every usable shot.
    """
    if subset not in HOLDOUT_SUBSETS:
        raise ConfigError(f"altimetry subset must be one of {', '.join(HOLDOUT_SUBSETS)}, got {subset!r}")
    lon, lat, hgt = [np.zeros(0)], [np.zeros(0)], [np.zeros(0)]
    for _, shots, held in altimetry_split(dataset):
        ok = shots.usable()
        if subset == "anchor":
            ok &= ~held
        elif subset == "holdout":
            ok &= held
        lon.append(shots.lon[ok])
        lat.append(shots.lat[ok])
        hgt.append(shots.height_m[ok])
    return np.concatenate(lon), np.concatenate(lat), np.concatenate(hgt)


def altimetry_shot_tracks(dataset, subset: str = "anchor") -> np.ndarray:
    """Track of each shot :func:`altimetry_shots` returns for ``subset``, in the same order:
    ``int64 (n,)`` numbered 0, 1, ... over the dataset's files (each file's tracks in time order,
    :func:`_file_tracks`, offset by the tracks of the files before it)."""
    if subset not in HOLDOUT_SUBSETS:
        raise ConfigError(f"altimetry subset must be one of {', '.join(HOLDOUT_SUBSETS)}, got {subset!r}")
    out, offset = [np.zeros(0, dtype=np.int64)], 0
    for _, shots, held in altimetry_split(dataset):
        if not len(shots):
            continue
        tracks = _file_tracks(shots)
        ok = shots.usable()
        if subset == "anchor":
            ok &= ~held
        elif subset == "holdout":
            ok &= held
        out.append(tracks[ok] + offset)
        offset += int(tracks.max()) + 1
    return np.concatenate(out)


def holdout_tracks(dataset, every: int, seed: int) -> dict:
    """The tracks to hold out from anchoring: every ``every``-th track, from a seeded start.

    Tracks are ranked over the dataset's altimetry files in their order, each file's tracks in
    time order (:func:`_file_tracks`); the track of rank ``r`` is held out when
    ``r % every == start`` with ``start`` drawn from ``numpy.random.default_rng(seed)`` below
    ``min(every, tracks)`` (so that two tracks or more always give one to check). Returns
    ``{path: [track numbers]}`` for the files with a held-out track (``{}`` for ``every`` < 2 or
    fewer than 2 tracks with a usable shot: nothing would be left to anchor on, or to check).
    """
    from dem.altimetry import read_altimetry

    every = int(every)
    if every < 2:
        return {}
    per_file = []
    for path in getattr(dataset, "altimetry", None) or ():
        shots = read_altimetry(path, body=dataset.body)
        tracks = _file_tracks(shots)[shots.usable()] if len(shots) else np.zeros(0, dtype=np.int64)
        per_file.append((Path(path), [int(t) for t in np.unique(tracks)]))
    if sum(len(t) for _, t in per_file) < 2:
        return {}
    total = sum(len(t) for _, t in per_file)
    start = int(np.random.default_rng(int(seed)).integers(min(every, total)))
    out, rank = {}, 0
    for path, tracks in per_file:
        held = [t for k, t in enumerate(tracks, start=rank) if k % every == start]
        rank += len(tracks)
        if held:
            out[path] = held
    return out


def holdout_manifest(dataset, every: int, seed: int) -> tuple[dict | None, dict]:
    """``(manifest, tracks)``: the dataset's manifest (paths absolute,
    :func:`lunar_satnerf.dataset.absolute_manifest`) with every ``every``-th LOLA track held out
    from anchoring (``altimetry_holdout``, :func:`holdout_tracks`; docs/formats.md), and the
    tracks held out (``{path: [tracks]}``); ``(None, {})`` where no track can be held out."""
    from .dataset import absolute_manifest

    held = holdout_tracks(dataset, every, seed)
    if not held:
        return None, {}
    tracks = {str(p): t for p, t in held.items()}
    m = absolute_manifest(dataset)
    m["altimetry_holdout"] = {"every": int(every), "seed": int(seed), "tracks": tracks,
                              "rule": "lunar_satnerf.anchors.holdout_tracks: every k-th track (ranked over the "
                                      "files, in time order) from a seeded start"}
    return m, tracks


def write_holdout_dataset(dataset_dir, out_dir, every: int, seed: int = 0):
    """Write ``out_dir/scene.json``: the dataset at ``dataset_dir`` with every ``every``-th LOLA
    track held out from anchoring (:func:`holdout_manifest`; its files stay where they are, the
    manifest names them by absolute path), as ``lunar-dem build`` trains; returns ``out_dir``, or
    ``None`` (nothing written) where no track can be held out."""
    from .dataset import load_dataset, write_manifest

    m, _ = holdout_manifest(load_dataset(dataset_dir), every, seed)
    if m is None:
        return None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out, m)
    return out


@dataclass
class TiePoints:
    """Triangulated tie points of a dataset's training images.

    Attributes
    ----------
    points:
        ``(M, 3)`` body-fixed metres (NaN where triangulation failed).
    rms_px:
        ``(M,)`` RMS reprojection error of each point, pixels.
    angle_deg:
        ``(M,)`` largest angle between the point's rays, degrees.
    images:
        The dataset image index of each camera the observations refer to.
    cam_idx, pt_idx:
        ``(K,)`` per observation: index into ``images`` and into ``points``.
    """

    points: np.ndarray
    rms_px: np.ndarray
    angle_deg: np.ndarray
    images: tuple
    cam_idx: np.ndarray
    pt_idx: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


#: most training images :func:`triangulated_tiepoints` matches (every pair that overlaps: the cost
#: grows with their square, ~1 s per 512-px pair here, so 100 views would be 4950 pairs)
TIEPOINT_MAX_IMAGES = 12


def view_emission_deg(dataset, cams) -> np.ndarray:
    """Angle (degrees) between each camera's central ray and the local vertical at the scene
    centre: 0 for a nadir view."""
    toward = [-np.asarray(cam.rays(np.array([[0.5 * cam.width, 0.5 * cam.height]]))[1], dtype=np.float64).reshape(3)
              for cam in cams]
    _, elevation = dataset.frame.azimuth_elevation(np.array(toward).reshape(-1, 3))
    return 90.0 - np.asarray(elevation, dtype=np.float64)


def tiepoint_images(dataset, train_images, cams, max_images: int = TIEPOINT_MAX_IMAGES) -> list[int]:
    """The training images tie points are matched between: all of them up to ``max_images``, else
    the ``max_images`` closest to nadir (ties by index), which see the most ground, look most
    alike and so match best; the points then anchor every training view (depth supervision projects
    them into each camera)."""
    idx = list(train_images)
    if len(idx) <= max_images:
        return idx
    order = np.lexsort((np.arange(len(idx)), np.round(view_emission_deg(dataset, cams), 6)))
    return sorted(idx[k] for k in order[:max_images])


def triangulated_tiepoints(dataset, train_images,
                           max_images: int = TIEPOINT_MAX_IMAGES) -> tuple[TiePoints | None, str | None]:
    """Tie points of the training images (at most ``max_images`` of them,
    :func:`tiepoint_images`), or ``(None, reason)`` when there are none."""
    from cameras.tiepoints import match_images
    from cameras.triangulation import project_observations, triangulate, triangulation_angles

    idx = list(train_images)
    if len(idx) < 2:
        return None, "tie points need at least two training images"
    if max_images < 2:
        raise ConfigError(f"tie points need at least 2 images to match, got max_images={max_images}")
    cams = {i: dataset.load_camera(i) for i in idx}
    idx = tiepoint_images(dataset, idx, [cams[i] for i in idx], max_images)
    cams = [cams[i] for i in idx]
    images = [dataset.load_image(i, check_camera=c) for i, c in zip(idx, cams)]
    obs = match_images(images, cams, tuple(dataset.altitude_range))
    if obs.n_points == 0:
        return None, "no tie points were matched between the training images"
    pts = triangulate(cams, obs.cam_idx, obs.pt_idx, obs.pix, min_angle_deg=MIN_TRIANGULATION_ANGLE_DEG)
    ang = triangulation_angles(cams, obs.cam_idx, obs.pt_idx, obs.pix)
    proj = project_observations(cams, obs.cam_idx, pts[obs.pt_idx])
    err2 = np.nan_to_num(np.sum((proj - obs.pix) ** 2, axis=1), nan=1e12)
    m = obs.n_points
    cnt = np.bincount(obs.pt_idx, minlength=m)
    rms = np.sqrt(np.bincount(obs.pt_idx, weights=err2, minlength=m) / np.maximum(cnt, 1))
    return TiePoints(points=pts, rms_px=rms, angle_deg=ang, images=tuple(idx), cam_idx=np.asarray(obs.cam_idx),
                     pt_idx=np.asarray(obs.pt_idx)), None
