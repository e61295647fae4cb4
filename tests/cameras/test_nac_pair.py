"""The real LRO NAC stereo pair (M1121188383LE, M1121202582LE), checked against code we did not write.

The independent route below reads the raw description with scipy (cubic Hermite positions,
scipy's slerp attitude) and hand-written usgscsm focal-plane conventions, then intersects the
sphere by the textbook quadratic; the camera must agree with it to centimetres. Getting the
line-time half-line offset, the boresight sign or the quaternion order wrong moves a point by
half a metre or more.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline
from scipy.spatial.transform import Rotation, Slerp

from cameras import PushbroomCamera
from cameras.frames import MOON
from tests.conftest import data_file


@pytest.fixture(scope="module")
def pair(pair_paths):
    out = []
    for path in pair_paths:
        with open(path) as fh:
            isd = json.load(fh)
        out.append((isd, PushbroomCamera.from_isd(path)))
    return out


@pytest.fixture(scope="module")
def pair_paths():
    return (data_file("lro_nac/M1121188383LE.json", "cameras/lro_nac/M1121188383LE.json"),
            data_file("lro_nac/M1121202582LE.json", "cameras/lro_nac/M1121202582LE.json"))


def independent_ground_point(isd, col, row):
    """Where the description's pose looks through pixel (col, row) onto the Moon's sphere."""
    line0, t_start, period = isd["line_scan_rate"][0]
    t = t_start + period * (row - line0 + 0.5)  # usgscsm getImageTime, relative to the centre time
    pos = np.array(isd["sensor_position"]["positions"])
    vel = np.array(isd["sensor_position"]["velocities"])
    te = isd["t0_ephemeris"] + isd["dt_ephemeris"] * np.arange(len(pos))
    c = CubicHermiteSpline(te, pos, vel, axis=0)(t)
    q = np.array(isd["sensor_orientation"]["quaternions"])  # x, y, z, w; sensor to body
    tq = isd["t0_quaternion"] + isd["dt_quaternion"] * np.arange(len(q))
    r = Slerp(tq, Rotation.from_quat(q))([t]).as_matrix()[0]
    # focal plane of the detector line (usgscsm computeDistortedFocalPlaneCoordinates, line 0)
    lines, samples = isd["focal2pixel_lines"], isd["focal2pixel_samples"]
    centre = isd["detector_center"]
    t1 = isd["starting_detector_line"] - centre["line"] - lines[0]
    t2 = col * isd["detector_sample_summing"] + isd["starting_detector_sample"] - centre["sample"] - samples[0]
    x, y = np.linalg.solve([[lines[1], lines[2]], [samples[1], samples[2]]], [t1, t2])
    k = isd["optical_distortion"]["lrolrocnac"]["coefficients"][0]
    y = y / (1.0 + k * y * y)  # LROC NAC: undistort along the line only
    look = r @ np.array([x, y, isd["focal_length_model"]["focal_length"]])
    look /= np.linalg.norm(look)
    radius = isd["radii"]["semimajor"] * 1000.0
    b = 2.0 * look @ c
    cc = c @ c - radius * radius
    s = (-b - np.sqrt(b * b - 4.0 * cc)) / 2.0
    return c + s * look


@pytest.mark.parametrize("which", [0, 1])
def test_centre_pixels_of_first_middle_last_lines(pair, which):
    isd, cam = pair[which]
    for row in (0.5, cam.height / 2.0, cam.height - 0.5):
        # the centre pixel, the boresight column and both edges (where the distortion is ~14 px)
        for col in (cam.width / 2.0, 2547.5, 0.5, cam.width - 0.5):
            g = cam.ground_points(np.array([col, row]))
            ref = independent_ground_point(isd, col, row)
            assert np.linalg.norm(g - ref) < 0.02  # metres; the GSD is ~1.1 m
            np.testing.assert_allclose(cam.project(ref), [col, row], atol=0.03)


def test_pair_geometry(pair):
    """~15 deg off nadir from ~110 km; footprints ~54 km long, ~6 km wide, overlapping."""
    (_, a), (_, b) = pair
    for cam in (a, b):
        t = cam.center_time
        p = cam.position(t)
        off = np.degrees(np.arccos(cam.attitude(t)[:, 2] @ (-p / np.linalg.norm(p))))
        assert 14.0 < off < 17.0
        assert 105e3 < np.linalg.norm(p) - MOON.radius < 115e3
        ends = cam.ground_points(np.array([[cam.width / 2, 0.0], [cam.width / 2, cam.height]]))
        assert 50e3 < np.linalg.norm(ends[1] - ends[0]) < 60e3
        sides = cam.ground_points(np.array([[0.0, cam.height / 2], [cam.width, cam.height / 2]]))
        assert 5.5e3 < np.linalg.norm(sides[1] - sides[0]) < 6.5e3
    cc, rr = np.meshgrid(np.linspace(0, a.width, 11), np.linspace(0, a.height, 41))
    pix = np.stack([cc.ravel(), rr.ravel()], axis=-1)
    assert a.in_image(a.project(b.ground_points(pix))).mean() > 0.7
    assert b.in_image(b.project(a.ground_points(pix))).mean() > 0.7
    # a real stereo pair: the two views of the scene centre converge by ~34 deg, one either side
    g = a.ground_points(np.array([a.width / 2, a.height / 2]))
    qb = b.project(g)
    va = a.position(a.center_time) - g
    vb = b.position(b.line_time(qb[1])) - g
    conv = np.degrees(np.arccos(va @ vb / np.linalg.norm(va) / np.linalg.norm(vb)))
    assert 25.0 < conv < 40.0


@pytest.mark.parametrize("which", [0, 1])
def test_round_trip_over_the_whole_image(pair, which):
    _, cam = pair[which]
    cc, rr = np.meshgrid(np.linspace(0.0, cam.width, 17), np.linspace(0.0, cam.height, 65))
    pix = np.stack([cc.ravel(), rr.ravel()], axis=-1)
    rng = np.random.default_rng(which)
    rand = np.stack([rng.uniform(0, cam.width, 20000), rng.uniform(0, cam.height, 20000)], axis=-1)
    for h in (-1000.0, 0.0, 1000.0):
        for p in (pix, rand):
            back = cam.project(cam.ground_points(p, h))
            assert np.all(np.isfinite(back))
            assert np.max(np.abs(back - p)) < 1e-6  # the issue asks 1e-4 px


def test_jacobian_on_the_real_camera(pair):
    _, cam = pair[0]
    x = cam.ground_points(np.array([[10.0, 100.0], [2532.0, 26112.0], [5000.0, 52000.0]]), 250.0)
    jac = cam.jacobian(x)
    num = np.empty_like(jac)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 0.1
        num[:, :, k] = (cam.project(x + e) - cam.project(x - e)) / 0.2
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-6)
    # roughly one pixel per metre on the ground (GSD ~1.1 m)
    assert 0.5 < np.linalg.norm(jac[1, 0]) < 1.5 and 0.5 < np.linalg.norm(jac[1, 1]) < 1.5
