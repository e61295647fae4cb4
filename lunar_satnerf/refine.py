"""Camera pointing refined through the field itself: ``lunar-dem refine-poses`` and ``build --refine-poses``.

Tie points fail where lunar users need them most (views under different suns, long shadows,
permanently shadowed floors). The field explains each image under its own Sun, so the
differences that defeat a feature matcher are what it models; its photometric loss, with the
rays of every batch passing through learnable camera corrections
(:mod:`lunar_satnerf.pointing`, :mod:`lunar_satnerf.raysource`), refines the pointing by render
and compare. :func:`refine_poses` does, for a dataset:

1. **joint refinement**: trains the field with pose refinement
   (:func:`lunar_satnerf.train_field` ``poses=``); by default the model anchors on the
   dataset's LOLA shots (``RefineOptions.anchors``) and the cameras follow the field they hold
   (the ``auto`` datum of :class:`~lunar_satnerf.pointing.PoseOptions` is then ``lola``;
   without shots it is ``mean``: the corrections together never translate the scene; ``median``
   is the same with their geometric median, so that one camera far off does not move the rest);
2. **held-out views** are registered to the trained field (their corrections alone move, the
   field frozen: :func:`register_views`), so every camera of the dataset is refined while the
   field never saw those images;
3. **observability** (:func:`observability`): per camera the Laplace information of its
   corrections from the photometric term, on the rays whose ground another training view also
   sees (the only ones that tell a camera's pointing from the field's freedom to follow it),
   ``H = (n / k) J^T J / sigma_I^2`` from central differences of the rendered radiance (field
   fixed), fused with the prior: ``theta = (H + P)^-1 H theta_hat``. A correction the data do not
   inform stays at the prior's mean and the report says ``unobservable``;
4. **absolute datum from LOLA** (the other half of ASP's ``pc_align``): the field's DEM is
   aligned to the dataset's LOLA shots in 3-D (:func:`dem.align.align_to_points`), and the
   cameras are moved by the opposite of the DEM's offset (``lola="apply"``, the default) or the
   offset is only reported (``"report"``);
5. writes a dataset directory (:mod:`lunar_satnerf.outputs`: a folder this tool marks as its
   own, written in a staging folder and swapped in whole): ``cameras/<image><suffix>.json``
   (standard camera files, loadable by :func:`cameras.load_camera`, read back before
   publishing), ``scene.json`` (the input manifest pointing at them, every other path
   absolute, as :mod:`lunar_satnerf.adjust` writes it) and ``refine_report.json``: per camera
   its correction (physical units and pixels), status, posterior sigma and, where the dataset
   holds ``true_camera``, the pixel error against the truth before and after (median and max
   over a 21 x 21 grid of ground points at mid-altitude); the LOLA alignment; the training.

Steps 1-4 are a **pass**. ``RefineOptions.passes`` (default :data:`PASSES`) run in a row, each on
the cameras the pass before refined, with a fresh field and the whole budget (the intermediate
datasets live in a temporary folder). The report's ``passes`` gives each pass's seconds, training
PSNR, LOLA shift and, against the truth, its cameras' error; a camera's ``correction`` is the last
pass's, and its ``total_correction_px`` the pixel motion from the given camera to the refined one
(median and max over the same ground grid).

Chaining: run :func:`lunar_satnerf.adjust.adjust_dataset` first (``write_manifest=True``) and
refine its dataset: tie points first, photometric refinement after (``lunar-dem refine-poses
DATASET --bundle-adjust``, ``lunar-dem build --bundle-adjust --refine-poses``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cameras.files import json_ready
from cameras.options import option_field, validate

from .errors import ConfigError, Interrupted, SatNerfError

__all__ = ["RefineOptions", "RefineResult", "RefineError", "refine_poses", "register_views", "observability",
           "lola_alignment", "datum_shifted_cameras", "truth_errors", "LOLA_MODES", "REPORT_NAME"]

log = logging.getLogger("lunar_satnerf.refine")

#: what is done with the DEM's 3-D offset against LOLA
LOLA_MODES = ("apply", "report", "off")
#: the report file of a refined dataset
REPORT_NAME = "refine_report.json"
#: a slot counts as observed when the data shrink its sigma below this share of the prior's
OBSERVED_SHARE = 0.5
#: central-difference step of the observability Jacobian, in slot units (pixels of image motion)
FD_STEP = 0.05
#: refinement passes by default. A field trained on biased cameras keeps some of the bias in its
#: shape, and the corrections learned with it stop short; a fresh field on the refined cameras
#: removes more of it (docs/benchmarks/poses.md, 3000 steps a pass, the ``mean`` datum: ``polar``
#: 3.50 px given, 1.75 after one pass, 0.97 after two, 0.83 after three; ``large`` 3.50, 0.45, 0.11).
#: One by default: with the ``lola`` datum a pass already reaches 0.23 px on ``large``, passes cost
#: their whole budget each (a third of it does not do: three passes of 1000 steps left ``polar`` at
#: 3.65 px), and on a jittered pushbroom the passes walk a camera away from the truth (+0.8 px
#: after three where one gave +0.36: each fresh field fits the jitter anew)
PASSES = 1


class RefineError(SatNerfError):
    """Pose refinement cannot run: no training view, a camera without pixels, bad options."""


def _suffix_ok(s) -> str | None:
    if not s or "/" in s or "\\" in s:
        return "a non-empty file-name suffix without a path separator"
    return None


@dataclass(frozen=True)
class RefineOptions:
    """What :func:`refine_poses` does besides training; each field is a ``lunar-dem refine-poses`` flag.

    >>> RefineOptions(lola="maybe")
    Traceback (most recent call last):
    ...
    lunar_satnerf.refine.RefineError: option 'lola' must be one of apply, report, off, got 'maybe'
    """

    anchors: tuple = option_field(("lola",), "absolute anchors while the poses are refined (lola, tiepoints): "
                                             "LOLA heights hold the field, and the cameras follow it; tie points "
                                             "are left out by default (they are triangulated with the cameras being "
                                             "corrected)", ("lola", "tiepoints"), metavar="ANCHOR")
    lola: str = option_field("apply", "the DEM's 3-D offset against the dataset's LOLA shots: apply it to the "
                                      "cameras, only report it, or skip the alignment", LOLA_MODES)
    register_iters: int = option_field(300, "steps registering each held-out view to the trained field (0: "
                                            "held-out cameras are left as given)", ge=0)
    observability_rays: int = option_field(512, "rays per camera for the observability (Laplace) estimate", ge=16)
    passes: int = option_field(PASSES, "refinements in a row, each training a fresh field on the cameras the one "
                                       "before refined (each with the whole budget: the time grows with the "
                                       "passes; docs/benchmarks/poses.md)", ge=1)
    suffix: str = option_field("_refined", "added to each image name for its refined camera file "
                                           "(view_000 -> cameras/view_000_refined.json)", check=_suffix_ok)

    def __post_init__(self):
        object.__setattr__(self, "anchors", tuple(self.anchors))
        validate(self, RefineError)


@dataclass
class RefineResult:
    """What :func:`refine_poses` did."""

    #: the content of ``refine_report.json``
    report: dict
    #: the refined camera of every image (standard camera objects)
    cameras: list
    #: where each was written (final paths)
    camera_paths: list
    #: the refined dataset directory (``scene.json`` pointing at the refined cameras)
    dataset_dir: Path
    #: the field trained with the corrections (its ``corrections`` hold the learned values)
    field: object = dataclasses.field(default=None, repr=False)


# ---------------------------------------------------------------------------------------------
# errors against the truth


def truth_errors(camera, true_camera, height_m: float) -> dict:
    """``{"median", "max", "rms"}`` pixel distance between two cameras over a 21 x 21 ground grid
    (:func:`lunar_satnerf.adjust.camera_truth_errors`); NaN where no point projects."""
    from .adjust import camera_truth_errors

    e = camera_truth_errors(camera, true_camera, height_m)
    if not e.size:
        return {"median": math.nan, "max": math.nan, "rms": math.nan}
    return {"median": float(np.median(e)), "max": float(np.max(e)), "rms": float(np.sqrt(np.mean(e * e)))}


# ---------------------------------------------------------------------------------------------
# held-out views


def _entries(ds, trained, indices):
    """A :class:`~lunar_satnerf.raysource.CorrectedRays` over images ``indices`` of ``ds``."""
    from .rays import dataset_rays
    from .raysource import CorrectedRays

    rays = dataset_rays(ds, trained.normalization, indices, intensity_scale=trained.scene.intensity_scale)
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    return CorrectedRays(rays, cams, trained.normalization, trained.corrections, trained.device)


def register_views(trained, ds, indices, iters: int, *, batch_rays: int = 1024) -> dict:
    """Register the views ``indices`` to the trained field: only their corrections move.

    Adam on their slots, ``pose_lr_px`` decaying tenfold over ``iters`` steps, the field frozen
    and rendered as for evaluation. Returns ``{index: mse of its pixels after}`` for the views
    registered (none for ``iters = 0``, nor for fixed cameras).
    """
    corr = trained.corrections
    indices = [i for i in indices if corr.active[i].abs().sum() > 0]
    if iters <= 0 or not indices:
        return {}
    source = _entries(ds, trained, indices)
    net = trained.model
    rows = torch.zeros(len(corr), 1, dtype=torch.float64, device=corr.theta.device)
    rows[indices] = 1.0
    opt = torch.optim.Adam([corr.theta], lr=corr.options.pose_lr_px, betas=(0.9, 0.99))
    gen = torch.Generator(device=trained.device).manual_seed(int(trained.config.seed) + 1)
    was = net.training
    grads = [p.requires_grad for p in net.parameters()]
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    mse = {}
    try:
        for step in range(iters):
            for g in opt.param_groups:
                g["lr"] = corr.options.pose_lr_px * 0.1 ** (step / max(iters - 1, 1))
            idx = torch.randint(0, len(source), (batch_rays,), generator=gen, device=gen.device)
            rays, target = source.batch(idx)
            result = net.render_rays(rays, trained.config.sampling, train=False)
            loss, _ = net.photometric_loss(result, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            corr.theta.grad.mul_(rows)
            opt.step()
        with torch.no_grad():
            for i in indices:
                sel = torch.nonzero(source.image == i).squeeze(-1)[:4096]
                rays, target = source.batch(sel)
                out = net.render_rays(rays, trained.config.sampling, train=False).channels["radiance"]
                mse[i] = float(torch.mean((out - target) ** 2))
    finally:
        for p, g in zip(net.parameters(), grads):
            p.requires_grad_(g)
        net.train(was)
    return mse


# ---------------------------------------------------------------------------------------------
# observability


def _shared(source, idx, cameras, others, frame, height_m: float) -> torch.Tensor:
    """Entries whose ground (the ray at mid-altitude) another camera of ``others`` also sees."""
    o, d = source.local_rays(idx)
    o, d = o.detach().cpu().numpy(), d.detach().cpu().numpy()
    t = (height_m - o[:, 2]) / np.where(np.abs(d[:, 2]) > 1e-12, d[:, 2], -1e-12)
    g = frame.to_body(o + t[:, None] * d)
    seen = np.zeros(len(g), dtype=bool)
    for k in others:
        cam = cameras[k]
        pix = cam.project(g)
        seen |= (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height)
    return torch.as_tensor(seen, device=idx.device)


@torch.no_grad()
def _jacobian(trained, source, idx, j: int, slots) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J (k, p), residuals (k,))``: central differences of the rendered radiance of entries
    ``idx`` in camera ``j``'s ``slots`` (rays that leave the scene at any step are dropped)."""
    net, corr = trained.model, trained.corrections
    renders, masks = [], []
    base = corr.theta[j].clone()
    try:
        for k in [None] + [s for s in slots for _ in (0, 1)]:
            corr.theta[j] = base
            if k is not None:  # each slot twice: +step (odd render), then -step (even render)
                corr.theta[j, k] += FD_STEP * (1 if len(renders) % 2 else -1)
            rays, target, floor = source.rays(idx)
            renders.append(net.render_rays(rays, trained.config.sampling, train=False).channels["radiance"])
            masks.append(floor)
    finally:
        corr.theta[j] = base
    keep = torch.stack(masks).all(0)
    resid = (renders[0] - target)[keep]
    J = torch.stack([(renders[2 * a + 1] - renders[2 * a + 2]) / (2 * FD_STEP) for a in range(len(slots))], -1)
    return J[keep].double(), resid.double()


