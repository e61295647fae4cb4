"""Building blocks of the surface model on synthetic tensors: spline, S-density, shading,
sun visibility, scattered light, anchors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lunar_satnerf.errors import ConfigError
from lunar_satnerf.render import composite
from lunar_satnerf.surface.ambient import AmbientRaster, one_bounce_irradiance, patch_geometry
from lunar_satnerf.surface.anchors import HeightAnchors, lola_anchors, pseudo_huber, tiepoint_anchors
from lunar_satnerf.surface.density import band_sections, first_crossing, section_optical_depth
from lunar_satnerf.surface.heightfield import (
    BSplinePyramid, FeatureField, HeightField, HeightRaster, bspline_weights, coarse_to_fine_weights,
    evaluate_bspline, knot_values, pyramid_resolutions, subdivide,
)
from lunar_satnerf.surface.shading import direct_reflectance, shade, surface_normal
from lunar_satnerf.surface.visibility import (
    SUN_ANGULAR_RADIUS_DEG, disc_fraction, find_horizon, horizon_distances, sun_visibility,
)

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")
BOX = (-1.0, 1.0, -1.0, 1.0)


def _random_field(res=(4, 8, 16), seed=0, dtype=F64) -> HeightField:
    hf = HeightField(BOX, list(res), h0=0.1).to(dtype)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in hf.pyramid.levels:
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype))
    return hf


# ---- height field ---------------------------------------------------------------------------


def test_bspline_basis_partition_of_unity_and_derivatives():
    t = torch.linspace(0, 1, 11, dtype=F64)
    torch.testing.assert_close(bspline_weights(t).sum(-1), torch.ones(11, dtype=F64))
    torch.testing.assert_close(bspline_weights(t, 1).sum(-1), torch.zeros(11, dtype=F64))
    eps = 1e-6
    num = (bspline_weights(t + eps) - bspline_weights(t - eps)) / (2 * eps)
    torch.testing.assert_close(num, bspline_weights(t, 1), atol=1e-8, rtol=0)
    with pytest.raises(ConfigError, match="order"):
        bspline_weights(t, 3)


def test_collapse_is_exact_knot_insertion():
    """The pyramid collapsed to its finest level equals the sum of the levels, with derivatives."""
    pyr = BSplinePyramid(BOX, [4, 8, 16], channels=2, init_std=1.0, generator=torch.Generator().manual_seed(1)).double()
    scales = torch.tensor([1.0, 0.5, 2.0], dtype=F64)
    xy = torch.rand(300, 2, dtype=F64, generator=torch.Generator().manual_seed(2)) * 2.2 - 1.1
    coll = pyr.collapse(scales)
    for k, (a, b) in enumerate(zip(
            evaluate_bspline(coll, BOX, xy, 2),
            [sum(scales[i] * evaluate_bspline(p, BOX, xy, 2)[k] for i, p in enumerate(pyr.levels)) for k in range(6)])):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_subdivide_keeps_the_surface_and_knots_match_evaluation():
    c = torch.randn(1, 7, 7, dtype=F64, generator=torch.Generator().manual_seed(3))  # r = 4
    fine = subdivide(c)
    assert fine.shape == (1, 11, 11)
    xy = torch.rand(50, 2, dtype=F64, generator=torch.Generator().manual_seed(4)) * 2 - 1
    torch.testing.assert_close(evaluate_bspline(c, BOX, xy)[0], evaluate_bspline(fine, BOX, xy)[0])
    xs = torch.linspace(-1, 1, 5, dtype=F64)
    yy, xx = torch.meshgrid(xs, xs, indexing="ij")
    at_knots = evaluate_bspline(c, BOX, torch.stack([xx, yy], -1).reshape(-1, 2))[0].view(5, 5)
    torch.testing.assert_close(knot_values(c[0]), at_knots)


def test_height_derivatives_match_finite_differences():
    hf = _random_field()
    xy = torch.rand(200, 2, dtype=F64, generator=torch.Generator().manual_seed(5)) * 1.8 - 0.9
    s = hf(xy, order=2)
    eps = 1e-6
    ex = torch.tensor([eps, 0.0], dtype=F64)
    ey = torch.tensor([0.0, eps], dtype=F64)
    px, mx, py, my = hf(xy + ex, 1), hf(xy - ex, 1), hf(xy + ey, 1), hf(xy - ey, 1)
    torch.testing.assert_close(s.hx, (px.h - mx.h) / (2 * eps), atol=1e-7, rtol=1e-7)
    torch.testing.assert_close(s.hy, (py.h - my.h) / (2 * eps), atol=1e-7, rtol=1e-7)
    torch.testing.assert_close(s.hxx, (px.hx - mx.hx) / (2 * eps), atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(s.hxy, (py.hx - my.hx) / (2 * eps), atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(s.hyy, (py.hy - my.hy) / (2 * eps), atol=1e-5, rtol=1e-6)


def test_gradient_finite_and_continuous_at_cell_boundaries():
    """Hard case: at the knots of every level the normal is finite and has no jump (C2 spline)."""
    hf = _random_field(res=(4, 8, 16))
    knots = torch.linspace(-1, 1, 17, dtype=F64)  # includes every level's cell boundaries
    y = torch.full_like(knots, 0.3)
    eps = 1e-9
    left = hf(torch.stack([knots - eps, y], -1), order=2)
    right = hf(torch.stack([knots + eps, y], -1), order=2)
    at = hf(torch.stack([knots, y], -1), order=2)
    for name in ("h", "hx", "hy", "hxx"):
        v = getattr(at, name)
        assert torch.isfinite(v).all()
        torch.testing.assert_close(getattr(left, name)[1:-1], getattr(right, name)[1:-1], atol=1e-6, rtol=0)
    # and the gradient with respect to the coefficients is finite at the knots too
    hf32 = _random_field(dtype=torch.float32)
    s = hf32(torch.stack([knots, y], -1).float(), order=1)
    (s.h.sum() + s.hx.sum() + s.hy.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in hf32.pyramid.levels)


def test_outside_the_rectangle_is_constant_with_zero_slope():
    hf = _random_field()
    edge = hf(torch.tensor([[1.0, 0.2]], dtype=F64), order=1)
    out = hf(torch.tensor([[1.5, 0.2]], dtype=F64), order=1)
    torch.testing.assert_close(out.h, edge.h)
    assert float(out.hx.detach()) == 0.0


def test_level_weights_and_pyramid_resolutions():
    assert pyramid_resolutions(128) == [4, 8, 16, 32, 64, 128]
    assert pyramid_resolutions(700)[-1] == 768 and pyramid_resolutions(700)[0] == 6
    assert pyramid_resolutions(5000, max_finest=512)[-1] == 512
    assert coarse_to_fine_weights(4, 0.0).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert coarse_to_fine_weights(4, 0.5, end=0.5).tolist() == [1.0, 1.0, 1.0, 1.0]
    hf = HeightField(BOX, [4, 8])
    with pytest.raises(ConfigError, match="level weights"):
        hf.set_level_weights([1.0, 2.0])
    with pytest.raises(ConfigError, match="double"):
        BSplinePyramid(BOX, [4, 6])


def test_raster_lookup_matches_field_at_nodes():
    hf = _random_field()
    r = hf.evaluator().raster()
    xs = torch.linspace(-1, 1, 17, dtype=F64)
    pts = torch.stack([xs, xs.flip(0)], -1)
    torch.testing.assert_close(r(pts), hf(pts).h, atol=1e-9, rtol=0)
    with pytest.raises(ConfigError, match="H, W"):
        HeightRaster(torch.zeros(1, 5), BOX)


def test_feature_field_output_shape_and_gradient():
    ff = FeatureField(BOX, [4, 8], features=3, hidden=8, seed=0)
    xy = torch.rand(5, 7, 2) * 2 - 1
    out = ff(xy)
    assert out.shape == (5, 7, 1)
    out.sum().backward()
    assert torch.isfinite(ff.levels[0].grad).all()


# ---- S-density and sampling -----------------------------------------------------------------


def test_first_crossing_finds_a_tilted_plane_for_oblique_rays():
    """Rays up to 60 deg off the vertical meet z = 0.1 + 0.2 x at the analytic point."""
    plane = lambda xy: 0.1 + 0.2 * xy[..., 0]  # noqa: E731
    b = 7
    em = torch.linspace(0, math.radians(60), b, dtype=F64)
    d = torch.stack([torch.sin(em), torch.zeros_like(em), -torch.cos(em)], -1)
    o = torch.zeros(b, 3, dtype=F64)
    o[:, 2] = 0.8
    t, hit = first_crossing(plane, o, d, torch.zeros(b, dtype=F64), torch.full((b,), 3.0, dtype=F64))
    assert hit.all()
    t_true = (0.8 - 0.1) / (torch.cos(em) + 0.2 * torch.sin(em))
    torch.testing.assert_close(t, t_true, atol=1e-9, rtol=0)
    # a ray that never reaches the ground reports far, one that starts below reports near
    t2, hit2 = first_crossing(plane, torch.tensor([[0.0, 0, 2.0], [0.0, 0, -1.0]], dtype=F64),
                              torch.tensor([[0.0, 0, -1.0], [0.0, 0, -1.0]], dtype=F64),
                              torch.tensor([0.0, 0.5], dtype=F64), torch.tensor([1.0, 1.0], dtype=F64))
    assert not hit2.any() and t2.tolist() == [1.0, 0.5]


def test_sdensity_weights_peak_at_the_crossing_through_the_renderer():
    """The band's S-density, composited by the field renderer, puts the depth at the surface."""
    b = 4
    t_star = torch.tensor([0.3, 0.5, 0.7, 0.9], dtype=F64)
    for s in (30.0, 300.0, 1e6):
        edges, t = band_sections(t_star, torch.full((b,), 4.0 / s, dtype=F64), 8)
        dfdt = torch.full_like(t, -1.0)
        f = (t_star[:, None] - t)  # f = z - h along a vertical ray crossing at t*
        tau = section_optical_depth(f, dfdt, edges[:, 1:] - edges[:, :-1], s)
        assert torch.isfinite(tau).all() and (tau >= 0).all()
        out = composite(tau / (edges[:, 1:] - edges[:, :-1]), edges, t, {"radiance": t}, opaque_floor=True)
        torch.testing.assert_close(out.weights.sum(-1) + out.floor, torch.ones(b, dtype=F64))
        # the band ends at |s f| = 4: 1.8 % of the light reaches its far edge
        torch.testing.assert_close(out.depth, t_star, atol=0.1 / s + 1e-9, rtol=0)


