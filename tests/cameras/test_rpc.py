"""RPC camera: GDAL and rpcm agreement on real files, round-trip properties, hard cases."""

from __future__ import annotations

import importlib.util
import sys
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import EARTH, MOON, RPCCamera, lonlat_to_xyz, xyz_to_lonlat
from cameras.errors import CameraError, ShapeError
from cameras.rpc_io import read_rpc_text, read_rpc_xml, read_satnerf_json, rpc_to_gdal_metadata
from tests.conftest import data_file

REAL = {
    "rpc_IKONOS.txt": read_rpc_text,
    "rpc_WV2.xml": read_rpc_xml,
    "JAX_068_001_RGB.json": read_satnerf_json,
}


def real_camera(name):
    return REAL[name](data_file(f"cameras/rpc/{name}"), body=EARTH)


def synthetic_rpc(body=MOON):
    """A lunar RPC with realistic structure: near-affine, mild cubic terms and denominators."""
    rng = np.random.default_rng(42)
    c = np.zeros((4, 20))
    c[0, :4] = [0.001, 0.04, -1.02, 0.03]
    c[2, :4] = [-0.002, 0.99, 0.05, -0.02]
    c[[0, 2], 4:] = rng.normal(0.0, 2e-3, (2, 16))
    c[[1, 3], 0] = 1.0
    c[[1, 3], 1:] = rng.normal(0.0, 1e-3, (2, 19))
    return RPCCamera(c, line_off=1023.5, samp_off=1535.5, lat_off=26.1, lon_off=3.6, height_off=-200.0,
                     line_scale=1024.0, samp_scale=1536.0, lat_scale=0.04, lon_scale=0.05,
                     height_scale=1500.0, body=body)


def box_points(cam, n, extend=1.0, seed=0):
    rng = np.random.default_rng(seed)
    L, P, H = (rng.uniform(-extend, extend, n) for _ in range(3))
    return cam.lon_off + L * cam.lon_scale, cam.lat_off + P * cam.lat_scale, cam.height_off + H * cam.height_scale


# ---- agreement with GDAL (rasterio.transform.RPCTransformer) and rpcm -------------------------


def gdal(cam, **opts):
    from rasterio.rpc import RPC
    from rasterio.transform import RPCTransformer

    return RPCTransformer(RPC.from_gdal(rpc_to_gdal_metadata(cam)), **opts)


@pytest.mark.parametrize("name", sorted(REAL))
def test_project_and_localize_agree_with_gdal(name):
    from rasterio.transform import TransformDirection

    cam = real_camera(name)
    lon, lat, h = box_points(cam, 2000, extend=1.2)
    pix = cam.project_lonlat(lon, lat, h)
    with gdal(cam) as tr:
        gc, gr = tr._transform(lon, lat, h, transform_direction=TransformDirection.reverse)
    np.testing.assert_allclose(pix, np.column_stack([gc, gr]), atol=1e-6, rtol=0)
    lo, la, ok = cam.localize(pix, h, return_converged=True)
    assert ok.all()
    with gdal(cam, RPC_PIXEL_ERROR_THRESHOLD=1e-9, RPC_MAX_ITERATIONS=50) as tr:
        glo, gla = tr._transform(pix[:, 0].copy(), pix[:, 1].copy(), h, transform_direction=TransformDirection.forward)
    np.testing.assert_allclose(lo, glo, atol=1e-6, rtol=0)
    np.testing.assert_allclose(la, gla, atol=1e-6, rtol=0)
    np.testing.assert_allclose(lo, lon, atol=1e-9, rtol=0)
    np.testing.assert_allclose(la, lat, atol=1e-9, rtol=0)


@pytest.fixture(scope="module")
def rpcm_model():
    """rpcm's RPCModel, imported without its srtm4 dependency (only rpc_model is needed)."""
    try:
        from rpcm.rpc_model import RPCModel

        return RPCModel
    except ModuleNotFoundError as exc:
        if exc.name != "srtm4":
            pytest.skip(f"rpcm is not installed ({exc})")
    spec = importlib.util.find_spec("rpcm")
    saved = {k: v for k, v in sys.modules.items() if k == "rpcm" or k.startswith("rpcm.")}
    shell = types.ModuleType("rpcm")
    shell.__path__ = list(spec.submodule_search_locations)
    sys.modules["rpcm"] = shell
    try:
        from rpcm.rpc_model import RPCModel
    finally:
        for k in [k for k in sys.modules if k == "rpcm" or k.startswith("rpcm.")]:
            del sys.modules[k]
        sys.modules.update(saved)
    return RPCModel


@pytest.mark.parametrize("name", ["rpc_IKONOS.txt", "rpc_WV2.xml"])
def test_agrees_with_rpcm_half_a_pixel_apart(name, rpcm_model):
    cam = real_camera(name)
    ref = rpcm_model({k: v for k, v in rpc_to_gdal_metadata(cam).items()}, dict_format="geotiff")
    lon, lat, h = box_points(cam, 500)
    col, row = ref.projection(lon, lat, h)
    np.testing.assert_allclose(cam.project_lonlat(lon, lat, h), np.column_stack([col, row]) + 0.5, atol=1e-6)
    rlon, rlat = ref.localization(col, row, h)
    lo, la = cam.localize(np.column_stack([col, row]) + 0.5, h)
    np.testing.assert_allclose(lo, rlon, atol=1e-6)
    np.testing.assert_allclose(la, rlat, atol=1e-6)


