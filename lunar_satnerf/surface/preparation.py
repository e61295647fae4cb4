"""What the ``surface`` model learns from its dataset before training.

Read once when the model is built (:func:`lunar_satnerf.models.surface.build_surface`), never
while it trains:

* height anchors from LOLA shots, triangulated tie points and control heights
  (:func:`lola_height_anchors`, :func:`tiepoint_height_anchors`, :func:`control_height_anchors`;
  :mod:`lunar_satnerf.surface.anchors`);
* each image's saturation level (:func:`saturation_levels`), inverse-noise weight
  (:func:`noise_weights`, Immerkaer's 1996 noise estimator) and dark level, the most its
  exposure offset may be (:func:`dark_levels`);
* a starting albedo (:func:`estimate_albedo`);
* the training views' median phase angle (:func:`median_phase`), the reference of the learned
  photometric function.
"""

from __future__ import annotations

import math

import numpy as np

from ..models.base import SceneInfo
from .anchors import control_anchors, dataset_altimetry_shots, lola_anchors, tiepoint_anchors

__all__ = ["lola_height_anchors", "tiepoint_height_anchors", "control_height_anchors", "saturation_levels", "noise_weights",
           "dark_levels", "estimate_albedo", "median_phase", "SATURATION_BITS", "SATURATED_SHARE", "IMMERKAER_MASK",
           "DARK_PERCENTILE"]

#: bit depths whose full-scale count 2^k - 1 marks a saturated DN
SATURATION_BITS = range(8, 17)
#: an image's largest DN saturates when more than this share of its pixels hold it
SATURATED_SHARE = 5e-3
#: Immerkaer's (1996) noise mask: cancels planar shading; white noise of sigma gives 6 sigma
IMMERKAER_MASK = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])
#: an image needs this many finite, unsaturated pixels for a noise estimate
NOISE_MIN_PIXELS = 100
#: the noise is measured on pixels at or below this percentile (texture is weakest there)
NOISE_DARK_PERCENTILE = 50
#: an image's dark level is this percentile of its pixels (its darkest one in a thousand)
DARK_PERCENTILE = 0.1
#: a training view whose flat-ground reflectance is below this says nothing of the albedo
ALBEDO_MIN_REFLECTANCE = 1e-3
#: the starting albedo (normalised intensity) when no view can estimate it
ALBEDO_FALLBACK = 0.3


def lola_height_anchors(dataset, norm, opts):
    """LOLA anchors from the dataset's altimetry files, or ``(None, reason)``."""
    if not dataset.altimetry:
        return None, "the dataset lists no altimetry files"
    from ..anchors import LOLA_FOOTPRINT_RADIUS_M, altimetry_precision, altimetry_shot_tracks

    track = altimetry_shot_tracks(dataset) if opts.lola_track_sigma_m > 0 or opts.lola_track_shift else None
    range_sigma, horizontal = altimetry_precision(dataset)
    # with a shift per track, a declared horizontal error is the tracks' (geolocation), and each
    # shot keeps only its footprint's; without one (real LOLA files do not say, nor do exact
    # laboratory shots) no shift is learned and the footprint is each shot's own, as before
    declared = "horizontal_sigma_m" in (getattr(dataset, "altimetry_precision", None) or {})
    shift = horizontal if opts.lola_track_shift and declared else 0.0
    own = min(horizontal, LOLA_FOOTPRINT_RADIUS_M) if shift > 0 else horizontal
    anc = lola_anchors(*dataset_altimetry_shots(dataset), norm, gsd_m=dataset.gsd_m, gsd_floor=opts.anchor_gsd_floor,
                       sigma_range_m=range_sigma, footprint_radius_m=own, track=track, track_shift_sigma_m=shift)
    if len(anc) == 0:
        return None, f"none of the {anc.info.get('given', 0)} altimetry shots falls inside the scene's bounds"
    return anc, None


def control_height_anchors(dataset, norm):
    """The dataset's control heights (:mod:`lunar_satnerf.control`) as anchors, or ``(None, reason)``."""
    from ..control import dataset_control_heights

    points = dataset_control_heights(dataset)
    if points is None:
        return None, "the dataset lists no control heights"
    anc = control_anchors(points, norm)
    if len(anc) == 0:
        return None, f"none of the {len(points)} control heights falls inside the scene's bounds"
    return anc, None


def tiepoint_height_anchors(dataset, norm, opts, train_images):
    """Tie-point anchors, or ``(None, reason)``: the training images' triangulated tie points
    (:func:`lunar_satnerf.anchors.triangulated_tiepoints`), each weighted by its RMS
    reprojection error and triangulation angle."""
    from ..anchors import triangulated_tiepoints

    tp, why = triangulated_tiepoints(dataset, train_images)
    if tp is None:
        return None, why
    anc = tiepoint_anchors(tp.points, tp.rms_px, tp.angle_deg, norm, gsd_m=dataset.gsd_m, mode=opts.tiepoint_mode,
                           systematic_gsd=opts.tiepoint_systematic_gsd)
    anc.info["tracks"] = len(tp)
    if len(anc) == 0:
        return None, f"none of the {len(tp)} triangulated tie points passed the quality checks"
    return anc, None


