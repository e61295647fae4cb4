"""The density fields' flat-ground start: its rendered surface begins at the datum, not below it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from lunar_satnerf.config import make_config
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.models import SceneInfo, build_model
from lunar_satnerf.models.density import prior_median_depth
from lunar_satnerf.rays import SceneNormalization, dataset_rays
from lunar_satnerf.surface.anchors import dataset_altimetry_datum

from tests.lunar_satnerf.conftest import TINY
from tests.lunar_satnerf.synthetic import make_dataset
from tests.lunar_satnerf.models.test_surface_model import add_lola


@pytest.mark.parametrize("activation,act", [("softplus", lambda v: np.logaddexp(0.0, v)),
                                            ("trunc_exp", np.exp)])
@pytest.mark.parametrize("gain", [3.0, 10.0, 30.0])
def test_prior_median_depth_is_where_the_prior_reaches_ln2(activation, act, gain):
    u = prior_median_depth(gain, activation)
    tau, _ = quad(lambda s: act(gain * s), -60.0 / gain, u, limit=200)
    assert tau == pytest.approx(math.log(2.0), abs=1e-6)
    assert 0.0 < u < 1.0


def _column_median_height(net, scene, xy) -> float:
    """Normalised height where the optical depth down a vertical column first reaches ln 2."""
    lo, hi = scene.box
    z = torch.linspace(float(hi[2]), float(lo[2]), 4001, dtype=torch.float64)
    x = torch.stack([torch.full_like(z, xy[0]), torch.full_like(z, xy[1]), z], -1).float()
    with torch.no_grad():
        sigma = net.density(x).double()
    dz = (z[:-1] - z[1:])
    tau = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(0.5 * (sigma[1:] + sigma[:-1]) * dz, 0)])
    k = int(torch.nonzero(tau >= math.log(2.0))[0])
    f = (math.log(2.0) - tau[k - 1]) / (tau[k] - tau[k - 1])
    return float(z[k - 1] + f * (z[k] - z[k - 1]))


@pytest.mark.parametrize("gain", [10.0, 30.0])
def test_untrained_surface_sits_at_the_altimetry_datum(tmp_path, gain):
    root = add_lola(make_dataset(tmp_path / "ds", size=16, views=2))
    ds = load_dataset(root)
    norm = SceneNormalization.from_dataset(ds)
    rays = dataset_rays(ds, norm, ds.split_indices("train"))
    scene = SceneInfo(norm, len(ds.images), rays.sun, effects=tuple(ds.effects), train_images=tuple(
        ds.split_indices("train")), intensity_scale=rays.intensity_scale, dataset=ds)
    torch.manual_seed(0)
    net = build_model(make_config("snerf", ground_prior=gain, **TINY), scene)
    datum = dataset_altimetry_datum(ds, norm)
    assert datum is not None
    thickness = scene.slab_thickness
    for xy in ((0.0, 0.0), (0.2, -0.1), (-0.3, 0.25)):
        # the untrained MLP's own output moves it by a little; without the raised zero the
        # crossing would sit prior_median_depth(gain) (0.2 - 0.33 slabs) below the datum
        assert abs(_column_median_height(net, scene, xy) - datum) < 0.05 * thickness
    # without altimetry the ground starts at the slab's middle
    scene_no = SceneInfo(norm, len(ds.images), rays.sun, effects=tuple(ds.effects), train_images=tuple(
        ds.split_indices("train")), intensity_scale=rays.intensity_scale, dataset=None)
    net_no = build_model(make_config("snerf", ground_prior=gain, **TINY), scene_no)
    lo_h, hi_h = norm.altitude
    mid = (0.5 * (lo_h + hi_h) - norm.centre[2]) / norm.scale
    assert abs(_column_median_height(net_no, scene_no, (0.0, 0.0)) - mid) < 0.05 * thickness
