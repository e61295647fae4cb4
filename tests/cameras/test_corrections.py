"""Correction models: zero is the identity, analytic Jacobians agree with differences, RPCs stay RPCs."""

from __future__ import annotations

import numpy as np
import pytest

from cameras import CameraError, ShapeError, load_camera, save_camera
from cameras.corrections import (
    Correction,
    ImageAffineCamera,
    ImageAffineCorrection,
    PinholeCorrection,
    PushbroomPoseCorrection,
    RPCCorrection,
    default_correction,
    left_jacobian_so3,
)
from cameras.frames import EARTH, LocalFrame, lonlat_to_xyz
from cameras.pinhole import PinholeCamera
from cameras.rotations import axis_angle_to_matrix

FRAME = LocalFrame(10.0, 20.0, 0.0)


def _pinhole(distortion=None):
    return PinholeCamera.look_at(FRAME.to_body([3000.0, -2000.0, 50_000.0]), FRAME.to_body([0.0, 0.0, 0.0]),
                                 width=600, height=400, fov_deg=8.0, distortion=distortion)


def _ground(n=40, seed=0, half=2000.0):
    rng = np.random.default_rng(seed)
    return FRAME.to_body(np.c_[rng.uniform(-half, half, (n, 2)), rng.uniform(-100, 100, n)])


def _fd(corr, p, xyz):
    """The base class's central differences, whatever the subclass does."""
    return Correction.linearize(corr, p, xyz)