def saturation_levels(dataset, scene: SceneInfo) -> np.ndarray:
    """Per image, the normalised intensity of its saturated pixels (inf where none saturate).

    A DN image saturates at its largest value when that value is a full-scale count
    ``2^k - 1`` (k = 8 ... 16) or when more than 0.5 % of its pixels share it.
    """
    from ..imagestats import scan_image

    out = np.full(scene.n_images, np.inf)
    full_scale = {2 ** k - 1 for k in SATURATION_BITS}
    for i in scene.train_images:
        rec = dataset.images[i]
        if rec.units != "DN":
            continue
        scan = scan_image(rec)  # strip by strip, exact
        top = scan.raw_max
        if not math.isfinite(top):
            continue
        if int(top) in full_scale or scan.raw_max_share > SATURATED_SHARE:
            out[i] = (float(top) * rec.radiometric_scale + rec.radiometric_offset) / float(scene.intensity_scale)
    return out


def noise_weights(dataset, scene: SceneInfo, cap: float) -> np.ndarray:
    """Per image, inverse noise variance relative to the noisiest training image, in ``[1, cap]``.

    The noise of an image is estimated with Immerkaer's (1996) operator: the image convolved
    with the mask ``[[1, -2, 1], [-2, 4, -2], [1, -2, 1]]`` (which cancels planar shading) has a
    standard deviation of ``6 sigma`` for white noise; its robust spread
    ``1.4826 MAD / 6`` is taken over the darker (not saturated) half of the image, where texture
    is weakest and a long exposure's low noise floor shows. An image without such pixels (all
    black) gets weight 1. An image over 4 Mpx is judged by its middle rows (4 Mpx of them,
    :func:`lunar_satnerf.imagestats.central_rows`), so that the estimate holds bounded memory.
    """
    from scipy import ndimage

    from ..imagestats import central_rows

    mask = IMMERKAER_MASK
    sig = np.full(scene.n_images, np.nan)
    for i in scene.train_images:
        img = central_rows(dataset.images[i])  # the whole image up to 4 Mpx, else its middle rows
        ok = np.isfinite(img) & (img < np.nanmax(img))
        if ok.sum() < NOISE_MIN_PIXELS:
            continue
        dark = ok & (img <= np.nanpercentile(img[ok], NOISE_DARK_PERCENTILE))
        dark = ndimage.binary_erosion(dark, np.ones((3, 3), bool))
        conv = ndimage.convolve(np.nan_to_num(img), mask, mode="nearest")[dark]
        if conv.size < NOISE_MIN_PIXELS // 2:
            continue
        s = 1.4826 * np.median(np.abs(conv - np.median(conv))) / 6.0
        if s > 0:
            sig[i] = s
    w = np.ones(scene.n_images)
    good = np.isfinite(sig)
    if good.any():
        ref = np.max(sig[good])
        w[good] = (ref / sig[good]) ** 2
    return np.clip(w, 1.0, cap)


def dark_levels(dataset, scene: SceneInfo) -> np.ndarray:
    """Per image, its dark level in normalised intensity: the :data:`DARK_PERCENTILE` percentile
    of its finite pixels (inf for images it does not train on, and for an image without finite
    pixels).

    It is the upper bound of the image's exposure offset. An offset adds the same value to every
    pixel, so it can be no brighter than the image's darkest pixels; free, it takes the faint
    light that terrain scatters into shadow as a constant and leaves the shadowed ground no
    albedo. Measured on the Mitsuba scene of Hadley Rille at 5-12 deg (benchmarks/bench_foreign.py,
    default build), whose renders have no offset: free offsets of 1e-4 to 1e-3 I/F (the scattered
    light's level) left the ground in shadow in every view 0.02x the albedo (recovered / truth)
    of the lit ground; bounded (every dark level 0 there), 1.44x. With sensor noise of sigma the
    bound lies a few sigma below a real offset, and the shadows' albedo carries the difference.
    """
    from ..imagestats import sampled_image

    out = np.full(scene.n_images, np.inf)
    for i in scene.train_images:
        img = sampled_image(dataset.images[i])  # the whole image up to 4 Mpx, else every k-th row and column
        ok = np.isfinite(img)
        if ok.any():
            out[i] = float(np.percentile(img[ok], DARK_PERCENTILE)) / float(scene.intensity_scale)
    return out


def estimate_albedo(dataset, scene: SceneInfo, reflectance: str) -> float:
    """Median over training images of ``median(I) / R_flat`` in normalised intensity units."""
    from ..imagestats import sampled_image
    from ..photometry import photometric_angles, reflectance as refl_fn

    vals = []
    up = np.array([0.0, 0.0, 1.0])
    for i in scene.train_images:
        sun = scene.sun[i].double().numpy()
        mu0, mu, alpha = photometric_angles(up, sun, up)
        r = float(refl_fn(reflectance, mu0, mu, alpha))
        if r < ALBEDO_MIN_REFLECTANCE:
            continue
        img = sampled_image(dataset.images[i])  # the whole image up to 4 Mpx, else every k-th row and column
        med = float(np.nanmedian(img)) / float(scene.intensity_scale)
        if med > 0:
            vals.append(med / r)
    return float(np.median(vals)) if vals else ALBEDO_FALLBACK


def median_phase(dataset, scene: SceneInfo) -> float:
    """Median over training images of the phase angle (degrees) at the image centre's ground:
    the angle between the image's sun and the direction from the ground toward its camera."""
    norm = scene.normalization
    vals = []
    for i in scene.train_images:
        cam = dataset.load_camera(i)
        _, d = cam.rays(np.array([[0.5 * cam.width, 0.5 * cam.height]]))
        view = -norm.frame.dirs_to_local(d)[0]
        sun = scene.sun[i].double().numpy()
        cos_a = float(np.dot(view, sun) / (np.linalg.norm(view) * np.linalg.norm(sun)))
        vals.append(float(np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))))
    return float(np.median(vals)) if vals else 30.0
