"""Map products of the ``surface`` model beyond what :mod:`lunar_satnerf.products` renders.

The DEM, albedo and shadow-free layers come from :func:`lunar_satnerf.products.render_grid`
(the DEM is the height field itself, through :meth:`SurfaceField.height_at`). This module adds
the **uncertainty layer** of the height field: the standard deviation of ``h`` from a diagonal
Laplace approximation of the training objective
(:meth:`lunar_satnerf.models.surface.SurfaceField.height_uncertainty`), sampled on a map grid.
It is large where no lit pixel and no anchor says anything about the height (a permanently
shadowed floor between LOLA tracks), unlike the depth spread of the rendering weights, which
for this model only reflects the S-density's width. Where the field's dataset holds out LOLA
tracks from anchoring (as ``lunar-dem build`` does), the layer is scaled so that 68 % of the
held-out shots' residuals fall inside one sigma (:mod:`lunar_satnerf.surface.calibration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import SatNerfError
from .calibration import ScaleCalibration, calibration_scale

__all__ = ["UncertaintyLayer", "uncertainty_layer", "heldout_calibration"]


@dataclass(frozen=True)
class UncertaintyLayer:
    """A height uncertainty layer and how it was calibrated.

    Attributes
    ----------
    sigma:
        ``(rows, cols)`` height standard deviation, metres (NaN where no training view reaches).
    calibration:
        :meth:`ScaleCalibration.to_dict` of the scale applied (1.0, ``determined`` False, where
        none was measured, with the reason).
    """

    sigma: np.ndarray
    calibration: dict


def heldout_calibration(field_, sigma_at) -> ScaleCalibration:
    """The scale of the layer ``sigma_at`` (a tensor of metres at normalised lateral points ``(P, 2)``) that
    puts 68 % of the residuals of the dataset's held-out LOLA shots inside one sigma, each shot's
    own error (:func:`lunar_satnerf.anchors.altimetry_precision`, its horizontal part on the
    DEM's slope) added in quadrature (:func:`lunar_satnerf.surface.calibration.calibration_scale`)."""
    from ..anchors import altimetry_precision, altimetry_shots

    ds = field_.dataset
    lon, lat, hgt = altimetry_shots(ds, "holdout")
    if not len(lon):
        return ScaleCalibration(1.0, False, 0, None, None,
                                "the dataset holds out no altimetry track (lunar-dem build holds out every k-th, "
                                "--lola-holdout): the layer is the Laplace approximation's, uncalibrated")
    model, norm = field_.model, field_.normalization
    p = norm.to_normalized(norm.frame.lonlat_to_local(lon, lat, hgt))
    xy = torch.as_tensor(p[:, :2], dtype=torch.float32)
    with torch.no_grad():
        hs = model.height.evaluator()(xy, order=1)
        seen = model.reached(xy)
        sig = sigma_at(xy.double()).double().numpy()
    metres = float(model.metres)
    resid = (hs.h.double().numpy() - p[:, 2]) * metres
    resid[~seen.numpy()] = np.nan
    slope = np.hypot(hs.hx.double().numpy(), hs.hy.double().numpy())
    range_sigma, horizontal_sigma = altimetry_precision(ds)
    noise = np.hypot(range_sigma, slope * horizontal_sigma)
    return calibration_scale(resid, sig, noise)


def uncertainty_layer(field_, grid=None, *, max_rays: int = 65536, probes: int = 4, samples: int = 64,
                      seed: int = 0, calibrate: bool = True) -> UncertaintyLayer:
    """Height standard deviation (m) of a trained ``surface`` field on ``grid``, ``(rows, cols)``.

    NaN where the DEM is NaN (where no training view reaches). Scaled by
    :func:`heldout_calibration` where the dataset holds out LOLA tracks and ``calibrate``.

    Parameters
    ----------
    field_:
        A :class:`~lunar_satnerf.train.TrainedField` of model ``surface`` that knows its dataset.
    grid:
        A :class:`dem.MapGrid` (default: the field's default grid).
    max_rays:
        Training rays used for the photometric information (a seeded random subset; their
        information is scaled to all the training rays).
    probes:
        Random-sign probes averaged per ray batch.
    samples:
        Perturbation samples of the Gaussian posterior.
    seed:
        Seed of the ray subset, the probes and the samples.
    calibrate:
        Scale the layer on the held-out LOLA shots (``False``: the Laplace approximation as it is).
    """
    from ..render import RayBatch
    from ..rays import dataset_rays
    from .heightfield import HeightRaster

    model = field_.model
    if not model.has_height_field:
        raise SatNerfError(f"model {field_.config.model!r} has no height-field uncertainty; use model 'surface'")
    ds = field_.dataset
    norm = field_.normalization
    train = list(field_.scene.train_images)
    # a seeded subset of each image's pixels, cast: never every ray of a large image (a 5064 x
    # 8192 view's would take 2.5 GB); their information is scaled to all the rays they stand for
    per_image = 2 * math.ceil(max(1, int(max_rays)) / max(1, len(train)))
    rays = dataset_rays(ds, norm, train, intensity_scale=field_.scene.intensity_scale,
                        max_rays_per_image=per_image, seed=int(seed), lateral=model.lateral_bounds or True)
    n_all = int(round(rays.population))
    gen = torch.Generator().manual_seed(int(seed))
    pick = torch.randperm(len(rays), generator=gen)[:max(1, int(max_rays))]
    batch = RayBatch(rays.origins[pick], rays.dirs[pick], rays.near[pick], rays.far[pick],
                     rays.sun[rays.image[pick]], rays.image[pick])
    sig = model.height_uncertainty(batch, rays.target[pick], n_rays=n_all, probes=probes, samples=samples,
                                   generator=gen)
    raster = HeightRaster(torch.as_tensor(sig), model.bounds)
    cal = (heldout_calibration(field_, raster) if calibrate else
           ScaleCalibration(1.0, False, 0, None, None, "calibration not asked for"))
    grid = field_.default_grid() if grid is None else grid
    lon, lat = grid.lonlat()
    p = norm.to_normalized(norm.frame.lonlat_to_local(lon, lat, np.zeros_like(lon)))
    xy = torch.as_tensor(p[..., :2].reshape(-1, 2))
    out = raster(xy)
    with torch.no_grad():
        seen = torch.isfinite(model.height_at(xy.float()))
    out = torch.where(seen, out * cal.scale, torch.full_like(out, float("nan")))
    return UncertaintyLayer(out.double().numpy().reshape(lon.shape), cal.to_dict())
