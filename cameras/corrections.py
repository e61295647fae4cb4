"""Correction models for bundle adjustment: a small parameter vector per camera.

A :class:`Correction` wraps one camera and maps a parameter vector ``p`` (zeros: the camera
as given) to a corrected camera of a standard kind, so the result can be written with
:func:`cameras.save_camera` and read by anything that reads camera files. It also gives the
bundle adjustment the projection and both Jacobians, ``d pix / d p`` and ``d pix / d X``.

The models, one per camera kind (:func:`default_correction` picks them):

* :class:`PinholeCorrection` - a rotation ``omega`` (axis-angle, radians, in the camera frame)
  and a shift ``dC`` of the centre (metres, body-fixed), optionally a relative focal-length
  change ``s``:

  .. math:: x_c = \\mathrm{Exp}(\\omega)\\, R\\, (X - C - dC), \\qquad f' = (1 + s) f

* :class:`PushbroomPoseCorrection` - position and attitude offsets, optionally their linear
  drifts in time, the terms ASP's ``bundle_adjust`` and the USGS CSM line-scan model adjust;
  applied through :meth:`PushbroomCamera.with_correction`.
* :class:`RPCCorrection` - an image-space affine correction after Grodecki & Dial (2003),
  *Block adjustment of high-resolution satellite images described by rational polynomials*,
  PE&RS 69(1): ``pix' = pix + t + A (pix - c) / s`` with ``c`` the image centre and ``s`` half
  the larger image side, so every parameter is in pixels (``t`` alone by default; ``A`` with
  ``affine=True``). The corrected camera is again an RPC: exact re-parametrisation of the
  offsets and scales where possible, a refit (:func:`cameras.fit_rpc`) where not.
* :class:`ImageAffineCorrection` - the same image-space affine model for any camera, giving an
  :class:`ImageAffineCamera`.

Each parameter has an optional prior standard deviation (``sigmas``, in the parameter's own
units); the bundle adjustment adds ``(p_k / sigma_k)^2`` to its cost, the "stated pointing /
position uncertainty" that keeps a block from drifting.
"""

from __future__ import annotations

import abc
import math

import numpy as np

from ._checks import as_pixels, as_points
from .base import Camera
from .errors import CameraError, ShapeError
from .rotations import axis_angle_to_matrix
from .triangulation import camera_point_jacobian

__all__ = [
    "Correction",
    "PinholeCorrection",
    "PushbroomPoseCorrection",
    "RPCCorrection",
    "ImageAffineCorrection",
    "ImageAffineCamera",
    "default_correction",
    "left_jacobian_so3",
]


