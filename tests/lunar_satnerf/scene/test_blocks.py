"""Views rendered and written block by block (lunar_satnerf.scene.blocks, imageio.ImageWriter)."""

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lunar_satnerf.errors import DatasetError, SceneSpecError
from lunar_satnerf.imageio import ImageWriter, read_image
from lunar_satnerf.scene import blocks
from lunar_satnerf.scene.presets import preset
from lunar_satnerf.scene.render import ViewRenderer, build_effects
from lunar_satnerf.scene.simulate import build_scene, make_cameras
from lunar_satnerf.scene.spec import with_overrides


# ---- the writer -----------------------------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(st.sampled_from([np.uint8, np.uint16, np.float32]), st.integers(1, 9), st.integers(1, 40), st.data())
def test_rows_written_in_blocks_read_back_as_the_image(tmp_path_factory, dtype, width, height, data):
    rng = np.random.default_rng(height * 100 + width)
    img = (rng.uniform(0, 250, (height, width))).astype(dtype)
    cuts = sorted(set(data.draw(st.lists(st.integers(1, height - 1), max_size=5)) if height > 1 else []))
    path = tmp_path_factory.mktemp("w") / "x.tif"
    with ImageWriter(path, width, height, dtype) as w:
        for a, b in zip([0] + cuts, cuts + [height]):
            w.write_rows(img[a:b])
    back = read_image(path)
    assert back.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(back, img)


def test_a_writer_that_stops_early_or_fails_leaves_nothing(tmp_path):
    path = tmp_path / "x.tif"
    with pytest.raises(DatasetError, match="ended after 3 of its 5 rows"):
        with ImageWriter(path, 4, 5, np.uint16) as w:
            w.write_rows(np.zeros((3, 4), np.uint16))
    with pytest.raises(RuntimeError):
        with ImageWriter(path, 4, 5, np.uint16) as w:
            w.write_rows(np.zeros((2, 4), np.uint16))
            raise RuntimeError("a render failed")
    with pytest.raises(DatasetError, match=r"must be \(rows, 4\)"):
        with ImageWriter(path, 4, 5, np.uint16) as w:
            w.write_rows(np.zeros((2, 3), np.uint16))
    with pytest.raises(DatasetError, match="would end at row 6"):
        with ImageWriter(path, 4, 5, np.uint16) as w:
            w.write_rows(np.zeros((6, 4), np.uint16))
    with pytest.raises(DatasetError, match="must be uint16"):
        with ImageWriter(path, 4, 5, np.uint16) as w:
            w.write_rows(np.zeros((2, 4), np.float32))
    with pytest.raises(DatasetError, match="uint8, uint16 or float32"):
        ImageWriter(path, 4, 5, np.int32)
    assert list(tmp_path.iterdir()) == []


def test_block_rows_cover_the_image_once():
    for w, h, n in [(100, 25, 1000), (7, 1, 3), (5064, 20000, blocks.BLOCK_PIXELS), (10, 10, 5)]:
        rows = blocks.block_rows(w, h, n)
        assert rows[0][0] == 0 and rows[-1][1] == h
        assert all(b0[1] == b1[0] for b0, b1 in zip(rows, rows[1:]))
        assert all(0 < (r1 - r0) * w <= max(n, w) for r0, r1 in rows)


# ---- rendering by blocks --------------------------------------------------------------------

def _built(effects, size=40, **fields):
    spec = with_overrides(preset("polar"), views=1, size=size, seed=2, effects=effects, **fields)
    built = build_scene(spec)
    build_effects(built.scene, spec, built.bounds)
    make_cameras(built)
    return spec, built


def _write(spec, built, folder, block_pixels):
    v = built.views[0]
    folder.mkdir()

    def noise_rng(b):
        return np.random.default_rng([spec.seed, 7, v.index] if b is None else [spec.seed, 7, v.index, b])

    out = blocks.write_view(spec, built.scene, v, folder / "img.tif", folder / "mask.tif", noise_rng,
                            block_pixels=block_pixels)
    return out, read_image(folder / "img.tif"), read_image(folder / "mask.tif")


def test_blocks_with_psf_halo_equal_the_whole_image(tmp_path):
    spec, built = _built(["cast_shadows", "psf_blur"], psf__sigma_px=1.3)
    w = built.views[0].camera.width
    whole, img1, mask1 = _write(spec, built, tmp_path / "whole", 10 ** 9)
    parts, img2, mask2 = _write(spec, built, tmp_path / "parts", 3 * w)
    assert whole.blocks == 1 and parts.blocks == 14  # 40 rows in blocks of 3 rows
    assert blocks.psf_halo(1.3) == 5
    assert mask1.any() and (img1 > 0).mean() > 0.9
    np.testing.assert_allclose(img2, img1, rtol=1e-6, atol=0)   # float32 files of the same values
    np.testing.assert_array_equal(mask2, mask1)
    np.testing.assert_allclose(parts.preview, whole.preview, rtol=1e-6)


