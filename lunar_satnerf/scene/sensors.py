"""The views: their geometry, illumination and cameras (pinhole, pushbroom, RPC).

Geometry of view ``k`` (laid out by ``views.rig`` unless given in ``views.explicit``): its
**emission** ``e_k`` -- the angle at the aim point between the local vertical and the direction
to the camera -- and the **azimuth** ``phi_k`` of the camera seen from the aim point.

* ``stratified`` (drawn with the scene's seed): ``e_k`` stratified over ``views.emission_deg``
  (each view gets its own slice of the range, in shuffled order, jittered inside it), ``phi_k``
  evenly spread around the circle from a random start, jittered by a quarter of the spacing.
  Together these give pairs converging at 10-45 deg for the default 0-30 deg range, as LROC
  NAC stereo pairs do;
* ``orbital-ring``: every view at ``e_k = views.off_nadir_deg``, ``phi_k = 360 k / n`` from
  north: the seed paper's orbital rig (20 pinhole cameras 617 km from the crater, 30 deg off
  nadir, 1200 x 1200 px, focal 2 055 674 px: ``sensor = "pinhole"``, ``distance_m = 617e3``,
  ``focal_px = 2055674.48``, ``size_px = 1200``);
* ``hemisphere``: the views spread evenly over the cap ``emission_deg[0] <= e <= emission_deg[1]``
  of the hemisphere around the aim point, on a golden-angle spiral: equal-area bands
  ``cos e_k = cos e_lo - (k + 1/2) (cos e_lo - cos e_hi) / n`` and ``phi_k = 137.508 k`` deg
  (the seed paper's hemisphere rig has 100 views);
* **Sun**: elevation and azimuth uniform in ``views.sun``; the manifest's ``sun_direction`` is
  the body-fixed unit vector toward the Sun, the same for the whole scene (the Sun is at
  infinity), from the site's local frame.

Sensors:

* ``pinhole``: :meth:`cameras.PinholeCamera.look_at` from ``distance_m`` away (in the site's
  local East-North-Up frame, as a Blender scene places it), the field of view covering
  ``coverage`` times the scene width at nadir, or the focal length ``focal_px``;
* ``pushbroom``: :meth:`cameras.PushbroomCamera.from_orbit` at ``distance_m`` altitude,
  ``size_px`` samples by ``lines_px`` lines (``size_px`` where not given), nadir ground sample
  distance ``coverage * width / max(size_px, lines_px)`` (``width`` the scene's longer side),
  the boresight rolled across track so the spacecraft sits at azimuth ``phi_k``:
  ``heading = phi_k + 90 deg`` and ``roll = asin(R_t sin(e_k) / (R + altitude))`` (positive roll looks right of the track);
* ``rpc``: the pushbroom as above renders the image; the delivered camera is
  :func:`cameras.fit_rpc` of it over the scene box and altitude range.

Effects on cameras: ``attitude_jitter`` renders with a pushbroom whose attitude carries roll and
pitch sinusoids (random phases) and delivers the jitter-free one; ``pointing_bias`` delivers a
camera with a constant error (attitude ``N(0, attitude_px IFOV)`` per axis, position
``N(0, position_gsd GSD)`` per axis). The rendering camera is always written as ``true_camera``
when it differs from the delivered one.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import SceneSpecError

__all__ = ["ACQUISITION_EPOCH", "View", "view_geometry", "build_camera", "jitter_terms", "bias_camera", "fit_rpc_camera", "footprint_local"]

#: acquisition time of view 0; view ``k`` is taken ``k`` days later (``View.time_iso``)
ACQUISITION_EPOCH = _dt.datetime(2024, 1, 1, tzinfo=_dt.timezone.utc)


@dataclass
class View:
    """One view: geometry, illumination and its cameras."""

    index: int
    name: str
    emission_deg: float
    azimuth_deg: float
    sun_elevation_deg: float
    sun_azimuth_deg: float
    target_east_m: float
    target_north_m: float
    exposure: object
    split: str
    where: str
    sun_body: np.ndarray | None = None
    camera: object = None          # renders the image (the truth)
    delivered: object = None       # written as the dataset's camera
    gsd_m: float = 0.0
    ifov_rad: float = 0.0
    jitter: list = field(default_factory=list)
    rpc_report: dict | None = None

    @property
    def time_iso(self) -> str:
        return (ACQUISITION_EPOCH + _dt.timedelta(days=self.index)).strftime("%Y-%m-%dT%H:%M:%SZ")


def _test_indices(n: int, count) -> set:
    if count is None:
        count = 2 if n >= 10 else (1 if n >= 5 else 0)
    if count <= 0:
        return set()
    return {int(round((k + 1) * n / (count + 1))) % n for k in range(count)}


def view_geometry(spec, rng: np.random.Generator) -> list[View]:
    """The views' angles, Sun, exposure and split (no cameras yet)."""
    vs = spec.views
    views = []
    if vs.explicit:
        for k, v in enumerate(vs.explicit):
            views.append(View(k, f"view_{k:03d}", v.emission_deg, v.azimuth_deg % 360.0, v.sun_elevation_deg,
                              v.sun_azimuth_deg % 360.0, v.target_east_m, v.target_north_m, v.exposure, v.split,
                              f"views.explicit[{k}]"))
        return views
    n = vs.count
    emis, az = _RIGS[vs.rig](vs, n, rng)
    sun_el = rng.uniform(*vs.sun.elevation_deg, n)
    sun_az = rng.uniform(*vs.sun.azimuth_deg, n) % 360.0
    tests = _test_indices(n, vs.test_views)
    for k in range(n):
        exposure = vs.exposure if vs.exposure != "alternate" else ("psr" if k % 2 else "auto")
        views.append(View(k, f"view_{k:03d}", float(emis[k]), float(az[k]), float(sun_el[k]), float(sun_az[k]),
                          0.0, 0.0, exposure, "test" if k in tests else "train", f"views (view {k})"))
    return views