def _skew(v: np.ndarray) -> np.ndarray:
    """``[v]_x`` ``(..., 3, 3)``: ``[v]_x w = v x w``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(v.shape[:-1] + (3, 3))


def left_jacobian_so3(omega) -> np.ndarray:
    """Left Jacobian of SO(3), ``(..., 3, 3)`` for rotation vectors ``(..., 3)``.

    ``Exp(omega + d) ~ Exp(J_l d) Exp(omega)`` with
    ``J_l = I + (1 - cos t) / t^2 [w]_x + (t - sin t) / t^3 [w]_x^2``, ``t = |omega|``, and
    Taylor coefficients for small ``t`` (Barfoot, *State Estimation for Robotics*, eq. 7.77).
    The right Jacobian is ``J_l(-omega)``.
    """
    w = np.asarray(omega, dtype=np.float64)
    t2 = np.sum(w * w, axis=-1)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    k = _skew(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _as_sigmas(sigmas, n: int, name: str):
    if sigmas is None:
        return np.full(n, np.nan)
    arr = np.asarray(sigmas, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,):
        raise ShapeError(f"{name} needs {n} prior sigmas (one per parameter), got shape {arr.shape}")
    if np.any(arr[np.isfinite(arr)] <= 0):
        raise CameraError(f"{name} prior sigmas must be positive (NaN: use the default), got {arr.tolist()}")
    return arr


class Correction(abc.ABC):
    """A parametrised correction of one camera (see the module docstring).

    Attributes
    ----------
    camera : Camera
        The camera as given (parameters all zero).
    names : tuple of str
        One name per parameter, e.g. ``("omega_x", ..., "dC_z")``.
    units : tuple of str
        The unit of each parameter.
    sigmas : (P,) float
        Prior standard deviation of each parameter in its unit; NaN where the bundle adjustment
        should use its default (``prior_sigma_px`` of image motion).
    """

    kind: str = "correction"
    names: tuple = ()
    units: tuple = ()

    def __init__(self, camera: Camera, sigmas=None):
        if not isinstance(camera, Camera):
            raise CameraError(f"a correction needs a Camera, got {type(camera).__name__}")
        self.camera = camera
        self.sigmas = _as_sigmas(sigmas, len(self.names), type(self).__name__)

    @property
    def n_params(self) -> int:
        """Number of parameters ``P``."""
        return len(self.names)

    def zeros(self) -> np.ndarray:
        """The parameters of the uncorrected camera."""
        return np.zeros(self.n_params)

    def _check_params(self, params) -> np.ndarray:
        p = np.asarray(params, dtype=np.float64)
        if p.shape != (self.n_params,):
            raise ShapeError(f"{type(self).__name__} takes {self.n_params} parameters {self.names}, got shape {p.shape}")
        return p

    @abc.abstractmethod
    def corrected(self, params) -> Camera:
        """The corrected camera for parameters ``params`` ``(P,)``: a standard camera object."""

    def _camera_at(self, params) -> Camera:
        """:meth:`corrected`, remembering the last one: an iteration projects and linearises at
        the same parameters, and building a camera (a pushbroom's tables) is not free."""
        key = np.asarray(params, dtype=np.float64).tobytes()
        cache = getattr(self, "_last", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        cam = self.corrected(params)
        self._last = (key, cam)
        return cam

    @abc.abstractmethod
    def fd_steps(self, params) -> np.ndarray:
        """Finite-difference step of each parameter, ``(P,)``, in its unit."""

    def project(self, params, xyz) -> np.ndarray:
        """Pixels ``(n, 2)`` of body-fixed points ``(n, 3)`` through the corrected camera.

        The last result is remembered (the adjustment evaluates a step, then linearises at the
        same parameters and points); a copy is returned.
        """
        key = np.asarray(params, dtype=np.float64).tobytes()
        xyz = np.asarray(xyz, dtype=np.float64)
        cache = getattr(self, "_last_pix", None)
        if cache is not None and cache[0] == key and cache[1].shape == xyz.shape and np.array_equal(cache[1], xyz):
            return cache[2].copy()
        pix = self._camera_at(params).project(xyz)
        self._last_pix = (key, xyz.copy(), pix)
        return pix.copy()

    def linearize(self, params, xyz):
        """``(pix (n, 2), d pix / d p (n, 2, P), d pix / d X (n, 2, 3))`` at ``params``.

        The default differentiates the parameters by central differences of
        :meth:`project` (steps :meth:`fd_steps`) and the points through the corrected camera's
        own ``jacobian``; subclasses replace either with analytic forms.
        """
        p = self._check_params(params)
        xyz = as_points(xyz)
        cam = self._camera_at(p)
        pix = self.project(p, xyz)
        jx = camera_point_jacobian(cam, xyz)
        jp = np.empty(xyz.shape[:-1] + (2, self.n_params))
        steps = self.fd_steps(p)
        for k in range(self.n_params):
            dp = np.zeros_like(p)
            dp[k] = steps[k]
            jp[..., k] = (self.project(p + dp, xyz) - self.project(p - dp, xyz)) / (2.0 * steps[k])
        return pix, jp, jx

    def summary(self, params) -> dict:
        """``{name: value}`` of the parameters, for reports."""
        p = self._check_params(params)
        return {n: float(v) for n, v in zip(self.names, p)}


# ---- pinhole -------------------------------------------------------------------------------


class PinholeCorrection(Correction):
    """Rotation (axis-angle, camera frame, rad) and centre shift (m), optionally focal scale.

    Parameters ``(omega_x, omega_y, omega_z, dC_x, dC_y, dC_z[, s])``; the corrected camera has
    ``R' = Exp(omega) R``, centre ``C' = C + dC``, ``t' = -R' C'`` and, with ``focal=True``,
    ``fx, fy`` and the skew times ``1 + s`` (principal point kept). ``omega_x`` and ``omega_y``
    tilt the view (moving the image by ``f omega`` pixels), ``omega_z`` turns it about the
    boresight. Derivatives are analytic:

    .. math::

        \\frac{\\partial pix}{\\partial \\omega} = -J_X R'^T [x_c]_\\times J_l(\\omega), \\quad
        \\frac{\\partial pix}{\\partial dC} = -J_X, \\quad
        \\frac{\\partial pix}{\\partial s} = \\frac{pix - c}{1 + s}

    with ``J_X = d pix / d X`` of the corrected camera and ``x_c`` the camera-frame point.

    ``pointing_sigma_rad`` and ``position_sigma_m`` (and ``focal_sigma``, relative) set the
    priors; ``None`` leaves the bundle adjustment's default.
    """

    kind = "pinhole"

    def __init__(self, camera, focal: bool = False, pointing_sigma_rad=None, position_sigma_m=None,
                 focal_sigma=None):
        from .pinhole import PinholeCamera

        if not isinstance(camera, PinholeCamera):
            raise CameraError(f"PinholeCorrection needs a PinholeCamera, got {type(camera).__name__}")
        self.focal = bool(focal)
        self.names = ("omega_x", "omega_y", "omega_z", "dC_x", "dC_y", "dC_z") + (("s",) if self.focal else ())
        self.units = ("rad",) * 3 + ("m",) * 3 + (("1",) if self.focal else ())
        nan = float("nan")
        sig = [pointing_sigma_rad] * 3 + [position_sigma_m] * 3 + ([focal_sigma] if self.focal else [])
        super().__init__(camera, [nan if v is None else float(v) for v in sig])

    def corrected(self, params):
        from .pinhole import PinholeCamera

        p = self._check_params(params)
        cam = self.camera
        R = axis_angle_to_matrix(p[:3]) @ cam.R
        # re-orthonormalise: keeps R a rotation to machine precision after many updates
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        center = cam.center + p[3:6]
        K = cam.K.copy()
        if self.focal:
            K[:2, :2] *= 1.0 + p[6]
        return PinholeCamera(K, R, -R @ center, cam.width, cam.height, distortion=cam.distortion, body=cam.body)

    def fd_steps(self, params):
        f = float(self.camera.K[0, 0])
        d = float(np.linalg.norm(self.camera.center))
        steps = [1e-3 / f] * 3 + [1e-7 * max(d, 1e-300)] * 3
        return np.array(steps + ([1e-7] if self.focal else []))

    def linearize(self, params, xyz):
        p = self._check_params(params)
        xyz = as_points(xyz)
        cam = self._camera_at(p)
        pix = self.project(p, xyz)
        jx = cam.jacobian(xyz)
        xc = cam.to_camera_frame(xyz)
        d_pix_d_xc = jx @ cam.R.T
        jp = np.empty(xyz.shape[:-1] + (2, self.n_params))
        jp[..., :3] = -(d_pix_d_xc @ _skew(xc)) @ left_jacobian_so3(p[:3])
        jp[..., 3:6] = -jx
        if self.focal:
            jp[..., 6] = (pix - cam.K[:2, 2]) / (1.0 + p[6])
        return pix, jp, jx

    def summary(self, params):
        p = self._check_params(params)
        out = super().summary(p)
        out["rotation_rad"] = float(np.linalg.norm(p[:3]))
        out["rotation_px"] = float(np.linalg.norm(p[:2]) * self.camera.K[0, 0])
        out["center_shift_m"] = float(np.linalg.norm(p[3:6]))
        return out


# ---- pushbroom -----------------------------------------------------------------------------


class PushbroomPoseCorrection(Correction):
    """Position and attitude offsets of a pushbroom, optionally with linear drifts in time.

    Parameters ``(dP_x, dP_y, dP_z, roll, pitch, yaw)`` and, with ``drift=True``,
    ``(vP_x, vP_y, vP_z, roll_rate, pitch_rate, yaw_rate)``: body-fixed metres (and m/s) added
    to the sensor position, and a rotation vector (radians, rad/s) about the sensor x, y, z
    axes applied on the sensor side, both linear in ``t - t_centre``:

    .. math::

        C'(t) = C(t) + dP + (t - t_c)\\, vP, \\qquad
        R'(t) = R(t)\\, \\mathrm{Exp}(a + (t - t_c)\\, \\dot a)

    (:meth:`~cameras.pushbroom.PushbroomCamera.with_correction`). Parameters add to any
    correction the camera already carries, so zeros give the camera as it is.

    Derivatives are analytic, through the point Jacobian ``J_X`` of the corrected camera. At the
    exposure time ``t*`` of a point's row, a small sensor-side rotation ``delta`` sees the point
    ``X`` where the uncorrected sensor sees ``X + R'(t*) [v]_x delta`` with
    ``v = R'(t*)^T (X - C'(t*))``; the exposure time itself moves only to second order, so

    .. math::

        \\frac{\\partial pix}{\\partial dP} = -J_X, \\quad
        \\frac{\\partial pix}{\\partial a} = J_X R'(t^*) [v]_\\times J_r(a^*), \\quad
        \\frac{\\partial pix}{\\partial (vP, \\dot a)} = (t^* - t_c)
            \\frac{\\partial pix}{\\partial (dP, a)}

    with ``J_r`` the right Jacobian of SO(3) at the total rotation ``a* = a + (t* - t_c) a_dot``.

    ``pointing_sigma_rad`` and ``position_sigma_m`` set the offsets' priors; the drifts'
    priors are those over the half time span of the image.
    """

    kind = "pushbroom"

    def __init__(self, camera, drift: bool = False, pointing_sigma_rad=None, position_sigma_m=None):
        from .pushbroom import PushbroomCamera

        if not isinstance(camera, PushbroomCamera):
            raise CameraError(f"PushbroomPoseCorrection needs a PushbroomCamera, got {type(camera).__name__}")
        self.drift = bool(drift)
        names = ("dP_x", "dP_y", "dP_z", "roll", "pitch", "yaw")
        units = ("m",) * 3 + ("rad",) * 3
        if self.drift:
            names += ("vP_x", "vP_y", "vP_z", "roll_rate", "pitch_rate", "yaw_rate")
            units += ("m/s",) * 3 + ("rad/s",) * 3
        self.names, self.units = names, units
        t0, t1 = camera.time_span
        self.half_span = max(abs(t1 - t0) / 2.0, 1e-300)
        nan = float("nan")
        pos = nan if position_sigma_m is None else float(position_sigma_m)
        att = nan if pointing_sigma_rad is None else float(pointing_sigma_rad)
        sig = [pos] * 3 + [att] * 3
        if self.drift:
            sig += [pos / self.half_span] * 3 + [att / self.half_span] * 3
        super().__init__(camera, sig)
        base = camera.correction
        self._base = np.concatenate([base.position_offset, base.attitude_offset,
                                     base.position_drift, base.attitude_drift]).astype(np.float64)

    def _full(self, p) -> np.ndarray:
        full = self._base.copy()
        full[: self.n_params] += p
        return full

    def corrected(self, params):
        f = self._full(self._check_params(params))
        return self.camera.with_correction(position_offset=f[0:3], attitude_offset=f[3:6],
                                           position_drift=f[6:9], attitude_drift=f[9:12])

    def fd_steps(self, params):
        t_mid = 0.5 * sum(self.camera.time_span)
        r = float(np.linalg.norm(self.camera.position(t_mid)))
        steps = [1e-7 * max(r, 1e-300)] * 3 + [1e-2 * self.camera.ifov_rad] * 3
        if self.drift:
            steps += [s / self.half_span for s in steps]
        return np.array(steps)

    def linearize(self, params, xyz):
        p = self._check_params(params)
        xyz = as_points(xyz)
        shape = xyz.shape[:-1]
        xyz = xyz.reshape(-1, 3)
        cam = self._camera_at(p)
        pix = self.project(p, xyz)
        jx = cam.jacobian(xyz)
        t = cam.line_time(np.where(np.isfinite(pix[:, 1]), pix[:, 1], cam.height / 2.0))
        rot = cam.attitude(t)  # (n, 3, 3) sensor to body
        v = np.einsum("nji,nj->ni", rot, xyz - cam.position(t))
        f = self._full(p)
        dt = t - cam.center_time
        a_tot = f[3:6][None, :] + dt[:, None] * f[9:12][None, :]
        jr = left_jacobian_so3(-a_tot)
        jp = np.empty((xyz.shape[0], 2, self.n_params))
        jp[:, :, 0:3] = -jx
        jp[:, :, 3:6] = jx @ rot @ _skew(v) @ jr
        if self.drift:
            jp[:, :, 6:12] = dt[:, None, None] * jp[:, :, 0:6]
        return pix.reshape(shape + (2,)), jp.reshape(shape + (2, self.n_params)), jx.reshape(shape + (2, 3))

    def summary(self, params):
        p = self._check_params(params)
        out = super().summary(p)
        out["position_shift_m"] = float(np.linalg.norm(p[0:3]))
        out["attitude_rad"] = float(np.linalg.norm(p[3:6]))
        out["attitude_px"] = float(np.linalg.norm(p[3:6]) / self.camera.ifov_rad)
        return out


# ---- image-space affine (RPC and any camera) -----------------------------------------------


class ImageAffineCamera(Camera):
    """A camera followed by an affine map of its image: ``pix' = pix + t + A (pix - c) / s``.

    ``c`` is the image centre ``(width / 2, height / 2)`` and ``s = max(width, height) / 2``,
    so ``t`` and ``A`` are both in pixels (``A`` is the motion at the image edge). ``rays``
    inverts the map first. Shapes follow :class:`~cameras.base.Camera`.
    """

    kind = "image_affine"

    def __init__(self, camera: Camera, offset, matrix=None):
        self.base = camera
        self.width = camera.width
        self.height = camera.height
        self.body = camera.body
        self.offset = np.asarray(offset, dtype=np.float64).reshape(2)
        self.matrix = np.zeros((2, 2)) if matrix is None else np.asarray(matrix, dtype=np.float64).reshape(2, 2)
        self.center = np.array([camera.width / 2.0, camera.height / 2.0])
        self.scale = max(camera.width, camera.height) / 2.0
        self._lin = np.eye(2) + self.matrix / self.scale
        if abs(np.linalg.det(self._lin)) < 1e-12:
            raise CameraError("the image affine correction is singular; its matrix folds the image")

    def apply(self, pix) -> np.ndarray:
        """The affine map of pixels ``(..., 2)``."""
        pix = as_pixels(pix)
        return pix + self.offset + (pix - self.center) @ (self.matrix.T / self.scale)

    def invert(self, pix) -> np.ndarray:
        """The inverse map of pixels ``(..., 2)``: ``pix = L^{-1} (pix' - k)``."""
        pix = as_pixels(pix)
        k = self.offset - self.matrix @ self.center / self.scale
        return (pix - k) @ np.linalg.inv(self._lin).T

    def project(self, xyz) -> np.ndarray:
        return self.apply(self.base.project(xyz))

    def rays(self, pix):
        return self.base.rays(self.invert(pix))

    def jacobian(self, xyz) -> np.ndarray:
        """``(..., 2, 3)``: ``(I + A / s)`` times the base camera's ``d pix / d X``."""
        return self._lin @ camera_point_jacobian(self.base, xyz)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "camera": self.base.to_dict(), "offset": self.offset.tolist(),
                "matrix": self.matrix.tolist()}


class ImageAffineCorrection(Correction):
    """Image-space affine correction of any camera (Grodecki & Dial 2003).

    Parameters ``(t_col, t_row)`` and, with ``affine=True``, ``(a_cc, a_cr, a_rc, a_rr)``, all in
    pixels: ``pix' = pix + t + A (pix - c) / s`` (see :class:`ImageAffineCamera`). Derivatives
    are analytic: ``d pix'/d t = I``, ``d pix'_i / d A_ij = (pix - c)_j / s``,
    ``d pix' / d X = (I + A / s) J_X``. ``sigma_px`` is the prior on every parameter.
    """

    kind = "image_affine"

    def __init__(self, camera, affine: bool = False, sigma_px=None):
        self.affine = bool(affine)
        self.names = ("t_col", "t_row") + (("a_cc", "a_cr", "a_rc", "a_rr") if self.affine else ())
        self.units = ("px",) * len(self.names)
        super().__init__(camera, None if sigma_px is None else [float(sigma_px)] * len(self.names))

    def _affine_camera(self, p) -> ImageAffineCamera:
        matrix = p[2:6].reshape(2, 2) if self.affine else None
        return ImageAffineCamera(self.camera, p[:2], matrix)

    def corrected(self, params) -> Camera:
        return self._affine_camera(self._check_params(params))

    def fd_steps(self, params):
        return np.full(self.n_params, 1e-3)

    def project(self, params, xyz):
        return self._affine_camera(self._check_params(params)).project(xyz)

    def linearize(self, params, xyz):
        p = self._check_params(params)
        xyz = as_points(xyz)
        acam = self._affine_camera(p)
        base_pix = self.camera.project(xyz)
        pix = acam.apply(base_pix)
        jx = acam._lin @ camera_point_jacobian(self.camera, xyz)
        jp = np.zeros(xyz.shape[:-1] + (2, self.n_params))
        jp[..., 0, 0] = 1.0
        jp[..., 1, 1] = 1.0
        if self.affine:
            q = (base_pix - acam.center) / acam.scale
            jp[..., 0, 2] = q[..., 0]
            jp[..., 0, 3] = q[..., 1]
            jp[..., 1, 4] = q[..., 0]
            jp[..., 1, 5] = q[..., 1]
        return pix, jp, jx


class RPCCorrection(ImageAffineCorrection):
    """:class:`ImageAffineCorrection` of an :class:`~cameras.rpc.RPCCamera`, giving an RPC.

    :meth:`corrected` returns a standard :class:`~cameras.rpc.RPCCamera`:

    * a translation (the default) and any map without cross terms,
      ``col' = a + b col``, is exact: ``samp_off' + 1/2 = a + b (samp_off + 1/2)``,
      ``samp_scale' = b samp_scale`` (the same for lines);
    * a full affine map is exact where the line and sample denominators are equal (then
      ``col' = [(a + b_c so + b_r lo) D + b_c ss N_s + b_r ls N_l] / D``, one ratio again);
    * otherwise the corrected model (:class:`ImageAffineCamera`) is refitted by
      :func:`cameras.fit_rpc` over the RPC's own ground domain, and the fit error is kept in
      ``fit_report``.
    """

    kind = "rpc"

    def __init__(self, camera, affine: bool = False, sigma_px=None):
        from .rpc import RPCCamera

        if not isinstance(camera, RPCCamera):
            raise CameraError(f"RPCCorrection needs an RPCCamera, got {type(camera).__name__}")
        super().__init__(camera, affine=affine, sigma_px=sigma_px)

    def corrected(self, params):
        p = self._check_params(params)
        acam = self._affine_camera(p)
        rpc = self.camera
        sh = rpc.pixel_shift
        lin = acam._lin
        # pix' = lin @ pix + k, with k collecting the offset and the centring
        k = acam.offset - lin @ acam.center + acam.center
        (b_cc, b_cr), (b_rc, b_rr) = lin
        if b_cr == 0.0 and b_rc == 0.0:
            samp_off = k[0] + b_cc * (rpc.samp_off + sh) - sh
            line_off = k[1] + b_rr * (rpc.line_off + sh) - sh
            return rpc.copy(samp_off=samp_off, line_off=line_off, samp_scale=b_cc * rpc.samp_scale,
                            line_scale=b_rr * rpc.line_scale)
        c = rpc.coeffs
        if np.allclose(c[1], c[3], rtol=0.0, atol=0.0):
            ss, ls = rpc.samp_scale, rpc.line_scale
            so, lo = rpc.samp_off + sh, rpc.line_off + sh
            new = c.copy()
            # col' - (k_c + b_cc so + b_cr lo) = (b_cc ss N_s + b_cr ls N_l) / D, scale kept
            new[2] = (b_cc * ss * c[2] + b_cr * ls * c[0]) / ss
            new[0] = (b_rc * ss * c[2] + b_rr * ls * c[0]) / ls
            samp_off = k[0] + b_cc * so + b_cr * lo - sh
            line_off = k[1] + b_rc * so + b_rr * lo - sh
            return rpc.copy(coeffs=new, samp_off=samp_off, line_off=line_off)
        return self._refit(acam)

    def _refit(self, acam):
        from .rpc_fit import fit_rpc

        rpc = self.camera
        lat0, lat1 = rpc.lat_off - abs(rpc.lat_scale), rpc.lat_off + abs(rpc.lat_scale)
        lon0, lon1 = rpc.lon_off - abs(rpc.lon_scale), rpc.lon_off + abs(rpc.lon_scale)
        fitted = fit_rpc(acam, (lon0, lat0, lon1, lat1), rpc.altitude_range, degree=3)
        return fitted


def default_correction(camera: Camera, *, focal: bool = False, drift: bool = False, affine: bool = False,
                       pointing_sigma_rad=None, position_sigma_m=None) -> Correction:
    """The usual correction model of a camera's kind.

    * :class:`~cameras.pinhole.PinholeCamera`: :class:`PinholeCorrection` (``focal`` adds the
      focal-length scale);
    * :class:`~cameras.pushbroom.PushbroomCamera`: :class:`PushbroomPoseCorrection` (``drift``
      adds the linear drifts);
    * :class:`~cameras.rpc.RPCCamera`: :class:`RPCCorrection` (``affine`` for the full affine);
    * anything else: :class:`ImageAffineCorrection`.

    ``pointing_sigma_rad`` and ``position_sigma_m`` set the priors of the physical models.
    """
    kind = getattr(camera, "kind", None)
    if kind == "pinhole":
        return PinholeCorrection(camera, focal=focal, pointing_sigma_rad=pointing_sigma_rad,
                                 position_sigma_m=position_sigma_m)
    if kind == "pushbroom":
        return PushbroomPoseCorrection(camera, drift=drift, pointing_sigma_rad=pointing_sigma_rad,
                                   position_sigma_m=position_sigma_m)
    if kind == "rpc":
        return RPCCorrection(camera, affine=affine)
    return ImageAffineCorrection(camera, affine=affine)
