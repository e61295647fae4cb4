"""The proposal sampler: the terrain band prior, the interlevel loss, the proposal fields."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lunar_satnerf.errors import ConfigError
from lunar_satnerf.models.density import prior_median_depth
from lunar_satnerf.proposal import (ProposalSampler, TerrainBand, band_edges, interlevel_loss, outer_measure,
                                    terrain_band, PLANE_SLAB_MARGIN)
from lunar_satnerf.render import RayBatch, composite

F64 = {"atol": 1e-12, "rtol": 1e-12}


def _down_rays(n=16, tilt=0.2, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    o = torch.cat([torch.rand(n, 2, generator=g) - 0.5, torch.zeros(n, 1)], -1).to(dtype)
    d = torch.nn.functional.normalize(torch.cat([tilt * (torch.rand(n, 2, generator=g) - 0.5), -torch.ones(n, 1)], -1),
                                      dim=-1).to(dtype)
    near = torch.full((n,), -0.5, dtype=dtype)
    far = torch.full((n,), 0.5, dtype=dtype)
    return RayBatch(o, d, near, far, torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand(n, 3),
                    torch.zeros(n, dtype=torch.long))


def test_band_interval_of_a_vertical_ray_is_hand_worked():
    band = TerrainBand((0.1, 0.0, 0.0), 0.05)
    o = torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64)
    d = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    ta, tb = band.interval(o, d, torch.tensor([-1.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64))
    # z(t) = -t: inside the band while 0.05 <= -t <= 0.15, i.e. t in [-0.15, -0.05]
    torch.testing.assert_close(ta, torch.tensor([-0.15], dtype=torch.float64), **F64)
    torch.testing.assert_close(tb, torch.tensor([-0.05], dtype=torch.float64), **F64)


def test_band_edges_put_most_samples_in_the_band_and_tile_the_segment():
    rays = _down_rays(64, dtype=torch.float64)
    band = TerrainBand((0.1, 0.0, 0.0), 0.05)
    edges = band_edges(band, rays.origins, rays.dirs, rays.near, rays.far, 40, 0.1, perturb=False)
    assert edges.shape == (64, 41)
    torch.testing.assert_close(edges[:, 0], rays.near, **F64)
    torch.testing.assert_close(edges[:, -1], rays.far, **F64)
    assert torch.all(edges[:, 1:] >= edges[:, :-1])
    z = (rays.origins[:, None, 2] + edges * rays.dirs[:, None, 2])
    inside = ((z >= 0.05 - 1e-9) & (z <= 0.15 + 1e-9)).double().mean()
    # 90 % of the probability (and of the edges) in a band that is ~10 % of the segment
    assert 0.85 < float(inside) < 0.95


@pytest.mark.parametrize("case", ["grazing", "band_misses", "behind"])
def test_band_edges_hard_cases_stay_finite_and_sorted(case):
    n = 8
    if case == "grazing":   # rays parallel to the band plane: no band interval at all
        o = torch.zeros(n, 3)
        o[:, 2] = 0.5
        d = torch.tensor([[1.0, 0.0, 0.0]]).expand(n, 3).contiguous()
        near, far = torch.full((n,), -0.3), torch.full((n,), 0.3)
    elif case == "band_misses":
        rays = _down_rays(n)
        o, d, near, far = rays.origins, rays.dirs, torch.full((n,), -0.5), torch.full((n,), -0.4)
    else:                   # every parameter negative: the whole segment before the origin
        rays = _down_rays(n)
        o, d, near, far = rays.origins, rays.dirs, torch.full((n,), -0.9), torch.full((n,), -0.2)
    band = TerrainBand((0.0, 0.0, 0.0), 0.02)
    edges = band_edges(band, o, d, near, far, 12, 0.1, perturb=True, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(edges).all()
    assert torch.all(edges[:, 1:] >= edges[:, :-1])
    assert torch.all(edges >= near[:, None] - 1e-6) and torch.all(edges <= far[:, None] + 1e-6)
    if case == "grazing":  # no band on the ray: uniform spacing over the segment
        torch.testing.assert_close(edges, torch.linspace(-0.3, 0.3, 13).expand(n, 13), atol=0.06, rtol=0.0)


def test_band_edges_refuse_bad_settings():
    rays = _down_rays(2)
    band = TerrainBand((0.0, 0.0, 0.0), 0.1)
    with pytest.raises(ConfigError, match="band_floor"):
        band_edges(band, rays.origins, rays.dirs, rays.near, rays.far, 8, 0.0, False)
    with pytest.raises(ConfigError, match="at least one sample"):
        band_edges(band, rays.origins, rays.dirs, rays.near, rays.far, 0, 0.1, False)


def test_terrain_band_is_the_l1_plane_and_ignores_a_shot_kilometres_off():
    g = np.random.default_rng(0)
    xy = g.uniform(-0.8, 0.8, (200, 2))
    z = 0.05 + 0.1 * xy[:, 0] - 0.04 * xy[:, 1] + g.normal(0, 0.002, 200)
    z[7] = 25.0  # a shot 10 km off, at a scale of 385 m per unit
    band = terrain_band(np.c_[xy, z], (-0.2, 0.3), gsd=0.01)
    a, b, c = band.plane
    assert a == pytest.approx(0.05, abs=2e-3) and b == pytest.approx(0.1, abs=2e-3) and c == pytest.approx(-0.04, abs=2e-3)
    assert band.source == "lola" and band.halfwidth < 0.05 and band.halfwidth >= 3 * 0.01
    # fewer than three points: the slab itself
    slab = terrain_band(np.zeros((2, 3)), (-0.2, 0.3), gsd=0.01)
    assert slab.plane == pytest.approx((0.05, 0.0, 0.0)) and slab.halfwidth == pytest.approx(0.25)
    with pytest.raises(ConfigError, match="z_lo < z_hi"):
        terrain_band(None, (0.3, 0.3), gsd=0.01)


def test_a_plane_that_leaves_the_slab_in_the_box_is_tilted_back_inside_and_one_inside_is_kept():
    """Three anchors near one corner of a tile whose fitted tilt reaches below the slab at the
    opposite corner: the plane keeps its height at the anchors and every corner ends inside the
    slab less its margin; the well-behaved plane of the test above is returned unchanged."""
    box, slab = (-1.0, 1.0, -1.0, 1.0), (-0.2, 0.3)
    xy = np.array([[0.8, 0.8], [0.9, 0.8], [0.8, 0.9], [0.9, 0.9]])
    z = 0.1 + 0.5 * (xy[:, 0] - 0.85) + 0.5 * (xy[:, 1] - 0.85)
    band = terrain_band(np.c_[xy, z], slab, gsd=0.01, box=box)
    a, b, c = band.plane
    assert a + b * 0.85 + c * 0.85 == pytest.approx(0.1, abs=1e-9)
    m = PLANE_SLAB_MARGIN * 0.5
    corners = [a + b * x + c * y for x in box[:2] for y in box[2:]]
    assert min(corners) == pytest.approx(slab[0] + m, abs=1e-9) and max(corners) <= slab[1] - m + 1e-12
    unclipped = terrain_band(np.c_[xy, z], slab, gsd=0.01)
    assert min(unclipped.height(torch.tensor([[-1.0, -1.0]]))) < slab[0]  # without the box it leaves the slab
    g = np.random.default_rng(0)
    xy2 = g.uniform(-0.8, 0.8, (200, 2))
    z2 = 0.05 + 0.1 * xy2[:, 0] - 0.04 * xy2[:, 1]
    assert terrain_band(np.c_[xy2, z2], slab, gsd=0.01, box=box).plane == terrain_band(np.c_[xy2, z2], slab, gsd=0.01).plane


def test_outer_measure_and_interlevel_loss_hand_worked():
    prop_edges = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
    prop_w = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    edges = torch.tensor([[0.0, 1.5, 2.0]], dtype=torch.float64)
    w = torch.tensor([[0.3, 0.6]], dtype=torch.float64)
    # [0, 1.5] overlaps both proposal intervals (1.0); [1.5, 2] only the second (0.5)
    torch.testing.assert_close(outer_measure(edges, prop_edges, prop_w), torch.tensor([[1.0, 0.5]], dtype=torch.float64))
    loss = interlevel_loss(edges, w, prop_edges, prop_w)
    assert float(loss) == pytest.approx(0.1 ** 2 / (0.6 + 1e-7), rel=1e-12)
    # a proposal that bounds the weights everywhere costs nothing
    assert float(interlevel_loss(edges, w, prop_edges, torch.tensor([[0.6, 0.6]], dtype=torch.float64))) == 0.0


def test_interlevel_loss_gradcheck_and_reaches_the_proposal_only():
    g = torch.Generator().manual_seed(3)
    prop_edges = torch.sort(torch.rand(4, 9, generator=g, dtype=torch.float64), -1)[0]
    prop_w = torch.rand(4, 8, generator=g, dtype=torch.float64).requires_grad_(True)
    edges = torch.sort(torch.rand(4, 6, generator=g, dtype=torch.float64), -1)[0]
    w = (torch.rand(4, 5, generator=g, dtype=torch.float64) * 2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: interlevel_loss(edges, w, prop_edges, p), (prop_w,))
    interlevel_loss(edges, w, prop_edges, prop_w).backward()
    assert w.grad is None and torch.isfinite(prop_w.grad).all()


def _sampler(band=None, samples=(16, 12)):
    lo, hi = np.array([-1.0, -1.0, -0.3]), np.array([1.0, 1.0, 0.3])
    # the soft ground's zero raised by its median depth, as the density models do
    offset = prior_median_depth(30.0) * 0.5
    return ProposalSampler((lo, hi), 0.5, band or TerrainBand((0.0, 0.0, 0.0), 0.1), samples, 0.1,
                           ground_gain=30.0, ground_offset=offset, seed=0)


def test_proposal_sampler_starts_around_the_band_plane():
    sampler = _sampler(TerrainBand((0.08, 0.0, 0.0), 0.1))
    rays = _down_rays(32)
    with torch.no_grad():
        edges, t, hist = sampler.sample(rays, 16)
    assert edges.shape == (32, 17) and t.shape == (32, 16) and len(hist) == 2
    assert torch.all(edges[:, 1:] >= edges[:, :-1]) and torch.all((t >= edges[:, :-1]) & (t <= edges[:, 1:]))
    z = rays.origins[:, None, 2] + t * rays.dirs[:, None, 2]
    # the untrained proposals' soft ground sits on the band's plane (z = 0.08)
    assert abs(float(z.median()) - 0.08) < 0.02
    for e, w in hist:
        assert torch.isfinite(w).all() and torch.all(w >= 0) and e.shape[1] == w.shape[1] + 1


def test_a_proposal_collapsed_to_one_interval_still_gives_finite_renders():
    sampler = _sampler()
    rays = _down_rays(8)

    class Spike(torch.nn.Module):  # all the proposal's weight in one thin slice at z = 0.01
        def forward(self, x):
            return torch.where((x[:, 2] - 0.01).abs() < 1e-3, torch.full_like(x[:, 0], 1e6), torch.zeros_like(x[:, 0]))

    sampler.fields = torch.nn.ModuleList([Spike(), Spike()])
    with torch.no_grad():
        edges, t, hist = sampler.sample(rays, 16)
    assert torch.isfinite(edges).all() and torch.all(edges[:, 1:] >= edges[:, :-1])
    sigma = torch.full_like(t, 5.0)
    comp = composite(sigma, edges, t, {"radiance": torch.ones_like(t)})
    assert torch.isfinite(comp.weights).all() and torch.isfinite(comp.depth).all()
    assert math.isfinite(float(interlevel_loss(edges, comp.weights, *hist[-1])))
