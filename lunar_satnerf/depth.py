"""Depth supervision of density and distance fields from absolute anchors (DS-NeRF).

DS-NeRF (Deng et al. 2022) supervises a NeRF with sparse 3-D points: each point seen from a
camera gives a ray whose termination depth is known. Here the points are the dataset's anchors
(:mod:`lunar_satnerf.anchors`): LOLA shots, triangulated tie points and control heights (with
their own sigma, :mod:`lunar_satnerf.control`). For every anchor and
every training camera that images it, :func:`anchor_rays` makes the camera ray through the
anchor's projection, normalised like the training rays, with

* the target depth ``D``: the ray parameter of the anchor point (its closest approach),
* a depth standard deviation ``sigma_t = sigma_h / |d_z|``: the anchor's height uncertainty
  ``sigma_h`` carried along the ray (a steep view spreads it less), floored at ``floor_gsd``
  GSDs, since a field resolves no finer. LOLA: ``sigma_h`` is the shots' range precision plus
  their footprint radius times a typical slope of 0.1 (:func:`lunar_satnerf.anchors.altimetry_precision`:
  what the dataset declares, else LOLA's 0.1 m and 2.5 m); tie points: the triangulation uncertainty
  ``max(err_px, 0.3) GSD / sin(angle)`` of :func:`lunar_satnerf.surface.anchors.tiepoint_anchors`.

Anchors no training camera images, or whose depth lies outside the ray's slab segment, are
dropped and counted in ``info``.

The loss (:func:`depth_loss`) is DS-NeRF's KL term between the normal distribution
``N(D, sigma_t^2)`` and the ray's termination distribution: with ``g_k`` the normal's
probability mass on interval ``k`` (normalised over the rendered intervals) and ``w_k`` the
rendering weights,

.. math::

    \\mathcal L_{depth} = \\frac1R \\sum_r \\sum_k g_{rk} \\, \\bigl(-\\log(w_{rk} + \\epsilon)\\bigr),

whose minimum puts the weight of each anchor ray where its anchor is. The rays are rendered with
extra edges at ``D +- k sigma_t`` (:func:`anchor_edges`) so the target is always sampled, even
before the proposal sampler has found the surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import ConfigError

__all__ = ["AnchorRays", "anchor_rays", "depth_loss", "anchor_edges", "LOLA_SLOPE", "TIEPOINTS_WITH_LOLA_REASON"]

#: typical terrain slope used to turn LOLA's footprint radius into a height uncertainty
LOLA_SLOPE = 0.1
#: tie points: a floor of the reprojection error, pixels
TIEPOINT_PX_FLOOR = 0.3
#: tie points with a larger reprojection error (pixels) or a smaller angle (degrees) are dropped
TIEPOINT_MAX_PX = 2.0
TIEPOINT_MIN_ANGLE_DEG = 3.0
_LOG_EPS = 1e-5


@dataclass
class AnchorRays:
    """Anchor rays in the normalised frame (float32 tensors, ``R`` rays).

    Attributes
    ----------
    origins, dirs:
        ``(R, 3)``.
    near, far:
        ``(R,)`` the slab segment.
    depth, sigma:
        ``(R,)`` target termination depth and its standard deviation.
    image:
        ``(R,)`` int64 dataset image index.
    kind:
        ``(R,)`` int64: index into ``kinds``.
    kinds:
        The anchor names, e.g. ``("lola", "tiepoints")``.
    info:
        Per anchor name: points given, imaged, rays kept, dropped (and why).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    depth: torch.Tensor
    sigma: torch.Tensor
    image: torch.Tensor
    kind: torch.Tensor
    kinds: tuple = ()
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    @classmethod
    def empty(cls, info=None) -> "AnchorRays":
        z3, z1 = torch.zeros(0, 3), torch.zeros(0)
        zi = torch.zeros(0, dtype=torch.int64)
        return cls(z3, z3, z1, z1, z1, z1, zi, zi, (), dict(info or {}))


def _inside(enu: np.ndarray, bounds) -> np.ndarray:
    """Which local points ``(N, 3)`` lie inside the lateral ``bounds`` ``(e0, e1, n0, n1)``."""
    e0, e1, n0, n1 = bounds
    return (enu[:, 0] >= e0) & (enu[:, 0] <= e1) & (enu[:, 1] >= n0) & (enu[:, 1] <= n1)