def observability(trained, ds, groups, rays: int = 512) -> dict:
    """Fuse each camera's learned correction with its prior through the data's information.

    ``groups``: ``{image index: source}`` (a :class:`~lunar_satnerf.raysource.CorrectedRays`
    holding that image's entries). Returns ``{index: entry}`` with ``posterior_sigma_px`` and
    ``prior_sigma_px`` per slot, ``observed`` per slot, ``learned_px`` (before the fusion),
    ``shared_fraction``, ``photometric_rms`` (I/F: the residual the correction leaves) and the
    ``status``; the corrections are replaced by the fused values (module docstring, step 3).
    """
    net, corr = trained.model, trained.corrections
    was = net.training
    net.eval()
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    train = list(trained.scene.train_images)
    frame, height = trained.normalization.frame, float(np.mean(ds.altitude_range))
    gen = torch.Generator().manual_seed(int(trained.config.seed) + 2)
    out = {}
    try:
        for j, source in groups.items():
            slots = [int(k) for k in torch.nonzero(corr.active[j] > 0).squeeze(-1).tolist()]
            if not slots:
                continue
            all_idx = torch.nonzero(source.image == j).squeeze(-1)
            pick = all_idx[torch.randperm(all_idx.numel(), generator=gen)[:rays].to(all_idx.device)]
            shared = _shared(source, pick, cams, [k for k in train if k != j], frame, height)
            rms = _photometric_rms(trained, source, pick)
            out[j] = _fuse(trained, source, pick[shared], j, slots, float(shared.float().mean()) * all_idx.numel())
            out[j]["photometric_rms"] = rms
    finally:
        net.train(was)
    return out


