"""Volume rendering and sampling: gradcheck, extreme densities, two routes to the weights."""

from __future__ import annotations

import math

import pytest
import torch

from lunar_satnerf.config import make_config
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.render import RayBatch, composite, quantile_depth, render_rays, weights_from_density
from lunar_satnerf.sampling import OccupancyGrid, resample, sample_pdf, stratified

F64 = {"atol": 1e-12, "rtol": 1e-12}


def _edges(r, s, dtype=torch.float64):
    e = torch.sort(torch.rand(r, s + 1, dtype=dtype), -1).values
    return e, 0.5 * (e[:, 1:] + e[:, :-1])


def test_gradcheck_float64():
    torch.manual_seed(0)
    sigma = (torch.rand(3, 6, dtype=torch.float64) * 4).requires_grad_(True)
    edges, t = _edges(3, 6)
    col = torch.rand(3, 6, dtype=torch.float64, requires_grad=True)
    vec = torch.rand(3, 6, 2, dtype=torch.float64, requires_grad=True)

    def f(s, c, v, floor):
        out = composite(s, edges, t, {"c": c, "v": v}, opaque_floor=floor)
        return out.channels["c"], out.channels["v"], out.depth, out.depth_var, out.opacity

    for floor in (False, True):
        assert torch.autograd.gradcheck(lambda s, c, v: f(s, c, v, floor), (sigma, col, vec))


def test_weights_two_routes_agree():
    """T_i alpha_i equals the drop of transmittance T_i - T_{i+1}."""
    sigma = torch.rand(4, 9, dtype=torch.float64) * 10
    edges, _ = _edges(4, 9)
    w, trans, _ = weights_from_density(sigma, edges)
    tau = sigma * (edges[:, 1:] - edges[:, :-1])
    t_all = torch.exp(-torch.cat([torch.zeros(4, 1, dtype=torch.float64), torch.cumsum(tau, -1)], -1))
    torch.testing.assert_close(w, t_all[:, :-1] - t_all[:, 1:], **F64)
    torch.testing.assert_close(trans, t_all[:, :-1], **F64)


def test_huge_densities_zero_intervals_and_empty_rays_stay_finite():
    sigma = torch.tensor([[1e6, 1e6, 1e6], [0.0, 1e6, 5.0], [3.0, 3.0, 3.0], [1e30, 0.0, 1e30]],
                         requires_grad=True)
    edges = torch.tensor([[0.0, 0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 0.5], [0.4, 0.4, 0.4, 0.4],
                          [0.0, 1e-9, 1.0, 2.0]])
    t = 0.5 * (edges[:, 1:] + edges[:, :-1])
    rad = torch.rand(4, 3, requires_grad=True)
    for floor in (False, True):
        out = composite(sigma, edges, t, {"radiance": rad}, opaque_floor=floor)
        loss = out.channels["radiance"].sum() + out.depth.sum() + out.depth_var.sum() + out.opacity.sum()
        g_s, g_r = torch.autograd.grad(loss, (sigma, rad))
        for v in (out.channels["radiance"], out.depth, out.depth_var, out.opacity, g_s, g_r):
            assert torch.isfinite(v).all()
        assert float(out.weights[0, 0]) == pytest.approx(1.0)     # the first dense interval absorbs all
        assert float(out.opacity[2]) == 0.0                        # empty ray: zero-length intervals
        assert float(out.weights[1, 0]) == 0.0 and float(out.weights[1, 1]) == 0.0  # delta = 0 means no mass
        total = out.weights.sum(-1) + out.floor
        torch.testing.assert_close(total, torch.ones(4))


