"""Whole-image statistics in bounded memory (lunar_satnerf.imagestats)."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lunar_satnerf import imagestats
from lunar_satnerf.imageio import write_image


def _record(path, scale=1.0, offset=0.0):
    return SimpleNamespace(image=path, radiometric_scale=scale, radiometric_offset=offset)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 13), st.integers(1, 30), st.integers(1, 7), st.booleans(), st.integers(0, 2 ** 31))
def test_a_scan_by_strips_equals_the_whole_image_statistics(tmp_path_factory, width, height, rows, dn, seed):
    rng = np.random.default_rng(seed)
    if dn:
        img = rng.integers(0, 4096, (height, width)).astype(np.uint16)
        img[rng.uniform(size=img.shape) < 0.2] = 4095        # a saturated share
        scale, offset = 2.5e-5, -32 * 2.5e-5
    else:
        img = rng.uniform(0.0, 0.3, (height, width)).astype(np.float32)
        img[rng.uniform(size=img.shape) < 0.3] = np.nan
        scale, offset = 1.0, 0.0
    path = tmp_path_factory.mktemp("s") / "x.tif"
    write_image(path, img)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(imagestats, "strip_rows", lambda w, b: rows)
        scan = imagestats.scan_image(_record(path, scale, offset))
    raw = img.astype(np.float64)
    fin = np.isfinite(raw)
    assert scan.finite_fraction == pytest.approx(fin.mean(), abs=1e-15)
    if not fin.any():
        assert np.isnan(scan.mean_if) and scan.raw_max_share == 0.0
        return
    i_f = raw[fin] * scale + offset
    assert scan.min_if == pytest.approx(i_f.min(), rel=1e-12, abs=1e-15)
    assert scan.max_if == pytest.approx(i_f.max(), rel=1e-12, abs=1e-15)
    assert scan.mean_if == pytest.approx(i_f.mean(), rel=1e-9, abs=1e-15)
    assert scan.raw_max == raw[fin].max()
    assert scan.raw_max_share == pytest.approx(np.mean(raw == raw[fin].max()), abs=1e-15)


def test_samples_and_central_rows_are_exact_slices(tmp_path):
    img = np.arange(40 * 23, dtype=np.float32).reshape(40, 23)
    path = tmp_path / "x.tif"
    write_image(path, img)
    rec = _record(path, 2.0, 1.0)
    want = img.astype(np.float64) * 2.0 + 1.0
    np.testing.assert_array_equal(imagestats.sampled_image(rec), want)           # small: whole
    np.testing.assert_array_equal(imagestats.sampled_image(rec, 100), want[::4, ::4])  # k = ceil(sqrt(920 / 100))
    np.testing.assert_array_equal(imagestats.central_rows(rec, 23 * 6), want[17:23])
    np.testing.assert_array_equal(imagestats.central_rows(rec), want)
    np.testing.assert_array_equal(imagestats.central_rows(rec, 1), want[18:21])  # at least 3 rows


def test_a_truncated_image_is_refused_naming_the_file(tmp_path):
    from lunar_satnerf.errors import DatasetError

    path = tmp_path / "x.tif"
    write_image(path, np.random.default_rng(0).integers(0, 4000, (64, 64)).astype(np.uint16))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"x.tif.*damaged or truncated: copy it again"):
        imagestats.scan_image(_record(path))