def _lola_points(dataset, norm, bounds) -> tuple[np.ndarray, np.ndarray, dict]:
    from cameras import lonlat_to_xyz

    from .anchors import altimetry_precision, altimetry_shots

    range_sigma, footprint = altimetry_precision(dataset)
    lon, lat, h = altimetry_shots(dataset)
    info = {"given": int(lon.size)}
    if lon.size == 0:
        return np.zeros((0, 3)), np.zeros(0), info
    inside = _inside(norm.frame.lonlat_to_local(lon, lat, h), bounds)
    info["outside_scene"] = int((~inside).sum())
    sigma = math.hypot(range_sigma, LOLA_SLOPE * footprint)
    xyz = lonlat_to_xyz(lon[inside], lat[inside], h[inside], dataset.body)
    return xyz, np.full(int(inside.sum()), sigma), info


def _control_points(dataset, norm, bounds) -> tuple[np.ndarray, np.ndarray, dict]:
    from cameras import lonlat_to_xyz

    from .control import dataset_control_heights

    c = dataset_control_heights(dataset)
    if c is None or not len(c):
        return np.zeros((0, 3)), np.zeros(0), {"given": 0, "reason": "the dataset lists no control heights"}
    inside = _inside(norm.frame.lonlat_to_local(c.lon, c.lat, c.height_m), bounds)
    info = {"given": len(c), "outside_scene": int((~inside).sum())}
    return lonlat_to_xyz(c.lon[inside], c.lat[inside], c.height_m[inside], dataset.body), c.sigma_m[inside], info


def _tiepoint_points(dataset, train_images, gsd_m: float) -> tuple[np.ndarray, np.ndarray, dict]:
    from .anchors import triangulated_tiepoints

    tp, why = triangulated_tiepoints(dataset, train_images)
    if tp is None:
        return np.zeros((0, 3)), np.zeros(0), {"given": 0, "reason": why}
    with np.errstate(invalid="ignore"):
        good = (tp.rms_px <= TIEPOINT_MAX_PX) & (tp.angle_deg >= TIEPOINT_MIN_ANGLE_DEG) & np.all(
            np.isfinite(tp.points), axis=1)
    sigma = (np.maximum(tp.rms_px, TIEPOINT_PX_FLOOR) * gsd_m
             / np.sin(np.radians(np.maximum(np.nan_to_num(tp.angle_deg), TIEPOINT_MIN_ANGLE_DEG))))
    info = {"given": len(tp), "dropped_quality": int((~good).sum())}
    return tp.points[good], sigma[good], info


def _rays_through(points, sigma_h, cams, images, norm, floor_m: float):
    """Per camera, the rays through the points it images: lists of arrays (normalised)."""
    out = {k: [] for k in ("o", "d", "near", "far", "depth", "sigma", "image")}
    dropped_depth = 0
    for img, cam in zip(images, cams):
        pix = cam.project(points)
        ok = np.all(np.isfinite(pix), axis=1)
        ok &= (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height)
        if not ok.any():
            continue
        o, d = cam.rays(pix[ok])
        bundle = norm.normalize_rays(o, d)
        p_norm = norm.to_normalized(norm.frame.to_local(points[ok]))
        t = np.sum((p_norm - bundle.origins) * bundle.dirs, axis=1)
        keep = bundle.valid & (t >= bundle.near) & (t <= bundle.far)
        dropped_depth += int((bundle.valid & ~keep).sum())
        sig_t = np.maximum(sigma_h[ok] / np.maximum(np.abs(bundle.dirs[:, 2]), 0.2), floor_m) / norm.scale
        for k, v in (("o", bundle.origins), ("d", bundle.dirs), ("near", bundle.near), ("far", bundle.far),
                     ("depth", t), ("sigma", sig_t)):
            out[k].append(v[keep])
        out["image"].append(np.full(int(keep.sum()), img))
    return out, dropped_depth


#: why the tie points are left out of the depth supervision where LOLA anchors the scene
TIEPOINTS_WITH_LOLA_REASON = ("left out: LOLA shots anchor the scene, and tie points matched across different Suns "
                              "follow the moving shadow edges (tiepoints_with_lola to use them too)")


