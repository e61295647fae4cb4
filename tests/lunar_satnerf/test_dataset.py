"""The scene.json manifest: validation names the offending key; writing is atomic and checked."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lunar_satnerf.dataset import load_dataset, write_manifest
from lunar_satnerf.errors import DatasetError
from lunar_satnerf.imageio import image_size, read_image, write_image


def _manifest(**over):
    m = {
        "site": {"lon": 3.5, "lat": 26.0},
        "bounds": {"east": [-350.0, 350.0], "north": [-350.0, 350.0]},
        "altitude_range": [-50.0, 30.0],
        "gsd_m": 1.0,
        "effects": ["cast_shadows"],
        "effect_seconds": {"cast_shadows": 0.5},
        "images": [
            {"image": "images/a.tif", "camera": "cameras/a.json", "sun_direction": [0.0, 0.0, 2.0],
             "units": "DN", "radiometric_scale": 1e-4, "radiometric_offset": 0.0},
            {"image": "images/b.tif", "camera": "cameras/b.json", "sun_direction": [1.0, 0.0, 0.0],
             "split": "test"},
        ],
    }
    m.update(over)
    return m


@pytest.fixture
def root(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "cameras").mkdir()
    for n in "ab":
        write_image(tmp_path / "images" / f"{n}.tif", np.full((4, 6), 1000, np.uint16))
        (tmp_path / "cameras" / f"{n}.json").write_text("{}")
    return tmp_path


def test_round_trip(root):
    write_manifest(root, _manifest())
    ds = load_dataset(root)
    assert ds.site == (3.5, 26.0, 0.0)
    assert ds.altitude_range == (-50.0, 30.0)
    assert ds.local_bounds() == (-350.0, 350.0, -350.0, 350.0)
    assert [r.name for r in ds.images] == ["a", "b"]
    np.testing.assert_allclose(ds.images[0].sun_direction, [0, 0, 1])  # normalised
    assert ds.split_indices("test") == [1]
    img = ds.load_image(0)
    assert img.dtype == np.float64 and img.shape == (4, 6)
    np.testing.assert_allclose(img, 0.1)
    saved = json.loads((root / "scene.json").read_text())
    assert saved["format"] == "lunar-satnerf/dataset" and saved["version"] == 1


@pytest.mark.parametrize("mutate, message", [
    (lambda m: m.update(colour="red"), "unknown key 'colour'"),
    (lambda m: m.pop("gsd_m"), "missing key 'gsd_m'"),
    (lambda m: m["images"][1].update(exposure="long"), r"images\[1\]: unknown key 'exposure'"),
    (lambda m: m["images"][0].update(sun_direction=[0, 0]), "sun_direction"),
    (lambda m: m.update(altitude_range=[10.0, -10.0]), "min < max"),
    (lambda m: m["images"][0].update(units="counts"), "units"),
    (lambda m: m["site"].update(lat=123.0), "site.lat"),
    (lambda m: m.update(gsd_m=float("nan")), "finite"),
])
def test_invalid_manifest_names_the_key(root, mutate, message):
    m = _manifest()
    mutate(m)
    (root / "scene.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=message):
        load_dataset(root)


def test_missing_image_names_the_file(root):
    (root / "images" / "b.tif").unlink()
    (root / "scene.json").write_text(json.dumps(_manifest()))
    with pytest.raises(DatasetError, match=r"images/b\.tif.*does not exist"):
        load_dataset(root)


def test_missing_directory_and_manifest(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="no scene.json"):
        load_dataset(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(tmp_path)


def test_write_manifest_refuses_invalid_and_leaves_nothing(root):
    with pytest.raises(DatasetError, match="unknown key"):
        write_manifest(root, _manifest(bogus=1))
    assert not (root / "scene.json").exists()
    assert not list(root.glob(".scene.json*"))


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.uint8])
def test_image_round_trip_is_exact(tmp_path, dtype):
    # a 2-D array must not come back scrambled (OpenImageIO pitfall, DESIGN.md)
    rng = np.random.default_rng(1)
    arr = (rng.random((7, 5)) * 200).astype(dtype)
    p = write_image(tmp_path / "x.tif", arr, description="test")
    assert image_size(p) == (5, 7)
    back = read_image(p)
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, arr)
    assert not list(tmp_path.glob(".x.tif*"))


def test_image_bad_input(tmp_path):
    with pytest.raises(DatasetError, match=r"\(H, W\)"):
        write_image(tmp_path / "x.tif", np.zeros((2, 2, 3), np.uint16))
    with pytest.raises(DatasetError, match="int32"):
        write_image(tmp_path / "x.tif", np.zeros((2, 2), np.int32))
    (tmp_path / "bad.tif").write_bytes(b"not an image")
    with pytest.raises(DatasetError, match="cannot open"):
        read_image(tmp_path / "bad.tif")