def test_opaque_floor_gives_the_rest_to_the_far_edge():
    sigma = torch.zeros(1, 4)
    edges = torch.linspace(0, 1, 5)[None]
    t = 0.5 * (edges[:, 1:] + edges[:, :-1])
    out = composite(sigma, edges, t, {"radiance": torch.tensor([[0.1, 0.2, 0.3, 0.4]])}, opaque_floor=True)
    assert float(out.depth) == pytest.approx(1.0) and float(out.channels["radiance"]) == pytest.approx(0.4)
    assert float(out.opacity) == 0.0 and float(out.floor) == pytest.approx(1.0)
    dark = composite(sigma, edges, t, {"radiance": torch.tensor([[0.1, 0.2, 0.3, 0.4]])})
    assert float(dark.depth) == pytest.approx(1.0) and float(dark.channels["radiance"]) == 0.0


def test_quantile_depth_hand_worked():
    w = torch.tensor([[0.2, 0.6, 0.2], [0.1, 0.1, 0.1]])
    edges = torch.tensor([[0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 2.0, 3.0]])
    q = quantile_depth(w, edges, 0.5)
    assert float(q[0]) == pytest.approx(1.0 + 0.3 / 0.6)  # crosses 0.5 half-way into the second interval
    assert float(q[1]) == pytest.approx(3.0)               # never reaches 0.5: the far edge
    with pytest.raises(ConfigError):
        quantile_depth(w, edges, 1.5)


def test_depth_variance_of_two_spikes():
    edges = torch.tensor([[0.0, 1.0, 1.0 + 1e-6, 3.0, 3.0 + 1e-6]], dtype=torch.float64)
    # half the light stops at t = 1, half at t = 3: alpha_1 = 0.5 needs sigma = ln 2 / delta
    sigma = torch.tensor([[0.0, math.log(2) / 1e-6, 0.0, 1e9]], dtype=torch.float64)
    t = torch.tensor([[0.5, 1.0, 2.0, 3.0]], dtype=torch.float64)
    out = composite(sigma, edges, t, {})
    assert float(out.depth) == pytest.approx(2.0, rel=1e-3)
    assert float(out.depth_var) == pytest.approx(1.0, rel=1e-3)


def test_stratified_and_importance_sampling():
    g = torch.Generator().manual_seed(0)
    near, far = torch.tensor([0.0, 1.0]), torch.tensor([1.0, 3.0])
    edges, t = stratified(near, far, 8, perturb=True, generator=g)
    assert torch.all((t >= edges[:, :-1]) & (t <= edges[:, 1:]))
    torch.testing.assert_close(edges[:, 0], near) and torch.testing.assert_close(edges[:, -1], far)
    w = torch.zeros(2, 8)
    w[:, 5] = 1.0
    draws = sample_pdf(edges, w, 200, perturb=True, generator=g)
    # mass follows the weights, widened to the neighbours by the max-blur (1 % floor elsewhere)
    inside = (draws >= edges[:, 4:5]) & (draws <= edges[:, 7:8])
    assert float(inside.float().mean()) > 0.95
    centre = (draws >= edges[:, 5:6]) & (draws <= edges[:, 6:7])
    assert float(centre.float().mean()) > 0.45
    assert torch.all(draws[:, 1:] >= draws[:, :-1])
    merged, tm = resample(edges, w, 16, perturb=False)
    assert merged.shape == (2, 8 + 16 + 1) and torch.all(merged[:, 1:] >= merged[:, :-1])
    zero = sample_pdf(edges, torch.zeros(2, 8), 8)       # all-zero weights: uniform, finite
    assert torch.isfinite(zero).all()
    with pytest.raises(ConfigError):
        stratified(near, far, 0)


def test_occupancy_grid_marks_where_density_is():
    occ = OccupancyGrid([-1, -1, -1], [1, 1, 1], (8, 8, 8), threshold=0.01, step=0.01)
    assert occ.fraction() == 1.0
    dens = (lambda x: torch.where(x[:, 2] < 0, 100.0, 0.0))
    for _ in range(3):
        occ.update(dens, generator=torch.Generator().manual_seed(1))
    x = torch.tensor([[0.0, 0.0, -0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 2.0]])
    assert occ.query(x).tolist() == [True, False, False]
    assert occ.fraction() == pytest.approx(0.5)
    with pytest.raises(ConfigError):
        OccupancyGrid([0, 0, 0], [1, 1, 1], (0, 4, 4))


