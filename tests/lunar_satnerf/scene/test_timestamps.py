"""Image timestamps for byte-identical reruns: write_image's DateTime (given, from
SOURCE_DATE_EPOCH, or OpenImageIO's current time)."""

from __future__ import annotations

import datetime as dt
import time

import numpy as np
import pytest

from lunar_satnerf.errors import DatasetError
from lunar_satnerf.imageio import read_image, tiff_datetime, write_image


def _stamp(path):
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    try:
        return inp.spec().getattribute("DateTime")
    finally:
        inp.close()


@pytest.fixture
def no_epoch(monkeypatch):
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)


def test_a_given_datetime_is_written_and_reruns_are_identical(tmp_path, no_epoch):
    arrays = {np.dtype(t).name: (np.arange(48).reshape(6, 8) % 7).astype(t) for t in (np.uint8, np.uint16, np.float32)}
    first = {k: write_image(tmp_path / f"a_{k}.tif", v, datetime="2024-01-02T03:04:05Z") for k, v in arrays.items()}
    time.sleep(1.1)   # OpenImageIO's own stamp has one-second resolution
    for k, arr in arrays.items():
        b = write_image(tmp_path / f"b_{k}.tif", arr, datetime="2024-01-02T03:04:05Z")
        assert _stamp(first[k]) == "2024:01:02 03:04:05"        # OpenImageIO keeps a DateTime it is given
        assert first[k].read_bytes() == b.read_bytes(), k
        np.testing.assert_array_equal(read_image(b), arr)


def test_time_zones_and_datetime_objects(no_epoch):
    assert tiff_datetime("2024-01-02T05:04:05+02:00") == "2024:01:02 03:04:05"
    assert tiff_datetime("2024-01-02T03:04:05") == "2024:01:02 03:04:05"          # no zone: UTC
    assert tiff_datetime(dt.datetime(2024, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)) == "2024:01:02 03:04:05"
    assert tiff_datetime(None) is None
    with pytest.raises(DatasetError, match="ISO 8601"):
        tiff_datetime("the second of January")


def test_source_date_epoch_and_the_current_time(tmp_path, monkeypatch):
    arr = np.zeros((4, 4), np.uint16)
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    before = dt.datetime.now().replace(microsecond=0)
    now = write_image(tmp_path / "now.tif", arr)
    got = dt.datetime.strptime(_stamp(now), "%Y:%m:%d %H:%M:%S")   # OpenImageIO: local time
    assert before - dt.timedelta(seconds=2) <= got <= dt.datetime.now() + dt.timedelta(seconds=2)
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "86400")
    assert _stamp(write_image(tmp_path / "env.tif", arr)) == "1970:01:02 00:00:00"
    assert _stamp(write_image(tmp_path / "given.tif", arr, datetime="2024-01-01T00:00:00Z")) == "2024:01:01 00:00:00"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "tomorrow")
    with pytest.raises(DatasetError, match="SOURCE_DATE_EPOCH"):
        write_image(tmp_path / "bad.tif", arr)
    assert not (tmp_path / "bad.tif").exists()
