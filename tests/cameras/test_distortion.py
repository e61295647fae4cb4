"""Brown distortion: round trips, OpenCV agreement, Jacobian, the fold, bad coefficients."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras.distortion import BrownDistortion
from cameras.errors import CameraError, ShapeError

DIST = BrownDistortion(-0.12, 0.03, 4e-4, -7e-4)


@settings(max_examples=60, deadline=None)
@given(u=st.floats(-0.6, 0.6), v=st.floats(-0.6, 0.6))
def test_undistort_inverts_distort(u, v):
    uv = np.array([u, v])
    back = DIST.undistort(DIST.distort(uv))
    np.testing.assert_allclose(back, uv, atol=1e-13, rtol=0)


def test_matches_opencv_project_points():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)])
    K = np.array([[900.0, 0.0, 320.0], [0.0, 910.0, 240.0], [0.0, 0.0, 1.0]])
    got, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(DIST.to_list()))
    ours = DIST.distort(pts[:, :2]) @ K[:2, :2].T + K[:2, 2]
    np.testing.assert_allclose(ours, got[:, 0, :], atol=1e-9, rtol=0)


def test_undistort_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(2)
    uvd = np.column_stack([rng.uniform(-0.3, 0.3, 40), rng.uniform(-0.3, 0.3, 40)])
    K = np.eye(3)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    got = cv2.undistortPoints(uvd[:, None, :], K, np.array(DIST.to_list()), None, None, None, crit)[:, 0, :]
    np.testing.assert_allclose(DIST.undistort(uvd), got, atol=1e-9, rtol=0)


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-0.5, 0.5, (20, 2))
    J = DIST.jacobian(uv)
    eps = 1e-6
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        num = (DIST.distort(uv + d) - DIST.distort(uv - d)) / (2 * eps)
        np.testing.assert_allclose(J[..., k], num, atol=1e-8, rtol=0)


def test_fold_gives_nan_not_a_wrong_branch():
    d = BrownDistortion(-0.5, 0.0, 0.0, 0.0)  # u (1 - 0.5 u^2) folds at u = sqrt(2/3)
    out = d.distort(np.array([[0.9, 0.0], [0.5, 0.0]]))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
    # a distorted radius beyond the fold's maximum has no undistorted point
    assert np.isnan(d.undistort(np.array([0.6, 0.0]))).all()


def test_nan_input_gives_nan():
    out = DIST.undistort(np.array([[np.nan, 0.1], [0.1, 0.1]]))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_bad_coefficients():
    with pytest.raises(CameraError, match="four numbers"):
        BrownDistortion.from_value([0.1, 0.2, 0.3])
    with pytest.raises(CameraError, match="NaN"):
        BrownDistortion(np.nan, 0.0, 0.0, 0.0)
    with pytest.raises(CameraError, match="unknown distortion keys"):
        BrownDistortion.from_value({"k1": 0.1, "k3": 0.2})
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        DIST.distort(np.zeros((4, 3)))