class PlaneField(torch.nn.Module):
    """An analytic field: opaque below z = z0 (density 1e4), radiance = 0.3 everywhere."""

    def __init__(self, z0):
        super().__init__()
        self.z0 = z0
        self.calls = 0

    def density(self, x):
        return torch.where(x[:, 2] < self.z0, 1e4, 0.0)

    def forward(self, x, dirs, sun, image, *, shadow_free=False):
        self.calls += x.shape[0]
        return {"sigma": self.density(x), "radiance": torch.full_like(x[:, 0], 0.3)}

    def render_rays(self, rays, sampling, **kw):
        return render_rays(self, rays, sampling, **kw)

    # the rest of the renderer's protocol (FieldModel's defaults)
    def proposal_sampler(self):
        return None

    def shade_composite(self, comp, rays, *, shadow_free=False, generator=None):
        return comp


def _rays(n=32):
    g = torch.Generator().manual_seed(5)
    o = torch.cat([torch.rand(n, 2, generator=g) - 0.5, torch.full((n, 1), 0.5)], -1)
    d = torch.nn.functional.normalize(torch.cat([0.3 * (torch.rand(n, 2, generator=g) - 0.5), -torch.ones(n, 1)], -1), dim=-1)
    near = torch.zeros(n)
    far = (0.5 + 0.3) / -d[:, 2]   # down to z = -0.3
    sun = torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3)
    return RayBatch(o, d, near, far, sun, torch.zeros(n, dtype=torch.long))


@pytest.mark.parametrize("sampler", ["hierarchical", "occupancy"])
def test_rendered_depth_of_an_analytic_plane(sampler):
    """Two routes: volume-rendered depth vs the geometric intersection with z = 0.1."""
    rays = _rays()
    cfg = make_config("nerf", n_coarse=64, n_fine=64, sampler=sampler).sampling
    field = PlaneField(0.1)
    occ = None
    if sampler == "occupancy":
        occ = OccupancyGrid([-1, -1, -0.4], [1, 1, 0.6], (16, 16, 16), step=0.01)
        occ.update(field.density)
    out = field.render_rays(rays, cfg, occupancy=occ)
    exact = (0.1 - 0.5) / rays.dirs[:, 2]
    spacing = rays.far / 64
    assert torch.all((out.depth - exact).abs() <= spacing + 1e-6)
    torch.testing.assert_close(out.channels["radiance"], torch.full((32,), 0.3))
    if sampler == "occupancy":
        # the empty cells above the plane (half of each ray) were skipped
        assert field.calls <= 0.5 * 32 * 64 + 2 * 32


def test_distortion_loss_matches_the_quadratic_form():
    from lunar_satnerf.render import distortion_loss

    torch.manual_seed(3)
    edges, _ = _edges(5, 7)
    w = torch.rand(5, 7, dtype=torch.float64)
    s = (edges - edges[:, :1]) / (edges[:, -1:] - edges[:, :1])
    m = 0.5 * (s[:, 1:] + s[:, :-1])
    brute = (w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2))
    brute = brute + (w * w * (s[:, 1:] - s[:, :-1])).sum(-1) / 3
    torch.testing.assert_close(distortion_loss(w, edges), brute.mean(), **F64)
    # a single spike costs less than the same weight spread along the ray
    spike = torch.zeros(1, 7, dtype=torch.float64)
    spike[0, 3] = 1.0
    flat = torch.full((1, 7), 1 / 7, dtype=torch.float64)
    e = torch.linspace(0, 1, 8, dtype=torch.float64)[None]
    assert float(distortion_loss(spike, e)) < float(distortion_loss(flat, e))