@torch.no_grad()
def _photometric_rms(trained, source, idx) -> float:
    """RMS of rendered minus observed I/F over entries ``idx`` (what the correction leaves)."""
    rays, target = source.batch(idx)
    out = trained.model.render_rays(rays, trained.config.sampling, train=False).channels["radiance"]
    return float(torch.sqrt(torch.mean((out - target) ** 2))) * float(trained.scene.intensity_scale)


def _fuse(trained, source, idx, j: int, slots, n_shared: float) -> dict:
    """The Laplace fusion of camera ``j``'s learned slots with their prior (see :func:`observability`)."""
    corr = trained.corrections
    prior = corr.sigma[j, slots].detach().double().cpu()
    H = torch.zeros(len(slots), len(slots), dtype=torch.float64)
    if idx.numel() >= 8:
        J, resid = _jacobian(trained, source, idx, j, slots)
        if resid.numel() >= 8:
            var = max(float(torch.mean(resid * resid)), 1e-10)
            H = (n_shared / resid.numel()) * (J.T @ J).cpu() / var
    P = torch.diag(1.0 / prior ** 2)
    C = torch.linalg.inv(H + P)
    theta_hat = corr.theta[j, slots].detach().double().cpu()
    fused = C @ H @ theta_hat
    with torch.no_grad():
        corr.theta[j, slots] = fused.to(corr.theta.dtype).to(corr.theta.device)
    post = torch.sqrt(torch.diag(C))
    observed = (post < OBSERVED_SHARE * prior).tolist()
    status = "refined" if all(observed) else ("unobservable" if not any(observed) else "partly observed")
    from .pointing import SLOTS

    names = [SLOTS[corr.kinds[j]][k] for k in slots]
    return {"status": status, "shared_fraction": n_shared / max(int((source.image == j).sum()), 1),
            "posterior_sigma_px": dict(zip(names, post.tolist())), "prior_sigma_px": dict(zip(names, prior.tolist())),
            "observed": dict(zip(names, observed)), "learned_px": dict(zip(names, theta_hat.tolist()))}


