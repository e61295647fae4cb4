"""Where the trainer's rays come from: batches of normalised rays from (image, pixel) entries.

A :class:`RaySource` holds a dataset's training entries (each an image index, a pixel and its
target intensity) and turns a batch of entry indices into a :class:`~lunar_satnerf.render.RayBatch`
and its targets. Two sources:

* :class:`StoredRays` - every entry's normalised ray cast once (float64, then float32, as
  :func:`lunar_satnerf.rays.dataset_rays` does); a batch is a gather. The path without pose
  refinement, as fast as it ever was.
* :class:`CorrectedRays` - every entry keeps its camera geometry in float64 (local ENU metres),
  and each batch applies the learnable corrections of
  :class:`~lunar_satnerf.pointing.PointingCorrections` to it in float64 *before* the
  normalisation (:meth:`~lunar_satnerf.rays.SceneNormalization.normalize_torch`), so the
  gradient of the photometric loss reaches the corrections.

How a correction acts on a stored ray (exactly the corrected camera's ray, not an approximation):

* **pinhole** ``R' = Exp(omega) R``, ``C' = C + dC``: the body-frame direction through a pixel
  is ``R'^T K^-1 p = Exp(-R^T omega) d``, the origin ``C + dC``;
* **pushbroom** ``R'(t) = R_q(t) Exp(b(t) + a(t))`` (``R_q`` the interpolated attitude, ``b`` any
  correction the camera already carries, ``a = a_0 + (t - t_c) a_dot``): with the stored
  ``d_q = R_q(t) v`` (the look vector ``v`` of the pixel's detector sample) the direction is
  ``Exp(R_q(t) (b + a)) d_q``; the origin ``C(t) + dP + (t - t_c) v_P``. The exposure time of a
  row does not depend on the pose, so each row (a *line*) has one ``R_q``, ``b`` and ``t - t_c``;
* **image-space** (RPC and other kinds) ``pix' = pix + t + A (pix - c) / s``: the ray of pixel
  ``p`` is the camera's ray at ``q = L^{-1} (p - k)``, cast again each batch (float64, the
  camera's own :meth:`rays`) at the current ``q``; its derivative in ``q`` (central differences
  of 1e-3 px) carries the gradient: value exact, gradient first order.

Rays that leave the slab or the lateral bounds after a correction are dropped from the batch.

Issue 13 will cast the rays of a batch from image windows; the interface stays "entries in,
rays out" (:meth:`RaySource.batch`).
"""

from __future__ import annotations

import abc

import numpy as np
import torch

from .render import RayBatch

__all__ = ["RaySource", "StoredRays", "CorrectedRays", "RayGate", "rotate", "JACOBIAN_STEP_PX"]

#: central-difference step of an image-space ray's derivative in its pixel, pixels
JACOBIAN_STEP_PX = 1e-3