def test_sdensity_gradcheck_and_no_density_where_the_ray_leaves_the_ground():
    f = torch.randn(3, 5, dtype=F64, generator=torch.Generator().manual_seed(6)).requires_grad_()
    dfdt = -torch.rand(3, 5, dtype=F64, generator=torch.Generator().manual_seed(7)) - 0.1
    delta = torch.full((3, 5), 0.2, dtype=F64)
    assert torch.autograd.gradcheck(lambda x: section_optical_depth(x, dfdt, delta, 3.0), (f,))
    # leaving the ground (df/dt > 0) gives no density at all
    up = section_optical_depth(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64), torch.ones(2, dtype=F64), 50.0)
    assert up.tolist() == [0.0, 0.0]


def test_band_jitter_is_seeded():
    t = torch.zeros(3)
    a = band_sections(t, torch.ones(3), 4, jitter=True, generator=torch.Generator().manual_seed(1))[0]
    b = band_sections(t, torch.ones(3), 4, jitter=True, generator=torch.Generator().manual_seed(1))[0]
    torch.testing.assert_close(a, b)
    assert not torch.equal(a, band_sections(t, torch.ones(3), 4)[0])


# ---- shading --------------------------------------------------------------------------------


def test_normal_of_a_plane():
    n = surface_normal(torch.tensor([0.5], dtype=F64), torch.tensor([0.0], dtype=F64))
    torch.testing.assert_close(n, torch.tensor([[-0.5, 0.0, 1.0]], dtype=F64) / math.sqrt(1.25))