# ---------------------------------------------------------------------------------------------
# the absolute datum


def lola_alignment(trained, ds):
    """The 3-D offset of the field's DEM against the dataset's LOLA shots
    (:func:`dem.align.align_to_points`, ``"3d"``), or None without shots on the DEM."""
    from dem import DEMError, read_altimetry
    from dem.align import align_to_points
    from dem.altimetry import AltimetryShots

    if not ds.altimetry:
        return None
    shots = AltimetryShots.concatenate([read_altimetry(p) for p in ds.altimetry])
    dem_ = trained.extract_dem()
    try:
        return align_to_points(dem_, shots.lon, shots.lat, shots.height_m, mode="3d")
    except DEMError as exc:
        log.warning("LOLA alignment: %s", exc)
        return None


def datum_shifted_cameras(trained, cameras, shift_body) -> list:
    """Every camera refined by its learned correction and moved so that the scene moves by
    ``-shift_body`` (body-fixed metres; the DEM's offset from LOLA).

    Pinhole and pushbroom cameras get ``-shift`` added to their position; an image-space
    correction gets the pixel offset ``P(X_c + s) - P(X_c)`` of the scene centre ``X_c`` added to
    its bias (exact for a translation of the ground seen through an affine image map).
    """
    corr = trained.corrections
    s = np.zeros(3) if shift_body is None else np.asarray(shift_body, dtype=np.float64)
    centre = trained.normalization.frame.to_body(trained.normalization.centre)
    out = []
    for j, cam in enumerate(cameras):
        if corr.kinds[j] != "image":
            out.append(corr.corrected_camera(j, cam, position_m=-s))
            continue
        first = corr.corrected_camera(j, cam)
        off = first.project(centre + s) - first.project(centre)
        out.append(corr.corrected_camera(j, cam, image_px=off))
    return out


