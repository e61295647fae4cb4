"""The affine factorisation of near-orthographic views (Tomasi-Kanade, metric upgrade, cameras)."""

from __future__ import annotations

import numpy as np
import pytest

from lunar_satnerf.affine_sfm import AffineError, affine_cameras, complete_tracks, factorise


def _look_at(centre, target=np.zeros(3)):
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _ring(n=8, distance=617e3, off_nadir_deg=30.0, f=2_055_674.48, size=1200, points=60, seed=0):
    """The seed's orbital ring: pinhole views of a 360 m patch with 60 m of relief."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-180, 180, (points, 2)), rng.uniform(-30, 30, points)]
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    views, w = [], np.zeros((2 * n, points))
    for k in range(n):
        az = 2 * np.pi * k / n
        c = distance * np.array([np.sin(np.radians(off_nadir_deg)) * np.cos(az),
                                 np.sin(np.radians(off_nadir_deg)) * np.sin(az), np.cos(np.radians(off_nadir_deg))])
        r = _look_at(c)
        t = -r @ c
        x = (K @ (r @ pts.T + t[:, None])).T
        w[2 * k:2 * k + 2] = (x[:, :2] / x[:, 2:]).T
        views.append((r, t))
    return w, views, np.stack([K] * n), pts


def _relative_errors_deg(est, true):
    errs = []
    for k in range(1, len(true)):
        d = (est[k][0] @ est[0][0].T) @ (true[k][0] @ true[0][0].T).T
        errs.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    return np.array(errs)


def test_the_ring_is_recovered_up_to_its_mirror_image():
    """Perspective pixels of the orbital ring (affine to 3e-4): one of the two mirror images has
    every relative rotation right to 0.01 deg, the other not; distances follow f / scale."""
    w, true, K, pts = _ring()
    motion, shape, centroids = factorise(w)
    assert motion.shape == (16, 3) and shape.shape == (3, 60)
    # rows orthogonal and of equal length after the metric upgrade
    for k in range(8):
        m, n = motion[2 * k], motion[2 * k + 1]
        assert abs(m @ n) < 1e-3 * (m @ m) and np.linalg.norm(m) == pytest.approx(np.linalg.norm(n), rel=1e-3)
    errs = [_relative_errors_deg(c, true) for c in affine_cameras(motion, centroids, K)]
    good, bad = sorted(errs, key=lambda e: e.max())
    assert good.max() < 0.01 and bad.max() > 1.0
    # each camera's points in front of it, at the same distance for every view of the ring
    for cams in affine_cameras(motion, centroids, K):
        depth = np.array([t[2] for _, t in cams])
        assert np.all(depth > 0) and np.ptp(depth) < 1e-3 * depth.mean()


def test_too_few_tracks_and_a_non_rigid_scene_are_errors():
    w, _, _, _ = _ring(points=60)
    with pytest.raises(AffineError, match="at least 3 images and 8 tracks"):
        factorise(w[:, :5])
    rng = np.random.default_rng(1)
    with pytest.raises(AffineError, match="not affine views of one rigid scene"):
        factorise(rng.normal(size=(16, 60)) * np.r_[np.ones(8), 1e-3 * np.ones(8)][:, None])


def test_the_measurement_matrix_keeps_only_the_tracks_every_image_sees():
    keypoints = [np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[5.0, 6.0]]), np.array([[7.0, 8.0], [9.0, 10.0]])]
    tracks = [np.array([[0, 1], [1, 0], [2, 0]]), np.array([[0, 0], [2, 1]])]
    w = complete_tracks(keypoints, tracks)
    np.testing.assert_array_equal(w, [[3.0], [4.0], [5.0], [6.0], [7.0], [8.0]])