@pytest.mark.parametrize("model", ["lunar-lambert", "lommel-seeliger", "lambert", "hapke"])
def test_shading_gradcheck_float64(model):
    """Hard case: the shading is differentiable (float64 gradcheck) in albedo, slopes,
    visibility, ambient, gain and offset, including low sun and oblique views."""
    g = torch.Generator().manual_seed(8)
    n = 6
    albedo = (torch.rand(n, dtype=F64, generator=g) * 0.2 + 0.05).requires_grad_()
    hx = (torch.randn(n, dtype=F64, generator=g) * 0.3).requires_grad_()
    hy = (torch.randn(n, dtype=F64, generator=g) * 0.3).requires_grad_()
    vis = torch.rand(n, dtype=F64, generator=g).requires_grad_()
    amb = (torch.rand(n, dtype=F64, generator=g) * 0.01).requires_grad_()
    gain = torch.tensor(1.1, dtype=F64, requires_grad=True)
    off = torch.tensor(0.01, dtype=F64, requires_grad=True)
    el = torch.tensor([1.0, 20.0, 45.0, 0.5, 60.0, 80.0], dtype=F64).deg2rad()
    sun = torch.stack([torch.cos(el), 0.2 * torch.ones_like(el), torch.sin(el)], -1)
    sun = sun / sun.norm(dim=-1, keepdim=True)
    view = torch.tensor([0.3, -0.5, 0.8], dtype=F64)
    view = view / view.norm()

    def fn(a, x, y, v, e, gn, o):
        return shade(a, surface_normal(x, y), sun, view.expand(n, 3), v, e, gn, o, model=model)

    assert torch.autograd.gradcheck(fn, (albedo, hx, hy, vis, amb, gain, off))