def rotate(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``Exp(w) v`` for rotation vectors ``w`` and vectors ``v`` ``(..., 3)`` (Rodrigues).

    ``v + A (w x v) + B (w x (w x v))``, ``A = sin t / t``, ``B = (1 - cos t) / t^2``, with
    Taylor coefficients below ``t = 1e-4`` (smooth, and differentiable at ``w = 0``).
    """
    t2 = (w * w).sum(-1, keepdim=True)
    small = t2 < 1e-8
    ts = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    a = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(ts) / ts)
    b = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(ts)) / (ts * ts))
    wv = torch.linalg.cross(w, v, dim=-1)
    return v + a * wv + b * torch.linalg.cross(w, wv, dim=-1)


class RayGate:
    """Per-ray weights of the gradient that reaches the corrections through a batch's rays.

    The rays of a batch pass through :meth:`apply` (values unchanged); ``weights`` ``(B,)``, set
    after the forward pass and before ``backward``, scale each ray's gradient (``None``: all 1).
    The field's own gradients do not pass through the rays, so only the corrections see them.
    """

    def __init__(self):
        self.weights = None

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return _Gate.apply(x, self)


class _Gate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, gate):
        ctx.gate = gate
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        w = ctx.gate.weights
        return (grad if w is None else grad * w.to(grad.dtype).reshape(-1, *([1] * (grad.dim() - 1)))), None


class RaySource(abc.ABC):
    """Training entries and their batches (module docstring).

    Attributes
    ----------
    image:
        ``(N,)`` int64 image index of each entry.
    target:
        ``(N,)`` float32 normalised intensity of each entry.
    sun:
        ``(n_images, 3)`` float32 normalised-frame unit vectors toward the Sun.
    corrections:
        The :class:`~lunar_satnerf.pointing.PointingCorrections` a batch applies, or ``None``.
    """

    corrections = None

    def __len__(self) -> int:
        return int(self.target.shape[0])

    @abc.abstractmethod
    def batch(self, idx: torch.Tensor) -> tuple[RayBatch, torch.Tensor]:
        """The rays (float32, normalised frame) and targets of entries ``idx`` ``(B,)``."""

    def rays_per_image(self, n_images: int) -> torch.Tensor:
        """``(n_images,)`` entries per image."""
        return torch.bincount(self.image, minlength=n_images)


class StoredRays(RaySource):
    """Rays cast once (:class:`~lunar_satnerf.rays.ImageRays`); a batch is a gather."""

    def __init__(self, rays, device=None):
        self.origins, self.dirs, self.near, self.far, self.target, self.image = (
            getattr(rays, k).to(device) for k in ("origins", "dirs", "near", "far", "target", "image"))
        self.sun = rays.sun.to(device)

    def batch(self, idx):
        img = self.image[idx]
        return (RayBatch(self.origins[idx], self.dirs[idx], self.near[idx], self.far[idx], self.sun[img], img),
                self.target[idx])


class CorrectedRays(RaySource):
    """Rays rebuilt each batch from float64 camera geometry and the learnable corrections.

    Parameters
    ----------
    rays:
        The entries (:class:`~lunar_satnerf.rays.ImageRays`: ``pixels``, ``image``, ``target``, ``sun``).
    cameras:
        One camera per dataset image (as the corrections were built from).
    norm:
        The :class:`~lunar_satnerf.rays.SceneNormalization`.
    corrections:
        The :class:`~lunar_satnerf.pointing.PointingCorrections` (shared with other sources).
    """

    def __init__(self, rays, cameras, norm, corrections, device=None):
        self.norm, self.cameras, self.corrections = norm, list(cameras), corrections
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.target = rays.target.to(self.device)
        self.image = rays.image.to(self.device)
        self.sun = rays.sun.to(self.device)
        self.rot = torch.as_tensor(norm.frame.rotation, dtype=torch.float64, device=self.device)
        pix = np.asarray(rays.pixels, dtype=np.float64)
        img = rays.image.numpy()
        n = pix.shape[0]
        o, d = np.zeros((n, 3)), np.zeros((n, 3))
        line = np.zeros(n, dtype=np.int64)
        tables = {"M": [], "b": [], "dt": [], "sign": []}
        for j in np.unique(img):
            sel = np.nonzero(img == j)[0]
            kind = corrections.kinds[j]
            if kind == "image":
                continue
            oj, dj, lj, tab = _line_geometry(self.cameras[j], kind, pix[sel], norm.frame)
            o[sel], d[sel], line[sel] = oj, dj, lj + len(tables["dt"])
            for k in tables:
                tables[k].extend(tab[k])
        f64 = dict(dtype=torch.float64, device=self.device)
        self.pixels = torch.as_tensor(pix, **f64)
        self.o, self.d = torch.as_tensor(o, **f64), torch.as_tensor(d, **f64)
        self.line = torch.as_tensor(line, device=self.device)
        self.M = torch.as_tensor(np.array(tables["M"]).reshape(-1, 3, 3), **f64)
        self.b = torch.as_tensor(np.array(tables["b"]).reshape(-1, 3), **f64)
        self.dt = torch.as_tensor(np.array(tables["dt"], dtype=np.float64), **f64)
        self.sign = torch.as_tensor(np.array(tables["sign"], dtype=np.float64), **f64)
        self.is_image = torch.as_tensor(np.array([k == "image" for k in corrections.kinds]), device=self.device)
        self.any_image = bool(self.is_image[self.image].any())

    def local_rays(self, idx: torch.Tensor, phys: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Corrected local-frame origins and directions ``(B, 3)`` float64 of entries ``idx``
        (``phys``: the corrections in physical units, default the module's current ones)."""
        phys = self.corrections.physical() if phys is None else phys
        if not self.any_image:
            return self._physical(idx, phys)
        img = self.image[idx]
        o = torch.empty(idx.shape[0], 3, dtype=torch.float64, device=self.device)
        d = torch.empty_like(o)
        image_space = self.is_image[img]
        phys_sel = torch.nonzero(~image_space).squeeze(-1)
        if phys_sel.numel():
            o_p, d_p = self._physical(idx[phys_sel], phys)
            o = o.index_put((phys_sel,), o_p)
            d = d.index_put((phys_sel,), d_p)
        for j in torch.unique(img[image_space]).tolist():
            sel = torch.nonzero(img == j).squeeze(-1)
            o_j, d_j = self._image_space(j, idx[sel], phys[j])
            o = o.index_put((sel,), o_j)
            d = d.index_put((sel,), d_j)
        return o, d

    def _physical(self, idx, phys):
        """Pinhole and pushbroom entries: rotate the stored direction, shift the origin."""
        p = phys[self.image[idx]]
        ln = self.line[idx]
        dt = self.dt[ln][:, None]
        a = p[:, 0:3] + dt * p[:, 6:9]
        w = torch.einsum("nij,nj->ni", self.M[ln], self.b[ln] + self.sign[ln][:, None] * a)
        d = rotate(self.d[idx], w)
        shift = (p[:, 3:6] + dt * p[:, 9:12]) @ self.rot.T
        return self.o[idx] + shift, d

    def _image_space(self, j: int, idx, p):
        """Image-space entries of camera ``j``: cast again at ``q = L^-1 (pix - k)``."""
        cam = self.cameras[j]
        c = torch.tensor([cam.width / 2.0, cam.height / 2.0], dtype=torch.float64, device=self.device)
        s = max(cam.width, cam.height) / 2.0
        A = p[2:6].reshape(2, 2)
        L = torch.eye(2, dtype=torch.float64, device=self.device) + A / s
        k = p[0:2] - A @ c / s
        q = torch.linalg.solve(L, (self.pixels[idx] - k).T).T
        q0 = q.detach().cpu().numpy()
        frame = self.norm.frame
        o0, d0 = _cast(cam, frame, q0)
        h = JACOBIAN_STEP_PX
        jac = []
        for axis in range(2):
            step = np.zeros(2)
            step[axis] = h
            op, dp = _cast(cam, frame, q0 + step)
            om, dm = _cast(cam, frame, q0 - step)
            jac.append(np.concatenate([op - om, dp - dm], axis=1) / (2.0 * h))
        J = torch.as_tensor(np.stack(jac, axis=-1), dtype=torch.float64, device=self.device)  # (B, 6, 2)
        delta = torch.einsum("nij,nj->ni", J, q - q.detach())
        f64 = dict(dtype=torch.float64, device=self.device)
        return torch.as_tensor(o0, **f64) + delta[:, 0:3], torch.as_tensor(d0, **f64) + delta[:, 3:6]

    def rays(self, idx, gate: RayGate | None = None) -> tuple[RayBatch, torch.Tensor, torch.Tensor]:
        """The rays of entries ``idx`` with their targets and ``floor`` mask (``(B,)``: the ray
        still sees the ground inside the scene), none dropped; through ``gate`` if given."""
        o, d = self.local_rays(idx)
        o_n, d_n, near, far, _, floor = self.norm.normalize_torch(o, d)
        o_n, d_n = o_n.float(), d_n.float()
        if gate is not None:
            o_n, d_n = gate.apply(o_n), gate.apply(d_n)
        img = self.image[idx]
        rays = RayBatch(o_n, d_n, near.float(), far.float(), self.sun[img], img)
        return rays, self.target[idx], floor

    def batch(self, idx, gate: RayGate | None = None):
        """:meth:`RaySource.batch`; the rays that leave the scene after the correction are dropped
        (the kept rays' order is that of ``idx``), and pass through ``gate`` if given."""
        rays, target, floor = self.rays(idx)
        if not bool(floor.all()):
            keep = torch.nonzero(floor).squeeze(-1)
            rays, target = rays.select(keep), target[keep]
        if gate is not None:
            rays = RayBatch(gate.apply(rays.origins), gate.apply(rays.dirs), rays.near, rays.far, rays.sun, rays.image)
        return rays, target


def _cast(camera, frame, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame origins and unit directions (float64) of ``camera``'s pixels ``(n, 2)``."""
    o, d = camera.rays(pix)
    return frame.to_local(o), frame.dirs_to_local(d)


def _line_geometry(camera, kind: str, pix: np.ndarray, frame):
    """Stored origins, uncorrected-attitude directions and line tables of one camera's pixels.

    Returns ``(o, d, line, tables)``: ``line`` indexes the camera's own lines (0-based) and
    ``tables`` holds per line ``M`` (sensor to local frame, 3 x 3), ``b`` (the correction the
    camera carries, sensor frame), ``dt`` (s from the centre time) and ``sign`` (the sense of
    the attitude slots: -1 for a pinhole's world-to-camera ``omega``, +1 for a pushbroom).
    """
    from cameras.rotations import axis_angle_to_matrix

    o, d = _cast(camera, frame, pix)
    rot = frame.rotation
    if kind == "pinhole":
        line = np.zeros(pix.shape[0], dtype=np.int64)
        return o, d, line, {"M": [rot @ camera.R.T], "b": [np.zeros(3)], "dt": [0.0], "sign": [-1.0]}
    rows, line = np.unique(pix[:, 1], return_inverse=True)
    t = camera.line_time(rows)
    dt = t - camera.center_time
    corr = camera.correction
    b = np.asarray(corr.attitude_offset)[None, :] + dt[:, None] * np.asarray(corr.attitude_drift)[None, :]
    r_q = camera.attitude(t) @ np.swapaxes(axis_angle_to_matrix(b), -1, -2)  # R(t) Exp(-b)
    M = rot[None] @ r_q
    w = np.einsum("nij,nj->ni", M, b)[line]
    d_q = rotate(torch.as_tensor(d), torch.as_tensor(-w)).numpy()
    return o, d_q, line, {"M": list(M), "b": list(b), "dt": list(dt), "sign": [1.0] * len(rows)}