def test_left_jacobian_matches_numerical():
    w = np.array([0.3, -0.2, 0.5])
    jl = left_jacobian_so3(w)
    eps = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        # Exp(w + d) Exp(w)^-1 = Exp(J_l d)
        m = axis_angle_to_matrix(w + d) @ axis_angle_to_matrix(w).T
        v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2.0
        np.testing.assert_allclose(v / eps, jl[:, k], atol=1e-6)
    np.testing.assert_allclose(left_jacobian_so3(np.zeros(3)), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(left_jacobian_so3([1e-6, 0, 0]), left_jacobian_so3([1.0000001e-6, 0, 0]), atol=1e-12)


@pytest.mark.parametrize("focal", [False, True])
def test_pinhole_jacobians_agree_with_differences(focal):
    cam = _pinhole(distortion=(1e-2, -3e-3, 1e-4, -2e-4))
    corr = PinholeCorrection(cam, focal=focal)
    assert corr.n_params == (7 if focal else 6)
    xyz = _ground()
    np.testing.assert_allclose(corr.project(corr.zeros(), xyz), cam.project(xyz), rtol=0, atol=1e-9)
    p = np.array([2e-4, -1e-4, 3e-3, 15.0, -8.0, 20.0] + ([1e-3] if focal else []))
    pix, jp, jx = corr.linearize(p, xyz)
    pix_f, jp_f, jx_f = _fd(corr, p, xyz)
    np.testing.assert_allclose(pix, pix_f, rtol=0, atol=1e-9)
    np.testing.assert_allclose(jx, jx_f, rtol=1e-9, atol=0)
    # central differences of a smooth map: agreement to ~1e-6 of the column size
    tol = 1e-6 * np.max(np.abs(jp_f), axis=(0, 1))
    assert np.all(np.abs(jp - jp_f) <= tol + 1e-12)


def test_pinhole_corrected_camera_is_standard_and_round_trips(tmp_path):
    cam = _pinhole()
    corr = PinholeCorrection(cam)
    p = np.array([1e-3, 0.0, 0.0, 0.0, 0.0, 0.0])
    new = corr.corrected(p)
    assert isinstance(new, PinholeCamera)
    # a rotation about the camera x axis by w tilts rows by about f * w pixels
    target = FRAME.to_body([0.0, 0.0, 0.0])
    shift = new.project(target) - cam.project(target)
    np.testing.assert_allclose(abs(shift[1]), cam.K[1, 1] * np.tan(1e-3), rtol=1e-3)
    path = save_camera(new, tmp_path / "c.json")
    back = load_camera(path)
    xyz = _ground()
    np.testing.assert_allclose(back.project(xyz), new.project(xyz), rtol=0, atol=1e-9)
    shifted = corr.corrected([0, 0, 0, 10.0, -5.0, 3.0])
    np.testing.assert_allclose(shifted.center - cam.center, [10.0, -5.0, 3.0], atol=1e-8)
    with pytest.raises(ShapeError, match="parameters"):
        corr.corrected(np.zeros(5))


def _pushbroom(**kw):
    from cameras.pushbroom import PushbroomCamera

    return PushbroomCamera.from_orbit(5.0, 15.0, 0.0, altitude_m=50_000, width=300, height=400, gsd_m=2.0,
                                      heading_deg=20.0, roll_deg=4.0, **kw)


@pytest.mark.parametrize("drift", [False, True])
def test_pushbroom_jacobians_agree_with_differences(drift):
    cam = _pushbroom()
    corr = PushbroomPoseCorrection(cam, drift=drift)
    fr = LocalFrame(5.0, 15.0, 0.0)
    rng = np.random.default_rng(1)
    xyz = fr.to_body(np.c_[rng.uniform(-250, 250, (30, 2)), rng.uniform(-30, 30, 30)])
    np.testing.assert_allclose(corr.project(corr.zeros(), xyz), cam.project(xyz), rtol=0, atol=1e-9)
    p = np.array([4.0, -3.0, 2.0, 1e-4, -2e-4, 3e-4] + ([0.5, 0.2, -0.1, 1e-5, 2e-5, -3e-5] if drift else []))
    pix, jp, jx = corr.linearize(p, xyz)
    pix_f, jp_f, _ = _fd(corr, p, xyz)
    ok = np.all(np.isfinite(pix), axis=1)
    assert ok.sum() > 20
    np.testing.assert_allclose(pix[ok], pix_f[ok], rtol=0, atol=1e-9)
    scale = np.max(np.abs(jp_f[ok]), axis=(0, 1))
    assert np.all(np.abs(jp[ok] - jp_f[ok]) <= 1e-5 * scale)


def test_pushbroom_correction_adds_to_an_existing_one():
    cam = _pushbroom().with_correction(attitude_offset=(1e-4, 0.0, 0.0))
    corr = PushbroomPoseCorrection(cam, drift=True)
    new = corr.corrected(np.r_[np.zeros(3), [2e-4, 0, 0], np.zeros(6)])
    assert new.correction.attitude_offset == pytest.approx((3e-4, 0.0, 0.0))
    assert corr.corrected(corr.zeros()).correction == cam.correction


@pytest.fixture
def ikonos(rpc_dir):
    return load_camera(rpc_dir / "rpc_IKONOS.txt", body=EARTH)


def _rpc_ground(rpc, n=50, seed=2):
    rng = np.random.default_rng(seed)
    lon = rpc.lon_off + rng.uniform(-0.8, 0.8, n) * abs(rpc.lon_scale)
    lat = rpc.lat_off + rng.uniform(-0.8, 0.8, n) * abs(rpc.lat_scale)
    h = rpc.height_off + rng.uniform(-0.8, 0.8, n) * abs(rpc.height_scale)
    return lonlat_to_xyz(lon, lat, h, rpc.body)


def test_rpc_translation_is_an_exact_reparametrisation(ikonos, tmp_path):
    corr = RPCCorrection(ikonos)
    assert corr.names == ("t_col", "t_row")
    xyz = _rpc_ground(ikonos)
    t = np.array([12.25, -7.5])
    new = corr.corrected(t)
    assert type(new) is type(ikonos)
    np.testing.assert_allclose(new.project(xyz), ikonos.project(xyz) + t, rtol=0, atol=1e-8)
    # written as a vendor RPC text file and read back by the ordinary reader
    path = save_camera(new, tmp_path / "adj_rpc.txt")
    back = load_camera(path, body=EARTH)
    np.testing.assert_allclose(back.project(xyz), ikonos.project(xyz) + t, rtol=0, atol=1e-6)


def test_rpc_affine_exact_and_refit(ikonos):
    xyz = _rpc_ground(ikonos, n=80)
    corr = RPCCorrection(ikonos, affine=True)
    base = ikonos.project(xyz)
    # no cross terms: exact through offsets and scales
    p = np.array([3.0, -2.0, 4.0, 0.0, 0.0, -6.0])
    want = corr.corrected(p).project(xyz)
    np.testing.assert_allclose(want, ImageAffineCamera(ikonos, p[:2], p[2:].reshape(2, 2)).project(xyz), atol=1e-8)
    # cross terms with a common denominator: exact too
    c = ikonos.coeffs.copy()
    c[3] = c[1]
    common = ikonos.copy(coeffs=c)
    corr_c = RPCCorrection(common, affine=True)
    p = np.array([3.0, -2.0, 4.0, 5.0, -3.0, -6.0])
    np.testing.assert_allclose(corr_c.corrected(p).project(xyz),
                               ImageAffineCamera(common, p[:2], p[2:].reshape(2, 2)).project(xyz), rtol=0, atol=1e-7)
    assert np.array_equal(ikonos.coeffs[1], ikonos.coeffs[3])  # IKONOS has one denominator


def test_rpc_affine_refit_for_distinct_denominators(rpc_dir):
    wv2 = load_camera(rpc_dir / "rpc_WV2.xml", body=EARTH)
    assert not np.allclose(wv2.coeffs[1], wv2.coeffs[3])
    corr = RPCCorrection(wv2, affine=True)
    p = np.array([3.0, -2.0, 4.0, 5.0, -3.0, -6.0])
    refit = corr.corrected(p)
    assert refit.fit_report is not None
    xyz = _rpc_ground(wv2, n=200, seed=5)
    want = ImageAffineCamera(wv2, p[:2], p[2:].reshape(2, 2)).project(xyz)
    err = np.linalg.norm(refit.project(xyz) - want, axis=1)
    assert np.max(err) < 0.01


def test_rpc_jacobians(ikonos):
    corr = RPCCorrection(ikonos, affine=True)
    xyz = _rpc_ground(ikonos, n=20)
    p = np.array([1.0, 2.0, 3.0, -1.0, 0.5, 2.0])
    pix, jp, jx = corr.linearize(p, xyz)
    pix_f, jp_f, jx_f = _fd(corr, p, xyz)
    np.testing.assert_allclose(pix, pix_f, atol=1e-9)
    np.testing.assert_allclose(jp, jp_f, atol=1e-6)
    np.testing.assert_allclose(jx, jx_f, rtol=1e-9, atol=1e-12)


def test_image_affine_camera_inverts():
    cam = _pinhole()
    acam = ImageAffineCamera(cam, [5.0, -3.0], [[2.0, -1.0], [0.5, 3.0]])
    pix = np.array([[10.5, 20.5], [300.0, 200.0], [599.0, 1.0]])
    np.testing.assert_allclose(acam.apply(acam.invert(pix)), pix, atol=1e-10)
    o, d = acam.rays(pix)
    xyz = o + d * 50_000.0
    np.testing.assert_allclose(acam.project(xyz), pix, atol=1e-6)
    with pytest.raises(CameraError, match="singular"):
        ImageAffineCamera(cam, [0, 0], [[-300.0, 0.0], [0.0, 0.0]])
    corr = ImageAffineCorrection(cam)
    assert isinstance(corr.corrected([1.0, 2.0]), ImageAffineCamera)


def test_default_correction_per_kind(ikonos):
    assert isinstance(default_correction(_pinhole()), PinholeCorrection)
    assert isinstance(default_correction(_pushbroom(), drift=True), PushbroomPoseCorrection)
    assert default_correction(_pushbroom(), drift=True).n_params == 12
    assert isinstance(default_correction(ikonos), RPCCorrection)
    assert isinstance(default_correction(ImageAffineCamera(_pinhole(), [0, 0])), ImageAffineCorrection)
    with pytest.raises(CameraError, match="PinholeCamera"):
        PinholeCorrection(ikonos)
    with pytest.raises(CameraError, match="Camera"):
        ImageAffineCorrection("not a camera")
    with pytest.raises(CameraError, match="positive"):
        PinholeCorrection(_pinhole(), pointing_sigma_rad=-1.0)
