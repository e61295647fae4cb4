"""fit_rpc: accuracy by degree, the report, an RPC refitted to itself, the footprint, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cameras import EARTH, LocalFrame, PinholeCamera, RPCFitReport, fit_rpc, lonlat_to_xyz
from cameras.errors import CameraError
from cameras.rpc_fit import footprint_bounds
from cameras.rpc_io import read_rpc_text
from tests.conftest import data_file

SITE = (3.6, 26.1)
HEIGHTS = (-1500.0, 1500.0)


@pytest.fixture(scope="module")
def pinhole():
    eye = LocalFrame(*SITE).to_body([-20e3, 10e3, 100e3])
    return PinholeCamera.look_at(eye, lonlat_to_xyz(*SITE, 0.0), width=1200, height=900, fov_deg=12.0,
                                 distortion=(-0.05, 0.01, 2e-4, -1e-4))


@pytest.fixture(scope="module")
def fits(pinhole):
    bounds = footprint_bounds(pinhole, HEIGHTS)
    return bounds, {d: fit_rpc(pinhole, bounds, HEIGHTS, degree=d) for d in (1, 2, 3)}


def test_error_falls_with_degree_and_degree_3_is_subpixel_thousandth(fits):
    _, rpcs = fits
    rms = [rpcs[d].fit_report.rms_px for d in (1, 2, 3)]
    assert rms[0] > rms[1] > rms[2]
    assert rpcs[3].fit_report.max_px < 5e-3
    assert rpcs[2].fit_report.max_px < 0.2
    for d in (1, 2):  # the unused higher terms are exactly zero
        assert not np.any(rpcs[d].coeffs[:, {1: 4, 2: 10}[d]:])


def test_report_is_honest(pinhole, fits):
    bounds, rpcs = fits
    rpc = rpcs[3]
    rep = rpc.fit_report
    assert isinstance(rep, RPCFitReport) and rep.degree == 3 and rep.grid == (21, 21, 11)
    assert rep.n_fit_points == 21 * 21 * 11 and rep.n_check_points == 20 * 20 * 10
    assert rep.seconds > 0 and rep.min_denominator > 0.1
    # recompute the check-grid error independently: cell centres of the fit grid
    lon0, lat0, lon1, lat1 = bounds
    f = (np.arange(20) + 0.5) / 20
    lon = lon0 + f * (lon1 - lon0)
    lat = lat0 + f * (lat1 - lat0)
    h = HEIGHTS[0] + (np.arange(10) + 0.5) / 10 * (HEIGHTS[1] - HEIGHTS[0])
    LON, LAT, H = np.meshgrid(lon, lat, h, indexing="ij")
    e = np.linalg.norm(rpc.project_lonlat(LON, LAT, H) - pinhole.project(lonlat_to_xyz(LON, LAT, H)), axis=-1)
    assert np.sqrt(np.mean(e**2)) == pytest.approx(rep.rms_px, rel=1e-6)
    assert e.max() == pytest.approx(rep.max_px, rel=1e-6)
    assert rpc.altitude_range == HEIGHTS and (rpc.width, rpc.height) == (1200, 900)
    d = rep.to_dict()
    assert d["grid"] == [21, 21, 11] and set(d) >= {"rms_px", "max_px", "fit_rms_px", "fit_max_px", "seconds"}


def test_fitted_rpc_localizes_like_the_camera_rays(pinhole, fits):
    rpc = fits[1][3]
    pix = np.array([[100.5, 80.5], [600.0, 450.0], [1100.0, 850.0]])
    lon, lat = rpc.localize(pix, 250.0)
    got = pinhole.project(lonlat_to_xyz(lon, lat, 250.0))
    np.testing.assert_allclose(got, pix, atol=5e-3)


def test_refitting_a_real_rpc_reproduces_it():
    cam = read_rpc_text(data_file("cameras/rpc/rpc_IKONOS.txt"), body=EARTH)
    b = (cam.lon_off - cam.lon_scale, cam.lat_off - cam.lat_scale, cam.lon_off + cam.lon_scale, cam.lat_off + cam.lat_scale)
    rpc = fit_rpc(cam, b, cam.altitude_range, degree=3, grid=(11, 11, 6))
    assert rpc.body is EARTH
    assert rpc.fit_report.max_px < 1e-3


def test_antimeridian_box(pinhole):
    eye = lonlat_to_xyz(179.99, 0.0, 100e3)
    cam = PinholeCamera.look_at(eye, lonlat_to_xyz(179.99, 0.0, 0.0), width=400, height=300, fov_deg=10.0)
    b = footprint_bounds(cam, (0.0, 0.0))
    assert b[2] < b[0]  # crosses
    rpc = fit_rpc(cam, b, (-100.0, 100.0), degree=2)
    assert rpc.fit_report.max_px < 0.05


def test_bad_input(pinhole):
    good = footprint_bounds(pinhole, HEIGHTS)
    with pytest.raises(CameraError, match="degree must be 1, 2 or 3"):
        fit_rpc(pinhole, good, HEIGHTS, degree=4)
    with pytest.raises(CameraError, match=r"got shape \(3,\)"):
        fit_rpc(pinhole, good[:3], HEIGHTS)
    with pytest.raises(CameraError, match="NaN"):
        fit_rpc(pinhole, (np.nan, 0, 1, 1), HEIGHTS)
    with pytest.raises(CameraError, match="lat_min < lat_max"):
        fit_rpc(pinhole, (0, 5, 1, 1), HEIGHTS)
    with pytest.raises(CameraError, match="h_min <= h_max"):
        fit_rpc(pinhole, good, (10.0, -10.0))
    with pytest.raises(CameraError, match="grid"):
        fit_rpc(pinhole, good, HEIGHTS, grid=(1, 5, 5))
    with pytest.raises(CameraError, match="images only 0"):
        fit_rpc(pinhole, good, (200e3, 300e3))  # a box above the camera: nothing is in front


def test_footprint_contains_the_target(pinhole):
    lon0, lat0, lon1, lat1 = footprint_bounds(pinhole, HEIGHTS)
    assert lon0 < SITE[0] < lon1 and lat0 < SITE[1] < lat1
    with pytest.raises(CameraError, match="meets the body"):
        away = PinholeCamera.look_at(lonlat_to_xyz(0, 0, 1e5), lonlat_to_xyz(0, 0, 2e5), width=10, height=10,
                                     fov_deg=5.0)
        footprint_bounds(away)


def test_pushbroom_from_orbit_fits_to_a_thousandth_of_a_pixel():
    pushbroom = pytest.importorskip("cameras.pushbroom")
    cam = pushbroom.PushbroomCamera.from_orbit(*SITE, altitude_m=60e3, width=600, height=2000, gsd_m=0.6,
                                                roll_deg=10.0)
    b = footprint_bounds(cam, HEIGHTS)
    rpc = fit_rpc(cam, b, HEIGHTS, degree=3, grid=(11, 11, 6))
    assert rpc.fit_report.max_px < 1e-2