def anchor_rays(dataset, norm, names, train_images, *, floor_gsd: float = 0.5,
                tiepoints_with_lola: bool = False) -> AnchorRays:
    """The anchor rays of ``names`` (``"lola"``, ``"tiepoints"``, ``"control"``) for the training cameras.

    Tie points supervise the depth only where no LOLA shot gives an anchor ray, unless
    ``tiepoints_with_lola``: matched across different Suns they follow the shadow edges, which
    move with the Sun, so their triangulated heights are biased by metres; on ``large`` (120
    CPU-s) S-NeRF's DEM had NMAD 1.74 m with LOLA and tie points, 1.02 m with LOLA alone and
    3.90 m with tie points alone (flat start 2.86 m; docs/benchmarks/field.md's ablations). Their
    entry in ``info`` then gives the reason.

    Parameters
    ----------
    dataset:
        A loaded :class:`~lunar_satnerf.dataset.Dataset`.
    norm:
        Its :class:`~lunar_satnerf.rays.SceneNormalization`.
    names:
        Anchor names (see :data:`lunar_satnerf.anchors.ANCHOR_NAMES`).
    train_images:
        Dataset indices of the training images (the cameras rays come from).
    floor_gsd:
        Floor of ``sigma_t``, in GSDs.
    """
    from .anchors import check_anchor_names

    names = check_anchor_names("density", names)
    if not names:
        return AnchorRays.empty()
    if not floor_gsd > 0:
        raise ConfigError(f"depth_sigma_gsd must be > 0, got {floor_gsd}")
    images = list(train_images)
    cams = [dataset.load_camera(i) for i in images]
    gsd = float(dataset.gsd_m)
    bounds = (*norm.east, *norm.north)
    parts, kinds, info = [], [], {}
    # LOLA first: whether it anchors the scene decides the tie points' part
    for name in sorted(names, key=lambda n: n != "lola"):
        if name == "tiepoints" and not tiepoints_with_lola and info.get("lola", {}).get("rays", 0) > 0:
            info[name] = {"given": 0, "points": 0, "rays": 0, "reason": TIEPOINTS_WITH_LOLA_REASON}
            continue
        if name == "lola":
            pts, sig, inf = _lola_points(dataset, norm, bounds)
        elif name == "control":
            pts, sig, inf = _control_points(dataset, norm, bounds)
        else:
            pts, sig, inf = _tiepoint_points(dataset, images, gsd)
        rays, dropped = _rays_through(pts, sig, cams, images, norm, floor_gsd * gsd) if len(pts) else ({}, 0)
        n = int(sum(len(v) for v in rays.get("depth", [])))
        inf.update({"points": int(len(pts)), "rays": n, "dropped_depth_outside_slab": dropped})
        if n:
            imaged = np.zeros(len(pts), bool)
            for cam in cams:
                pix = cam.project(pts)
                imaged |= np.all(np.isfinite(pix), axis=1) & (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width) & (
                    pix[:, 1] >= 0) & (pix[:, 1] <= cam.height)
            inf["not_imaged"] = int((~imaged).sum())
            kinds.append(name)
            parts.append((len(kinds) - 1, rays))
        info[name] = inf
    if not parts:
        return AnchorRays.empty(info)

    def cat(key, dtype):
        return torch.as_tensor(np.concatenate([np.concatenate(r[key]) for _, r in parts]), dtype=dtype)

    kind = torch.as_tensor(np.concatenate([np.full(int(sum(len(v) for v in r["depth"])), k) for k, r in parts]),
                           dtype=torch.int64)
    return AnchorRays(origins=cat("o", torch.float32), dirs=cat("d", torch.float32), near=cat("near", torch.float32),
                      far=cat("far", torch.float32), depth=cat("depth", torch.float32),
                      sigma=cat("sigma", torch.float32), image=cat("image", torch.int64), kind=kind,
                      kinds=tuple(kinds), info=info)


def anchor_edges(depth: torch.Tensor, sigma: torch.Tensor, near: torch.Tensor, far: torch.Tensor, n: int = 8,
                 k: float = 3.0) -> torch.Tensor:
    """``n + 1`` edges ``(R, n + 1)`` evenly over ``D +- k sigma_t`` (clipped to the segment)."""
    s = torch.linspace(-k, k, n + 1, dtype=depth.dtype, device=depth.device)
    e = depth[:, None] + sigma[:, None] * s
    return torch.minimum(torch.maximum(e, near[:, None]), far[:, None])


def depth_loss(weights: torch.Tensor, edges: torch.Tensor, depth: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """DS-NeRF's KL depth loss (module docstring), mean over rays, ``weights`` ``(R, S)`` on
    ``edges`` ``(R, S + 1)``; 0 for no rays."""
    if weights.shape[0] == 0:
        return weights.sum() * 0.0
    z = (edges - depth[:, None]) / sigma[:, None].clamp_min(1e-9)
    cdf = 0.5 * (1.0 + torch.erf(z / math.sqrt(2.0)))
    g = (cdf[:, 1:] - cdf[:, :-1]).clamp_min(0.0)
    g = g / g.sum(-1, keepdim=True).clamp_min(1e-12)
    return torch.mean(torch.sum(g * -torch.log(weights + _LOG_EPS), -1))
