"""Models, registry and configuration."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import pytest
import torch

from lunar_satnerf.config import QUALITY_CHANGES, FieldConfig, describe_fields, make_config
from lunar_satnerf.encodings import ENCODINGS
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.models import MODELS, SceneInfo, build_model, model_names
from lunar_satnerf.models.satnerf import solar_correction_rays
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.render import RayBatch

DENSITY_MODELS = ("nerf", "rff", "gaussnerf", "snerf", "satnerf")


def _scene(effects=("cast_shadows",)):
    norm = SceneNormalization(lon=3.0, lat=26.0, east=(-50.0, 50.0), north=(-50.0, 50.0), altitude=(-15.0, 15.0))
    sun = torch.nn.functional.normalize(torch.tensor([[0.3, 0.2, 0.9], [-0.5, 0.1, 0.8]]), dim=-1)
    return SceneInfo(norm, 2, sun, effects=effects)


def _inputs(n=11):
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.6, 1.6, 0.4])
    d = torch.nn.functional.normalize(torch.rand(n, 3, generator=g) - torch.tensor([0.5, 0.5, 2.0]), dim=-1)
    sun = torch.nn.functional.normalize(torch.tensor([[0.3, 0.2, 0.9]]).expand(n, 3), dim=-1)
    return x, d, sun, torch.zeros(n, dtype=torch.long)


def test_registry_is_constant_and_complete():
    assert set(DENSITY_MODELS) <= set(model_names())
    with pytest.raises(TypeError):
        MODELS["mine"] = MODELS["nerf"]  # a read-only mapping
    with pytest.raises(ConfigError, match="unknown model 'nerv'; use one of"):
        make_config("nerv")


@pytest.mark.parametrize("model", DENSITY_MODELS)
@pytest.mark.parametrize("kind", ENCODINGS)
def test_every_model_on_every_encoding(model, kind, tiny):
    cfg = make_config(model, "draft", kind=kind, shading="learned", **tiny)
    net = build_model(cfg, _scene())
    out = net(*_inputs())
    assert out["sigma"].shape == (11,) and out["radiance"].shape == (11,)
    for v in out.values():
        assert torch.isfinite(v).all()
    assert torch.all(out["sigma"] >= 0) and torch.all((out["radiance"] >= 0) & (out["radiance"] <= 2))
    (out["sigma"].sum() + out["radiance"].sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


@pytest.mark.parametrize("model", DENSITY_MODELS)
def test_physically_shaded_variant_trains_through_the_normal(model, tiny):
    cfg = make_config(model, "draft", shading="lunar-lambert", shading_normal="samples", **tiny)
    net = build_model(cfg, _scene())
    assert net.physical and net.has_sun_terms
    out = net(*_inputs())
    assert torch.isfinite(out["radiance"]).all() and "albedo" in out
    out["radiance"].sum().backward()  # second-order: through the density gradient
    grads = [p.grad for p in net.trunk.parameters()]
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)


def test_normal_from_density_gradient_is_exact_for_a_plane(tiny):
    """raw density = -(z - a x - b y): the surface normal is (-a, -b, 1) / norm."""
    cfg = make_config("nerf", "draft", shading="lambert", shading_normal="samples", **tiny)
    net = build_model(cfg, _scene())
    a, b = 0.3, -0.2

    def trunk(x):
        raw = -(x[:, 2] - a * x[:, 0] - b * x[:, 1]) * 10.0
        return raw, torch.zeros(x.shape[0], cfg.network.feature_dim)

    net._trunk = trunk
    x, d, sun, img = _inputs()
    _, _, normal = net._trunk_with_normal(x)
    expect = torch.nn.functional.normalize(torch.tensor([-a, -b, 1.0]), dim=0).expand_as(normal)
    torch.testing.assert_close(normal, expect, atol=1e-6, rtol=1e-6)
    # Lambert shading of that plane is n . sun, times the albedo
    out = net(x, d, sun, img)
    torch.testing.assert_close(out["radiance"], out["albedo"] * (expect * sun).sum(-1).clamp_min(0))


def test_sun_visibility_follows_the_declared_effects(tiny):
    def mode(effects, **over):
        return build_model(make_config("snerf", "draft", **over, **tiny), _scene(effects)).visibility_mode

    # physically shaded (the default): geometric where shadows are declared, or nothing is
    assert (mode(("cast_shadows",)), mode(()), mode(None)) == ("geometric", "off", "geometric")
    # learned radiance: S-NeRF's learned head, also when asked for on a scene without shadows
    assert (mode(("cast_shadows",), shading="learned"), mode((), shading="learned")) == ("learned", "off")
    forced = build_model(make_config("snerf", "draft", sun_visibility="on", shading="learned", **tiny), _scene(()))
    assert forced.use_visibility
    off = build_model(make_config("snerf", "draft", shading="learned", **tiny), _scene(()))
    assert not off.use_visibility and "visibility" not in off(*_inputs())


def test_shadow_free_render_is_at_least_as_bright(tiny):
    net = build_model(make_config("satnerf", "draft", shading="learned", **tiny), _scene())
    x, d, sun, img = _inputs()
    with torch.no_grad():
        normal = net(x, d, sun, img)
        free = net(x, d, sun, img, shadow_free=True)
    assert torch.all(free["radiance"] >= normal["radiance"] - 1e-7)
    torch.testing.assert_close(free["radiance"], free["albedo"])
    torch.testing.assert_close(free["sigma"], normal["sigma"])


def test_density_models_take_anchors_as_an_option(tiny):
    for model in DENSITY_MODELS:
        cfg = make_config(model, "draft", **tiny)
        assert cfg.options.anchors == ("lola", "tiepoints", "control")
        with pytest.raises(ConfigError, match="'anchors' must be one of"):
            build_model(cfg.with_changes(anchors=("radar",)), _scene())
        net = build_model(cfg, _scene(), anchors=())  # no dataset: no anchor rays either way
        assert net.config.options.anchors == () and len(net.anchor_rays) == 0


def test_solar_correction_rays_pass_through_the_surface_points():
    scene = _scene()
    n = 6
    o = torch.zeros(n, 3)
    d = torch.tensor([[0.0, 0.0, -1.0]]).expand(n, 3)
    sun = scene.sun[[0] * n]
    rays = RayBatch(o, d, torch.full((n,), -0.1), torch.full((n,), 0.1), sun, torch.zeros(n, dtype=torch.long))
    depth = torch.linspace(-0.05, 0.05, n)
    sc = solar_correction_rays(scene, rays, depth)
    assert len(sc) == n
    torch.testing.assert_close(sc.dirs, -sun)
    assert torch.all(sc.near < 0) and torch.all(sc.far > 0)  # the point lies inside the slab segment
    torch.testing.assert_close(sc.origins[:, 2], depth * -1.0)


def test_config_overrides_types_and_round_trip():
    cfg = make_config("satnerf", "fine", hidden=48, kind="hash", sampler="auto", occupancy_resolution=[8, 8, 4],
                      seed=3)
    assert cfg.network.hidden == 48 and cfg.encoding.kind == "hash" and cfg.sampler == "occupancy"
    assert cfg.train.iters == QUALITY_CHANGES["fine"]["iters"] and cfg.seed == 3
    assert cfg.sampling.occupancy_resolution == (8, 8, 4)
    back = FieldConfig.from_dict(cfg.to_dict())
    assert back == cfg
    old = cfg.to_dict()
    old["train"]["log_every"] = 25  # a retired option of older checkpoints is ignored, an unknown one is not
    assert FieldConfig.from_dict(old) == cfg
    old["train"]["log_evry"] = 25
    with pytest.raises(ConfigError, match="unknown key 'log_evry'"):
        FieldConfig.from_dict(old)
    with pytest.raises(ConfigError, match="did you mean hidden"):
        make_config("nerf", hiden=3)
    with pytest.raises(ConfigError, match="wants an integer"):
        make_config("nerf", hidden=3.5)
    for bad in (float("nan"), float("inf")):  # not a bare ValueError from int()
        with pytest.raises(ConfigError, match="wants an integer"):
            make_config("nerf", iters=bad)
    with pytest.raises(ConfigError, match="must be one of"):
        make_config("nerf", shading="phong")
    with pytest.raises(ConfigError, match="must be >= 1"):
        make_config("nerf", batch_rays=0)
    with pytest.raises(ConfigError, match="unknown quality"):
        make_config("nerf", "ultra")


def test_quality_presets_are_derived_from_one_base():
    d, s, f = (make_config("snerf", q) for q in ("draft", "standard", "fine"))
    assert d.train.iters < s.train.iters < f.train.iters
    changed = {fld.name for fld in dataclasses.fields(d.sampling)
               if getattr(d.sampling, fld.name) != getattr(s.sampling, fld.name)}
    assert changed <= set(QUALITY_CHANGES["draft"])
    assert d.network == s.network == f.network


def test_every_option_is_documented():
    fields = describe_fields("satnerf")
    assert {"kind", "hidden", "n_coarse", "iters", "shading", "solar_weight"} <= set(fields)
    for name, info in fields.items():
        assert len(info["doc"]) > 10, name


@pytest.mark.parametrize("model", DENSITY_MODELS + ("neus", "neudf"))
def test_default_configuration_renders_rays_with_one_shading_normal_per_ray(model, tiny):
    """The defaults: proposal sampler, lunar-Lambert shading from one density normal per ray."""
    cfg = make_config(model, "draft", **{k: v for k, v in tiny.items() if k not in ("n_coarse", "n_fine")})
    assert cfg.sampler == "proposal" and cfg.options.shading == "lunar-lambert"
    assert cfg.options.shading_normal == "surface" and cfg.encoding.kind == "planar"
    net = build_model(cfg, _scene())
    assert net.proposal_sampler() is not None and net.per_ray_normal
    n = 32
    g = torch.Generator().manual_seed(0)
    o = torch.cat([(torch.rand(n, 2, generator=g) - 0.5) * 1.2, torch.zeros(n, 1)], -1)
    d = torch.nn.functional.normalize(torch.cat([0.3 * (torch.rand(n, 2, generator=g) - 0.5), -torch.ones(n, 1)], -1),
                                      dim=-1)
    sun = _scene().sun[[0] * n]
    rays = RayBatch(o, d, torch.full((n,), -0.2), torch.full((n,), 0.2), sun, torch.zeros(n, dtype=torch.long))
    comp = net.render_rays(rays, cfg.sampling, train=True, generator=g)
    assert comp.t.shape == (n, cfg.sampling.n_samples) and len(comp.proposals) == len(cfg.sampling.proposal_samples)
    rad = comp.channels["radiance"]
    assert rad.shape == (n,) and torch.isfinite(rad).all() and torch.all(rad >= 0)
    assert "direct" not in comp.channels and torch.isfinite(comp.channels["normal_z"]).all()
    rad.sum().backward()  # through the per-ray normal (second order) into the trunk
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in net.trunk.parameters())
    # the seed paper's architecture stays selectable
    seed = make_config(model, architecture="seed")
    assert (seed.encoding.kind, seed.network.hidden, seed.network.layers, seed.sampler) == ("pe", 256, 8,
                                                                                           "hierarchical")
    assert seed.options.shading == "learned" and seed.sampling.n_coarse + seed.sampling.n_fine == 128
    with pytest.raises(ConfigError, match="unknown architecture"):
        make_config(model, architecture="huge")


def test_geometric_sun_visibility_is_the_transmittance_toward_the_sun(tiny):
    """A block occludes the Sun for a point behind it and not for one in front; the visibility's
    gradient reaches the occluder's density (cast shadows shape the geometry)."""
    scene = _scene()
    scene.gsd_m = 1.0
    net = build_model(make_config("snerf", "draft", shadow_offset_gsd=0.0, shadow_samples=64, **tiny), scene)
    assert net.visibility_mode == "geometric"
    dens = torch.nn.Parameter(torch.tensor(200.0))

    def block(x):
        inside = (x[:, 0] > 0.0) & (x[:, 0] < 0.2) & (x[:, 2] > -0.2) & (x[:, 2] < 0.15)
        return torch.where(inside, dens, torch.zeros((), dtype=x.dtype)) * torch.ones_like(x[:, 0])

    net.density = block
    sun = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, 0.5]]), dim=-1).expand(2, 3)
    pts = torch.tensor([[-0.2, 0.0, 0.0], [0.4, 0.0, 0.0]])
    vis = net.sun_transmittance(pts, sun)
    assert float(vis[0].detach()) < 1e-3 and float(vis[1].detach()) == pytest.approx(1.0)
    vis[0].backward()
    assert dens.grad is not None and float(dens.grad) < 0     # denser occluder, darker shadow
    with pytest.raises(ConfigError, match="geometric"):
        build_model(make_config("nerf", "draft", sun_visibility="geometric", shading="learned", **tiny), scene)
    learned = build_model(make_config("snerf", "draft", shading="learned", **tiny), scene)
    assert learned.visibility_mode == "learned" and learned.use_visibility
    # the NeRF family has no shadow term: auto leaves it off; asked for, it gets the geometric one
    assert build_model(make_config("nerf", "draft", **tiny), scene).visibility_mode == "off"
    asked = build_model(make_config("nerf", "draft", sun_visibility="geometric", **tiny), scene)
    assert asked.visibility_mode == "geometric"


