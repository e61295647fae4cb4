"""Bodies, geographic conversions, local frames, CRSs and geodesics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cameras
from cameras import EARTH, MOON, LocalFrame, lonlat_to_xyz, xyz_to_lonlat
from cameras.errors import CameraError, ShapeError

lons = st.floats(-180.0, 179.999999, allow_nan=False)
lats = st.floats(-90.0, 90.0, allow_nan=False)
heights = st.floats(-10_000.0, 200_000.0, allow_nan=False)


def test_moon_constants():
    assert cameras.MOON.radius == 1737400.0
    assert cameras.MOON.is_sphere
    assert EARTH.radius == 6378137.0
    assert EARTH.semi_minor == pytest.approx(6356752.314245, abs=1e-6)


def test_hand_worked_points():
    np.testing.assert_allclose(lonlat_to_xyz(90.0, 0.0, 0.0), [0.0, 1737400.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(lonlat_to_xyz(0.0, 90.0, 10.0), [0.0, 0.0, 1737410.0], atol=1e-9)
    lon, lat, h = xyz_to_lonlat([-1737400.0, 0.0, 0.0])
    assert lon == -180.0 and lat == 0.0 and h == 0.0  # 180 wraps to -180
    # WGS84 equator / pole
    np.testing.assert_allclose(lonlat_to_xyz(0.0, 90.0, 0.0, EARTH), [0, 0, EARTH.semi_minor], atol=1e-6)


def test_against_pyproj_geocentric():
    from pyproj import Transformer

    rng = np.random.default_rng(0)
    lon = rng.uniform(-180, 180, 200)
    lat = rng.uniform(-90, 90, 200)
    h = rng.uniform(-5000, 100000, 200)
    t = Transformer.from_crs(cameras.geographic_crs(MOON), cameras.geocentric_crs(MOON), always_xy=True)
    ref = np.stack(t.transform(lon, lat, h), axis=-1)
    np.testing.assert_allclose(lonlat_to_xyz(lon, lat, h), ref, atol=1e-6)
    te = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    ref = np.stack(te.transform(lon, lat, h), axis=-1)
    np.testing.assert_allclose(lonlat_to_xyz(lon, lat, h, EARTH), ref, atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(lons, lats, heights)
def test_round_trip_moon(lon, lat, h):
    xyz = lonlat_to_xyz(lon, lat, h)
    assert xyz.dtype == np.float64
    lon2, lat2, h2 = xyz_to_lonlat(xyz)
    back = lonlat_to_xyz(lon2, lat2, h2)
    np.testing.assert_allclose(back, xyz, atol=1e-6)
    assert -180.0 <= lon2 < 180.0
    assert abs(h2 - h) < 1e-6


@settings(max_examples=300, deadline=None)
@given(lons, lats, heights)
def test_round_trip_earth(lon, lat, h):
    xyz = lonlat_to_xyz(lon, lat, h, EARTH)
    back = lonlat_to_xyz(*xyz_to_lonlat(xyz, EARTH), body=EARTH)
    np.testing.assert_allclose(back, xyz, atol=1e-6)


def test_broadcasting_and_shapes():
    lon = np.zeros((4, 1))
    lat = np.linspace(-10, 10, 5)
    xyz = lonlat_to_xyz(lon, lat, 0.0)
    assert xyz.shape == (4, 5, 3)
    lon2, lat2, h2 = xyz_to_lonlat(xyz)
    assert lon2.shape == (4, 5)
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\).*\(4, 2\)"):
        xyz_to_lonlat(np.zeros((4, 2)))
    with pytest.raises(CameraError):
        xyz_to_lonlat("not numbers")


@settings(max_examples=200, deadline=None)
@given(lons, st.floats(-90.0, 90.0), st.floats(-3000.0, 3000.0),
       st.lists(st.floats(-5e4, 5e4), min_size=3, max_size=3))
def test_local_frame_round_trip_at_lunar_radius(lon, lat, h, enu):
    f = LocalFrame(lon, lat, h)
    xyz = f.to_body(np.array(enu))
    assert np.linalg.norm(xyz) > 1.6e6
    np.testing.assert_allclose(f.to_local(xyz), enu, atol=1e-6)


def test_local_frame_axes():
    f = LocalFrame(0.0, 0.0)
    np.testing.assert_allclose(f.to_body([0.0, 0.0, 10.0]), [1737410.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(f.to_body([10.0, 0.0, 0.0]), [1737400.0, 10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(f.to_body([0.0, 10.0, 0.0]), [1737400.0, 0.0, 10.0], atol=1e-9)
    assert np.allclose(f.rotation @ f.rotation.T, np.eye(3), atol=1e-15)
    # directions: sun at azimuth 90 (east), elevation 30
    d = f.direction(90.0, 30.0)
    np.testing.assert_allclose(f.dirs_to_local(d), [np.cos(np.radians(30)), 0, 0.5], atol=1e-12)
    az, el = f.azimuth_elevation(d)
    assert az == pytest.approx(90.0) and el == pytest.approx(30.0)


def test_local_frame_south_pole_site():
    f = LocalFrame(45.0, -89.5)
    lon, lat, h = f.local_to_lonlat(np.array([[0.0, 0.0, 0.0], [0.0, -10000.0, 0.0]]))
    assert lat[0] == pytest.approx(-89.5, abs=1e-12)
    # 10 km south on the tangent plane is 10 km / R radians closer to the pole (to first order)
    assert lat[1] == pytest.approx(-89.5 - np.degrees(10000.0 / MOON.radius), abs=1e-4)
    # h of a point 1 km east on the tangent plane: curvature drop d^2 / (2R)
    _, _, h1 = f.local_to_lonlat(np.array([1000.0, 0.0, 0.0]))
    assert float(h1) == pytest.approx(1000.0**2 / (2 * MOON.radius), rel=1e-5)


def test_local_frame_bad_input():
    with pytest.raises(CameraError, match="latitude"):
        LocalFrame(0.0, 95.0)
    with pytest.raises(CameraError, match="finite"):
        LocalFrame(float("nan"), 0.0)


def test_lunar_crs_codes():
    for code in (30100, 30110, 30115, 30130, 30135):
        crs = cameras.lunar_crs(code)
        assert "Moon" in crs.name
    assert cameras.geocentric_crs().is_geocentric
    with pytest.raises(CameraError, match="IAU_2015"):
        cameras.lunar_crs(99999)


def test_geodesic_on_the_moon():
    # a quarter of a great circle on the sphere
    d, az = cameras.geodesic_inverse(0.0, 0.0, 90.0, 0.0)
    assert float(d) == pytest.approx(np.pi / 2 * MOON.radius, rel=1e-12)
    assert float(az) == pytest.approx(90.0)
    d, az = cameras.geodesic_inverse([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, -1.0])
    np.testing.assert_allclose(d, np.radians(1.0) * MOON.radius, rtol=1e-12)
    np.testing.assert_allclose(az, [0.0, 180.0], atol=1e-9)
