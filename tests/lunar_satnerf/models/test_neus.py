"""NeuS and NeUDF: distance densities, sharpness clamp, plane start, eikonal, level-set DEMs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lunar_satnerf import train_field
from lunar_satnerf.config import make_config
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.models import SceneInfo, build_model
from lunar_satnerf.models.neus import eikonal_loss, first_root, sdf_optical_depth, udf_optical_depth
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.render import RayBatch

from tests.lunar_satnerf.conftest import TINY
from tests.lunar_satnerf.synthetic import make_dataset
from tests.lunar_satnerf.models.test_surface_model import add_lola

F64 = {"atol": 1e-12, "rtol": 1e-10}


def _scene(extent=100.0, relief=30.0, gsd=1.0):
    norm = SceneNormalization(lon=3.0, lat=26.0, east=(-extent / 2, extent / 2), north=(-extent / 2, extent / 2),
                              altitude=(-relief / 2, relief / 2))
    sun = torch.nn.functional.normalize(torch.tensor([[0.3, 0.2, 0.9]]), dim=-1)
    return SceneInfo(norm, 1, sun, effects=("cast_shadows",), gsd_m=gsd)


def test_sdf_optical_depth_is_neus_discrete_opacity():
    s = 7.0
    f = torch.tensor([[0.4, 0.1, -0.2, -0.5]], dtype=torch.float64)
    phi = torch.sigmoid(s * f)
    alpha = ((phi[:, :-1] - phi[:, 1:]) / phi[:, :-1]).clamp_min(0.0)  # NeuS eq. 13
    torch.testing.assert_close(1.0 - torch.exp(-sdf_optical_depth(f, s)), alpha, **F64)
    # a section moving away from the surface (f growing) is transparent
    assert float(sdf_optical_depth(torch.tensor([[-0.3, 0.2]], dtype=torch.float64), s)) == 0.0


def test_udf_optical_depth_is_the_inverse_proportional_map_and_opaque_on_the_zero_set():
    s = 5.0
    u = torch.tensor([[0.6, 0.3, 0.0, 0.2]], dtype=torch.float64)
    psi = s * u / (1.0 + s * u)
    tau = udf_optical_depth(u, s)
    torch.testing.assert_close(1.0 - torch.exp(-tau[:, 0]), (psi[:, 0] - psi[:, 1]) / psi[:, 0], **F64)
    assert torch.isfinite(tau).all() and float(1.0 - torch.exp(-tau[0, 1])) > 0.999  # ends on u = 0
    assert float(tau[0, 2]) == 0.0  # leaving the surface: no density


@pytest.mark.parametrize("fn", [sdf_optical_depth, udf_optical_depth])
def test_distance_densities_gradcheck_and_survive_huge_sharpness(fn):
    g = torch.Generator().manual_seed(0)
    d = (torch.rand(3, 6, generator=g, dtype=torch.float64) - (0.5 if fn is sdf_optical_depth else 0.0)) * 0.4
    d = d.abs() + 0.01 if fn is udf_optical_depth else d
    d.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fn(x, 3.0), (d,))
    for s in (1e6, 1e12):  # s at and far past any clamp: finite values and gradients
        out = fn(d, s)
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(d.grad).all()
        d.grad = None


def test_neus_starts_as_the_plane_and_its_sharpness_is_clamped(tiny):
    scene = _scene()
    net = build_model(make_config("neus", "draft", **tiny), scene)
    x = (torch.rand(50, 3) - 0.5) * torch.tensor([1.6, 1.6, 0.2])
    expect = x[:, 2] - net.ground(x[:, :2])
    torch.testing.assert_close(net.distance(x), expect)  # f = signed height above the datum plane
    opts = net.config.options
    gsd_u = 1.0 / scene.normalization.scale
    with torch.no_grad():
        net.log_s_extra.fill_(100.0)
    assert float(net.sharpness()) == pytest.approx(1.0 / (opts.width_min_gsd * gsd_u), rel=1e-5)
    with torch.no_grad():
        net.log_s_extra.fill_(-100.0)
    assert float(net.sharpness()) == pytest.approx(1.0 / (opts.width_max_gsd * gsd_u), rel=1e-5)
    with pytest.raises(ConfigError, match="width_min_gsd"):
        build_model(make_config("neus", "draft", width_min_gsd=30.0, **tiny), scene)


def test_neudf_zero_set_has_a_vanishing_gradient_and_finite_normals(tiny):
    net = build_model(make_config("neudf", "draft", **tiny), _scene())
    xy = torch.tensor([[0.1, -0.2], [0.0, 0.3]])
    on = torch.cat([xy, net.ground(xy)[:, None]], 1)
    u, _, normal = net._trunk_with_normal(on)
    assert torch.all(u.abs() < 1e-6)
    with torch.enable_grad():
        xg = on.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(net.distance(xg).sum(), xg)
    assert float(grad.norm(dim=-1).max()) < 1e-3  # the UDF's gradient vanishes on its zero set
    assert torch.isfinite(normal).all()
    # eikonal loss skips the zero set: here every point would count |grad| = 0 -> loss 1
    assert float(eikonal_loss(grad)) == pytest.approx(1.0, abs=1e-3)


def test_eikonal_loss_is_the_same_at_5_m_and_700_m():
    """The re-scale step: one scene at two sizes gives the same normalised field and loss."""
    losses = []
    for extent in (5.0, 700.0):
        scene = _scene(extent=extent, relief=extent * 0.1, gsd=extent / 100.0)
        torch.manual_seed(0)
        net = build_model(make_config("neus", "draft", **TINY), scene)
        x = (torch.rand(256, 3, generator=torch.Generator().manual_seed(1)) - 0.5) * torch.tensor([1.6, 1.6, 0.15])
        with torch.enable_grad():
            xg = x.requires_grad_(True)
            (grad,) = torch.autograd.grad(net.distance(xg).sum(), xg)
        losses.append(float(eikonal_loss(grad)))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-7)


def test_first_root_signed_and_unsigned():
    o = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).repeat(2, 1)
    d = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64).repeat(2, 1)
    t = torch.linspace(0.0, 2.0, 9, dtype=torch.float64).repeat(2, 1)

    def f(x):  # surface at z = 0.37
        return x[:, 2] - 0.37

    root, hit = first_root(f, o, d, t)
    torch.testing.assert_close(root, torch.full((2,), 0.63, dtype=torch.float64), atol=1e-8, rtol=0)
    assert hit.all()
    root_u, hit_u = first_root(lambda x: (x[:, 2] - 0.37).abs(), o, d, t, unsigned=True, threshold=0.2)
    torch.testing.assert_close(root_u, torch.full((2,), 0.63, dtype=torch.float64), atol=1e-6, rtol=0)
    miss, hit_m = first_root(lambda x: x[:, 2] + 5.0, o, d, t)
    assert not hit_m.any() and torch.all(miss == 2.0)


@pytest.mark.parametrize("model", ["neus", "neudf"])
def test_distance_models_train_and_give_a_level_set_dem(model, tmp_path, tiny):
    root = add_lola(make_dataset(tmp_path / "ds", size=24, views=3))
    over = dict(tiny, batch_rays=128, lr=1e-2, lr_final=3e-3, n_samples=12, proposal_samples=(16, 12),
                depth_rays=64, eikonal_points=128)
    field = train_field(root, model, iters=60, progress=False, **over)
    assert field.skipped_steps == 0
    losses = [h["loss"] for h in field.history]
    assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
    # NeUDF's anchors hold its zero set, NeuS's also its rays' weights (module docstring of neus)
    expect = {"eikonal", "proposal", "zero_set"} | ({"depth"} if model == "neus" else {"normal_consistency"})
    assert expect <= set(field.history[-1])
    dem = field.extract_dem()
    h = np.asarray(dem.heights, dtype=np.float64)
    assert np.isfinite(h).mean() > 0.9
    lo, hi = field.normalization.altitude
    assert np.nanmin(h) >= lo - 1.0 and np.nanmax(h) <= hi + 1.0
    rays = RayBatch(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, -1.0]]), torch.tensor([-0.5]), torch.tensor([0.5]),
                    torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, dtype=torch.long))
    t, hit = field.model.surface_depth(rays.origins, rays.dirs, rays.near, rays.far)
    assert torch.isfinite(t).all()
