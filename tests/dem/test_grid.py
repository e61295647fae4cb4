"""Map grids: the automatic choice per site, the seam and the poles, CRS comparison, round trips."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import CRS

from cameras.frames import EARTH, MOON, LocalFrame, geodesic_inverse, lunar_crs
from dem import DEMError, MapGrid
from dem.grid import (
    DEFAULT_GSD_FACTOR,
    crs_body,
    equirectangular_crs,
    iau_family_code,
    polar_stereographic_crs,
    resolve_crs,
    same_crs,
)
from tests.conftest import TOLERANCES

TOL64 = TOLERANCES[np.float64]


def _lat_ts(crs) -> float:
    params = {p["name"]: p["value"] for p in crs.to_json_dict()["conversion"]["parameters"]}
    return params["Latitude of 1st standard parallel"]


def test_low_latitude_site_gets_equirectangular_true_at_the_site():
    g = MapGrid.for_site(3.63, 26.1, (-1000.0, 1000.0, -600.0, 600.0), 5.0)
    assert g.iau_code == 30110
    assert _lat_ts(g.crs) == pytest.approx(26.1, abs=1e-12)
    # true scale at the site: a cell is 5 m on the ground in both directions
    dx, dy = g.cell_size_m
    assert dx == pytest.approx(5.0, rel=2e-5) and dy == pytest.approx(5.0, rel=1e-9)
    assert g.res == (5.0, 5.0)
    # origin snapped to whole postings, so grids of a site align cell for cell
    assert g.transform.c / 5.0 == pytest.approx(round(g.transform.c / 5.0), abs=1e-9)
    assert g.transform.f / 5.0 == pytest.approx(round(g.transform.f / 5.0), abs=1e-9)


def test_the_box_is_covered():
    lon, lat = -40.0, -12.0
    box = (-750.0, 1250.0, -300.0, 900.0)
    g = MapGrid.for_site(lon, lat, box, 20.0)
    f = LocalFrame(lon, lat)
    corners = np.array([[e, n, 0.0] for e in box[:2] for n in box[2:]])
    clon, clat, _ = f.local_to_lonlat(corners)
    col, row = g.lonlat_to_pixel(clon, clat)
    assert np.all((col >= 0) & (col <= g.width) & (row >= 0) & (row <= g.height))
    # and not much more than the box: at most one posting of slack on each side
    assert g.width * 20.0 <= 2000.0 + 2 * 20.0 + 1e-6
    assert g.height * 20.0 <= 1200.0 + 2 * 20.0 + 1e-6


def test_far_side_site_uses_the_180_family_and_crosses_the_seam():
    g = MapGrid.for_site(179.99, 5.0, (-2000.0, 2000.0, -1000.0, 1000.0), 25.0)
    assert g.iau_code == 30115
    lon, _ = g.lonlat()
    assert lon.max() > 179.9 and lon.min() < -179.9  # cell centres on both sides of the seam
    x, _ = g.xy()
    assert np.all(np.diff(x[0]) > 0)  # map x runs continuously across it
    col, row = g.lonlat_to_pixel([-179.97, 179.97], [5.0, 5.0])
    assert np.all((col > 0) & (col < g.width) & (row > 0) & (row < g.height))
    assert col[0] > col[1]  # -179.97 lies east of 179.97


def test_grid_straddling_its_own_seam_keeps_x_continuous():
    # a 30110 (central meridian 0) grid forced across +-180: x must run past pi R, not jump back
    half_turn = math.pi * MOON.radius
    g = MapGrid(30110, Affine(100.0, 0.0, half_turn - 5000.0, 0.0, -100.0, 5000.0), (100, 100))
    col, _ = g.lonlat_to_pixel([179.99, -179.99], [0.0, 0.0])
    assert 0 < col[0] < col[1] < g.width
    lon, _ = g.lonlat()
    assert lon[0, 0] > 179.0 and lon[0, -1] < -179.0


@pytest.mark.parametrize("lat, code", [(-90.0, 30135), (-75.0, 30135), (60.0, 30130), (88.0, 30130)])
def test_polar_sites_get_the_iau_polar_stereographic(lat, code):
    g = MapGrid.for_site(45.0, lat, (-1500.0, 1500.0, -1500.0, 1500.0), 30.0)
    assert g.iau_code == code
    assert g.crs == lunar_crs(code)  # exactly the named IAU CRS


def test_polar_threshold_is_60_degrees():
    assert MapGrid.for_site(10.0, 59.9, (-100, 100, -100, 100), 10.0).iau_code == 30110
    assert MapGrid.for_site(10.0, 60.0, (-100, 100, -100, 100), 10.0).iau_code == 30130


def test_grid_at_the_pole_surrounds_it():
    g = MapGrid.for_site(0.0, -90.0, (-3000.0, 3000.0, -3000.0, 3000.0), 100.0)
    lon, lat = g.lonlat()
    assert lat.max() < -89.85 and lon.min() < -170 and lon.max() > 170
    col, row = g.lonlat_to_pixel([0.0, 90.0, 180.0, -90.0], [-89.99] * 4)
    assert np.all((col > 0) & (col < g.width) & (row > 0) & (row < g.height))


def test_crs_override_geographic_converts_the_posting_to_degrees():
    g = MapGrid.for_site(20.0, 0.0, (-500, 500, -500, 500), 10.0, crs="IAU_2015:30100")
    assert g.crs.is_geographic and g.iau_code == 30100
    assert g.res[0] == pytest.approx(10.0 / (math.pi / 180.0 * MOON.radius), rel=1e-12)
    assert g.cell_size_m[1] == pytest.approx(10.0, rel=1e-9)


def test_crs_override_by_code_and_wkt():
    a = MapGrid.for_site(0.0, 0.0, (-100, 100, -100, 100), 10.0, crs=30110)
    b = MapGrid.for_site(0.0, 0.0, (-100, 100, -100, 100), 10.0, crs=lunar_crs(30110).to_wkt())
    assert a == b and a.crs == lunar_crs(30110)


def test_posting_from_gsd():
    assert DEFAULT_GSD_FACTOR == 3.0
    assert MapGrid.posting_from_gsd(0.5) == 1.5
    assert MapGrid.posting_from_gsd(0.5, factor=4) == 2.0
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(DEMError):
            MapGrid.posting_from_gsd(bad)


def test_dict_round_trip_through_json():
    for g in (MapGrid.for_site(3.6, 26.0, (-200, 200, -100, 100), 5.0),
              MapGrid.for_site(0.0, -89.0, (-200, 200, -100, 100), 5.0)):
        d = json.loads(json.dumps(g.to_dict()))
        back = MapGrid.from_dict(d)
        assert back == g and back.iau_code == g.iau_code and back.shape == g.shape
    assert MapGrid.for_site(0.0, -89.0, (-200, 200, -100, 100), 5.0).to_dict()["crs"] == "IAU_2015:30135"


def test_polar_crs_read_back_unnamed_compares_by_points():
    named = lunar_crs(30135)
    unnamed = CRS.from_wkt(named.to_wkt(version="WKT1_GDAL"))
    assert named != unnamed  # the pitfall: == says different ...
    assert same_crs(named, unnamed)  # ... while every coordinate agrees
    assert not same_crs(lunar_crs(30130), lunar_crs(30135))
    assert not same_crs(lunar_crs(30110), equirectangular_crs(10.0, 0.0))
    assert not same_crs(lunar_crs(30100), CRS.from_epsg(4326))  # same axes, other body


def test_iau_family_of_foreign_crs():
    usgs = CRS.from_proj4("+proj=eqc +lat_ts=26 +lat_0=0 +lon_0=0 +x_0=0 +y_0=0 +R=1737400 +units=m +no_defs")
    assert iau_family_code(usgs) == 30110
    assert iau_family_code("+proj=eqc +lat_ts=0 +lon_0=180 +R=1737400 +units=m") == 30115
    assert iau_family_code("+proj=tmerc +lon_0=10 +R=1737400 +units=m") is None
    assert iau_family_code("+proj=stere +lat_0=-90 +lat_ts=-90 +lon_0=0 +R=1737400 +units=m") == 30135
    assert iau_family_code(CRS.from_epsg(4326)) is None
    assert crs_body(usgs) is MOON and crs_body(CRS.from_epsg(4326)) is EARTH


def test_equirectangular_constructor():
    assert equirectangular_crs(0.0, 0.0) == lunar_crs(30110)
    assert equirectangular_crs(0.0, 180.0) == lunar_crs(30115)
    assert polar_stereographic_crs(True) == lunar_crs(30130)
    with pytest.raises(DEMError, match="polar stereographic"):
        equirectangular_crs(89.5)


def test_xy_lonlat_and_windows_agree():
    g = MapGrid.for_site(-120.0, 33.0, (-400, 400, -300, 300), 10.0)
    x, y = g.xy()
    xw, yw = g.xy(window=(5, 7, 3, 4))
    np.testing.assert_array_equal(xw, x[5:8, 7:11])
    np.testing.assert_array_equal(yw, y[5:8, 7:11])
    sub = g.subgrid((5, 7, 3, 4))
    np.testing.assert_allclose(sub.xy()[0], xw, **TOL64)
    lon, lat = g.lonlat()
    col, row = g.lonlat_to_pixel(lon, lat)
    cc, rr = np.meshgrid(np.arange(g.width) + 0.5, np.arange(g.height) + 0.5)
    np.testing.assert_allclose(col, cc, atol=1e-6)
    np.testing.assert_allclose(row, rr, atol=1e-6)
    with pytest.raises(DEMError, match="outside the grid"):
        g.xy(window=(0, 0, g.height + 1, 1))


@pytest.mark.parametrize("bad", [
    dict(bounds_local=(10, 0, 0, 10)),
    dict(bounds_local=(0, 10, 0)),
    dict(posting_m=0.0),
    dict(posting_m=float("inf")),
    dict(lat=95.0),
    dict(crs="not a crs"),
])
def test_for_site_refuses_bad_input(bad):
    kw = dict(lon=0.0, lat=0.0, bounds_local=(-10, 10, -10, 10), posting_m=1.0)
    kw.update(bad)
    with pytest.raises(DEMError):
        MapGrid.for_site(**kw)


def test_constructor_refuses_bad_shape_and_transform():
    with pytest.raises(DEMError, match="shape"):
        MapGrid(30110, Affine.identity(), (0, 5))
    with pytest.raises(DEMError, match="degenerate"):
        MapGrid(30110, Affine(0.0, 0, 0, 0, 0.0, 0), (2, 2))
    with pytest.raises(DEMError, match="IAU_2015"):
        resolve_crs(None)


@settings(max_examples=15, deadline=None)
@given(lon=st.floats(-180.0, 179.99), lat=st.floats(-89.9, 89.9), half=st.floats(50.0, 3000.0))
def test_cell_centres_round_trip_everywhere(lon, lat, half):
    posting = half / 10.0
    g = MapGrid.for_site(lon, lat, (-half, half, -half, half), posting)
    glon, glat = g.lonlat()
    col, row = g.lonlat_to_pixel(glon, glat)
    cc, rr = np.meshgrid(np.arange(g.width) + 0.5, np.arange(g.height) + 0.5)
    np.testing.assert_allclose(col, cc, atol=1e-6)
    np.testing.assert_allclose(row, rr, atol=1e-6)
    # the ground length of the top row is the posting times its cells within the projection's
    # scale error there (polar stereographic k <= 1.072; equirectangular cos(lat_row) / cos(lat_ts))
    d, _ = geodesic_inverse(glon[0, 0], glat[0, 0], glon[0, -1], glat[0, -1])
    assert 0.9 * posting * (g.width - 1) <= d <= 1.005 * posting * (g.width - 1) + 1e-6