def test_a_sun_1_deg_high_sees_past_a_soft_surface_haze_but_not_past_a_hill(tiny):
    """Under a grazing Sun the shadow ray runs ~100 GSDs just above the surface: the faint density
    a soft field leaves there once darkened every lit point (polar: visibility 0.013 on lit
    ground, its light taken over by an ambient term 0.41); the clearance and the haze floor let
    the Sun through while a hill 5 GSDs high still casts its shadow."""
    scene = _scene()
    scene.gsd_m = 1.0
    g = scene.gsd_m / scene.normalization.scale  # one GSD, normalised units

    def terrain(x):  # opaque below the surface (a hill 5 GSDs high at 0.3 < x < 0.5), haze above
        top = torch.where((x[:, 0] > 0.3) & (x[:, 0] < 0.5), torch.full_like(x[:, 0], 5 * g), torch.zeros_like(x[:, 0]))
        return torch.where(x[:, 2] < top, torch.full_like(top, 20.0 / g), 0.5 / g * torch.exp(-(x[:, 2] - top) / g))

    elev = math.radians(1.0)
    sun = torch.tensor([[math.cos(elev), 0.0, math.sin(elev)]]).expand(2, 3)
    pts = torch.tensor([[-0.5, 0.0, 0.0], [0.6, 0.0, 0.0]])  # behind the hill, past it
    net = build_model(make_config("snerf", "draft", shadow_samples=64, **tiny), scene)
    net.density = terrain
    vis = net.sun_transmittance(pts, sun)
    assert float(vis[0]) < 1e-3 and float(vis[1]) > 0.95
    bare = build_model(make_config("snerf", "draft", shadow_samples=64, shadow_clearance_gsd=0.0,
                                   shadow_haze_per_gsd=0.0, **tiny), scene)
    bare.density = terrain
    assert float(bare.sun_transmittance(pts, sun)[1]) < 0.01  # the haze alone put it in shadow
    # a Sun 40 deg high: the offset already rises above the clearance, the start is unchanged
    high = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, math.tan(math.radians(40.0))]]), dim=-1)
    start = net.config.options.shadow_offset_gsd * g
    seen = []
    net.density = lambda x: seen.append(x.detach().clone()) or torch.zeros_like(x[:, 0])
    net.sun_transmittance(pts[:1], high)
    first = seen[0].reshape(1, -1, 3)[0, 0]
    lo = pts[0] + start * high[0]
    assert float((first - lo) @ high[0]) >= 0 and abs(float(first[1])) < 1e-7
    assert float(torch.linalg.norm(torch.linalg.cross(first - pts[0], high[0]))) < 1e-6  # on the sun ray


