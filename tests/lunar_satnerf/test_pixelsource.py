"""Rays cast per batch from pixel indices, windowed reads, and memory that does not grow with image area."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.imageio import read_image
from lunar_satnerf.imagesource import WindowedImage, footprint_window
from lunar_satnerf.pixelsource import WindowedRays, choose_rays
from lunar_satnerf.rays import SceneNormalization, dataset_rays
from lunar_satnerf.scene.upscale import upscale_dataset

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from lunar_satnerf.scene import simulate

    return simulate("small", tmp_path_factory.mktemp("px") / "ds", views=3, size=24, seed=3, output__quicklook=False)


def test_windowed_read_matches_whole_read(small):
    path = sorted((small / "images").glob("*.tif"))[0]
    whole = read_image(path).astype(np.float64)
    with WindowedImage(path, scale=2.0, offset=1.0) as img:
        assert np.array_equal(img.read((3, 5, 17, 20)), whole[5:20, 3:17] * 2.0 + 1.0)
        strips = list(img.strips((0, 0, 24, 24), 7))
        assert [a for a, _ in strips] == [0, 7, 14, 21]
        assert np.array_equal(np.concatenate([s for _, s in strips]), whole * 2.0 + 1.0)
        with pytest.raises(Exception, match="not inside"):
            img.read((0, 0, 25, 5))


def test_footprint_window_holds_every_ray_that_sees_the_scene(small):
    ds = load_dataset(small)
    norm = SceneNormalization.from_dataset(ds)
    for i in range(len(ds.images)):
        cam = ds.load_camera(i)
        from lunar_satnerf.rays import camera_rays

        bundle, shape = camera_rays(cam, norm)
        floor = bundle.floor.reshape(shape)
        rows, cols = np.nonzero(floor)
        c0, r0, c1, r1 = footprint_window(cam, norm.frame, (*norm.east, *norm.north), norm.altitude)
        assert c0 <= cols.min() and cols.max() < c1 and r0 <= rows.min() and rows.max() < r1
        # a box that is a corner of the scene has a smaller window
        small_win = footprint_window(cam, norm.frame, (norm.east[0], norm.east[0] + 1.0, norm.north[0],
                                                        norm.north[0] + 1.0), norm.altitude)
        assert (small_win[2] - small_win[0]) * (small_win[3] - small_win[1]) < (c1 - c0) * (r1 - r0)


def test_rays_per_batch_equal_the_stored_rays(small):
    ds = load_dataset(small)
    norm = SceneNormalization.from_dataset(ds)
    idx = ds.split_indices("train")
    stored = dataset_rays(ds, norm, idx)
    src = WindowedRays(ds, norm, idx, budget_bytes=2 ** 30)
    assert src.stride == 1 and src.nbytes == 4 * len(src)
    batch, target = src.batch(torch.arange(len(src)))
    assert len(batch.origins) == len(stored)  # the floor test drops the same entries
    for key in ("origins", "dirs", "near", "far"):
        assert torch.equal(getattr(batch, key), getattr(stored, key)), key
    assert torch.equal(batch.image, stored.image)
    np.testing.assert_allclose(target.numpy() * src.intensity_scale, stored.target.numpy() * stored.intensity_scale,
                               rtol=5e-7)  # two float32 roundings
    # a random batch: the stored rays of the same pixels, in the batch's order
    pick = torch.as_tensor(np.sort(np.random.default_rng(1).choice(len(src), 300, replace=False)))
    b, _ = src.batch(pick)
    slot, pix, _ = src.pixels(pick.numpy())
    where = {(int(i), float(c), float(r)): k for k, (i, (c, r)) in enumerate(zip(stored.image.tolist(), stored.pixels))}
    rows = [where[key] for key in ((src.images[j], float(c), float(r)) for j, (c, r) in zip(slot, pix)) if key in where]
    assert 0 < len(rows) == len(b.origins) <= 300
    assert torch.equal(b.origins, stored.origins[rows]) and torch.equal(b.image, stored.image[rows])


def test_budget_picks_the_path_and_thins_the_values(small):
    ds = load_dataset(small)
    norm = SceneNormalization.from_dataset(ds)
    idx = ds.split_indices("train")
    assert not isinstance(choose_rays(ds, norm, idx, 1.0, None, 0), WindowedRays)
    tiny = 4 * 24 * 24 / 2 ** 30  # room for one image's values: the stored rays do not fit
    src = choose_rays(ds, norm, idx, tiny, None, 0)
    assert isinstance(src, WindowedRays) and src.stride == 2 and src.nbytes <= tiny * 2 ** 30
    b, t = src.batch(torch.arange(len(src)))
    assert len(t) > 0 and torch.all(torch.isfinite(t))


def _peak_rss_mb(ds: Path, out: Path, memory_gb: float) -> float:
    """Peak resident memory (MiB) of a child process running a 2-step build (LOLA anchors only: tie-point
    matching loads every training image whole, a cost of its own that would hide the rays')."""
    # VmHWM, not getrusage's ru_maxrss: Linux keeps ru_maxrss across fork + exec, so a child of a
    # pytest worker that had grown to 1.3 GB reported 1.3 GB for every build (seen in CI).
    code = ("import re, sys; from cli.main import main; "
            f"rc = main(['build', {str(ds)!r}, '--out', {str(out)!r}, '--model', 'snerf', '--quality', 'draft', "
            f"'--iters', '2', '-q', '--anchors', 'lola', '--memory-gb', '{memory_gb}']); "
            "print(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1)); sys.exit(rc)")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0


def test_build_memory_does_not_scale_with_image_area(small, tmp_path):
    """3 views of 192 px and of 1536 px (64 x the pixels): with a 20 MB ray budget the peak RSS
    grows by far less than the 450 MB the larger images' stored rays take (more than the build's
    other peaks, which would hide a smaller difference); without the budget (stored rays) it does
    grow by that much, so the check can fail."""
    lo = upscale_dataset(small, tmp_path / "lo", 8, scale_gsd=False)
    hi = upscale_dataset(small, tmp_path / "hi", 64, scale_gsd=False)
    budget = 0.02
    rss_lo = _peak_rss_mb(lo, tmp_path / "b_lo", budget)
    rss_hi = _peak_rss_mb(hi, tmp_path / "b_hi", budget)
    rss_hi_stored = _peak_rss_mb(hi, tmp_path / "b_hi_stored", 8.0)
    assert rss_hi - rss_lo < 80.0, (rss_lo, rss_hi)
    assert rss_hi_stored - rss_hi > 100.0, (rss_hi, rss_hi_stored)