# ---- properties over lon / lat / height boxes --------------------------------------------------

CAM = synthetic_rpc()


@settings(max_examples=80, deadline=None)
@given(L=st.floats(-1.3, 1.3), P=st.floats(-1.3, 1.3), H=st.floats(-2.0, 2.0))
def test_localize_then_project_returns_the_pixel(L, P, H):
    lon, lat = CAM.denormalize_ground(L, P)
    h = CAM.height_off + H * CAM.height_scale  # up to twice beyond the normalisation range
    pix = CAM.project_lonlat(lon, lat, h)
    lo, la, ok = CAM.localize(pix, h, return_converged=True)
    assert ok
    np.testing.assert_allclose(CAM.project_lonlat(lo, la, h), pix, atol=1e-6, rtol=0)


@settings(max_examples=40, deadline=None)
@given(col=st.floats(-1000.0, 4000.0), row=st.floats(-800.0, 3000.0))
def test_rays_end_on_the_pixel(col, row):
    """Pixels inside and well outside the 3072 x 2048 image."""
    o, d = CAM.rays(np.array([col, row]))
    h0, h1 = CAM.altitude_range
    np.testing.assert_allclose(CAM.project(o), [col, row], atol=1e-6, rtol=0)
    assert xyz_to_lonlat(o)[2] == pytest.approx(h1, abs=1e-6)
    # the far end: where the line of sight crosses h_min
    bottom = o + d * np.linalg.norm(lonlat_to_xyz(*CAM.localize([col, row], h0), h0) - o)
    np.testing.assert_allclose(CAM.project(bottom), [col, row], atol=1e-6, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(d), 1.0, atol=1e-15)


def test_rays_at_lunar_radius_are_float64():
    o, d = CAM.rays(CAM.pixel_grid(512.0))
    assert o.dtype == d.dtype == np.float64
    assert np.all(np.abs(np.linalg.norm(o, axis=-1) - MOON.radius - CAM.altitude_range[1]) < 1e-6)
    # millimetre moves on the ground are resolved (no single-precision rounding, 0.125 m there)
    p = lonlat_to_xyz(3.6, 26.1, 0.0)
    e = np.array([1e-3, 0.0, 0.0])
    shift = CAM.project(p + e) - CAM.project(p)
    np.testing.assert_allclose(shift, CAM.jacobian(p) @ e, rtol=1e-4)


def test_altitude_range_default_and_settable():
    assert CAM.altitude_range == (-1700.0, 1300.0)
    cam = CAM.copy(altitude_range=(-50.0, 80.0))
    o, _ = cam.rays([10.0, 20.0])
    assert xyz_to_lonlat(o)[2] == pytest.approx(80.0, abs=1e-6)
    with pytest.raises(CameraError, match="altitude_range"):
        CAM.copy(altitude_range=(5.0, -5.0))


# ---- hard cases --------------------------------------------------------------------------------


def pole_rpc():
    """Sample denominator 1 + 2 L: a pole at L = -1/2, inside the normalised cube."""
    c = np.zeros((4, 20))
    c[0, 2] = c[2, 1] = 1.0
    c[1, 0] = 1.0
    c[3, 0], c[3, 1] = 1.0, 2.0
    return RPCCamera(c, line_off=99.5, samp_off=99.5, lat_off=0.0, lon_off=0.0, height_off=0.0,
                     line_scale=100.0, samp_scale=100.0, lat_scale=0.01, lon_scale=0.01, height_scale=100.0)


def test_denominator_near_zero_is_nan_never_inf():
    cam = pole_rpc()
    L = np.concatenate([np.linspace(-1, 1, 20001), [-0.5, -0.5 + 1e-12, -0.5 - 1e-15]])
    with np.errstate(all="raise"):
        pix = cam.project_normalized(L, 0.3, 0.0)
    assert not np.isinf(pix).any()
    assert np.isnan(pix[-3:]).all()
    assert np.isfinite(pix[np.abs(1 + 2 * L) > 1e-6]).all()
    J = cam.jacobian_lonlat(-0.005, 0.0, 0.0)  # L = -0.5
    assert np.isnan(J).all()


