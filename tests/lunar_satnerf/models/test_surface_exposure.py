"""The surface model's per-image exposure: the offset is bounded by the image's dark level."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lunar_satnerf import train_field
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.models.base import SceneInfo
from lunar_satnerf.surface.preparation import DARK_PERCENTILE, dark_levels
from tests.lunar_satnerf.synthetic import make_dataset

FAST = dict(batch_rays=256, surface_samples=6, march_steps=16, horizon_steps=24, ambient_cells=8)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_dark_level_is_the_darkest_pixel_in_a_thousand_in_normalised_units(tmp_path):
    from lunar_satnerf.imageio import read_image, write_image

    root = make_dataset(tmp_path / "dark", size=40, views=2, test_views=1)
    ds = load_dataset(root)
    rng = np.random.default_rng(3)
    vals = rng.uniform(0.02, 0.5, (40, 40))
    vals[:4, :] = -0.004  # a shadow (10 % of the pixels) whose dark current was over-subtracted
    vals[5, 7] = np.nan  # an invalid pixel is not counted
    write_image(ds.images[1].image, vals.astype(np.float32))
    scene = SceneInfo(normalization=None, n_images=3, sun=torch.zeros(3, 3), train_images=(0, 1), intensity_scale=0.5)
    levels = dark_levels(load_dataset(root), scene)
    stored = read_image(ds.images[1].image).astype(np.float64)
    assert levels[1] == pytest.approx(np.percentile(stored[np.isfinite(stored)], DARK_PERCENTILE) / 0.5, rel=1e-12)
    assert levels[1] == pytest.approx(-0.008, rel=1e-6)  # the shadow's -0.004, in units of the scale 0.5
    img0 = read_image(ds.images[0].image).astype(np.float64)
    assert levels[0] == pytest.approx(np.percentile(img0, DARK_PERCENTILE) / 0.5, rel=1e-12)
    assert math.isinf(levels[2])  # the test view trains no offset: unbounded


@pytest.fixture(scope="module")
def exposed(tmp_path_factory):
    """A shadowed scene trained with exposure on (its images' shadows are black: dark level 0)."""
    root = make_dataset(tmp_path_factory.mktemp("exposure") / "ds", size=32, views=3, sun_elevation=15.0)
    return train_field(root, model="surface", iters=60, progress=False, anchors=(), exposure="on", **FAST)


def test_the_bound_is_each_training_image_dark_level(exposed):
    m = exposed.model
    ds = exposed.dataset
    want = dark_levels(ds, m.scene)
    np.testing.assert_allclose(m.offset_max.double().numpy(), want, rtol=1e-6)
    assert np.all(want[list(m.scene.train_images)] < 0.05)  # black cast shadows in every view
    assert torch.all(m.exposure_offsets() <= m.offset_max)
    rep = m.exposure_report
    assert rep["learned"] is True and len(rep["offset_if"]) == m.scene.n_images
    for off, cap in zip(rep["offset_if"], rep["offset_max_if"]):
        assert off <= cap * (1 + 1e-6) + 1e-12


def test_an_offset_past_its_bound_renders_as_the_bound_and_is_projected_back(exposed):
    m = exposed.model
    saved = m.offset.detach().clone()
    try:
        with torch.no_grad():
            m.offset.copy_(m.offset_max + 0.05)
            over = m.exposure_offsets().clone()
            m.offset.copy_(m.offset_max)
            at = m.exposure_offsets().clone()
        torch.testing.assert_close(over, at, rtol=0, atol=0)
        with torch.no_grad():
            m.offset.copy_(m.offset_max + 0.05)
        m.on_step(5, 0.5)  # before each training step: the parameter itself comes back
        torch.testing.assert_close(m.offset.detach(), m.offset_max.to(m.offset.dtype), rtol=0, atol=0)
        with torch.no_grad():
            m.offset.copy_(m.offset_max - 0.01)
        m.on_step(6, 0.5)  # below the bound it is left alone
        torch.testing.assert_close(m.offset.detach(), (m.offset_max - 0.01).to(m.offset.dtype), rtol=0, atol=0)
    finally:
        with torch.no_grad():
            m.offset.copy_(saved)


def test_a_field_saved_before_the_bound_loads_unbounded(exposed, tmp_path):
    from lunar_satnerf.train import load_field

    path = tmp_path / "field.pt"
    exposed.save(path)
    state = torch.load(path, weights_only=True)
    key = next(k for k in state["model_state"] if k.endswith("offset_max"))
    del state["model_state"][key]
    torch.save(state, path)
    loaded = load_field(path)
    assert torch.all(torch.isinf(loaded.model.offset_max))
    np.testing.assert_allclose(loaded.model.exposure_offsets().detach().numpy(), exposed.model.offset.detach().numpy())