def test_shading_is_zero_in_attached_shadow_and_plain_at_zenith():
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    below = torch.tensor([[1.0, 0.0, -0.01]], dtype=F64)
    assert float(direct_reflectance(up, below / below.norm(), up)) == 0.0
    torch.testing.assert_close(direct_reflectance(up, up, up), torch.ones(1, dtype=F64))


# ---- sun visibility -------------------------------------------------------------------------


def test_disc_fraction_values_and_gradient():
    u = torch.linspace(-1.5, 1.5, 31, dtype=F64).requires_grad_()
    v = disc_fraction(u)
    assert float(v[0].detach()) == 0.0 and float(v[-1].detach()) == 1.0
    torch.testing.assert_close(disc_fraction(torch.tensor([0.0], dtype=F64)), torch.tensor([0.5], dtype=F64))
    v.sum().backward()
    expected = torch.where(u.abs() < 1, 2 / math.pi * torch.sqrt(torch.clamp(1 - u.detach() ** 2, min=0)),
                           torch.zeros_like(u))
    torch.testing.assert_close(u.grad, expected)
    uu = torch.tensor([-0.7, 0.1, 0.9], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(disc_fraction, (uu,))


def _step_raster(height=0.1):
    xs = torch.linspace(-1, 1, 401, dtype=F64)
    vals = torch.where(xs[None, :] < 0, torch.tensor(height, dtype=F64), torch.tensor(0.0, dtype=F64))
    return HeightRaster(vals.expand(401, 401).contiguous(), BOX)


@pytest.mark.parametrize("elev_deg", [10.0, 0.5])
def test_step_shadow_length_and_penumbra(elev_deg):
    """A wall of height H shadows the ground up to H / tan(e), with a penumbra of the disc's width;
    at a 0.5 deg sun most of the scene lies in shadow."""
    r = _step_raster()
    el = math.radians(elev_deg)
    sun = torch.tensor([-math.cos(el), 0.0, math.sin(el)], dtype=F64)
    x = torch.linspace(0.02, 0.98, 49, dtype=F64)
    p = torch.stack([x, torch.zeros_like(x)], -1)
    q, dq = find_horizon(r, p, r(p), sun, horizon_distances(0.002, 3.0, 200))
    radius = math.radians(SUN_ANGULAR_RADIUS_DEG)
    v = sun_visibility(r(p), r(q), dq, sun, radius)
    length = 0.1 / math.tan(el)
    full = length * math.tan(el) / math.tan(el + radius)  # beyond: the whole disc is shadowed ... before
    assert torch.all(v[x < 0.9 * min(full, 1.0)] == 0.0)
    if length < 0.9:
        assert torch.all(v[x > 1.1 * 0.1 / math.tan(el - radius)] == 1.0)
    else:
        assert float(v.mean()) == 0.0  # at 0.5 deg the wall's shadow covers the whole scene


def test_visibility_gradient_flows_to_both_heights():
    h_p = torch.tensor([0.0, 0.0], dtype=F64, requires_grad=True)
    h_q = torch.tensor([0.0174, 0.02], dtype=F64, requires_grad=True)
    sun = torch.tensor([1.0, 0.0, math.sin(math.radians(1.0))], dtype=F64)
    sun = sun / sun.norm()
    dist = torch.tensor([1.0, 1.0], dtype=F64)
    assert torch.autograd.gradcheck(lambda a, b: sun_visibility(a, b, dist, sun, math.radians(0.27)), (h_p, h_q))


# ---- scattered light ------------------------------------------------------------------------


def test_flat_ground_receives_no_scattered_light():
    xs = torch.linspace(-1, 1, 6, dtype=F64)
    yy, xx = torch.meshgrid(xs, xs, indexing="ij")
    pts = torch.stack([xx.ravel(), yy.ravel(), torch.zeros(36, dtype=F64)], -1)
    normals = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand(36, 3)
    geom = patch_geometry(pts, normals, torch.full((36,), 0.16, dtype=F64))
    sun = torch.tensor([0.6, 0.0, 0.8], dtype=F64)
    e = one_bounce_irradiance(geom, torch.full((36,), 0.1, dtype=F64), normals, sun, torch.ones(36, dtype=F64))
    assert float(e.abs().max()) == 0.0


def test_facing_patches_exchange_the_form_factor():
    """Two small facing patches a distance r apart: E = A R cos cos a / (pi r^2 + a), one way only
    (the sun lights only the patch that faces it)."""
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64)
    normals = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=F64)
    a = torch.tensor([1e-3, 1e-3], dtype=F64)
    geom = patch_geometry(pts, normals, a)
    sun = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)  # shines on patch 1 only (its normal is -x)
    e = one_bounce_irradiance(geom, torch.tensor([0.2, 0.2], dtype=F64), normals, sun,
                              torch.ones(2, dtype=F64), model="lambert")
    torch.testing.assert_close(e, torch.tensor([0.2 * 1.0 * 1e-3 / (math.pi + 1e-3), 0.0], dtype=F64))