def test_satnerf_weighs_by_its_uncertainty_only_after_beta_start(tiny):

    target = torch.tensor([0.3, 0.2])
    err2 = torch.tensor([0.01, 0.16])
    beta = torch.tensor([0.05, 0.5])

    def loss(power, progress, radiance=None):
        net = build_model(make_config("satnerf", "draft", beta_start=0.25, beta_nll_power=power, **tiny), _scene())
        net.train()
        radiance = torch.tensor([0.2, 0.6]) if radiance is None else radiance
        net.on_step(0, progress)
        # the loss reads the composited channels only
        return net.photometric_loss(SimpleNamespace(channels={"radiance": radiance, "beta": beta - 0.05}), target)[0]

    torch.testing.assert_close(loss(0.0, 0.1), err2.mean())   # before beta_start: the plain squared error
    sat = 2 * 0.05**2 * (torch.mean(err2 / (2 * beta**2)) + 0.5 * (3 + torch.log(beta).mean()))
    torch.testing.assert_close(loss(0.0, 0.5), sat)          # Sat-NeRF's own loss
    w = beta / 0.05
    nll = 2 * 0.05**2 * torch.mean(w * (err2 / (2 * beta**2) + 0.5 * (3 + torch.log(beta))))
    torch.testing.assert_close(loss(0.5, 0.5), nll)          # beta-NLL, p = 0.5
    # p = 1: each pixel pulls on the radiance as in the mean squared error, whatever its beta
    rad = torch.tensor([0.2, 0.6], requires_grad=True)
    loss(1.0, 0.5, rad).backward()
    torch.testing.assert_close(rad.grad, 2 * (rad.detach() - target) / 2)