# ---------------------------------------------------------------------------------------------
# the function


#: the surface model's ``footprint_margin`` while poses are refined (unless overridden): the
#: height field stays on the scene's bounds. Ground beyond them is mostly seen by one view, whose
#: rays the field can then fit wherever the camera points: a 5-px bias on one of four views was
#: left at 2.2 px with the default margin of 0.5, and corrected to 0.28 px with none.
REFINE_FOOTPRINT_MARGIN = 0.0


def _training_overrides(model, overrides) -> dict:
    """``overrides`` with :data:`REFINE_FOOTPRINT_MARGIN` added where the model has that option."""
    from .config import make_config
    from .models.registry import DEFAULT_MODEL

    out = dict(overrides or {})
    if "footprint_margin" not in out and hasattr(make_config(model or DEFAULT_MODEL).options, "footprint_margin"):
        out["footprint_margin"] = REFINE_FOOTPRINT_MARGIN
    return out


def _train(ds, options: RefineOptions, poses, model, quality, seed, iters, max_seconds, progress, overrides):
    from .train import train_field

    log.info("refining the camera pointing of %s through the %s model", ds.root, model or "default")
    trained = train_field(ds.root, model, iters=iters, max_seconds=max_seconds, seed=seed, quality=quality,
                          anchors=options.anchors, poses=poses, progress=progress,
                          **_training_overrides(model, overrides))
    if trained.stop_signal is not None:
        raise Interrupted("interrupted while refining the poses; nothing was written", trained.stop_signal)
    return trained


def _camera_entry(ds, j, trained, info, before, after, path) -> dict:
    corr = trained.corrections
    rec = ds.images[j]
    status = info.get("status", "held-out, not registered" if rec.split != "train" else "no rays")
    if j in corr.fixed:
        status = "datum" if corr.datum.get("image") == rec.name else "fixed"
    entry = {"name": rec.name, "split": rec.split, "kind": corr.kinds[j], "status": status,
             "camera": str(rec.camera), "refined_camera": str(path), "correction": corr.values(j),
             "correction_px": corr.pixels(j), **{k: v for k, v in info.items() if k != "status"}}
    if before is not None:
        entry["truth_error_before_px"], entry["truth_error_after_px"] = before, after
    return entry


def _summary(entries) -> dict:
    out = {}
    for key in ("truth_error_before_px", "truth_error_after_px"):
        vals = [e[key] for e in entries if key in e]
        if vals:
            out[key] = {"median": float(np.median([v["median"] for v in vals])),
                        "max": float(np.max([v["max"] for v in vals]))}
    return out