def test_unreachable_pixels_are_nan_with_a_false_mask():
    c = np.zeros((4, 20))
    c[0, 2] = 1.0
    c[2, 7] = 1.0  # samp = L^2 >= 0: no ground point has a negative normalised column
    c[[1, 3], 0] = 1.0
    cam = RPCCamera(c, line_off=0.0, samp_off=0.0, lat_off=0.0, lon_off=0.0, height_off=0.0, line_scale=100.0,
                    samp_scale=100.0, lat_scale=0.01, lon_scale=0.01, height_scale=100.0, width=200, height=200)
    pix = np.array([[-50.0, 10.0], [25.5, 10.0], [np.nan, 3.0]])
    lon, lat, ok = cam.localize(pix, 0.0, return_converged=True)
    assert ok.tolist() == [False, True, False]
    assert np.isnan(lon[[0, 2]]).all() and np.isnan(lat[[0, 2]]).all()
    np.testing.assert_allclose(cam.project_lonlat(lon[1], lat[1], 0.0), pix[1], atol=1e-6)
    lon2, lat2 = cam.localize(pix, 0.0)  # the plain form returns the same with NaN holes
    np.testing.assert_array_equal(lon2, lon)


def test_localize_pixels_far_outside_the_image():
    pix = np.array([[-3000.0, -2000.0], [9000.0, 6000.0], [1536.0, -1500.0]])
    lon, lat, ok = CAM.localize(pix, 0.0, return_converged=True)
    assert ok.all()
    np.testing.assert_allclose(CAM.project_lonlat(lon, lat, 0.0), pix, atol=1e-6)


def test_longitude_wraps_across_the_antimeridian():
    c = CAM.coeffs
    cam = RPCCamera(c, line_off=CAM.line_off, samp_off=CAM.samp_off, lat_off=10.0, lon_off=179.99,
                    height_off=0.0, line_scale=CAM.line_scale, samp_scale=CAM.samp_scale, lat_scale=0.04,
                    lon_scale=0.05, height_scale=1000.0)
    a = cam.project_lonlat(-179.98, 10.0, 0.0)
    b = cam.project_lonlat(180.02, 10.0, 0.0)
    np.testing.assert_allclose(a, b, atol=1e-9)
    lon, lat = cam.localize(a, 0.0)
    assert lon == pytest.approx(-179.98, abs=1e-9)


def test_jacobian_matches_central_differences_moon_and_earth():
    for cam, (lon, lat, h) in ((CAM, box_points(CAM, 8)),):
        xyz = lonlat_to_xyz(lon, lat, h, cam.body)
        J = cam.jacobian(xyz)
        step = 0.5
        for k in range(3):
            d = np.zeros(3)
            d[k] = step
            num = (cam.project(xyz + d) - cam.project(xyz - d)) / (2 * step)
            np.testing.assert_allclose(J[..., k], num, rtol=1e-6, atol=1e-9)
    cam = real_camera("rpc_IKONOS.txt")
    xyz = lonlat_to_xyz(*box_points(cam, 8), EARTH)
    J = cam.jacobian(xyz)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 0.5
        num = (cam.project(xyz + d) - cam.project(xyz - d)) / 1.0
        np.testing.assert_allclose(J[..., k], num, rtol=1e-6, atol=1e-7)


def test_project_xyz_equals_project_lonlat():
    lon, lat, h = box_points(CAM, 50)
    np.testing.assert_allclose(CAM.project(lonlat_to_xyz(lon, lat, h)), CAM.project_lonlat(lon, lat, h), atol=1e-8)
    out = CAM.project(np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]]))
    assert np.isnan(out).all()


def test_bad_input_names_the_problem():
    with pytest.raises(ShapeError, match=r"\(4, 20\).*got \(4, 19\)"):
        RPCCamera(np.zeros((4, 19)), line_off=0, samp_off=0, lat_off=0, lon_off=0, height_off=0,
                  line_scale=1, samp_scale=1, lat_scale=1, lon_scale=1, height_scale=1)
    good = dict(line_off=0, samp_off=0, lat_off=0, lon_off=0, height_off=0, line_scale=1, samp_scale=1,
                lat_scale=1, lon_scale=1, height_scale=1)
    c = CAM.coeffs.copy()
    c[0, 3] = np.nan
    with pytest.raises(CameraError, match="NaN"):
        RPCCamera(c, **good)
    with pytest.raises(CameraError, match="lat_scale must be non-zero"):
        RPCCamera(CAM.coeffs, **{**good, "lat_scale": 0.0})
    with pytest.raises(CameraError, match="denominator is identically zero"):
        RPCCamera(np.zeros((4, 20)), **good)
    with pytest.raises(ShapeError, match=r"does not broadcast"):
        CAM.localize(np.zeros((5, 2)), np.zeros(3))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\)"):
        CAM.localize(np.zeros((5, 3)), 0.0)
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        CAM.project(np.zeros(2))


def test_shapes_broadcast():
    pix = np.zeros((3, 4, 2)) + 100.0
    lon, lat = CAM.localize(pix, np.array([0.0, 10.0, 20.0, 30.0]))
    assert lon.shape == lat.shape == (3, 4)
    assert CAM.project_lonlat(np.zeros((2, 1)) + 3.6, np.zeros(5) + 26.1, 0.0).shape == (2, 5, 2)
    o, d = CAM.rays(pix)
    assert o.shape == d.shape == (3, 4, 3)
    assert CAM.jacobian(np.broadcast_to(lonlat_to_xyz(3.6, 26.1, 0.0), (2, 3, 3))).shape == (2, 3, 2, 3)
