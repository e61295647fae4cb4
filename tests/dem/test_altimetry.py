"""LOLA shots: the real RDR excerpt, units checked both ways, plain CSV, round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dem import AltimetryShots, DEMError, read_altimetry, write_lola_csv, write_plain_csv
from dem.altimetry import RDR_COLUMNS
from tests.conftest import data_file

RDR = "altimetry/RDR_hadley_LOLA_first3000.csv"


@pytest.fixture(scope="module")
def real():
    return read_altimetry(data_file(RDR))


def test_real_rdr_excerpt(real):
    assert len(real) == 3000
    # first row: Pt_Radius 1735.473796 km -> 1735473.796 - 1737400 m
    assert real.height_m[0] == pytest.approx(1735473.796 - 1737400.0, abs=1e-6)
    assert real.lon[0] == pytest.approx(2.6301089, abs=1e-12) and real.lat[0] == pytest.approx(25.7683364, abs=1e-12)
    assert real.utc[0] == "2009-09-06T07:50:38.77335829"
    assert set(np.unique(real.spot)) == {1, 2, 3, 4, 5} and np.all(real.flag == 0)
    assert real.sc_radius_km[0] == pytest.approx(1891.827875) and real.sol_inc[0] == pytest.approx(37.122)
    assert -3000.0 < real.height_m.min() < real.height_m.max() < -500.0  # Hadley Rille floor to mare
    assert real.usable().all()
    assert "Mission_ET" in real.extra and real.extra["Terrestrial_Dyn_Time"][0] == "305495504.957358301"


def test_rdr_round_trip_keeps_every_column(real, tmp_path):
    path = write_lola_csv(tmp_path / "shots.csv", real)
    assert path.read_text().splitlines()[0] == ",".join(RDR_COLUMNS)
    back = read_altimetry(path)
    np.testing.assert_allclose(back.height_m, real.height_m, atol=1e-4)
    np.testing.assert_allclose(back.lon, real.lon, atol=1e-9)
    np.testing.assert_allclose(back.lat, real.lat, atol=1e-9)
    np.testing.assert_array_equal(back.utc, real.utc)
    np.testing.assert_array_equal(back.spot, real.spot)
    for k, v in real.extra.items():
        np.testing.assert_array_equal(back.extra[k], v)


def _rdr_text(radius_values):
    rows = [",".join(RDR_COLUMNS)]
    for i, r in enumerate(radius_values):
        vals = ["nan"] * len(RDR_COLUMNS)
        vals[0] = f"2010-01-01T00:00:{i:02d}.000"
        vals[1], vals[2], vals[3] = "3.5", "26.0", repr(r)
        vals[10], vals[11] = "0", "1"
        rows.append(",".join(vals))
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize("radius, message", [
    (1735473.796, "metres, but the LOLA RDR gives Pt_Radius in km"),  # a radius column in metres
    (-1.926, "heights in km"),                                       # heights in km in Pt_Radius
    (-1926.2, "heights in metres"),                                  # heights in m in Pt_Radius
    (3389500.0, "not lunar radii"),                                  # Mars, in metres
])
def test_rdr_units_are_checked(tmp_path, radius, message):
    p = tmp_path / "bad.csv"
    p.write_text(_rdr_text([radius, radius + 0.001]))
    with pytest.raises(DEMError, match=message):
        read_altimetry(p)


def test_rdr_km_is_accepted(tmp_path):
    p = tmp_path / "ok.csv"
    p.write_text(_rdr_text([1737.4, 1737.5]))
    np.testing.assert_allclose(read_altimetry(p).height_m, [0.0, 100.0], atol=1e-9)


def test_plain_csv_variants(tmp_path):
    (tmp_path / "m.csv").write_text("# comment\nlon,lat,height_m,track\n350.5,-10,12.5,7\n-9.5,-10.1,-3,7\n")
    s = read_altimetry(tmp_path / "m.csv")
    np.testing.assert_allclose(s.lon, [-9.5, -9.5])
    np.testing.assert_allclose(s.height_m, [12.5, -3.0])
    assert s.track.tolist() == [7, 7]
    (tmp_path / "rkm.csv").write_text("longitude,latitude,radius_km\n1,2,1737.41\n")
    assert read_altimetry(tmp_path / "rkm.csv").height_m[0] == pytest.approx(10.0, abs=1e-6)
    (tmp_path / "rm.csv").write_text("lon,lat,radius_m\n1,2,1737390\n")
    assert read_altimetry(tmp_path / "rm.csv").height_m[0] == pytest.approx(-10.0)


@pytest.mark.parametrize("text, message", [
    ("lon,lat,height_km\n1,2,-1.9\n", "heights must be in metres"),
    ("lon,lat,radius\n1,2,1737.4\n", "units of 'radius' are not stated"),
    ("lon,lat,height\n1,2,1737400\n", "radii in metres"),
    ("lon,lat\n1,2\n", "no height column"),
    ("x,y,height\n1,2,3\n", "need columns lon and lat"),
    ("lon,lat,height\n1,2\n", "line 2"),
    ("lon,lat,height\n1,abc,3\n", "not a number"),
    ("lon,lat,height\n", "no shots"),
    ("lon,lat,height\n1,95,3\n", r"\[-90, 90\]"),
])
def test_plain_csv_errors(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(DEMError, match=message):
        read_altimetry(p)


def test_missing_file_and_shape_errors(tmp_path):
    with pytest.raises(DEMError, match="does not exist"):
        read_altimetry(tmp_path / "nope.csv")
    with pytest.raises(DEMError, match="one per shot"):
        AltimetryShots(lon=[1.0, 2.0], lat=[1.0], height_m=[0.0, 0.0])


def test_minimal_shots_written_as_rdr_read_back(tmp_path):
    s = AltimetryShots(lon=[179.9, -179.9], lat=[-89.5, 10.0], height_m=[-1234.5678, 4321.0])
    back = read_altimetry(write_lola_csv(tmp_path / "sim.csv", s))
    np.testing.assert_allclose(back.height_m, s.height_m, atol=1e-4)
    np.testing.assert_allclose(back.lon, s.lon, atol=1e-9)
    assert back.spot.tolist() == [0, 0] and back.flag.tolist() == [0, 0]


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-180, 179.999), st.floats(-90, 90), st.floats(-9000, 11000)),
                min_size=1, max_size=20))
def test_plain_round_trip_property(tmp_path_factory, pts):
    lon, lat, h = (np.array(v) for v in zip(*pts))
    s = AltimetryShots(lon=lon, lat=lat, height_m=h, track=np.arange(len(lon)))
    back = read_altimetry(write_plain_csv(tmp_path_factory.mktemp("p") / "s.csv", s))
    np.testing.assert_allclose(back.height_m, s.height_m, atol=1e-4)
    np.testing.assert_allclose(np.mod(back.lon - s.lon + 180, 360) - 180, 0.0, atol=1e-9)
    np.testing.assert_allclose(back.lat, s.lat, atol=1e-9)
    assert back.track.tolist() == s.track.tolist()
