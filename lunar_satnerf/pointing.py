"""Learnable camera corrections: the parameters that render-and-compare pose refinement moves.

Per camera a small vector of the kinds :mod:`cameras.corrections` applies after bundle
adjustment, held as a learnable float64 tensor:

* pinhole (:class:`~cameras.corrections.PinholeCorrection`): a rotation ``omega`` in the camera
  frame and a centre shift ``dC`` (body-fixed), ``R' = Exp(omega) R``, ``C' = C + dC``;
* pushbroom (:class:`~cameras.corrections.PushbroomPoseCorrection`): attitude angles ``a``
  (roll, pitch, yaw about the sensor axes, sensor side) and a position offset ``dP``, and with
  ``drift`` their rates, ``R'(t) = R(t) Exp(a + (t - t_c) a_dot)``, ``C'(t) = C(t) + dP + (t - t_c) v``;
* anything else (RPC: :class:`~cameras.corrections.RPCCorrection`; other kinds:
  :class:`~cameras.corrections.ImageAffineCorrection`): an image-space bias ``t`` and, with
  ``affine``, the matrix ``A`` of ``pix' = pix + t + A (pix - c) / s``.

**Units.** The learnable values are in *pixels of image motion*: an attitude unit is one
instantaneous field of view (IFOV, radians per pixel at the boresight), a position unit one
ground sample distance of that camera (its range to the scene centre times its IFOV), a rate
unit the same over the image's half time span, an image-space unit one pixel. Adam's step is
then comparable across cameras and kinds, and the priors are stated in pixels.

Layout: a ``(n_images, 12)`` tensor; pinhole uses slots ``omega 0:3, dC 3:6``, pushbroom
``a 0:3, dP 3:6, a_dot 6:9, v 9:12``, image-space ``t 0:2, A 2:6``; a mask zeroes the slots a
camera does not use, the options turn off, or a fixed camera (the datum) holds.

**Prior.** ``theta_k ~ N(0, sigma_k^2)`` with ``sigma`` the a-priori pointing sigma
(``pointing_sigma_px``) and position sigma (``position_sigma_gsd``). In training it enters as
the MAP term ``(mse / n_j) sum_k (theta_k / sigma_k)^2`` per camera ``j`` with ``n_j`` training
rays (:meth:`PointingCorrections.prior_loss`); after training the learned values are fused with
the prior through the Laplace information of the data (:func:`lunar_satnerf.refine.observability`).

>>> import torch
>>> opts = PoseOptions(position=False)
>>> opts.pointing_sigma_px, opts.datum
(20.0, 'auto')
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from cameras.options import option_field, validate

from .errors import ConfigError

__all__ = ["PoseOptions", "PointingCorrections", "build_corrections", "resolve_datum", "camera_kind", "SLOTS", "KINDS",
           "DATUMS"]

#: the correction kinds: physical pinhole / pushbroom models, or an image-space bias
KINDS = ("pinhole", "pushbroom", "image")
#: parameter names of each kind, slot by slot (``None``: an unused slot)
SLOTS = {
    "pinhole": ("omega_x", "omega_y", "omega_z", "dC_x", "dC_y", "dC_z") + (None,) * 6,
    "pushbroom": ("roll", "pitch", "yaw", "dP_x", "dP_y", "dP_z", "roll_rate", "pitch_rate", "yaw_rate",
                  "vP_x", "vP_y", "vP_z"),
    "image": ("t_col", "t_row", "a_cc", "a_cr", "a_rc", "a_rr") + (None,) * 6,
}
#: what holds the scene while the corrections move: ``auto`` (``lola`` where the model anchors on
#: LOLA shots, else ``mean``; with ``fix`` given and no LOLA, the fixed cameras hold it,
#: ``fixed``), ``lola`` (the model's LOLA height anchors hold the field, and the cameras follow it:
#: no gauge of their own, so LOLA corrects an error common to all cameras; over gentle terrain the
#: field and the cameras can drift together, docs/benchmarks/poses.md: ``polar`` 3.50 px given,
#: 4.85 after, where ``mean`` gave 1.75), ``mean`` (the corrections never translate the scene
#: as a whole: :meth:`PointingCorrections.remove_common_translation` after every step),
#: ``median`` (the same with the corrections' geometric median instead of their mean: one camera
#: far off does not move the others by its share), ``first``
#: (the first training image's camera stays as given), ``image:NAME``, ``none`` (the priors
#: alone); the DEM's offset against LOLA is solved after training (:mod:`lunar_satnerf.refine`)
DATUMS = ("auto", "lola", "mean", "median", "first", "none")
N_SLOTS = 12
#: Weiszfeld steps of the ``median`` datum's geometric median (from the least-squares start)
MEDIAN_ITERS = 20
#: the residual image motion (px) below which a camera's Weiszfeld weight stops growing
MEDIAN_FLOOR_PX = 1e-3


def _datum_ok(v) -> str | None:
    if v in DATUMS or (isinstance(v, str) and v.startswith("image:") and len(v) > 6):
        return None
    return f"one of {', '.join(DATUMS)} or image:NAME"


@dataclass(frozen=True)
class PoseOptions:
    """How the trainer refines camera pointing (``train_field(poses=...)``); saved in checkpoints.

    >>> PoseOptions(pointing_sigma_px=-1)
    Traceback (most recent call last):
    ...
    lunar_satnerf.errors.ConfigError: option 'pointing_sigma_px' must be > 0, got -1
    """

    position: bool = option_field(False, "also learn position offsets (pinhole centre, pushbroom position); from "
                                         "orbit a position offset moves the image as an attitude change does, but "
                                         "for the parallax of the relief (relief / range)")
    drift: bool = option_field(False, "pushbroom: also learn linear drifts of attitude and position over the image")
    affine: bool = option_field(False, "RPC and other image-space corrections: a full affine map, not a translation")
    pointing_sigma_px: float = option_field(20.0, "a-priori pointing sigma, pixels of image motion", gt=0)
    position_sigma_gsd: float = option_field(10.0, "a-priori position sigma, ground sample distances", gt=0)
    pose_lr_px: float = option_field(0.05, "Adam step of the corrections at the peak learning rate, pixels per "
                                           "step (it follows the field's schedule)", gt=0)
    pose_start: float = option_field(0.02, "share of the budget before the corrections start to move (the field "
                                           "first takes a coarse shape)", ge=0, lt=1)
    pose_warmup: float = option_field(0.15, "share of the budget during which the model is held at the start of "
                                            "its coarse-to-fine schedules (coarse levels, soft shadows) while the "
                                            "corrections move", ge=0, lt=1)
    datum: str = option_field("auto", "what holds the scene while the corrections move: the LOLA anchors of the "
                                      "model (lola), no net translation of the scene by the corrections (mean), "
                                      "nor by their geometric median (median), the first training image's camera "
                                      "(first), an image's (image:NAME) or the priors alone (none); auto: lola where "
                                      "the model anchors on LOLA, else the --fix cameras where given, else mean",
                              check=_datum_ok)
    fix: tuple = option_field((), "hold this image's camera as it is (an image name; repeatable)", metavar="IMAGE")
    pose_rays: str = option_field("lit", "which rays move the corrections: lit (the field sees the ground sunlit "
                                         "and fits the pixel within 3 robust sigmas: mispredicted shadow edges under "
                                         "a low Sun do not drag the pointing; on polar, 8 views, 3 px bias: 1.59 px "
                                         "left against 3.22 with all, on large 0.50 against 0.51), or all",
                                  ("all", "lit"))

    def __post_init__(self):
        fix = (self.fix,) if isinstance(self.fix, str) else tuple(str(f) for f in self.fix)
        object.__setattr__(self, "fix", fix)
        validate(self, ConfigError)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "PoseOptions":
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    def model_progress(self, p: float) -> float:
        """The progress the model's own schedules see at training progress ``p``: 0 during the
        warm-up, then the remaining budget stretched onto [0, 1]."""
        w = self.pose_warmup
        return 0.0 if p <= w else min((p - w) / (1.0 - w), 1.0)


def camera_kind(camera) -> str:
    """``pinhole``, ``pushbroom`` or ``image`` (every other camera: an image-space correction)."""
    k = getattr(camera, "kind", None)
    return k if k in ("pinhole", "pushbroom") else "image"


def _scene_range(camera, centre_body: np.ndarray) -> float:
    """Distance (m) from the camera to the scene centre (its ray origin at the image centre)."""
    o, _ = camera.rays(np.array([camera.width / 2.0, camera.height / 2.0]))
    r = float(np.linalg.norm(np.asarray(centre_body) - o))
    return r if math.isfinite(r) and r > 0 else 1.0


def prior_sigmas(camera, kind: str, opts: PoseOptions, centre_body) -> np.ndarray:
    """A-priori sigma of each slot ``(12,)`` in physical units: the pointing sigma as an angle
    (``pointing_sigma_px`` IFOVs) on each attitude axis, the position sigma in metres
    (``position_sigma_gsd`` of this camera's GSD), the rates' over the half time span; pixels
    for image-space slots."""
    s = np.full(N_SLOTS, float(opts.pointing_sigma_px))
    if kind == "image":
        return s
    ifov = 1.0 / float(camera.K[0, 0]) if kind == "pinhole" else float(camera.ifov_rad)
    gsd = ifov * _scene_range(camera, centre_body)
    s[0:3] = opts.pointing_sigma_px * ifov
    s[3:6] = opts.position_sigma_gsd * gsd
    s[6:12] = np.inf
    if kind == "pushbroom":
        t0, t1 = camera.time_span
        half = max(abs(t1 - t0) / 2.0, 1e-300)
        s[6:9], s[9:12] = s[0:3] / half, s[3:6] / half
    return s


def _full_model(camera, kind: str):
    """The :mod:`cameras.corrections` model with every slot, and each slot's parameter index."""
    from cameras.corrections import ImageAffineCorrection, PinholeCorrection, PushbroomPoseCorrection

    if kind == "pinhole":
        return PinholeCorrection(camera), [0, 1, 2, 3, 4, 5] + [None] * 6
    if kind == "pushbroom":
        return PushbroomPoseCorrection(camera, drift=True), [3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]
    return ImageAffineCorrection(camera, affine=True), [0, 1, 2, 3, 4, 5] + [None] * 6


def slot_units(camera, kind: str, sigmas: np.ndarray, height_m: float, n: int = 9) -> np.ndarray:
    """Physical size of one learnable unit per slot ``(12,)``: what moves the image by one pixel.

    ``1 / max_g |d pix / d p_k|`` over an ``n x n`` grid of ground points ``g`` the camera sees at
    ``height_m`` (the analytic Jacobians of :mod:`cameras.corrections`), capped at the slot's
    prior sigma (a slot that hardly moves the image gets one sigma per unit). Unused slots: 1.
    """
    from cameras.triangulation import intersect_surface

    model, where = _full_model(camera, kind)
    u = (np.arange(n) + 0.5) / n
    cc, rr = np.meshgrid(u * camera.width, u * camera.height)
    o, d = camera.rays(np.stack([cc.ravel(), rr.ravel()], -1))
    g = intersect_surface(o, d, camera.body, height_m)
    g = g[np.all(np.isfinite(g), axis=1)]
    _, jp, _ = model.linearize(model.zeros(), g)
    motion = np.nanmax(np.linalg.norm(jp, axis=1), axis=0)  # pixels per parameter unit
    units = np.ones(N_SLOTS)
    for k, i in enumerate(where):
        if i is not None:
            m = motion[i]
            units[k] = min(1.0 / m if m > 0 else np.inf, sigmas[k])
    return np.where(np.isfinite(units) & (units > 0), units, 1.0)


def _centre_jacobians(camera, kind: str, centre_body, units: np.ndarray):
    """``(G (2, 12), J (2, 3))`` at the scene centre: the image motion (px) per unit of each slot
    and per metre of ground translation (NaN-free; zeros where the camera does not see it)."""
    model, where = _full_model(camera, kind)
    _, jp, jx = model.linearize(model.zeros(), np.asarray(centre_body, dtype=np.float64)[None])
    G = np.zeros((2, N_SLOTS))
    for k, i in enumerate(where):
        if i is not None:
            G[:, k] = jp[0, :, i] * units[k]
    return np.nan_to_num(G), np.nan_to_num(jx[0])


def _mask(kind: str, opts: PoseOptions) -> np.ndarray:
    m = np.zeros(N_SLOTS)
    if kind == "image":
        m[0:2] = 1.0
        if opts.affine:
            m[2:6] = 1.0
        return m
    m[0:3] = 1.0
    if opts.position:
        m[3:6] = 1.0
    if kind == "pushbroom" and opts.drift:
        m[6:9] = 1.0
        if opts.position:
            m[9:12] = 1.0
    return m


class PointingCorrections(nn.Module):
    """The learnable corrections of a dataset's cameras (module docstring).

    Parameters
    ----------
    cameras:
        One camera per dataset image.
    options:
        :class:`PoseOptions`.
    centre_body:
        ``(3,)`` body-fixed scene centre (metres): sets each camera's ground sample distance.
    fixed:
        Indices of cameras held as given (the datum, ``options.fix``, images without rays).
    names:
        Image names (for reports).

    ``theta`` ``(n, 12)`` float64 is the only parameter; :meth:`physical` gives the corrections in
    physical units (radians, metres, per second; pixels for image-space slots).
    """

    def __init__(self, cameras, options: PoseOptions, centre_body, height_m: float, fixed=(), names=None):
        super().__init__()
        self.options = options
        self.kinds = tuple(camera_kind(c) for c in cameras)
        self.names = tuple(names) if names is not None else tuple(f"image {i}" for i in range(len(cameras)))
        n = len(cameras)
        phys_sigma = np.ones((n, N_SLOTS))
        units = np.ones((n, N_SLOTS))
        mask = np.zeros((n, N_SLOTS))
        motion = np.zeros((n, 2, N_SLOTS))
        ground = np.zeros((n, 2, 3))
        for j, (cam, kind) in enumerate(zip(cameras, self.kinds)):
            phys_sigma[j] = prior_sigmas(cam, kind, options, centre_body)
            units[j] = slot_units(cam, kind, phys_sigma[j], height_m)
            mask[j] = _mask(kind, options)
            motion[j], ground[j] = _centre_jacobians(cam, kind, centre_body, units[j])
        self.fixed = tuple(sorted({int(i) for i in fixed}))
        for i in self.fixed:
            mask[i] = 0.0
        self.theta = nn.Parameter(torch.zeros(n, N_SLOTS, dtype=torch.float64))
        self.register_buffer("units", torch.as_tensor(units, dtype=torch.float64))
        self.register_buffer("active", torch.as_tensor(mask, dtype=torch.float64))
        sigma = np.where(np.isfinite(phys_sigma), phys_sigma / units, 1.0)
        self.register_buffer("sigma", torch.as_tensor(sigma, dtype=torch.float64))
        # image motion at the scene centre per unit of each slot, and per metre of ground translation
        self.register_buffer("motion", torch.as_tensor(np.nan_to_num(motion), dtype=torch.float64))
        self.register_buffer("ground", torch.as_tensor(np.nan_to_num(ground), dtype=torch.float64))
        #: the cameras the ``mean`` datum is taken over (set by :func:`build_corrections`: the
        #: training images; held-out views are registered to the trained field afterwards)
        self.register_buffer("in_gauge", torch.ones(n, dtype=torch.bool))
        #: what holds the scene: ``{"mode": "lola" | "mean" | "median" | "image" | "fixed" | "none", "image": name or None}``
        self.datum = {"mode": "none", "image": None}
        self._gauge = None

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def effective(self) -> torch.Tensor:
        """``(n, 12)`` the learnable values with inactive slots zeroed (pixel units)."""
        return self.theta * self.active

    def physical(self) -> torch.Tensor:
        """``(n, 12)`` corrections in physical units (differentiable)."""
        return self.effective() * self.units

    def prior_loss(self, mse: float, rays_per_camera: torch.Tensor) -> torch.Tensor:
        """The MAP prior term ``sum_j (mse / n_j) sum_k (theta_jk / sigma_jk)^2``.

        ``mse`` estimates the photometric noise variance (the loss is a mean over rays, so a
        camera's prior counts as ``1 / n_j`` of its ``n_j`` rays' squared residuals).
        """
        z = self.effective() / self.sigma
        per = (z * z).sum(-1)
        w = float(mse) / rays_per_camera.clamp_min(1.0).to(per.dtype)
        return (w * per).sum()

    @torch.no_grad()
    def common_translation(self, theta: torch.Tensor | None = None, robust: bool | None = None) -> torch.Tensor:
        """``(3,)`` body-fixed metres: the ground translation ``T`` that best explains the
        corrections' image motion at the scene centre over the cameras of the gauge (``G_j``:
        image motion per unit, ``J_j``: per metre of ground): ``argmin_T sum_j |G_j theta_j - J_j T|^2``
        or, ``robust`` (default: the ``median`` datum), ``argmin_T sum_j |G_j theta_j - J_j T|``,
        the geometric median, by Weiszfeld's re-weighting (:data:`MEDIAN_ITERS` steps from the
        least-squares start, each camera's weight ``1 / max(|r_j|, MEDIAN_FLOOR_PX)``). One camera
        far off among true ones then leaves the translation at theirs, where the mean moves by
        its share."""
        th = self.effective() if theta is None else theta * self.active
        use = self._gauge_cameras()
        m = torch.einsum("nik,nk->ni", self.motion, th)[use]
        J = self.ground[use]
        T = self._gauge_solve()[0] @ torch.einsum("nia,ni->a", J, m)
        if not (self.datum["mode"] == "median" if robust is None else robust) or m.shape[0] < 3:
            return T
        for _ in range(MEDIAN_ITERS):
            r = torch.linalg.vector_norm(m - torch.einsum("nia,a->ni", J, T), dim=-1)
            w = 1.0 / r.clamp_min(MEDIAN_FLOOR_PX)
            A = torch.einsum("n,nia,nib->ab", w, J, J)
            T = torch.linalg.pinv(A, rtol=1e-10) @ torch.einsum("n,nia,ni->a", w, J, m)
        return T

    @torch.no_grad()
    def remove_common_translation(self) -> torch.Tensor:
        """The ``mean`` and ``median`` datums: subtract from every camera of the gauge the
        least-norm correction that moves its image as the common translation
        :meth:`common_translation` does, so that the corrections together never translate the
        scene. Returns the translation removed (m)."""
        T = self.common_translation()
        self.theta -= torch.einsum("nka,a->nk", self._gauge_solve()[1], T)
        return T

    def _gauge_solve(self):
        """``(A^+ (3, 3), K (n, 12, 3))``: the pseudo-inverse of ``sum_j J_j^T J_j`` and each gauge
        camera's least-norm slot change per metre of translation, ``pinv(G_j) J_j`` (zero rows
        elsewhere); computed once (the Jacobians and masks are fixed)."""
        if getattr(self, "_gauge", None) is None or self._gauge[0].device != self.theta.device:
            use = self._gauge_cameras()
            A = torch.einsum("nia,nib->ab", self.ground[use], self.ground[use])
            K = torch.zeros(len(self), N_SLOTS, 3, dtype=torch.float64, device=self.theta.device)
            for j in torch.nonzero(use).squeeze(-1).tolist():
                act = self.active[j] > 0
                K[j, act] = torch.linalg.pinv(self.motion[j][:, act]) @ self.ground[j]
            self._gauge = (torch.linalg.pinv(A, rtol=1e-10), K)
        return self._gauge

    def _gauge_cameras(self) -> torch.Tensor:
        return (self.active.abs().sum(-1) > 0) & self.in_gauge

    @staticmethod
    def ray_weights(result, target: torch.Tensor) -> torch.Tensor:
        """``(R,)`` weights of each ray's gradient to the corrections for ``pose_rays = "lit"``: the
        rendered sun visibility (1 where a model has none) times a Cauchy weight
        ``1 / (1 + (r / c)^2)`` of the photometric residual ``r``, ``c = 3 * 1.4826 MAD(r)``."""
        with torch.no_grad():
            r = (result.channels["radiance"] - target).double()
            c = 3.0 * 1.4826 * torch.median(torch.abs(r - torch.median(r))).clamp_min(1e-6)
            w = 1.0 / (1.0 + (r / c) ** 2)
            vis = result.channels.get("visibility")
            return w if vis is None else w * vis.double().clamp(0.0, 1.0)

    def param_group(self, lr: float) -> dict:
        """The optimiser group: Adam's step ``pose_lr_px`` pixels at the field's peak ``lr``."""
        scale = self.options.pose_lr_px / lr
        return {"params": [self.theta], "lr": lr * scale, "lr_scale": scale, "name": "pose_corrections"}

    def values(self, j: int) -> dict:
        """``{name: value}`` of camera ``j``'s active slots, physical units."""
        phys = self.physical().detach().cpu().numpy()[j]
        act = self.active.cpu().numpy()[j]
        return {name: float(phys[k]) for k, name in enumerate(SLOTS[self.kinds[j]]) if name and act[k]}

    def pixels(self, j: int) -> dict:
        """``{name: value}`` of camera ``j``'s active slots in pixel units."""
        eff = self.effective().detach().cpu().numpy()[j]
        act = self.active.cpu().numpy()[j]
        return {name: float(eff[k]) for k, name in enumerate(SLOTS[self.kinds[j]]) if name and act[k]}

    def correction(self, j: int, camera, position_m=None, image_px=None):
        """``(Correction, params)``: camera ``j``'s learned values as a :mod:`cameras.corrections`
        model of ``camera`` (the camera trained with) and its parameter vector.

        ``position_m`` ``(3,)`` body-fixed metres is added to a physical camera's position and
        ``image_px`` ``(2,)`` to an image-space bias (a datum shift,
        :func:`lunar_satnerf.refine.datum_shifted_cameras`).
        """
        from cameras.corrections import ImageAffineCorrection, PinholeCorrection, PushbroomPoseCorrection, RPCCorrection

        phys = self.physical().detach().cpu().numpy()[j].copy()
        kind = self.kinds[j]
        if position_m is not None and kind != "image":
            phys[3:6] += np.asarray(position_m, dtype=np.float64)
        if image_px is not None and kind == "image":
            phys[0:2] += np.asarray(image_px, dtype=np.float64)
        if kind == "pinhole":
            return PinholeCorrection(camera), phys[0:6]
        if kind == "pushbroom":
            drift = bool(np.any(phys[6:12]))
            corr = PushbroomPoseCorrection(camera, drift=drift)
            p = np.concatenate([phys[3:6], phys[0:3]] + ([phys[9:12], phys[6:9]] if drift else []))
            return corr, p
        affine = bool(np.any(phys[2:6]))
        cls = RPCCorrection if getattr(camera, "kind", None) == "rpc" else ImageAffineCorrection
        corr = cls(camera, affine=affine)
        return corr, phys[0:6] if affine else phys[0:2]

    def corrected_camera(self, j: int, camera, position_m=None, image_px=None):
        """Camera ``j`` with its correction applied: a standard camera (``save_camera``-able)."""
        corr, p = self.correction(j, camera, position_m, image_px)
        return corr.corrected(p)

    def options_dict(self) -> dict:
        return {"options": self.options.to_dict(), "fixed": list(self.fixed), "kinds": list(self.kinds),
                "names": list(self.names), "datum": dict(self.datum)}


def resolve_datum(options: PoseOptions, names, train_images, lola_used: bool = False) -> tuple[dict, list]:
    """``({"mode", "image"}, fixed indices)``: what holds the scene while the corrections move,
    and which cameras stay as given (the datum image and ``options.fix``). ``lola_used``: the
    model anchors on LOLA shots (``auto`` then means ``lola``; ``lola`` without them is refused)."""
    names = list(names)
    mode = options.datum
    if mode == "auto":  # cameras held as given (--fix) already hold the scene: no gauge of the others
        mode = "lola" if lola_used else ("fixed" if options.fix else "mean")
    if mode == "lola" and not lola_used:
        raise ConfigError("--datum lola: the model does not anchor on LOLA shots here (the dataset has none, or "
                          "its anchors leave lola out); use --datum mean, or give the dataset altimetry")
    fixed = []
    datum = {"mode": mode, "image": None}
    if mode == "first" or mode.startswith("image:"):
        name = names[int(train_images[0])] if mode == "first" else mode[6:]
        if name not in names:
            raise ConfigError(f"--datum {mode}: no such image; the dataset's images are {', '.join(names)}")
        datum = {"mode": "image", "image": name}
        fixed.append(names.index(name))
    for f in options.fix:
        if f not in names:
            raise ConfigError(f"--fix {f!r}: no such image; the dataset's images are {', '.join(names)}")
        fixed.append(names.index(f))
    return datum, sorted(set(fixed))


def build_corrections(dataset, cameras, options: PoseOptions, norm, train_images, *, lola_used: bool = False,
                      saved: dict | None = None) -> PointingCorrections:
    """The :class:`PointingCorrections` of a dataset's cameras, with the datum resolved
    (:func:`resolve_datum`); ``saved`` (a checkpoint's ``poses`` entry) restores learned values."""
    names = [r.name for r in dataset.images]
    datum, fixed = resolve_datum(options, names, train_images, lola_used)
    if saved is not None:
        datum, fixed = dict(saved.get("datum") or datum), list(saved["fixed"])
    centre = norm.frame.to_body(norm.centre)
    corr = PointingCorrections(cameras, options, centre, 0.5 * sum(norm.altitude), fixed, names)
    corr.datum = datum
    corr.in_gauge.zero_()
    corr.in_gauge[list(train_images)] = True
    corr._gauge = None
    if saved is not None:
        if list(saved["kinds"]) != list(corr.kinds):
            raise ConfigError("the checkpoint's pose corrections are for other camera kinds "
                              f"({saved['kinds']}, not {list(corr.kinds)}); train without resuming")
        corr.load_state_dict(saved["state"])
    return corr