def _stratified(vs, n: int, rng: np.random.Generator):
    lo, hi = vs.emission_deg
    slots = rng.permutation(n)
    jit = rng.uniform(0.15, 0.85, n)
    emis = lo + (hi - lo) * (slots + jit) / n
    start = rng.uniform(0.0, 360.0)
    az = (start + 360.0 * np.arange(n) / n + rng.uniform(-0.25, 0.25, n) * 360.0 / n) % 360.0
    return emis, az


def _orbital_ring(vs, n: int, rng: np.random.Generator):
    return np.full(n, float(vs.off_nadir_deg)), 360.0 * np.arange(n) / n


#: the golden angle, degrees: successive views of the hemisphere spiral turn by it
GOLDEN_ANGLE_DEG = 180.0 * (3.0 - math.sqrt(5.0))


def _hemisphere(vs, n: int, rng: np.random.Generator):
    c_lo, c_hi = (math.cos(math.radians(e)) for e in vs.emission_deg)
    cos_e = c_lo - (np.arange(n) + 0.5) * (c_lo - c_hi) / n
    return np.degrees(np.arccos(cos_e)), (GOLDEN_ANGLE_DEG * np.arange(n)) % 360.0


#: rig name -> ``(views_spec, n, rng) -> (emission_deg[n], azimuth_deg[n])``
_RIGS = {"stratified": _stratified, "orbital-ring": _orbital_ring, "hemisphere": _hemisphere}


def jitter_terms(spec, view: View, rng: np.random.Generator) -> list[dict]:
    """The ``attitude_jitter`` sinusoids of a view: roll and pitch, random phases."""
    amp = spec.jitter.amplitude_px * view.ifov_rad
    f_roll, f_pitch = spec.jitter.frequencies_hz
    ph = rng.uniform(0.0, 2.0 * math.pi, 2)
    return [{"axis": "roll", "amplitude_rad": amp, "frequency_hz": f_roll, "phase_rad": float(ph[0])},
            {"axis": "pitch", "amplitude_rad": amp, "frequency_hz": f_pitch, "phase_rad": float(ph[1])}]


def _aim(spec, frame, view: View, target_h: float):
    from .terrain import up_from_height

    e, n = view.target_east_m, view.target_north_m
    u = float(up_from_height(e, n, target_h, frame.body.radius))
    return np.array([e, n, u])


def build_camera(spec, frame, view: View, target_h: float, jitter=()):
    """The rendering camera of a view (pinhole or pushbroom; RPC views render with a pushbroom).

    ``target_h`` is the height of the aim point above the sphere. Sets ``view.gsd_m`` and
    ``view.ifov_rad`` and returns the camera.
    """
    from cameras import PinholeCamera, PushbroomCamera

    vs = spec.views
    width = max(spec.extent_m)
    size = vs.size_px
    aim_local = _aim(spec, frame, view, target_h)
    aim_body = frame.to_body(aim_local)
    e_rad, a_rad = math.radians(view.emission_deg), math.radians(view.azimuth_deg)
    if vs.sensor == "pinhole":
        # the camera direction at the aim point, in the frame at the aim point (~ the scene frame)
        up_dir = np.array([math.sin(e_rad) * math.sin(a_rad), math.sin(e_rad) * math.cos(a_rad), math.cos(e_rad)])
        eye_body = frame.to_body(aim_local + vs.distance_m * up_dir)
        focal = vs.focal_px
        if focal is None:
            focal = 0.5 * size * vs.distance_m / (0.5 * vs.coverage * width)
        cam = PinholeCamera.look_at(eye_body, aim_body, width=size, height=size, focal_px=focal, body=frame.body)
        view.gsd_m = vs.distance_m / focal
        view.ifov_rad = 1.0 / focal
        return cam
    lon, lat, h = frame.local_to_lonlat(aim_local)
    r_t = frame.body.radius + float(h)
    roll = math.degrees(math.asin(min(r_t * math.sin(e_rad) / (frame.body.radius + vs.distance_m), 1.0)))
    lines = vs.lines_px or size
    gsd = vs.coverage * width / max(size, lines)
    cam = PushbroomCamera.from_orbit(float(lon), float(lat), float(h), altitude_m=vs.distance_m, width=size,
                                     height=lines, gsd_m=gsd, heading_deg=(view.azimuth_deg + 90.0) % 360.0,
                                     roll_deg=roll, jitter=list(jitter), body=frame.body,
                                     start_time=3600.0 * view.index)
    view.gsd_m = gsd
    view.ifov_rad = float(cam.ifov_rad)
    return cam