def test_mutual_visibility_blocks_light_behind_a_ridge():
    """A wall between two facing patches hides them from each other."""
    pts = torch.tensor([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=F64)
    normals = torch.tensor([[0.6, 0.0, 0.8], [-0.6, 0.0, 0.8]], dtype=F64)
    a = torch.tensor([1e-2, 1e-2], dtype=F64)
    ridge = lambda xy: torch.where(xy[:, 0].abs() < 0.1, torch.tensor(1.0, dtype=F64),  # noqa: E731
                                   torch.tensor(0.0, dtype=F64))
    open_ = patch_geometry(pts, normals, a)
    hidden = patch_geometry(pts, normals, a, ridge, azimuths=8, step=0.05, steps=30)
    assert float(open_.form[0, 1]) > 0 and float(hidden.form[0, 1]) == 0.0


def test_ambient_raster_bilinear():
    vals = torch.arange(2 * 3 * 3, dtype=F64).view(2, 3, 3)
    amb = AmbientRaster(vals, BOX)
    out = amb(torch.tensor([0, 1]), torch.tensor([[0.0, 0.0], [1.0, -1.0]], dtype=F64))
    torch.testing.assert_close(out, torch.tensor([4.0, 11.0], dtype=F64))


# ---- anchors --------------------------------------------------------------------------------


def test_pseudo_huber_shape():
    r = torch.tensor([0.0, 1e-3, 10.0, -100.0], dtype=F64)
    p = pseudo_huber(r)
    assert float(p[0]) == 0.0
    torch.testing.assert_close(p[1], r[1] ** 2, rtol=1e-5, atol=0)
    torch.testing.assert_close(p[3], torch.tensor(2 * 100.0 - 2, dtype=F64), rtol=1e-3, atol=0)


def test_lola_anchors_in_the_normalised_frame(tiny_norm):
    norm = tiny_norm
    frame = norm.frame
    enu = np.array([[10.0, -20.0, 3.0], [40.0, 45.0, -2.0], [500.0, 0.0, 0.0]])  # the last is outside
    lon, lat, h = frame.local_to_lonlat(enu)
    anc = lola_anchors(lon, lat, h, norm, gsd_m=2.0)
    assert len(anc) == 2 and anc.info["dropped_outside"] == 1
    back = norm.to_local(np.c_[anc.xy.double().numpy(), anc.z.double().numpy()])
    np.testing.assert_allclose(back, enu[:2], atol=1e-3)
    np.testing.assert_allclose(anc.sigma.numpy() * norm.scale, 0.5, rtol=1e-6)  # 0.25 GSD floor
    # a flat field at the anchors' mean height: residuals are +-2.5 m; the loss is finite
    hf = HeightField((-1.2, 1.2, -1.2, 1.2), [4, 8], h0=float(anc.z.mean()))
    assert torch.isfinite(anc.loss(hf)) and float(anc.loss(hf)) > 0
    stats = anc.residual_stats(hf, norm.scale)
    assert stats["n"] == 2 and abs(stats["max_abs_m"] - 2.5) < 1e-3
    with pytest.raises(ConfigError, match="same shape"):
        lola_anchors(lon, lat[:1], h, norm)


def test_tiepoint_anchor_weights(tiny_norm):
    norm = tiny_norm
    pts = norm.frame.to_body(np.array([[0.0, 0.0, 1.0], [5.0, 5.0, 2.0], [6.0, 6.0, 3.0]]))
    anc = tiepoint_anchors(pts, [0.5, 0.1, 5.0], [30.0, 30.0, 30.0], norm, gsd_m=2.0)
    assert len(anc) == 2 and anc.info["dropped_quality"] == 1  # 5 px reprojection error is refused
    sig = anc.sigma.numpy() * norm.scale
    np.testing.assert_allclose(sig, [0.5 * 2.0 / 0.5, 0.3 * 2.0 / 0.5], rtol=1e-5)


def test_plane_mode_anchors_the_datum_not_the_scatter():
    """Tie points in plane mode: a common offset is penalised, zero-mean scatter is not, and the
    systematic floor bounds how hard a small common offset pulls."""
    g = torch.Generator().manual_seed(0)
    n = 200
    xy = torch.rand(n, 2, generator=g) * 1.6 - 0.8
    z = 0.1 + torch.randn(n, generator=g) * 0.02
    anc = HeightAnchors("tiepoints", xy, z, torch.full((n,), 0.02), torch.zeros(n), mode="plane")
    hf = HeightField(BOX, [4, 8], h0=0.1)
    at_truth = float(anc.loss(hf).detach())
    hf.set_datum(0.1 + 6 * 0.02 / math.sqrt(n))  # a 6-sigma offset of the mean
    shifted = float(anc.loss(hf).detach())
    assert at_truth < 2.0 and shifted > 5.0 * at_truth
    points = HeightAnchors("tiepoints", xy, z, torch.full((n,), 0.02), torch.zeros(n), mode="points")
    hf.set_datum(0.1)
    assert float(points.loss(hf).detach()) > 0.5  # per-point mode pays for the scatter
    floored = HeightAnchors("tiepoints", xy, z, torch.full((n,), 0.02), torch.zeros(n), mode="plane", systematic=0.05)
    hf.set_datum(0.1 + 6 * 0.02 / math.sqrt(n))
    assert float(floored.loss(hf).detach()) < 0.1 * shifted


def test_per_track_offsets_absorb_each_tracks_height_error_and_pay_their_prior():
    """Hand-worked: a flat field at 0, two tracks of three shots at +0.1 and -0.1 (sigma 0.1):
    without offsets every standardised residual is 1; with the offsets (-0.1, +0.1) they are 0
    and the loss is the prior, ((0.1 / 0.2)^2 + (0.1 / 0.2)^2) / 6; without tracks the offsets
    are ignored."""
    xy = torch.zeros(6, 2)
    z = torch.tensor([0.1, 0.1, 0.1, -0.1, -0.1, -0.1])
    track = torch.tensor([0, 0, 0, 1, 1, 1])
    anc = HeightAnchors("lola", xy, z, torch.full((6,), 0.1), torch.zeros(6), track=track)
    hf = HeightField(BOX, [4], h0=0.0)
    assert anc.n_tracks == 2
    plain = float(anc.loss(hf).detach())
    assert plain == pytest.approx(float(pseudo_huber(torch.tensor(1.0))), rel=1e-6)
    off = torch.tensor([-0.1, 0.1])
    assert float(anc.loss(hf, off, 0.2).detach()) == pytest.approx(0.5 / 6, rel=1e-5)
    assert float(anc.loss(hf, -off, 0.2).detach()) > plain  # the wrong way costs more than none
    untracked = HeightAnchors("lola", xy, z, torch.full((6,), 0.1), torch.zeros(6))
    assert untracked.n_tracks == 0 and float(untracked.loss(hf, off, 0.2).detach()) == pytest.approx(plain)
    assert anc.subset(torch.tensor([True, False, False, True, True, False])).track.tolist() == [0, 1, 1]


@settings(max_examples=25, deadline=None)
@given(st.floats(-40, 40), st.floats(-40, 40), st.floats(-30, 30))
def test_lola_round_trip_property(e, n, u):
    from lunar_satnerf.rays import SceneNormalization

    norm = SceneNormalization(lon=3.5, lat=26.0, east=(-50.0, 50.0), north=(-50.0, 50.0), altitude=(-40.0, 40.0))
    lon, lat, h = norm.frame.local_to_lonlat(np.array([[e, n, u]]))
    anc = lola_anchors(lon, lat, h, norm)
    back = norm.to_local([[float(anc.xy[0, 0]), float(anc.xy[0, 1]), float(anc.z[0])]])[0]
    np.testing.assert_allclose(back, [e, n, u], atol=2e-4)  # float32 normalised storage


@pytest.fixture
def tiny_norm():
    from lunar_satnerf.rays import SceneNormalization

    return SceneNormalization(lon=3.5, lat=26.0, east=(-50.0, 50.0), north=(-50.0, 50.0), altitude=(-20.0, 20.0))


def test_second_and_third_bounce_between_facing_patches():
    """Bounce k re-emits what bounce k - 1 brought, diffusely: between two facing patches with
    form factor F, E = [E1 (1 + (A F)^2), A F E1] after three bounces (Lambert, R(1, 1, 0) = 1)."""
    from lunar_satnerf.surface.ambient import scattered_irradiance

    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64)
    normals = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=F64)
    a = torch.tensor([1e-3, 1e-3], dtype=F64)
    geom = patch_geometry(pts, normals, a)
    sun = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)
    albedo = torch.tensor([0.2, 0.2], dtype=F64)
    direct = torch.tensor([0.0, 1.0], dtype=F64)  # only patch 1 is sunlit
    f = 1e-3 / (math.pi + 1e-3)
    e1 = 0.2 * f
    for bounces, want in ((1, [e1, 0.0]), (2, [e1, 0.2 * f * e1]), (3, [e1 * (1 + (0.2 * f) ** 2), 0.2 * f * e1])):
        got = scattered_irradiance(geom, albedo, normals, sun, direct, "lambert", bounces=bounces)
        torch.testing.assert_close(got, torch.tensor(want, dtype=F64), rtol=1e-12, atol=1e-18)