def test_the_cauchy_loss_is_the_squared_error_for_small_residuals_and_logarithmic_beyond(tiny):
    """Hand-worked: c = 0.05, residuals 0.001 and 0.5: c^2 log(1 + (r/c)^2) is 1e-6 (to 2e-4 relative)
    and 0.0025 log 101; its gradient at 0.5 is 2 r / (1 + (r/c)^2), a hundredth of the squared
    error's; ``mse`` is reported either way."""
    target = torch.tensor([0.3, 0.1], dtype=torch.float64)
    radiance = torch.tensor([0.301, 0.6], dtype=torch.float64, requires_grad=True)
    res = SimpleNamespace(channels={"radiance": radiance})
    mse_net = build_model(make_config("nerf", "draft", photometric_loss="mse", **tiny), _scene())
    net = build_model(make_config("nerf", "draft", photometric_loss="cauchy", cauchy_scale=0.05, **tiny), _scene())
    loss, terms = net.photometric_loss(res, target)
    expect = 0.5 * (0.0025 * math.log1p((0.001 / 0.05) ** 2) + 0.0025 * math.log(101.0))
    assert float(loss) == pytest.approx(expect, rel=1e-12)
    assert 0.0025 * math.log1p((0.001 / 0.05) ** 2) == pytest.approx(1e-6, rel=2e-4)
    assert float(terms["mse"]) == pytest.approx(float(mse_net.photometric_loss(res, target)[0]), rel=1e-12)
    loss.backward()
    assert float(radiance.grad[1]) == pytest.approx(0.5 * 2 * 0.5 / 101.0, rel=1e-9)
    with pytest.raises(ConfigError, match="photometric_loss 'cauchy' would be ignored"):
        build_model(make_config("satnerf", "draft", photometric_loss="cauchy", **tiny), _scene())
    # NeRF-PE and NeRF-RFF default to it (they have no shadow term), the seed's architecture not
    for model in ("nerf", "rff"):
        cfg = make_config(model)
        assert (cfg.options.photometric_loss, cfg.options.cauchy_scale) == ("cauchy", 0.1)
        assert make_config(model, architecture="seed").options.photometric_loss == "mse"
    assert make_config("rff").encoding.rff_sigma == 1.0
    assert make_config("rff", architecture="seed").encoding.rff_sigma == 6.0
    assert make_config("gaussnerf").options.photometric_loss == "mse"