def bias_camera(spec, camera, view: View, rng: np.random.Generator):
    """``camera`` with a constant pointing error (``pointing_bias``)."""
    from cameras import PinholeCamera
    from cameras.rotations import axis_angle_to_matrix

    att = rng.normal(0.0, spec.pointing_bias.attitude_px * view.ifov_rad, 3)
    pos = rng.normal(0.0, spec.pointing_bias.position_gsd * view.gsd_m, 3)
    if isinstance(camera, PinholeCamera):
        rot = axis_angle_to_matrix(att) @ camera.R
        centre = camera.center + pos
        return PinholeCamera(camera.K, rot, -rot @ centre, camera.width, camera.height,
                             distortion=camera.distortion, body=camera.body)
    return camera.with_correction(position_offset=pos, attitude_offset=att)


def fit_rpc_camera(spec, camera, frame, bounds, heights, view: View):
    """An RPC fitted to ``camera`` over the scene box (for ``views.sensor = "rpc"``)."""
    from cameras import fit_rpc

    e0, e1, n0, n1 = bounds
    ee, nn = np.meshgrid(np.linspace(e0, e1, 9), np.linspace(n0, n1, 9))
    lon, lat, _ = frame.local_to_lonlat(np.stack([ee.ravel(), nn.ravel(), np.zeros(ee.size)], axis=-1))
    rpc = fit_rpc(camera, bounds=(float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())),
                  heights=heights, degree=spec.views.rpc_degree)
    report = getattr(rpc, "fit_report", None)
    view.rpc_report = report.to_dict() if report is not None else None
    return rpc


def footprint_local(camera, frame, heights, samples: int = 9) -> np.ndarray:
    """Local ``(e, n)`` of where the image border's rays meet the spheres at ``heights``.

    Returns ``(M, 2)``; rays that miss a sphere are left out.
    """
    w, h = camera.width, camera.height
    s = np.linspace(0.0, 1.0, samples)
    border = np.concatenate([
        np.stack([s * w, np.zeros_like(s)], -1), np.stack([s * w, np.full_like(s, h)], -1),
        np.stack([np.zeros_like(s), s * h], -1), np.stack([np.full_like(s, w), s * h], -1),
    ])
    o, d = camera.rays(border)
    out = []
    for hgt in heights:
        r = frame.body.radius + hgt
        b = np.einsum("ij,ij->i", o, d)
        c = np.einsum("ij,ij->i", o, o) - r * r
        disc = b * b - c
        ok = disc >= 0.0
        t = -b[ok] - np.sqrt(disc[ok])
        ok2 = t > 0
        p = o[ok][ok2] + t[ok2, None] * d[ok][ok2]
        out.append(frame.to_local(p)[:, :2])
    return np.concatenate(out) if out else np.zeros((0, 2))


def check_sees_scene(camera, frame, bounds, mean_h: float, view: View) -> None:
    """Raise :class:`SceneSpecError` naming the view if its camera sees none of the scene."""
    e0, e1, n0, n1 = bounds
    ee, nn = np.meshgrid(np.linspace(e0, e1, 5), np.linspace(n0, n1, 5))
    from .terrain import up_from_height

    uu = up_from_height(ee, nn, mean_h, frame.body.radius)
    pts = frame.to_body(np.stack([ee.ravel(), nn.ravel(), uu.ravel()], axis=-1))
    if not np.any(camera.sees(pts)):
        raise SceneSpecError(
            f"{view.where}: the camera does not see the scene (aim point {view.target_east_m:.1f} m east, "
            f"{view.target_north_m:.1f} m north, emission {view.emission_deg:.1f} deg); "
            "aim it inside the scene's extent")