def test_laplace_marginals_match_the_dense_inverse():
    """The sampled knot standard deviations of the sparse Gaussian field agree with the exact
    ones of the dense precision (within Monte Carlo error), and ground no data informs is the
    uncertain side."""
    from lunar_satnerf.surface.laplace import GaussianHeights, curvature_operator, knot_stencils

    ny, nx = 7, 9
    data = np.zeros((ny, nx))
    data[:, : nx // 2] = 50.0  # the left half is observed
    curv = curvature_operator(ny, nx, 0.5, 0.5)
    post = GaussianHeights((ny, nx), data, [(curv, 0.3)])
    std = post.knot_std(4000, np.random.default_rng(0))
    q = np.diag(data.ravel() + post.ridge) + 0.3 * (curv.T @ curv).toarray()
    v = np.kron(knot_stencils(ny, 1.0)["value"].toarray(), knot_stencils(nx, 1.0)["value"].toarray())
    exact = np.sqrt(np.diag(v @ np.linalg.inv(q) @ v.T)).reshape(ny - 2, nx - 2)
    np.testing.assert_allclose(std, exact, rtol=0.08)
    assert exact[:, -1].min() > 3 * exact[:, 0].max()


def test_laplace_knot_values_are_the_splines_value_stencil():
    """knot_std applies the (1, 4, 1) / 6 knot stencil of knot_stencils to the same samples,
    to rounding."""
    from lunar_satnerf.surface.laplace import GaussianHeights, curvature_operator, knot_stencils

    ny, nx = 6, 11
    post = GaussianHeights((ny, nx), np.linspace(1.0, 40.0, ny * nx), [(curvature_operator(ny, nx, 1.0, 2.0), 0.5)])
    x = post.samples(5, np.random.default_rng(3))
    vy, vx = knot_stencils(ny, 1.0)["value"].toarray(), knot_stencils(nx, 1.0)["value"].toarray()
    want = np.sqrt(np.mean(np.stack([vy @ xs @ vx.T for xs in x]) ** 2, axis=0))
    np.testing.assert_allclose(post.knot_std(5, np.random.default_rng(3)), want, rtol=1e-12)


def test_laplace_factor_keeps_its_sparsity_under_strong_anchors():
    """Strong anchors must not make the factorisation pivot off the diagonal: the factor of the
    precision with 300 anchors weighted 1e7 has no more entries than the anchors' own couplings
    add to it (row exchanges tripled it on a 259 x 259 level and took 100 times longer), and its
    draws still solve the system."""
    from lunar_satnerf.surface.laplace import GaussianHeights, bspline_design, curvature_operator

    n = 60
    rng = np.random.default_rng(0)
    data = rng.uniform(0.0, 50.0, n * n)
    data[: n * 10] = 0.0                      # ground no image informs
    curv = (curvature_operator(n, n, 1.0, 0.4), 1e-3)
    plain = GaussianHeights((n, n), data, [curv])
    anchors = bspline_design(rng.uniform(-1, 1, (300, 2)), (-1, 1, -1, 1), n - 3)
    strong = GaussianHeights((n, n), data, [curv, (anchors, 1e7)])
    fill = lambda g: g._lu.L.nnz + g._lu.U.nnz  # noqa: E731
    assert fill(strong) < 1.3 * fill(plain), (fill(strong), fill(plain))
    b = rng.standard_normal(n * n)
    q = strong._lu.solve(b)
    import scipy.sparse as sp
    full = sp.diags(data + strong.ridge) + 1e-3 * (curv[0].T @ curv[0]) + 1e7 * (anchors.T @ anchors)
    assert np.linalg.norm(full @ q - b) / np.linalg.norm(b) < 1e-8