def _report(ds, step, options, poses, entries, t0) -> dict:
    trained, alignment, applied, held = step.trained, step.alignment, step.applied, step.held
    corr = trained.corrections
    last = trained.history[-1] if trained.history else {}
    lola = None
    if alignment is not None:
        res = alignment.residuals[np.isfinite(alignment.residuals)]
        lola = {**alignment.to_dict(), "applied": applied, "n": int(res.size),
                "residual_median_m": float(np.median(res)) if res.size else None,
                "residual_nmad_m": float(1.4826 * np.median(np.abs(res - np.median(res)))) if res.size else None,
                "shift_m": float(np.linalg.norm(alignment.shift))}
    return json_ready({
        "dataset": str(ds.root), "model": trained.config.model, "quality": trained.config.quality,
        "datum": dict(corr.datum), "lola": lola, "lola_mode": options.lola,
        "common_translation_m": corr.common_translation().tolist(),
        "training": {"iters": trained.step, "seconds": trained.seconds, "psnr": last.get("psnr"),
                     "anchors": list(options.anchors)},
        "registered": {ds.images[i].name: v for i, v in held.items()}, "options": dataclasses.asdict(options) | {"anchors": list(options.anchors)},
        "pose_options": poses.to_dict(), "summary": _summary(entries), "images": entries,
        "seconds_total": time.perf_counter() - t0})


def _write(stage: Path, final: Path, ds, cameras, names) -> list:
    """The refined cameras (read back) and the manifest pointing at them, in ``stage``."""
    from cameras import load_camera, save_camera

    from .adjust import _adjusted_manifest
    from .dataset import write_manifest

    (stage / "cameras").mkdir()
    paths = []
    for cam, name in zip(cameras, names):
        save_camera(cam, stage / "cameras" / name)
        load_camera(stage / "cameras" / name, body=ds.body)
        paths.append(final / "cameras" / name)
    write_manifest(stage, {k: v for k, v in _adjusted_manifest(ds, paths).items() if k not in ("format", "version")})
    return paths


@dataclass
class _Pass:
    """One refinement: the field trained with the corrections, what was done with it, the cameras."""

    trained: object
    held: dict
    info: dict
    alignment: object
    applied: bool
    cameras: list
    seconds: float


def _one_pass(ds, options: RefineOptions, poses, training) -> _Pass:
    """Train with the corrections on ``ds``, register its held-out views, fuse each correction
    with its prior, align to LOLA; the refined camera of every image."""
    t = time.perf_counter()
    trained = _train(ds, options, poses, *training)
    train_idx = list(trained.scene.train_images)
    held = register_views(trained, ds, [i for i in range(len(ds.images)) if i not in train_idx],
                          options.register_iters)
    groups = {}
    for indices in (train_idx, sorted(held)):
        if indices:
            src = _entries(ds, trained, indices)
            groups.update({j: src for j in indices})
    info = observability(trained, ds, groups, options.observability_rays)
    alignment = lola_alignment(trained, ds) if options.lola != "off" else None
    applied = alignment is not None and options.lola == "apply" and alignment.converged
    if alignment is not None and options.lola == "apply" and not alignment.converged:
        log.warning("the DEM's 3-D alignment to the LOLA shots did not converge (shift %s m); it is reported, "
                    "not applied", np.round(alignment.shift, 2).tolist())
    shift = alignment.frame.rotation.T @ alignment.shift if applied else None
    cameras = datum_shifted_cameras(trained, [ds.load_camera(i) for i in range(len(ds.images))], shift)
    return _Pass(trained, held, info, alignment, applied, cameras, time.perf_counter() - t)


def _psnr(step: _Pass) -> float | None:
    """The training PSNR at the end of a pass (dB; None before any record)."""
    hist = step.trained.history
    return None if not hist else hist[-1].get("psnr")


def _pass_summary(k: int, step: _Pass, truths, mid: float) -> dict:
    """What pass ``k`` did: seconds, the LOLA shift and, against the truth, its cameras' errors."""
    errors = [truth_errors(c, t, mid) for c, t in zip(step.cameras, truths) if t is not None]
    out = {"pass": k + 1, "seconds": step.seconds, "iters": step.trained.step, "psnr": _psnr(step),
           "common_translation_m": step.trained.corrections.common_translation().tolist(),
           "lola_shift_m": None if step.alignment is None else float(np.linalg.norm(step.alignment.shift)),
           "lola_applied": step.applied}
    if errors:
        out["truth_error_after_px"] = {"median": float(np.median([e["median"] for e in errors])),
                                       "max": float(np.max([e["max"] for e in errors]))}
    log.info("refinement pass %d of the cameras: %.0f s%s", k + 1, step.seconds,
             "" if not errors else f", median error against the truth {out['truth_error_after_px']['median']:.3f} px")
    return json_ready(out)


