"""The linear pushbroom camera on synthetic orbits: round trips, hard cases, corrections, API.

Geometry runs in float64 throughout; round trips are held to 1e-6 px (the issue asks 1e-4 px).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cameras import CameraError, CameraFileError, PushbroomCamera, ShapeError
from cameras.frames import MOON, LocalFrame, lonlat_to_xyz
from cameras.interpolation import QuaternionLagrange, UniformLagrange, align_quaternion_signs, interval_orders
from cameras.orbit import intersect_sphere
from cameras.pushbroom import PushbroomCorrection

RT_TOL = 1e-6  # px, round trips in float64 (measured ~1e-9)


def make_camera(**kw):
    args = dict(altitude_m=100e3, width=400, height=600, gsd_m=1.0, heading_deg=20.0, roll_deg=12.0,
                pitch_deg=-5.0)
    args.update(kw)
    lon, lat = args.pop("lon", 30.0), args.pop("lat", -10.0)
    return PushbroomCamera.from_orbit(lon, lat, **args)


@pytest.fixture(scope="module")
def cam():
    return make_camera()


def pixel_grid(cam, pad=0.0, nx=13, ny=11):
    cc, rr = np.meshgrid(np.linspace(-pad, cam.width + pad, nx), np.linspace(-pad, cam.height + pad, ny))
    return np.stack([cc.ravel(), rr.ravel()], axis=-1)


def round_trip_error(cam, pix, heights=(-900.0, 0.0, 1200.0)):
    worst = 0.0
    for h in heights:
        xyz = cam.ground_points(pix, h)
        assert np.all(np.isfinite(xyz))
        back = cam.project(xyz)
        assert np.all(np.isfinite(back)), "a point on a pixel's ray failed to project"
        worst = max(worst, float(np.max(np.abs(back - pix))))
    return worst


# ---- interpolation (usgscsm's Lagrange rule) -----------------------------------------------------


def usgscsm_lagrange(values, t0, dt, t):
    """An independent, per-point transcription of the rule in usgscsm lagrangeInterp."""
    n = values.shape[0]
    s = (t - t0) / dt
    i = min(max(int(s), 0), n - 2)
    if 3 <= i < n - 4:
        order = 8
    elif 2 <= i < n - 3:
        order = 6
    elif 1 <= i < n - 2:
        order = 4
    else:
        order = 2
    tau = s - i
    nodes = np.arange(order) - (order // 2 - 1)
    out = np.zeros(values.shape[1])
    for m in range(order):
        w = np.prod([(tau - nodes[j]) / (nodes[m] - nodes[j]) for j in range(order) if j != m])
        out += w * values[i - order // 2 + 1 + m]
    return out


def test_lagrange_matches_usgscsm_rule_everywhere():
    rng = np.random.default_rng(3)
    values = 1.7e6 + 300.0 * rng.normal(size=(14, 3))
    series = UniformLagrange(-2.0, 0.25, values)
    times = np.linspace(-2.6, 1.9, 301)  # both ends, every interval order, extrapolation
    ref = np.array([usgscsm_lagrange(values, -2.0, 0.25, t) for t in times])
    np.testing.assert_allclose(series(times), ref, rtol=0, atol=1e-8)  # m at lunar radius
    np.testing.assert_array_equal(series(-2.0 + 0.25 * np.arange(14)), values)  # exact at samples
    assert interval_orders(14).tolist() == [2, 4, 6, 8, 8, 8, 8, 8, 8, 8, 6, 4, 2]


def test_lagrange_derivative_and_polynomial_exactness():
    t = np.linspace(-1.0, 1.0, 41)
    cubic = np.stack([t ** 3 - 2 * t, 5.0 + t ** 2], axis=-1)
    series = UniformLagrange(-1.0, 0.05, cubic)
    tq = np.array([-0.93, -0.333, 0.0, 0.4567, 0.92])  # off the two end intervals: order >= 4
    np.testing.assert_allclose(series(tq), np.stack([tq ** 3 - 2 * tq, 5.0 + tq ** 2], -1), atol=1e-12)
    np.testing.assert_allclose(series.derivative(tq), np.stack([3 * tq ** 2 - 2, 2 * tq], -1), atol=1e-9)
    assert np.all(np.isnan(series(np.array([np.nan]))))


def test_quaternion_interpolation_is_unit_and_sign_continuous():
    angles = np.linspace(0.0, 0.5, 20)
    q = np.stack([np.sin(angles / 2), 0 * angles, 0 * angles, np.cos(angles / 2)], axis=-1)
    q[5::3] *= -1.0  # the same rotations with flipped signs
    aligned = align_quaternion_signs(q)
    assert np.all(np.sum(aligned[1:] * aligned[:-1], axis=1) > 0)
    interp = QuaternionLagrange(0.0, 1.0, q)
    tq = np.linspace(0.0, 19.0, 97)
    out = interp(tq)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-15)
    # a uniform rotation about x is reproduced, angle = 0.5 t / 19: to round-off where the
    # order is 8, to ~1e-7 rad in the linear end intervals of usgscsm's rule
    angle = 2 * np.arctan2(out[:, 0], out[:, 3])
    inner = (tq >= 3.0) & (tq <= 15.0)
    np.testing.assert_allclose(angle[inner], 0.5 * tq[inner] / 19.0, atol=1e-12)
    np.testing.assert_allclose(angle, 0.5 * tq / 19.0, atol=1e-6)


# ---- the synthetic orbit constructor ------------------------------------------------------------


def test_centre_pixel_sees_target_and_gsd(cam):
    target = lonlat_to_xyz(30.0, -10.0, 0.0)
    np.testing.assert_allclose(cam.project(target), [200.0, 300.0], atol=1e-7)
    np.testing.assert_allclose(cam.ground_points([[200.0, 300.0]])[0], target, atol=1e-5)
    nadir = make_camera(roll_deg=0.0, pitch_deg=0.0)
    g = nadir.ground_points(np.array([[199.5, 300.0], [200.5, 300.0], [200.0, 299.5], [200.0, 300.5]]))
    across, along = np.linalg.norm(g[1] - g[0]), np.linalg.norm(g[3] - g[2])
    assert across == pytest.approx(1.0, rel=1e-6)  # the nadir GSD asked for
    assert along == pytest.approx(across, rel=1e-4)  # default line period: square lines
    gt = cam.ground_points(np.array([[199.5, 300.0], [200.5, 300.0], [200.0, 299.5], [200.0, 300.5]]))
    assert np.linalg.norm(gt[3] - gt[2]) == pytest.approx(np.linalg.norm(gt[1] - gt[0]), rel=1e-4)


def test_line_time_convention(cam):
    t0, dt = cam.line_scan_rate[0, 1], cam.line_scan_rate[0, 2]
    assert cam.line_scan_rate[0, 0] == 0.5
    np.testing.assert_allclose(cam.line_time([0.0, 0.5, 10.25]), [t0, t0 + 0.5 * dt, t0 + 10.25 * dt], atol=1e-15)
    assert cam.center_time == pytest.approx(t0 + 300.0 * dt, abs=1e-15)
    v = cam.velocity(cam.center_time)
    assert np.linalg.norm(v) == pytest.approx(cam.orbit_info["speed_m_s"], rel=1e-9)


def test_attitude_is_a_rotation_with_tilted_boresight(cam):
    r = cam.attitude(np.array([cam.center_time]))[0]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    down = -cam.position(cam.center_time) / np.linalg.norm(cam.position(cam.center_time))
    off_nadir = math.degrees(math.acos(r[:, 2] @ down))
    assert off_nadir == pytest.approx(math.degrees(math.acos(math.cos(math.radians(12)) * math.cos(math.radians(5)))),
                                      abs=1e-9)


# ---- round trips and hard cases -----------------------------------------------------------------


def test_round_trip_corners_and_just_outside(cam):
    corners = np.array([[0.0, 0.0], [cam.width, 0.0], [0.0, cam.height], [cam.width, cam.height],
                        [0.5, 0.5], [cam.width - 0.5, cam.height - 0.5]])
    outside = np.array([[-3.0, 10.0], [cam.width + 3.0, 10.0], [20.0, -4.0], [20.0, cam.height + 4.0],
                        [-2.0, -2.0], [cam.width + 2.0, cam.height + 2.0]])
    assert round_trip_error(cam, np.vstack([corners, outside, pixel_grid(cam)])) < RT_TOL
    # the outside ones really project outside the image
    back = cam.project(cam.ground_points(outside))
    assert not np.any(cam.in_image(back))


def test_points_at_lunar_radius_keep_float64_precision(cam):
    pix = np.array([[123.25, 456.75]])
    x = cam.ground_points(pix, 0.0)
    # a millimetre along the surface moves the pixel by ~1e-3 px, and that is resolved
    east = LocalFrame(30.0, -10.0).rotation[0]
    shifted = cam.project(x + 1e-3 * east)
    d = np.abs(shifted - cam.project(x)).max()
    assert 2e-4 < d < 5e-3


def test_strong_attitude_jitter_round_trip():
    base = make_camera()
    amp = 0.5 * base.ifov_rad  # a 0.5 px sinusoid
    jit = make_camera(jitter=[{"axis": "roll", "amplitude_rad": amp, "frequency_hz": 37.0, "phase_rad": 0.3},
                              {"axis": "pitch", "amplitude_rad": amp, "frequency_hz": 23.0},
                              {"axis": "yaw", "amplitude_rad": amp, "frequency_hz": 11.0}])
    assert round_trip_error(jit, pixel_grid(jit, pad=2.0, nx=17, ny=31)) < RT_TOL
    # the jitter really moves the image: ground points of the smooth camera shift by up to ~0.5 px
    x = base.ground_points(pixel_grid(base, nx=9, ny=41))
    shift = np.abs(jit.project(x) - base.project(x))
    assert 0.2 < shift.max() < 0.8


def test_grazing_view_at_60_degrees_emission():
    r = MOON.radius
    eta = math.degrees(math.asin(r * math.sin(math.radians(60.0)) / (r + 100e3)))
    cam = make_camera(roll_deg=eta, pitch_deg=0.0, heading_deg=0.0)
    assert cam.orbit_info["emission_deg"] == pytest.approx(60.0, abs=1e-9)
    assert round_trip_error(cam, pixel_grid(cam, pad=2.0)) < RT_TOL


@pytest.mark.parametrize("heading", [0.0, 90.0, 180.0, 300.0])
def test_near_the_south_pole(heading):
    cam = make_camera(lon=45.0, lat=-89.5, altitude_m=50e3, gsd_m=0.5, heading_deg=heading, roll_deg=20.0,
                      pitch_deg=3.0, width=300, height=400)
    np.testing.assert_allclose(cam.project(lonlat_to_xyz(45.0, -89.5, 0.0)), [150.0, 200.0], atol=1e-7)
    assert round_trip_error(cam, pixel_grid(cam, pad=1.0, nx=7, ny=7)) < RT_TOL


def test_over_the_pole_itself():
    cam = make_camera(lon=0.0, lat=-90.0, altitude_m=50e3, gsd_m=0.5, heading_deg=0.0, roll_deg=0.0,
                      pitch_deg=0.0, width=200, height=200)
    assert round_trip_error(cam, pixel_grid(cam, nx=5, ny=5)) < RT_TOL


def test_points_never_seen_give_nan(cam):
    c = cam.position(cam.center_time)
    points = np.stack([
        lonlat_to_xyz(210.0, 10.0, 0.0),  # far side of the Moon
        c * 1.01,  # above the spacecraft, behind the camera
        lonlat_to_xyz(30.0, -4.0, 0.0),  # on the ground track but long after the image
        lonlat_to_xyz(30.0, -16.0, 0.0),  # long before
        np.zeros(3),  # the centre of the Moon: before the acquisition span by far
    ])
    assert np.all(np.isnan(cam.project(points)))
    # far across track yet inside the span: no garbage, either NaN or off the image
    side = cam.ground_points(np.array([[-40000.0, 300.0]]))
    if np.all(np.isfinite(side)):
        p = cam.project(side)
        assert np.all(np.isnan(p)) or not cam.in_image(p).any()


def test_non_finite_input_gives_nan_and_bad_shapes_raise(cam):
    x = cam.ground_points(np.array([[100.0, 100.0]]))[0]
    out = cam.project(np.stack([x, [np.nan, 0.0, 0.0], [np.inf, 1.0, 2.0]]))
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1:]))
    o, d = cam.rays(np.array([[np.nan, 3.0], [10.0, 1e9]]))
    assert np.all(np.isnan(o)) and np.all(np.isnan(d))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        cam.rays(np.zeros((5, 3)))
    with pytest.raises(CameraError):
        cam.project("not numbers")


def test_leading_dimensions_broadcast(cam):
    pix = pixel_grid(cam, nx=4, ny=3).reshape(3, 4, 2)
    o, d = cam.rays(pix)
    assert o.shape == d.shape == (3, 4, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-14)
    x = intersect_sphere(o, d, MOON.radius)
    assert cam.project(x).shape == (3, 4, 2)
    assert cam.project(x[0, 0]).shape == (2,)


lon_box = st.floats(29.97, 30.03)
lat_box = st.floats(-10.03, -9.97)
h_box = st.floats(-1500.0, 2500.0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(col=st.floats(-2.0, 402.0), row=st.floats(-2.0, 602.0), h=h_box)
def test_property_project_of_point_on_ray_returns_pixel(cam, col, row, h):
    pix = np.array([col, row])
    o, d = cam.rays(pix)
    x = intersect_sphere(o, d, MOON.radius + h)
    assert np.all(np.isfinite(x))
    np.testing.assert_allclose(cam.project(x), pix, atol=1e-4)
    # and any point along the ray, not only on the sphere
    np.testing.assert_allclose(cam.project(o + 0.7 * (x - o)), pix, atol=1e-4)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lon=lon_box, lat=lat_box, h=h_box)
def test_property_lonlat_boxes_project_then_cast(cam, lon, lat, h):
    x = lonlat_to_xyz(lon, lat, h)
    pix = cam.project(x)
    if not np.all(np.isfinite(pix)):
        return  # outside the row margin: nothing to check
    o, d = cam.rays(pix)
    # the point lies on the ray of its pixel: distance from the ray below 1e-4 px worth
    v = x - o
    miss = np.linalg.norm(v - (v @ d) * d)
    assert miss < 1e-4 * cam.ifov_rad * np.linalg.norm(v)


# ---- the Jacobian --------------------------------------------------------------------------------


def test_jacobian_matches_central_differences(cam):
    x = cam.ground_points(pixel_grid(cam, nx=4, ny=4), 300.0)
    jac = cam.jacobian(x)
    assert jac.shape == (16, 2, 3)
    num = np.empty_like(jac)
    step = 0.05  # m
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        num[:, :, k] = (cam.project(x + e) - cam.project(x - e)) / (2 * step)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-7)
    assert np.all(np.isnan(cam.jacobian(np.zeros((1, 3)))))


# ---- corrections ---------------------------------------------------------------------------------


def test_zero_correction_is_identity_and_offsets_act(cam):
    x = cam.ground_points(pixel_grid(cam, nx=5, ny=5))
    same = cam.with_correction()
    np.testing.assert_allclose(same.project(x), cam.project(x), atol=1e-9)
    assert same.correction == PushbroomCorrection()
    # shifting the sensor by d moves the image like moving the ground by -d
    d = np.array([3.0, -2.0, 1.5])
    moved = cam.with_correction(position_offset=d)
    np.testing.assert_allclose(moved.project(x), cam.project(x - d), atol=1e-6)
    np.testing.assert_allclose(moved.position(cam.center_time), cam.position(cam.center_time) + d, atol=1e-9)
    # a yaw about the boresight of one IFOV turns the line: edge columns move ~row-wise
    rolled = cam.with_correction(attitude_offset=(cam.ifov_rad, 0.0, 0.0))
    shift = rolled.project(x) - cam.project(x)
    np.testing.assert_allclose(np.abs(shift[:, 0]), 1.0, rtol=0.02)  # roll moves columns by 1 px


def test_drift_is_linear_in_time_from_the_centre(cam):
    drift = np.array([0.0, 0.0, 10.0])
    c2 = cam.with_correction(position_drift=drift)
    t = np.array([cam.center_time - 0.1, cam.center_time, cam.center_time + 0.2])
    np.testing.assert_allclose(c2.position(t) - cam.position(t), np.outer(t - cam.center_time, drift), atol=1e-9)
    rate = (0.0, 0.0, 1e-4)
    c3 = cam.with_correction(attitude_drift=rate)
    r0, r1 = cam.attitude(t), c3.attitude(t)
    np.testing.assert_allclose(r1[1], r0[1], atol=1e-15)  # no change at the centre time
    ang = np.arctan2((r0[2].T @ r1[2])[1, 0], (r0[2].T @ r1[2])[0, 0])
    assert ang == pytest.approx(1e-4 * 0.2, rel=1e-9)


def test_correction_survives_to_dict_and_json(cam):
    c2 = cam.with_correction(position_offset=(1, 2, 3), attitude_offset=(1e-6, -2e-6, 3e-6),
                             position_drift=(0.1, 0, 0), attitude_drift=(0, 1e-7, 0))
    d = json.loads(json.dumps(c2.to_dict()))
    assert d["format"] == "lunar-satnerf/camera" and d["version"] == 1 and d["kind"] == "pushbroom"
    assert d["body"] == "moon"
    assert d["correction"]["position_offset"] == [1.0, 2.0, 3.0]
    back = PushbroomCamera.from_dict(d)
    assert back.correction == c2.correction
    assert back.orbit_info == pytest.approx(cam.orbit_info)
    x = cam.ground_points(pixel_grid(cam, nx=5, ny=5))
    np.testing.assert_allclose(back.project(x), c2.project(x), atol=1e-9)
    assert back.width == cam.width and back.height == cam.height and back.body is MOON
    with pytest.raises(CameraError):
        cam.with_correction(position_offset=(1.0, 2.0))
    with pytest.raises(CameraError):
        cam.with_correction(attitude_offset=(np.nan, 0.0, 0.0))


# ---- serialisation and bad input -----------------------------------------------------------------


def test_distortion_round_trip_and_effect():
    plain = make_camera(width=5064, height=200, gsd_m=0.5)
    dist = make_camera(width=5064, height=200, gsd_m=0.5, distortion_k=1.81e-5)
    assert round_trip_error(dist, pixel_grid(dist, pad=2.0, nx=9, ny=5)) < RT_TOL
    edge = np.array([[0.5, 100.0], [2532.0, 100.0]])
    moved = dist.project(plain.ground_points(edge))[:, 0] - edge[:, 0]
    assert abs(moved[1]) < 1e-6  # none at the boresight column
    assert 10.0 < abs(moved[0]) < 20.0  # ~14 px at the NAC's edge (k y^3, y = 17.7 mm)
    back = PushbroomCamera.from_dict(dist.to_dict())
    np.testing.assert_allclose(back.project(plain.ground_points(edge)), dist.project(plain.ground_points(edge)),
                               atol=1e-9)


def test_from_dict_rejects_broken_descriptions(cam):
    d = cam.to_dict()
    with pytest.raises(CameraFileError, match="kind"):
        PushbroomCamera.from_dict({**d, "kind": "pinhole"})
    broken = {k: v for k, v in d.items() if k != "ephemeris"}
    with pytest.raises(CameraFileError, match="ephemeris"):
        PushbroomCamera.from_dict(broken)
    bad = json.loads(json.dumps(d))
    del bad["attitude"]["quaternions"]
    with pytest.raises(CameraFileError, match="attitude.quaternions"):
        PushbroomCamera.from_dict(bad)
    bad = json.loads(json.dumps(d))
    bad["ephemeris"]["positions"] = bad["ephemeris"]["positions"][:1]
    with pytest.raises(CameraFileError, match="positions"):
        PushbroomCamera.from_dict(bad)


def test_from_orbit_rejects_bad_arguments():
    with pytest.raises(CameraError, match="misses"):
        make_camera(roll_deg=80.0)
    with pytest.raises(CameraError, match="gsd_m"):
        make_camera(gsd_m=0.0)
    with pytest.raises(CameraError, match="finite"):
        make_camera(heading_deg=float("nan"))
    with pytest.raises(CameraError, match="axis"):
        make_camera(jitter=[{"axis": "spin", "amplitude_rad": 1e-6, "frequency_hz": 5.0}])
    with pytest.raises(CameraError, match="width"):
        make_camera(width=0)


def test_help_reads_as_documentation():
    doc = PushbroomCamera.__doc__ + PushbroomCamera.project.__doc__ + PushbroomCamera.from_orbit.__doc__
    for word in ("detector", "row_margin", "NaN", "jitter", "heading"):
        assert word in doc