def test_a_blockwise_detector_keeps_the_exposure_and_the_noise_statistics(tmp_path):
    spec, built = _built(["cast_shadows", "sensor_noise"], size=64)
    w = built.views[0].camera.width
    whole, dn1, _ = _write(spec, built, tmp_path / "whole", 10 ** 9)
    parts, dn2, _ = _write(spec, built, tmp_path / "parts", 5 * w)
    again, dn3, _ = _write(spec, built, tmp_path / "again", 5 * w)
    np.testing.assert_array_equal(dn3, dn2)           # seeded per block: reproducible
    assert parts.blocks == 13
    # the exposure from a decimated render is the whole image's to within its sampling
    assert abs(parts.exposure_s / whole.exposure_s - 1.0) < 0.02
    # other draws of the same detector: the mean signal agrees, the pixels do not
    assert not np.array_equal(dn2, dn1)
    i1, i2 = dn1 * whole.radiometric_scale, dn2 * parts.radiometric_scale
    assert abs(i2.mean() / i1.mean() - 1.0) < 0.02


def _peak_bytes(spec, built, folder, block_pixels):
    v = built.views[0]
    ViewRenderer(built.scene, v.camera, v.sun_body).pixels(np.array([[0.5, 0.5]]))  # the scene's lazy tables
    tracemalloc.start()
    try:
        _write(spec, built, folder, block_pixels)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_grows_with_the_block_not_with_the_view(tmp_path, monkeypatch):
    """A pushbroom view 8 times longer (lines_px, over a scene 8 times longer at the same GSD)
    is rendered, detected and written holding the same memory (the exposure sample and the
    preview capped below both views' sizes, as they are below a NAC view's)."""
    monkeypatch.setattr(blocks, "EXPOSURE_SAMPLE_PIXELS", 1024)
    monkeypatch.setattr(blocks, "PREVIEW_SIDE", 32)
    peaks = {}
    view = {"emission_deg": 0.0, "azimuth_deg": 270.0, "sun_elevation_deg": 3.0, "sun_azimuth_deg": 120.0}
    for lines, north in ((96, 1400.0), (768, 11200.0)):
        spec, built = _built(["cast_shadows", "sensor_noise", "psf_blur"], size=48, views__lines_px=lines,
                             extent_m=[700.0, north], terrain__resolution_m=12.0, views__explicit=[view])
        cam = built.views[0].camera
        assert (cam.width, cam.height) == (48, lines)
        assert built.views[0].gsd_m == pytest.approx(1.15 * 1400.0 / 96)
        peaks[lines] = _peak_bytes(spec, built, tmp_path / f"l{lines}", 48 * 24)
    assert peaks[768] < 1.5 * peaks[96], peaks


# ---- non-square pushbroom views -------------------------------------------------------------

def test_pushbroom_lines_set_the_height_and_the_gsd():
    spec = with_overrides(preset("large"), views=1, size=64, views__lines_px=256)
    assert spec.nominal_gsd_m == pytest.approx(spec.views.coverage * max(spec.extent_m) / 256)
    square = with_overrides(preset("large"), views=1, size=64)
    assert square.nominal_gsd_m == pytest.approx(square.views.coverage * max(square.extent_m) / 64)
    with pytest.raises(SceneSpecError, match="views.lines_px: is for pushbroom and rpc views"):
        with_overrides(preset("small"), views__lines_px=512)
    with pytest.raises(SceneSpecError, match="views.lines_px"):
        with_overrides(preset("large"), views__lines_px=4)


def test_a_terrain_too_large_to_hold_is_refused_before_anything_is_written(tmp_path):
    """NAC-size views over the 700 m preset would put terrain nodes every 2.7 cm (1.4e9 nodes):
    refused with the spacing that fits, and nothing written."""
    from lunar_satnerf.scene import simulate

    with pytest.raises(SceneSpecError, match=r"terrain.resolution_m: the terrain would have 36834 x 36834 nodes.*"
                                             r"set terrain.resolution_m to 0.16 m or more"):
        simulate("large", tmp_path / "ds", views=1, size=5064, views__lines_px=20000)
    assert list(tmp_path.iterdir()) == []
