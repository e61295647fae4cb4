"""Tracks from time gaps, a track column or distance jumps; along / cross distances (GeographicLib)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cameras.frames import MOON
from dem import AltimetryShots, assign_tracks, read_altimetry, track_profiles
from tests.conftest import data_file


def test_real_shots_split_into_their_five_passes():
    s = read_altimetry(data_file("altimetry/RDR_hadley_LOLA_first3000.csv"))
    tr = assign_tracks(s)
    assert np.bincount(tr).tolist() == [36, 788, 780, 784, 612]
    profiles = track_profiles(s)
    assert len(profiles) == 5
    for p in profiles:
        assert 15_000.0 < p.length_m < 25_000.0  # each pass crosses the ~20 km excerpt
        assert np.all(np.abs(p.cross_m) < 150.0)  # the LOLA cross pattern stays near the ground track


def test_meridian_track_distances_are_arc_lengths():
    lat = np.linspace(0.0, 1.0, 11)
    lon = np.zeros(11)
    utc = [f"2010-01-01T00:00:{i:02d}.0" for i in range(11)]
    s = AltimetryShots(lon=lon, lat=lat, height_m=np.zeros(11), utc=utc)
    (p,) = track_profiles(s)
    np.testing.assert_allclose(p.along_m, MOON.radius * np.radians(lat), rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(p.cross_m, 0.0, atol=1e-6)
    # a shot 25 m east of a northward track is on its right: cross = +25 m
    lon2 = lon.copy()
    lon2[5] = math.degrees(25.0 / (MOON.radius * math.cos(math.radians(lat[5]))))
    (q,) = track_profiles(AltimetryShots(lon=lon2, lat=lat, height_m=np.zeros(11), utc=utc))
    assert q.cross_m[5] == pytest.approx(25.0, abs=1e-3)


def test_time_gaps_track_column_and_distance_jumps():
    utc = ["2010-01-01T00:00:00.00", "2010-01-01T00:00:00.03", "2010-01-01T02:00:00.00", "2010-01-01T00:00:00.06"]
    s = AltimetryShots(lon=[0, 0, 0, 0], lat=[0, 0.001, 0.5, 0.002], height_m=[0, 0, 0, 0], utc=utc)
    assert assign_tracks(s).tolist() == [0, 0, 1, 0]  # sorted by time; the 2 h gap starts track 1
    s2 = AltimetryShots(lon=[0, 0, 0], lat=[0, 0, 0], height_m=[0, 0, 0], track=[42, 7, 42])
    assert assign_tracks(s2).tolist() == [0, 1, 0]
    s3 = AltimetryShots(lon=[0, 0, 0, 0], lat=[0, 0.001, 1.0, 1.001], height_m=[0, 0, 0, 0])
    assert assign_tracks(s3).tolist() == [0, 0, 1, 1]  # a 30 km jump without times


def test_profiles_carry_errors_and_summaries():
    utc = [f"2010-01-01T00:00:{i:02d}.0" for i in range(5)]
    s = AltimetryShots(lon=np.zeros(5), lat=np.linspace(0, 0.01, 5), height_m=np.arange(5.0), utc=utc)
    (p,) = track_profiles(s, dem_heights=np.arange(5.0) + 2.0)
    np.testing.assert_allclose(p.error_m, 2.0)
    summ = p.summary()
    assert summ["n"] == 5 and summ["stats"]["mean"] == pytest.approx(2.0)
