"""Reading USGS CSM / ALE line-scan image support data (ISD) for :class:`~cameras.PushbroomCamera`.

Two JSON layouts describe a line scanner (``"name_model":
"USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL"``); both are read into one :class:`LinescanISD`:

*older usgscsm form* (``tests/data/lro_nac/*.json``)
    ``sensor_position.positions / velocities`` (body-fixed, unit given by ``unit``) sampled at
    ``t0_ephemeris + i * dt_ephemeris`` and ``sensor_orientation.quaternions`` (``x, y, z, w``,
    sensor-to-body) at ``t0_quaternion + i * dt_quaternion``; times are seconds relative to
    ``center_ephemeris_time``.

*ALE form* (what ``ale.formatters.formatter.to_isd`` writes)
    ``instrument_position`` (km and km/s in J2000, at absolute ``ephemeris_times``),
    ``instrument_pointing`` (quaternions ``w, x, y, z`` of the rotation J2000 -> an
    intermediate frame, then ``constant_rotation``, a row-major 3 x 3 matrix, to the sensor
    frame) and ``body_rotation`` (J2000 -> the body frame, same layout). As usgscsm does, the
    positions are rotated into the body frame (velocities get the transport term
    ``dM/dt r``), and the sensor-to-body attitude ``M_body(t) M_sensor(t)^T`` is resampled on a
    uniform grid over the pointing table's span (by slerp between the table's samples, which
    ALE writes at irregular times) with as many samples as the table. Irregular position
    tables are resampled the same way with the cubic Hermite through positions and velocities.

Conventions shared by both (usgscsm ``UsgsAstroLsSensorModel``): the image time of CSM line
``L`` (top edge of the first line is 0, its centre 0.5) is
``T_i + dt_i (L - l_i + 0.5)`` for the last entry ``[l_i, T_i, dt_i]`` of ``line_scan_rate`` with
``l_i <= L``, relative to ``center_ephemeris_time``; focal-plane millimetres map to detector
pixels through ``focal2pixel_lines / focal2pixel_samples`` (affine, ``[c, per x, per y]``)
around ``detector_center``; ``optical_distortion.lrolrocnac.coefficients = [k]`` is the LROC
NAC model ``y_u = y_d / (1 + k y_d^2)`` along the line.

A missing or malformed key raises :class:`~cameras.CameraFileError` naming it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CameraFileError
from .frames import EARTH, MOON, Body
from .rotations import matrix_to_axis_angle, matrix_to_quat, quat_slerp, quat_to_matrix

__all__ = ["LINESCAN_MODEL_NAME", "LinescanISD", "is_linescan_isd", "read_isd", "parse_linescan_isd"]

#: ``name_model`` of the USGS CSM line scanner
LINESCAN_MODEL_NAME = "USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL"

_UNITS = {"m": 1.0, "km": 1000.0}


@dataclass
class LinescanISD:
    """Everything :meth:`cameras.PushbroomCamera.from_isd` needs, in SI units.

    Times are seconds relative to ``center_time`` (ephemeris seconds past J2000); positions are
    body-fixed metres, velocities m/s, quaternions ``(x, y, z, w)`` of the sensor-to-body
    rotation; lengths in the focal plane are millimetres.
    """

    width: int
    height: int
    focal_length_mm: float
    focal2pixel_lines: tuple
    focal2pixel_samples: tuple
    detector_center_line: float
    detector_center_sample: float
    starting_detector_line: float
    starting_detector_sample: float
    line_summing: float
    sample_summing: float
    distortion_model: str
    distortion_coefficients: tuple
    line_scan_rate: tuple
    center_time: float
    starting_time: float
    positions: np.ndarray
    velocities: np.ndarray
    ephemeris_t0: float
    ephemeris_dt: float
    quaternions: np.ndarray
    attitude_t0: float
    attitude_dt: float
    body: Body
    name: str = ""
    height_range: tuple = (-1000.0, 1000.0)
    sun_position: np.ndarray | None = None
    form: str = "usgscsm"
    extra: dict = field(default_factory=dict)


def is_linescan_isd(d) -> bool:
    """True if ``d`` (a parsed JSON object) is a USGS CSM / ALE line-scan description.

    It is when ``name_model`` is the line scanner's, or, lacking a model name, when it carries a
    ``line_scan_rate`` table with sensor positions in either layout.
    """
    if not isinstance(d, dict):
        return False
    name = d.get("name_model")
    if name is not None:
        return name == LINESCAN_MODEL_NAME
    return "line_scan_rate" in d and ("sensor_position" in d or "instrument_position" in d)


def read_isd(path_or_dict) -> tuple[dict, str]:
    """Load an ISD from a path (JSON) or pass a dict through; returns ``(dict, name)``."""
    if isinstance(path_or_dict, dict):
        return path_or_dict, str(path_or_dict.get("image_identifier", ""))
    path = Path(path_or_dict)
    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise CameraFileError(f"camera description {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CameraFileError(f"cannot read {str(path)!r} as a JSON camera description: {exc}") from None
    if not isinstance(d, dict):
        raise CameraFileError(f"{str(path)!r} holds a JSON {type(d).__name__}, not an ISD object")
    return d, str(d.get("image_identifier", path.stem))


# ------------------------------------------------------------------------------------------------
# small typed getters that name the offending key


def _get(d: dict, key: str, where: str = ""):
    if not isinstance(d, dict):
        raise CameraFileError(f"line-scan ISD: {where.rstrip('.') or 'the description'} must be a JSON object")
    if key not in d:
        raise CameraFileError(f"line-scan ISD lacks '{where}{key}'; regenerate it with ALE (isd_generate)")
    return d[key]


def _number(d: dict, key: str, where: str = "", positive: bool = False) -> float:
    v = _get(d, key, where)
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise CameraFileError(f"line-scan ISD key '{where}{key}' must be a number, got {v!r}") from None
    if not math.isfinite(x) or (positive and x <= 0.0):
        raise CameraFileError(f"line-scan ISD key '{where}{key}' must be a finite{' positive' if positive else ''} "
                              f"number, got {v!r}")
    return x


def _array(d: dict, key: str, where: str, shape_tail: tuple, min_rows: int = 1) -> np.ndarray:
    v = _get(d, key, where)
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraFileError(f"line-scan ISD key '{where}{key}' must be a numeric array") from None
    want = "(n, " + ", ".join(str(s) for s in shape_tail) + ")" if shape_tail else "(n,)"
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail or arr.shape[0] < min_rows:
        raise CameraFileError(f"line-scan ISD key '{where}{key}' must have shape {want} with n >= {min_rows}, "
                              f"got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CameraFileError(f"line-scan ISD key '{where}{key}' holds NaN or infinite values")
    return arr


def _unit(d: dict, where: str, default: str) -> float:
    unit = str(d.get("unit", default)).strip().lower()
    if unit not in _UNITS:
        raise CameraFileError(f"line-scan ISD key '{where}unit' is {unit!r}; use 'm' or 'km'")
    return _UNITS[unit]


def _body_from_radii(d: dict) -> Body:
    radii = _get(d, "radii")
    scale = _unit(radii, "radii.", "km")
    a = _number(radii, "semimajor", "radii.", positive=True) * scale
    b = _number(radii, "semiminor", "radii.", positive=True) * scale
    for body in (MOON, EARTH):
        if abs(a - body.radius) < 1.0 and abs(b - body.semi_minor) < 1.0:
            return body
    raise CameraFileError(
        f"line-scan ISD radii ({a:.1f} m, {b:.1f} m) are neither the Moon's nor the Earth's; "
        "pass body=... to PushbroomCamera.from_isd to use the description anyway")


# ------------------------------------------------------------------------------------------------


def parse_linescan_isd(path_or_dict, body: Body | None = None) -> LinescanISD:
    """Parse an older-usgscsm-form or ALE-form line-scan ISD into a :class:`LinescanISD`.

    ``body`` overrides the body inferred from ``radii`` (the Moon or the Earth).
    Raises :class:`~cameras.CameraFileError` naming a missing or malformed key.
    """
    d, name = read_isd(path_or_dict)
    if not is_linescan_isd(d):
        raise CameraFileError(
            f"not a USGS CSM line-scan description (name_model={d.get('name_model')!r}); "
            f"expected {LINESCAN_MODEL_NAME!r}")
    method = str(d.get("interpolation_method", "lagrange")).lower()
    if method != "lagrange":
        raise CameraFileError(f"line-scan ISD key 'interpolation_method' is {method!r}; only 'lagrange' is supported")
    if body is None:
        body = _body_from_radii(d)

    width = int(_number(d, "image_samples", positive=True))
    height = int(_number(d, "image_lines", positive=True))
    focal = _number(_get(d, "focal_length_model"), "focal_length", "focal_length_model.", positive=True)
    f2l = _array(d, "focal2pixel_lines", "", ())
    f2s = _array(d, "focal2pixel_samples", "", ())
    if f2l.shape != (3,) or f2s.shape != (3,):
        raise CameraFileError(f"line-scan ISD keys 'focal2pixel_lines' / 'focal2pixel_samples' must hold 3 "
                              f"numbers each, got {f2l.shape} and {f2s.shape}")
    center = _get(d, "detector_center")
    c_line = _number(center, "line", "detector_center.")
    c_sample = _number(center, "sample", "detector_center.")
    start_line = _number(d, "starting_detector_line")
    start_sample = _number(d, "starting_detector_sample")
    line_sum = _number(d, "detector_line_summing", positive=True)
    sample_sum = _number(d, "detector_sample_summing", positive=True)
    dist_model, dist_coef = _distortion(d)
    lsr = _array(d, "line_scan_rate", "", (3,))
    if np.any(lsr[:, 2] <= 0.0) or np.any(np.diff(lsr[:, 0]) <= 0.0):
        raise CameraFileError("line-scan ISD key 'line_scan_rate' must list [line, time, period] rows with "
                              "increasing lines and positive periods")
    center_time = _number(d, "center_ephemeris_time")
    starting_time = float(d.get("starting_ephemeris_time", center_time + lsr[0, 1]))

    if "sensor_position" in d:
        form = "usgscsm"
        pos, vel, e_t0, e_dt, quats, q_t0, q_dt = _states_usgscsm(d)
        sun = _sun_usgscsm(d)
    elif "instrument_position" in d:
        form = "ale"
        pos, vel, e_t0, e_dt, quats, q_t0, q_dt, sun = _states_ale(d, center_time)
    else:
        raise CameraFileError("line-scan ISD lacks 'sensor_position' (usgscsm form) or 'instrument_position' "
                              "(ALE form); regenerate it with ALE (isd_generate)")

    heights = (-1000.0, 1000.0)
    ref = d.get("reference_height")
    if isinstance(ref, dict) and "minheight" in ref and "maxheight" in ref:
        scale = _unit(ref, "reference_height.", "m")
        heights = (_number(ref, "minheight", "reference_height.") * scale,
                   _number(ref, "maxheight", "reference_height.") * scale)

    return LinescanISD(
        width=width, height=height, focal_length_mm=focal,
        focal2pixel_lines=tuple(f2l.tolist()), focal2pixel_samples=tuple(f2s.tolist()),
        detector_center_line=c_line, detector_center_sample=c_sample,
        starting_detector_line=start_line, starting_detector_sample=start_sample,
        line_summing=line_sum, sample_summing=sample_sum,
        distortion_model=dist_model, distortion_coefficients=tuple(dist_coef),
        line_scan_rate=tuple(tuple(r) for r in lsr.tolist()),
        center_time=center_time, starting_time=starting_time,
        positions=pos, velocities=vel, ephemeris_t0=e_t0, ephemeris_dt=e_dt,
        quaternions=quats, attitude_t0=q_t0, attitude_dt=q_dt,
        body=body, name=name or str(d.get("image_identifier", "")), height_range=heights,
        sun_position=sun, form=form,
        extra={k: d[k] for k in ("name_platform", "name_sensor") if k in d},
    )


def _distortion(d: dict) -> tuple[str, list]:
    od = d.get("optical_distortion")
    if od is None or od == {}:
        return "none", []
    if not isinstance(od, dict) or len(od) != 1:
        raise CameraFileError("line-scan ISD key 'optical_distortion' must hold exactly one model")
    model, params = next(iter(od.items()))
    model = str(model).lower()
    if model == "lrolrocnac":
        coef = _array(params, "coefficients", "optical_distortion.lrolrocnac.", ())
        if coef.shape != (1,):
            raise CameraFileError(f"line-scan ISD 'optical_distortion.lrolrocnac.coefficients' must hold one "
                                  f"number (k per mm^2), got {coef.size}")
        return "lrolrocnac", coef.tolist()
    # any other model is accepted only when it is the identity
    values = []
    if isinstance(params, dict):
        for v in params.values():
            try:
                values.extend(np.asarray(v, dtype=np.float64).ravel().tolist())
            except (TypeError, ValueError):
                values.append(float("nan"))
    if model == "radial" and values and all(v == 0.0 for v in values):
        return "none", []
    raise CameraFileError(f"line-scan ISD distortion model {model!r} is not supported; this camera models the "
                          "LROC NAC ('lrolrocnac') distortion or none")


def _states_usgscsm(d: dict):
    sp = _get(d, "sensor_position")
    scale = _unit(sp, "sensor_position.", "m")
    pos = _array(sp, "positions", "sensor_position.", (3,), min_rows=2) * scale
    if "velocities" in sp:
        vel = _array(sp, "velocities", "sensor_position.", (3,), min_rows=2) * scale
        if vel.shape != pos.shape:
            raise CameraFileError(f"line-scan ISD 'sensor_position.velocities' has shape {vel.shape}, "
                                  f"positions {pos.shape}; they must match")
    else:
        vel = None
    e_t0 = _number(d, "t0_ephemeris")
    e_dt = _number(d, "dt_ephemeris", positive=True) if pos.shape[0] > 1 else 1.0
    so = _get(d, "sensor_orientation")
    quats = _array(so, "quaternions", "sensor_orientation.", (4,), min_rows=2)
    q_t0 = _number(d, "t0_quaternion")
    q_dt = _number(d, "dt_quaternion", positive=True)
    return pos, vel, e_t0, e_dt, quats, q_t0, q_dt


def _sun_usgscsm(d: dict):
    sun = d.get("sun_position")
    if not isinstance(sun, dict) or "positions" not in sun:
        return None
    scale = _unit(sun, "sun_position.", "m")
    arr = _array(sun, "positions", "sun_position.", (3,))
    return arr[arr.shape[0] // 2] * scale


# ------------------------------------------------------------------------------------------------
# ALE form


def _uniform(times: np.ndarray) -> bool:
    if times.size < 3:
        return True
    steps = np.diff(times)
    return bool(np.max(np.abs(steps - steps.mean())) <= 1e-7 * max(abs(steps.mean()), 1e-12))


def _rotation_table(block: dict, where: str):
    """(times or None, time-dependent matrices (n, 3, 3) or None, constant matrix (3, 3))."""
    const = np.eye(3)
    if "constant_rotation" in block:
        c = _array(block, "constant_rotation", where, ())
        if c.shape != (9,):
            raise CameraFileError(f"line-scan ISD '{where}constant_rotation' must hold 9 numbers, got {c.size}")
        const = c.reshape(3, 3)
    if "quaternions" not in block:
        return None, None, const
    times = _array(block, "ephemeris_times", where, ())
    q_wxyz = _array(block, "quaternions", where, (4,))
    if q_wxyz.shape[0] != times.shape[0]:
        raise CameraFileError(f"line-scan ISD '{where}quaternions' has {q_wxyz.shape[0]} rows for "
                              f"{times.shape[0]} ephemeris_times")
    if np.any(np.diff(times) <= 0.0):
        raise CameraFileError(f"line-scan ISD '{where}ephemeris_times' must increase")
    q_xyzw = q_wxyz[:, [1, 2, 3, 0]]
    return times, q_xyzw, const


def _rotation_at(table, t: np.ndarray, rate: bool = False):
    """J2000 -> frame matrices ``(m, 3, 3)`` at times ``t`` (slerp between table samples).

    With ``rate``, also their time derivatives: on a slerp segment ``M(u) = M_i (M_i^T
    M_{i+1})^u``, so ``dM/dt = M(t) [w]_x / (t_{i+1} - t_i)`` with ``w`` the rotation vector of
    ``M_i^T M_{i+1}`` (exact, unlike a finite difference of nearly equal matrices).
    """
    times, q, const = table
    if times is None or times.size == 1:
        m = const if times is None else const @ quat_to_matrix(q[0])
        m = np.broadcast_to(m, t.shape + (3, 3)).copy()
        return (m, np.zeros_like(m)) if rate else m
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.size - 2)
    u = np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    m = const @ quat_to_matrix(quat_slerp(q[i], q[i + 1], u))
    if not rate:
        return m
    mi, mj = quat_to_matrix(q[i]), quat_to_matrix(q[i + 1])
    w = matrix_to_axis_angle(np.swapaxes(mi, -1, -2) @ mj) / (times[i + 1] - times[i])[:, None]
    zero = np.zeros_like(w[:, 0])
    skew = np.stack([zero, -w[:, 2], w[:, 1], w[:, 2], zero, -w[:, 0], -w[:, 1], w[:, 0], zero],
                    axis=-1).reshape(-1, 3, 3)
    return m, m @ skew


def _states_ale(d: dict, center_time: float):
    ip = _get(d, "instrument_position")
    p_times = _array(ip, "ephemeris_times", "instrument_position.", (), min_rows=2)
    pos_j = _array(ip, "positions", "instrument_position.", (3,), min_rows=2) * 1000.0
    if pos_j.shape[0] != p_times.shape[0]:
        raise CameraFileError(f"line-scan ISD 'instrument_position.positions' has {pos_j.shape[0]} rows for "
                              f"{p_times.shape[0]} ephemeris_times")
    vel_j = None
    if "velocities" in ip:
        vel_j = _array(ip, "velocities", "instrument_position.", (3,), min_rows=2) * 1000.0
        if vel_j.shape != pos_j.shape:
            raise CameraFileError("line-scan ISD 'instrument_position.velocities' must match positions in shape")
    body_table = _rotation_table(_get(d, "body_rotation"), "body_rotation.")
    point_table = _rotation_table(_get(d, "instrument_pointing"), "instrument_pointing.")
    if point_table[0] is None:
        raise CameraFileError("line-scan ISD lacks 'instrument_pointing.quaternions'")

    if not _uniform(p_times):
        # resample on a uniform grid with the cubic Hermite through positions and velocities
        from scipy.interpolate import CubicHermiteSpline, CubicSpline

        grid = np.linspace(p_times[0], p_times[-1], p_times.size)
        if vel_j is not None:
            spline = CubicHermiteSpline(p_times, pos_j, vel_j, axis=0)
        else:
            spline = CubicSpline(p_times, pos_j, axis=0)
        pos_j, vel_j = spline(grid), spline(grid, 1)
        p_times = grid
    m_body, dm = _rotation_at(body_table, p_times, rate=True)
    pos = np.einsum("nij,nj->ni", m_body, pos_j)
    vel = None
    if vel_j is not None:
        vel = np.einsum("nij,nj->ni", m_body, vel_j) + np.einsum("nij,nj->ni", dm, pos_j)
    e_t0 = float(p_times[0] - center_time)
    e_dt = float((p_times[-1] - p_times[0]) / (p_times.size - 1))

    q_times = point_table[0]
    grid = np.linspace(q_times[0], q_times[-1], q_times.size) if q_times.size > 1 else q_times
    m_sensor = _rotation_at(point_table, grid)  # J2000 -> sensor
    m_body_q = _rotation_at(body_table, grid)  # J2000 -> body
    s2b = m_body_q @ np.swapaxes(m_sensor, -1, -2)
    quats = matrix_to_quat(s2b)
    q_t0 = float(grid[0] - center_time)
    q_dt = float((grid[-1] - grid[0]) / (grid.size - 1)) if grid.size > 1 else 1.0
    if grid.size < 2:
        raise CameraFileError("line-scan ISD 'instrument_pointing' needs at least 2 samples")

    sun = None
    sp = d.get("sun_position")
    if isinstance(sp, dict) and "positions" in sp and "ephemeris_times" in sp:
        s_pos = _array(sp, "positions", "sun_position.", (3,)) * 1000.0
        s_t = _array(sp, "ephemeris_times", "sun_position.", ())
        k = s_pos.shape[0] // 2
        sun = _rotation_at(body_table, np.array([s_t[min(k, s_t.size - 1)]]))[0] @ s_pos[k]
    return pos, vel, e_t0, e_dt, quats, q_t0, q_dt, sun
