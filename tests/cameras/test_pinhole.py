"""Pinhole camera: look_at, projection at lunar radius, rays, Jacobian, OpenCV, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import MOON, LocalFrame, PinholeCamera, lonlat_to_xyz
from cameras.errors import CameraError, ShapeError

SITE = (3.6, 26.1)  # Hadley-Apennine
TARGET = lonlat_to_xyz(*SITE, 0.0)


def oblique_camera(distortion=(-0.08, 0.012, 3e-4, -5e-4)):
    eye = LocalFrame(*SITE).to_body([-30e3, 20e3, 90e3])
    return PinholeCamera.look_at(eye, TARGET, width=1024, height=768, fov_deg=25.0, distortion=distortion)


def test_look_at_centres_the_target_and_is_north_up_from_nadir():
    cam = PinholeCamera.look_at(lonlat_to_xyz(*SITE, 50e3), TARGET, width=1000, height=800, focal_px=5000.0)
    np.testing.assert_allclose(cam.project(TARGET), [500.0, 400.0], atol=1e-9)
    frame = LocalFrame(*SITE)
    north, east = cam.project(frame.to_body([[0, 100.0, 0], [100.0, 0, 0]]))
    assert north[1] < 400.0 and abs(north[0] - 500.0) < 1e-6  # straight up the image
    assert east[0] > 500.0 and abs(east[1] - 400.0) < 1e-6  # to the right
    np.testing.assert_allclose(cam.center, lonlat_to_xyz(*SITE, 50e3), atol=1e-9)
    assert cam.K[0, 0] == 5000.0


def test_look_at_fov_and_horizontal_fallback():
    cam = PinholeCamera.look_at(lonlat_to_xyz(0, 0, 1e5), lonlat_to_xyz(0, 0, 0), width=200, height=100, fov_deg=90.0)
    assert cam.K[0, 0] == pytest.approx(100.0, rel=1e-12)
    # looking due north along the meridian: north is parallel to the view; radial up is used
    frame = LocalFrame(0.0, 0.0)
    eye = frame.to_body([0.0, -1000.0, 0.0])
    cam = PinholeCamera.look_at(eye, frame.origin, width=100, height=100, focal_px=100.0)
    above = cam.project(frame.to_body([0.0, 0.0, 10.0]))
    assert above[1] < 50.0


def test_look_at_rejects_bad_input():
    with pytest.raises(CameraError, match="exactly one"):
        PinholeCamera.look_at(TARGET * 1.1, TARGET, width=10, height=10, focal_px=5.0, fov_deg=3.0)
    with pytest.raises(CameraError, match="coincide"):
        PinholeCamera.look_at(TARGET, TARGET, width=10, height=10, focal_px=5.0)
    with pytest.raises(CameraError, match="parallel"):
        PinholeCamera.look_at(TARGET * 1.1, TARGET, width=10, height=10, focal_px=5.0, up=TARGET)
    with pytest.raises(ShapeError, match=r"\(2,\)"):
        PinholeCamera.look_at(TARGET[:2], TARGET, width=10, height=10, focal_px=5.0)
    with pytest.raises(CameraError, match="NaN"):
        PinholeCamera.look_at(np.array([np.nan, 0, 0]), TARGET, width=10, height=10, focal_px=5.0)


@settings(max_examples=50, deadline=None)
@given(col=st.floats(0.0, 1024.0), row=st.floats(0.0, 768.0), dist=st.floats(1e3, 3e5))
def test_point_on_ray_projects_back(col, row, dist):
    cam = oblique_camera()
    o, d = cam.rays(np.array([col, row]))
    np.testing.assert_allclose(np.linalg.norm(d), 1.0, atol=1e-15)
    back = cam.project(o + dist * d)
    np.testing.assert_allclose(back, [col, row], atol=1e-6, rtol=0)


def test_rays_hit_the_surface_where_projection_says():
    cam = oblique_camera()
    lon = SITE[0] + np.linspace(-0.05, 0.05, 7)
    lat = SITE[1] + np.linspace(-0.05, 0.05, 7)
    pts = lonlat_to_xyz(*np.meshgrid(lon, lat), 120.0)
    pix = cam.project(pts)
    o, d = cam.rays(pix)
    along = np.sum((pts - o) * d, axis=-1)
    miss = np.linalg.norm(o + along[..., None] * d - pts, axis=-1)
    assert miss.max() < 1e-6  # metres, at lunar radius: float64 throughout


def test_lunar_radius_precision():
    cam = PinholeCamera.look_at(lonlat_to_xyz(*SITE, 100e3), TARGET, width=4000, height=4000, focal_px=1e5)
    # 1 mm across the view at 100 km with f = 1e5 px is 1e-3 px: resolved to 1e-9 px
    step = LocalFrame(*SITE).to_body([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    p = cam.project(step)
    assert p[1, 0] - p[0, 0] == pytest.approx(1e-3, rel=1e-6)
    assert cam.project(step.astype(np.float32).astype(np.float64))[1, 0] != p[1, 0]


def test_behind_and_non_finite_points_are_nan():
    cam = oblique_camera()
    o, d = cam.rays(np.array([500.0, 400.0]))
    pts = np.stack([o - 1000.0 * d, o, o + 1000.0 * d, [np.nan, 0, 0], [np.inf, 0, 0]])
    with np.errstate(all="raise"):
        out = cam.project(pts)
    assert np.isnan(out[:2]).all() and np.isnan(out[3:]).all()
    np.testing.assert_allclose(out[2], [500.0, 400.0], atol=1e-6)


def test_shapes_broadcast_and_bad_shapes_raise():
    cam = oblique_camera(None)
    pts = np.broadcast_to(TARGET, (4, 5, 3))
    assert cam.project(pts).shape == (4, 5, 2)
    o, d = cam.rays(np.zeros((2, 3, 2)))
    assert o.shape == d.shape == (2, 3, 3)
    with pytest.raises(ShapeError, match=r"got \(4, 2\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        cam.rays(np.zeros(3))


def test_constructor_rejects_bad_matrices():
    cam = oblique_camera(None)
    with pytest.raises(ShapeError, match=r"\(3, 3\)"):
        PinholeCamera(np.eye(2), cam.R, cam.t, 10, 10)
    with pytest.raises(CameraError, match="NaN"):
        PinholeCamera(np.full((3, 3), np.nan), cam.R, cam.t, 10, 10)
    with pytest.raises(CameraError, match="rotation"):
        PinholeCamera(cam.K, 2.0 * cam.R, cam.t, 10, 10)
    with pytest.raises(CameraError, match="last row"):
        PinholeCamera(np.ones((3, 3)), cam.R, cam.t, 10, 10)
    with pytest.raises(CameraError, match="positive integer"):
        PinholeCamera(cam.K, cam.R, cam.t, 0, 10)


def test_jacobian_matches_central_differences():
    cam = oblique_camera()
    rng = np.random.default_rng(5)
    pts = lonlat_to_xyz(SITE[0] + rng.uniform(-0.05, 0.05, 10), SITE[1] + rng.uniform(-0.05, 0.05, 10),
                        rng.uniform(-500, 500, 10))
    J = cam.jacobian(pts)
    assert J.shape == (10, 2, 3)
    h = 0.5  # metres; the camera is ~100 km away
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (cam.project(pts + d) - cam.project(pts - d)) / (2 * h)
        np.testing.assert_allclose(J[..., k], num, rtol=1e-6, atol=1e-9)


def test_matches_opencv_with_half_pixel_shift():
    cv2 = pytest.importorskip("cv2")
    cam = oblique_camera()
    rng = np.random.default_rng(6)
    pts = lonlat_to_xyz(SITE[0] + rng.uniform(-0.05, 0.05, 30), SITE[1] + rng.uniform(-0.05, 0.05, 30), 0.0)
    K_cv = cam.K.copy()
    K_cv[:2, 2] -= 0.5  # OpenCV: top-left pixel centre at (0, 0)
    rvec, _ = cv2.Rodrigues(cam.R)
    got, _ = cv2.projectPoints(pts - cam.center, rvec, np.zeros(3), K_cv, np.array(cam.distortion.to_list()))
    np.testing.assert_allclose(cam.project(pts), got[:, 0, :] + 0.5, atol=1e-7)


def test_to_dict_round_trip_is_exact():
    cam = oblique_camera()
    d = cam.to_dict()
    assert d["format"] == "lunar-satnerf/camera" and d["kind"] == "pinhole" and d["body"] == "moon"
    back = PinholeCamera.from_dict(d)
    for name in ("K", "R", "t"):
        assert np.array_equal(getattr(back, name), getattr(cam, name))
    assert back.distortion == cam.distortion
    with pytest.raises(CameraError, match="lacks"):
        PinholeCamera.from_dict({"kind": "pinhole"})
    assert back.body is MOON
