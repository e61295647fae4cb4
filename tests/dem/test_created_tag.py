"""The CREATED tag of written rasters: a caller-given time wins, SOURCE_DATE_EPOCH is honoured,
and a fixed time makes reruns byte-identical."""

from __future__ import annotations

import datetime as dt
import time

import numpy as np
import pytest

from dem import DEMError, read_dem, write_dem, write_raster
from dem.raster import created_time, raster_info
from tests.dem.synthetic import site_dem


@pytest.fixture
def no_epoch(monkeypatch):
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)


def _created(path):
    return raster_info(path)["tags"]["CREATED"]


def test_created_time_normalises_to_utc(no_epoch):
    assert created_time("2024-01-01T00:00:00Z") == "2024-01-01T00:00:00Z"
    assert created_time("2024-01-01T02:30:00+02:30") == "2024-01-01T00:00:00Z"
    assert created_time("2024-03-05 06:07:08") == "2024-03-05T06:07:08Z"          # no zone: UTC
    assert created_time(dt.datetime(2023, 5, 1, 12, tzinfo=dt.timezone(dt.timedelta(hours=-4)))) == "2023-05-01T16:00:00Z"
    now = dt.datetime.now(dt.timezone.utc)
    got = dt.datetime.strptime(created_time(), "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.timezone.utc)
    assert abs((got - now).total_seconds()) < 5.0
    with pytest.raises(DEMError, match="CREATED must be an ISO 8601"):
        created_time("yesterday")


def test_source_date_epoch(monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert created_time() == "2023-11-14T22:13:20Z"
    assert created_time("2024-01-01T00:00:00Z") == "2024-01-01T00:00:00Z"    # a given time wins
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "soon")
    with pytest.raises(DEMError, match="SOURCE_DATE_EPOCH"):
        created_time()


def test_a_given_created_tag_is_written_and_reruns_are_identical(tmp_path, no_epoch):
    d, _ = site_dem(3.6, 26.1, half_m=200.0, posting=10.0)
    a = write_dem(d, tmp_path / "a.tif", tags={"created": "2024-01-01T00:00:00Z", "SCENE": "x"})
    time.sleep(1.1)
    b = write_dem(d, tmp_path / "b.tif", tags={"CREATED": "2024-01-01T00:00:00Z", "SCENE": "x"})
    assert _created(a) == "2024-01-01T00:00:00Z"
    assert a.read_bytes() == b.read_bytes()
    arr = np.asarray(d.heights)
    r1 = write_raster(tmp_path / "r1.tif", arr, d.grid, kind="albedo", units="1", tags={"CREATED": "2024-02-03T04:05:06Z"})
    r2 = write_raster(tmp_path / "r2.tif", arr, d.grid, kind="albedo", units="1", tags={"CREATED": "2024-02-03T04:05:06Z"})
    assert _created(r1) == "2024-02-03T04:05:06Z" and r1.read_bytes() == r2.read_bytes()
    # without one, the time of writing
    c = write_dem(d, tmp_path / "c.tif")
    stamp = dt.datetime.strptime(_created(c), "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.timezone.utc)
    assert abs((stamp - dt.datetime.now(dt.timezone.utc)).total_seconds()) < 30.0
    with pytest.raises(DEMError, match="CREATED"):
        write_raster(tmp_path / "bad.tif", arr, d.grid, kind="albedo", units="1", tags={"CREATED": "noon"})


def test_a_rewritten_dem_gets_a_new_time_unless_one_is_given(tmp_path, monkeypatch):
    d, _ = site_dem(3.6, 26.1, half_m=200.0, posting=10.0)
    old = write_dem(d, tmp_path / "old.tif", tags={"CREATED": "2020-01-01T00:00:00Z"})
    back = read_dem(old)
    assert back.tags["CREATED"] == "2020-01-01T00:00:00Z"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1704067200")
    # the DEM's own (stale) CREATED is replaced: by SOURCE_DATE_EPOCH here
    assert _created(write_dem(back, tmp_path / "new.tif")) == "2024-01-01T00:00:00Z"
    # a caller-given one wins over both
    assert _created(write_dem(back, tmp_path / "given.tif", tags={"CREATED": "2025-06-07T08:09:10Z"})) == "2025-06-07T08:09:10Z"