def refine_poses(dataset, out_dir, options: RefineOptions | None = None, poses=None, *, model: str | None = None,
                 quality: str | None = None, seed: int = 0, iters: int | None = None,
                 max_seconds: float | None = None, overwrite: bool = False, progress: bool | None = None,
                 overrides: dict | None = None, extra_report: dict | None = None) -> RefineResult:
    """Refine a dataset's camera pointing through the field and write the refined dataset.

    Parameters
    ----------
    dataset:
        A dataset directory (or a loaded :class:`~lunar_satnerf.dataset.Dataset`).
    out_dir:
        The refined dataset's folder (:func:`lunar_satnerf.outputs.new_output`: refused if it
        exists unless ``overwrite`` of an earlier ``refine-poses`` output).
    options:
        :class:`RefineOptions`.
    poses:
        :class:`~lunar_satnerf.pointing.PoseOptions` (default: its defaults).
    model, quality, seed, iters, max_seconds, overrides:
        The training (:func:`lunar_satnerf.train_field`).
    extra_report:
        Entries added to the report (``lunar-dem refine-poses --bundle-adjust`` adds the tie-point
        adjustment's report); ``None`` values are left out.

    Returns
    -------
    :class:`RefineResult`.

    Raises
    ------
    DatasetError, ConfigError, OutputError, RefineError
        Bad input (before training wherever it can be known).
    Interrupted
        Ctrl-C or SIGTERM during training; nothing is written.
    """
    from .dataset import Dataset, load_dataset
    from .outputs import check_out, new_output, unique_names
    from .pointing import PoseOptions

    t0 = time.perf_counter()
    options = options or RefineOptions()
    poses = poses or PoseOptions()
    if not isinstance(options, RefineOptions) or not isinstance(poses, PoseOptions):
        raise ConfigError("refine_poses takes RefineOptions and PoseOptions")
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    if not ds.split_indices("train"):
        raise RefineError(f"{ds.root}: no training image; pose refinement trains on the 'train' split")
    inputs = [ds.root, *ds.altimetry, *(p for r in ds.images for p in (r.image, r.camera, r.true_camera) if p)]
    check_out(out_dir, subcommand="refine-poses", overwrite=overwrite, inputs=inputs)
    names = [f"{n}{options.suffix}.json" for n in unique_names([r.name for r in ds.images], "image")]
    given = [ds.load_camera(i) for i in range(len(ds.images))]
    truths = [ds.load_camera(j, true=True) if rec.true_camera is not None else None for j, rec in enumerate(ds.images)]
    mid = float(np.mean(ds.altitude_range))
    runs = []
    with tempfile.TemporaryDirectory(prefix="lunar-refine-") as tmp:
        current = ds
        for k in range(options.passes):
            step = _one_pass(current, options, poses, (model, quality, seed, iters, max_seconds, progress, overrides))
            runs.append(_pass_summary(k, step, truths, mid))
            if k + 1 < options.passes:  # the next pass trains on this one's cameras
                stage = Path(tmp) / f"pass_{k + 1}"
                stage.mkdir()
                _write(stage, stage, current, step.cameras, names)
                current = load_dataset(stage)
    with new_output(out_dir, subcommand="refine-poses", overwrite=overwrite, inputs=inputs) as o:
        paths = _write(o.stage, o.path, ds, step.cameras, names)
        entries = []
        for j, rec in enumerate(ds.images):
            before = truth_errors(given[j], truths[j], mid) if truths[j] is not None else None
            after = truth_errors(step.cameras[j], truths[j], mid) if truths[j] is not None else None
            entry = _camera_entry(ds, j, step.trained, step.info.get(j, {}), before, after, paths[j])
            entry["total_correction_px"] = truth_errors(step.cameras[j], given[j], mid)
            entries.append(entry)
        report = _report(ds, step, options, poses, entries, t0)
        report["passes"] = runs
        report.update(json_ready({k: v for k, v in (extra_report or {}).items() if v is not None}))
        (o.stage / REPORT_NAME).write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    refined = step.cameras
    s = report["summary"].get("truth_error_after_px")
    log.info("refined %d cameras%s; report in %s", len(refined),
             "" if s is None else f" (median error against the truth {s['median']:.3f} px, max {s['max']:.3f} px)",
             Path(out_dir))
    return RefineResult(report, refined, paths, Path(out_dir).resolve(), step.trained)
