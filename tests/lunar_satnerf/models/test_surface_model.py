"""The surface model end to end on tiny synthetic scenes: training, anchoring, hard cases,
products, saving and loading."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from lunar_satnerf import load_field, train_field
from lunar_satnerf.config import describe_fields, make_config
from lunar_satnerf.dataset import load_dataset, write_manifest
from lunar_satnerf.errors import ConfigError
from tests.lunar_satnerf.synthetic import make_dataset, terrain, write_shots

#: small settings so that each training run takes a second or two on 2 cores
FAST = dict(batch_rays=256, surface_samples=6, march_steps=16, horizon_steps=24, ambient_cells=8)
EXTENT, RELIEF = 100.0, 12.0


pytestmark = pytest.mark.usefixtures("one_thread")


def add_lola(root, n: int = 60, seed: int = 0, where=None):
    """Write LOLA-like shots of the synthetic terrain (exact heights) and list them in the manifest."""
    rng = np.random.default_rng(seed)
    if where is None:
        e = rng.uniform(-45, 45, n)
        nn = rng.uniform(-45, 45, n)
    else:
        e, nn = where
    return write_shots(root, e, nn, terrain(e, nn, EXTENT, RELIEF))


def dem_errors(field, root, mask=None):
    """DEM (``extract_dem``) minus the synthetic truth on a 2 m grid, and the plane's errors."""
    from dem import MapGrid

    norm = field.normalization
    dem = field.extract_dem(MapGrid.for_site(norm.lon, norm.lat, (*norm.east, *norm.north), 2.0))
    lon, lat = dem.grid.lonlat()
    ds = load_dataset(root)
    enu = ds.frame.lonlat_to_local(lon, lat, np.nan_to_num(dem.heights))
    truth_u = terrain(enu[..., 0], enu[..., 1], EXTENT, RELIEF)
    truth_h = ds.frame.local_to_lonlat(np.stack([enu[..., 0], enu[..., 1], truth_u], -1))[2]
    err = dem.heights - truth_h
    a = np.c_[enu[..., 0].ravel(), enu[..., 1].ravel(), np.ones(err.size)]
    coef, *_ = np.linalg.lstsq(a, truth_h.ravel(), rcond=None)
    plane = (a @ coef).reshape(err.shape) - truth_h
    if mask is not None:
        sel = mask(enu[..., 0], enu[..., 1])
        return err[sel], plane[sel]
    return err, plane


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return add_lola(make_dataset(tmp_path_factory.mktemp("surface") / "ds", size=32, views=3, test_views=1))


@pytest.fixture(scope="module")
def trained(scene):
    return train_field(scene, model="surface", iters=160, progress=False, anchors=("lola",), **FAST)


# ---- configuration and registry -------------------------------------------------------------


def test_registered_with_documented_options():
    cfg = make_config("surface", "draft")
    assert type(cfg.options).__name__ == "SurfaceOptions"
    fields = describe_fields("surface")
    assert "ambient_mode" in fields and fields["ambient_mode"]["choices"] == ["auto", "bounce", "off"]
    assert all(v["doc"] for v in fields.values())



def test_bad_option_is_refused_when_built(scene):
    with pytest.raises(ConfigError, match="surface_samples"):
        train_field(scene, model="surface", iters=1, progress=False, surface_samples=0)


def test_unknown_anchor_is_refused(scene):
    with pytest.raises(ConfigError, match="'anchors' must be one of"):
        train_field(scene, model="surface", iters=1, progress=False, anchors=("gps",), **FAST)


# ---- training -------------------------------------------------------------------------------


def test_trains_beats_the_plane_and_is_anchored(trained, scene):
    losses = [h["loss"] for h in trained.history]
    assert losses[-1] < 0.5 * losses[0]
    err, plane = dem_errors(trained, scene)
    assert np.isfinite(err).all()
    mae, plane_mae = float(np.mean(np.abs(err))), float(np.mean(np.abs(plane)))
    assert mae < 0.6 * plane_mae, (mae, plane_mae)
    assert abs(float(np.median(err))) < 0.5  # the datum comes from LOLA: no post-hoc shift
    rep = trained.model.anchor_report["lola"]
    assert rep["used"] and rep["kept"] == 60 and abs(rep["residual_now"]["median_m"]) < 0.3
    assert "anchor_lola" in trained.history[-1] and "curvature" in trained.history[-1]


def test_anchors_off_and_anchor_without_data(tmp_path):
    root = make_dataset(tmp_path / "noalt", size=24, views=2)
    f = train_field(root, model="surface", iters=3, progress=False, anchors=(), **FAST)
    assert f.model.anchor_report == {} and f.model.anchors == []
    g = train_field(root, model="surface", iters=3, progress=False, anchors=("lola", "tiepoints"), **FAST)
    rep = g.model.anchor_report
    assert rep["lola"] == {"used": False, "reason": "the dataset lists no altimetry files"}
    assert "used" in rep["tiepoints"]  # matched or not, the tie-point anchor is reported
    if not rep["tiepoints"]["used"]:
        assert rep["tiepoints"]["reason"]


def test_low_sun_most_of_the_scene_in_shadow(tmp_path):
    """Hard case: a 0.5 deg sun; training stays finite and the renders are mostly shadowed."""
    root = add_lola(make_dataset(tmp_path / "low", size=32, views=3, sun_elevation=0.5))
    f = train_field(root, model="surface", iters=40, progress=False, anchors=("lola",), **FAST)
    assert all(math.isfinite(h["loss"]) for h in f.history) and f.skipped_steps == 0
    out = f.render_image(0, step=2.0)
    vis = out["visibility"][np.isfinite(out["visibility"])]
    assert vis.size and float(np.mean(vis < 0.5)) > 0.5
    assert np.isfinite(f.extract_dem().heights).all()


def test_floor_without_direct_light_falls_back_to_the_anchors(tmp_path):
    """Hard case: a crater floor that no view's sun reaches (3 deg suns from three azimuths);
    only the anchors inform it: it must stay finite and follow the LOLA shots there."""
    s = EXTENT / 100.0
    ce, cn = -18.0 * s, 12.0 * s
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = (np.r_[ce + 6 * s * np.cos(ang), ce, np.random.default_rng(1).uniform(-45, 45, 40)],
           np.r_[cn + 6 * s * np.sin(ang), cn, np.random.default_rng(2).uniform(-45, 45, 40)])
    root = add_lola(make_dataset(tmp_path / "psr", size=32, views=3, sun_elevation=3.0,
                                 sun_azimuth=[0.0, 120.0, 240.0]), where=pts)
    f = train_field(root, model="surface", iters=120, progress=False, anchors=("lola",), **FAST)
    assert all(math.isfinite(h["loss"]) for h in f.history)
    floor = lambda e, n: np.hypot(e - ce, n - cn) < 7 * s  # noqa: E731
    err, _ = dem_errors(f, root, floor)
    assert err.size > 5 and np.isfinite(err).all()
    assert float(np.max(np.abs(err))) < 2.0, err


def test_all_black_images_give_the_anchored_surface(tmp_path):
    """Hard case: every image black (a permanently shadowed scene): the albedo goes dark, the
    losses stay finite and the DEM is the anchors' surface."""
    root = add_lola(make_dataset(tmp_path / "black", size=24, views=2, black=(0, 1)), n=80)
    f = train_field(root, model="surface", iters=60, progress=False, anchors=("lola",), **FAST)
    assert all(math.isfinite(h["loss"]) for h in f.history)
    err, plane = dem_errors(f, root)
    assert np.isfinite(err).all()
    assert abs(float(np.median(err))) < 1.0
    assert float(np.percentile(np.abs(err), 90)) < float(np.percentile(np.abs(plane), 90)) + 1.0


def test_oblique_view_at_60_degrees(tmp_path):
    """Hard case: views 60 deg off nadir (rays cross the band obliquely) still train and anchor."""
    root = add_lola(make_dataset(tmp_path / "oblique", size=32, views=3, off_nadir=60.0))
    f = train_field(root, model="surface", iters=80, progress=False, anchors=("lola",), **FAST)
    losses = [h["loss"] for h in f.history]
    assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
    err, plane = dem_errors(f, root)
    assert np.isfinite(err).all() and np.mean(np.abs(err)) < np.mean(np.abs(plane))


def test_single_view_plus_lola(tmp_path):
    """Hard case: one view and LOLA: shape from shading alone gives a finite, anchored DEM."""
    root = add_lola(make_dataset(tmp_path / "one", size=32, views=1))
    f = train_field(root, model="surface", iters=100, progress=False, anchors=("lola",), **FAST)
    err, plane = dem_errors(f, root)
    assert np.isfinite(err).all()
    assert abs(float(np.median(err))) < 0.5
    assert np.mean(np.abs(err)) < np.mean(np.abs(plane))


# ---- losses ---------------------------------------------------------------------------------


def test_saturated_pixels_only_count_when_rendered_darker_and_quiet_images_weigh_more(trained):
    m = trained.model
    sat, wts = m.saturation.clone(), m.image_weight.clone()
    try:
        m.saturation.fill_(0.5)
        m.image_weight.copy_(torch.tensor([1.0, 3.0, 1.0, 1.0]))
        res = type("R", (), {})()
        res.channels = {"radiance": torch.tensor([0.7, 0.3, 0.2, 0.6])}
        res.samples = {"image": torch.tensor([0, 0, 1, 1])}
        loss, terms = m.photometric_loss(res, torch.tensor([0.5, 0.5, 0.1, 0.4]))
        # saturated targets (0.5): 0.7 is fine (brighter), 0.3 counts; unsaturated count both ways;
        # image 1 weighs 3; the reported mse is unweighted
        torch.testing.assert_close(loss, torch.tensor((0.0 + 0.04 + 3 * 0.01 + 3 * 0.04) / 4))
        torch.testing.assert_close(terms["mse"], torch.tensor((0.0 + 0.04 + 0.01 + 0.04) / 4))
    finally:
        m.saturation.copy_(sat)
        m.image_weight.copy_(wts)


def test_noise_weights_favour_the_quieter_exposure(tmp_path):
    """A copy of a view with 4x less noise gets ~16x the weight of the noisy one."""
    from lunar_satnerf.imageio import read_image, write_image
    from lunar_satnerf.models.base import SceneInfo
    from lunar_satnerf.surface.preparation import noise_weights

    root = make_dataset(tmp_path / "noise", size=48, views=2, shadows=False)
    ds = load_dataset(root)
    rng = np.random.default_rng(0)
    for i, sigma in ((0, 8e-3), (1, 2e-3)):
        img = read_image(ds.images[i].image).astype(np.float64)
        write_image(ds.images[i].image, (img + rng.normal(0, sigma, img.shape)).astype(np.float32))
    scene = SceneInfo(normalization=None, n_images=2, sun=torch.zeros(2, 3), train_images=(0, 1))
    w = noise_weights(load_dataset(root), scene, cap=100.0)
    assert w[0] == 1.0 and 8.0 < w[1] < 24.0, w


# ---- products -------------------------------------------------------------------------------


def test_dem_is_the_height_field(trained):
    """``extract_dem`` gives h itself: the vertical at each cell meets z = h(x, y)."""
    dem = trained.extract_dem()
    lon, lat = dem.grid.lonlat()
    norm = trained.normalization
    enu = norm.frame.lonlat_to_local(lon, lat, dem.heights)
    p = norm.to_normalized(enu)
    with torch.no_grad():
        z = trained.model.height_at(torch.as_tensor(p[..., :2].reshape(-1, 2), dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(z.reshape(enu.shape[:2]) * norm.scale + norm.centre[2], enu[..., 2], atol=2e-3)


def test_heights_wherever_the_views_reach_and_holes_beyond(tmp_path):
    """Coverage: near a pole the default map grid (polar stereographic) is rotated against the
    local frame and its corners lie outside the scene's bounds; every cell of it that two
    training views see gets a height, there too, and a larger grid is NaN where no view reaches."""
    from dem import MapGrid
    from cameras import lonlat_to_xyz
    from lunar_satnerf.surface.footprint import views_covering

    root = add_lola(make_dataset(tmp_path / "pole", size=32, views=3, lon=45.0, lat=-89.5))
    f = train_field(root, model="surface", iters=30, progress=False, anchors=("lola",), **FAST)
    norm, ds = f.normalization, f.dataset

    def seen_counts(grid):
        lon, lat = grid.lonlat()
        train = ds.split_indices("train")
        counts = [views_covering(ds, train, lonlat_to_xyz(lon, lat, np.full_like(lon, h), norm.body)).sum(0)
                  for h in norm.altitude]
        enu = norm.frame.lonlat_to_local(lon, lat, np.zeros_like(lon))
        out = (np.abs(enu[..., 0]) > 52.5) | (np.abs(enu[..., 1]) > 52.5)
        return np.minimum(*counts), np.maximum(*counts), out

    dem = f.extract_dem()
    low, _, out = seen_counts(dem.grid)
    seen, finite = low >= 2, np.isfinite(dem.heights)
    assert (seen & out).sum() > 20 and finite[seen & out].mean() > 0.98  # corners beyond the bounds
    assert finite[seen].mean() > 0.99
    big = MapGrid.for_site(norm.lon, norm.lat, (-200.0, 200.0, -200.0, 200.0), 4.0)
    dem = f.extract_dem(big)
    _, high, _ = seen_counts(big)
    # NaN where no view reaches, up to the footprint raster's node spacing at its edge
    assert (high == 0).sum() > 50 and np.isfinite(dem.heights[high == 0]).mean() < 0.02


def test_shadow_free_and_relit_renders(trained, tmp_path):
    f = trained
    lit = f.render_image(0)
    free = f.render_image(0, shadow_free=True)
    shadowed = lit["visibility"] < 0.5
    np.testing.assert_allclose(free["visibility"][np.isfinite(free["visibility"])], 1.0, atol=1e-5)
    if shadowed.any():
        assert np.nanmean(free["radiance"][shadowed]) > np.nanmean(lit["radiance"][shadowed])
    # relighting: the test view's own sun (never trained on) against its image
    ds = f.dataset
    test = ds.split_indices("test")[0]
    out = f.render_image(test)
    img = ds.load_image(test)
    ok = np.isfinite(out["radiance"])
    mse = np.mean((out["radiance"][ok] - img[ok]) ** 2)
    psnr = 10 * np.log10(f.scene.intensity_scale ** 2 / mse)
    assert psnr > 20.0, psnr
    other = f.render_image(0, sun_direction=ds.frame.direction(300.0, 20.0))
    assert np.isfinite(other["radiance"][ok]).all() and not np.allclose(other["radiance"][ok], lit["radiance"][ok])


def test_uncertainty_layer(trained):
    from lunar_satnerf.surface.products import uncertainty_layer

    unc = uncertainty_layer(trained, max_rays=2048).sigma
    assert unc.shape == trained.default_grid().shape
    assert np.isfinite(unc).all() and (unc > 0).all()  # the default grid is the scene's bounds
    assert np.median(unc) < trained.scene.slab_thickness * trained.normalization.scale


def test_uncertainty_level_keeps_under_its_knot_cap(trained):
    """A site too large for the 2-GSD level's sparse factorisation takes a coarser level (the
    cap bounds the memory: 1024 x 1024 cells once held 14 GB)."""
    import dataclasses

    model = trained.model
    free = model.uncertainty_level()
    res = model.height.resolutions
    assert free > 0, res
    was = model.opts
    try:
        model.opts = dataclasses.replace(was, uncertainty_knots_max=(res[free] + 3) ** 2 - 1)
        capped = model.uncertainty_level()
        assert capped == free - 1 and (res[capped] + 3) ** 2 <= model.opts.uncertainty_knots_max
        model.opts = dataclasses.replace(was, uncertainty_knots_max=16)
        assert model.uncertainty_level() == 0
    finally:
        model.opts = was


def test_save_and_load_round_trip(trained, tmp_path):
    path = trained.save(tmp_path / "f.pt")
    back = load_field(path)
    xy = torch.rand(50, 2) * 1.6 - 0.8
    with torch.no_grad():
        torch.testing.assert_close(back.model.height_at(xy), trained.model.height_at(xy))
        torch.testing.assert_close(back.model.albedo_at(xy), trained.model.albedo_at(xy))
    assert back.model.height.resolutions == trained.model.height.resolutions


def test_checkpoint_resume_is_exact_with_scattered_light(tmp_path):
    """A run resumed from a checkpoint between two refreshes of the scattered-light vectors ends
    with the same parameters as an uninterrupted run."""
    root = make_dataset(tmp_path / "sec", size=24, views=2, sun_elevation=10.0)
    m = json.loads((root / "scene.json").read_text())
    m["effects"] = ["cast_shadows", "secondary_illumination"]
    write_manifest(root, {k: v for k, v in m.items() if k not in ("format", "version")})
    kw = dict(progress=False, anchors=(), ambient_every=4, **FAST)
    full = train_field(root, model="surface", iters=10, **kw)
    assert full.model.use_ambient and int(full.model.ambient_step) == 8
    ckpt = tmp_path / "ck.pt"
    stopped = train_field(root, model="surface", iters=10, checkpoint=ckpt,
                          callback=lambda rec, f: rec["iter"] >= 6, **kw)
    assert stopped.interrupted and stopped.step == 6
    resumed = train_field(root, model="surface", iters=10, resume=ckpt, progress=False, anchors=())
    assert resumed.step == 10
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["loss"] for h in full.history] == [h["loss"] for h in resumed.history]


def test_lit_error_does_not_grow_with_training_on_a_small_polar_scene(tmp_path):
    """Stability (issue 15): on a small polar scene (grazing suns, a permanently shadowed floor,
    scattered light, noise) the DEM error on the cells lit in every view at the end of a budget
    is at most 10 % above its error after the budget's first quarter."""
    from lunar_satnerf.scene import simulate
    from lunar_satnerf.scoring import TruthScorer

    root = simulate("polar", tmp_path / "polar", views=4, size=40, seed=5)
    scorer = TruthScorer(load_dataset(root))
    iters, lit = 160, {}

    def grade(rec, f):
        if rec["iter"] >= iters // 4 and not lit:
            lit["quarter"] = scorer.score(f.extract_dem())["lit"]["mae"]

    f = train_field(root, model="surface", iters=iters, progress=False, callback=grade, **FAST)
    assert all(math.isfinite(h["loss"]) for h in f.history)
    lit["end"] = scorer.score(f.extract_dem())["lit"]["mae"]
    assert lit["end"] <= 1.1 * lit["quarter"], lit


def test_ground_few_views_reach_stays_near_the_truth_under_a_grazing_sun(tmp_path):
    """Hard case (issue 15): at a polar Sun of ~1 deg, ground that only some of the training
    views reach has one slope component per image and no parallax; without the sparse-view
    membrane prior it drifts with the shadows it casts on the rest (measured at 256 px: 13-39 m
    low). On a tiny polar scene its MAE must be under 0.6 x the MAE with the prior off, on two
    seeds (here 2.9 / 2.6 m off and 1.2 / 1.1 m on)."""
    from lunar_satnerf.scene import simulate
    from lunar_satnerf.scoring import TruthScorer

    root = simulate("polar", tmp_path / "polar", views=4, size=40, seed=5)
    ds = load_dataset(root)
    scorer = TruthScorer(ds)
    for seed in (0, 1):
        mae = {}
        for w in (0.0, 3.0):
            f = train_field(root, model="surface", iters=160, progress=False, seed=seed, sparse_view_slope=w, **FAST)
            dem = f.extract_dem()
            err = scorer.errors(dem)
            seen = scorer.views_seeing(dem.grid, ds.split_indices("train"))
            ok = np.isfinite(err)
            sparse = ok & (seen > 0) & (seen < seen[ok].max())
            assert sparse.sum() >= 30
            mae[w] = float(np.mean(np.abs(err[sparse])))
        assert mae[3.0] < 0.6 * mae[0.0], (seed, mae)


def test_the_sparse_view_slope_prior_weighs_ground_by_the_share_of_views_it_misses(tmp_path):
    """``slope_prior_weight = slope_weight + k (1 - n / n_max)``: nothing extra where every view
    reaches (n = n_max), the full ``k = sparse_view_slope`` where none does under a polar Sun,
    ramped off between the two elevations of ``sparse_view_sun_deg``; without sparse ground
    (every node reached alike) only the uniform weight is left."""
    root = make_dataset(tmp_path / "ds", size=24, views=2)
    f = train_field(root, model="surface", iters=2, progress=False, anchors=(), slope_weight=0.5,
                    sparse_view_slope=2.0, sparse_view_sun_deg=(2.0, 5.0), **FAST)
    m = f.model
    m._min_sun_elevation = math.radians(1.0)  # a polar Sun: the full weight
    m.reach = torch.tensor([[4, 3], [1, 0]], dtype=torch.uint8)
    m.reach_box = torch.tensor([-1.0, 1.0, -1.0, 1.0], dtype=torch.float64)
    xy = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    assert m.view_count(xy).tolist() == [4, 3, 1, 0]
    w = m.slope_prior_weight(xy)
    assert torch.allclose(w, torch.tensor([0.5, 0.5 + 2.0 * 0.25, 0.5 + 2.0 * 0.75, 2.5], dtype=torch.float64),
                          atol=1e-12)
    assert m.has_slope_prior
    # the ramp of sparse_view_sun_deg: half the weight at 3.5 deg, none from 5 deg
    m._min_sun_elevation = math.radians(3.5)
    assert m.slope_prior_weight(xy)[3].item() == pytest.approx(0.5 + 1.0, abs=1e-9)
    m._min_sun_elevation = math.radians(5.0)
    assert torch.allclose(m.slope_prior_weight(xy), torch.full((4,), 0.5, dtype=torch.float64))
    m.reach = torch.full((2, 2), 4, dtype=torch.uint8)
    m._min_sun_elevation = math.radians(1.0)
    assert torch.allclose(m.slope_prior_weight(xy), torch.full((4,), 0.5, dtype=torch.float64))


def test_per_track_lola_offsets_take_up_each_tracks_radial_error(tmp_path):
    """Four LOLA tracks, each 1-1.5 m off (mean 0, like orbits after crossover adjustment):
    the learned offsets follow the tracks' errors (correlation > 0.7 with the negated errors)
    and the DEM is closer to the truth than with the offsets off (lola_track_sigma_m 0)."""
    root = make_dataset(tmp_path / "ds", size=32, views=3)
    rng = np.random.default_rng(0)
    e = np.repeat([-30.0, -10.0, 10.0, 30.0], 20) + rng.normal(0, 1, 80)
    n = np.tile(np.linspace(-45, 45, 20), 4)
    track = np.repeat([0, 1, 2, 3], 20)
    dz = np.array([1.5, -1.5, 1.0, -1.0])
    write_shots(root, e, n, terrain(e, n, EXTENT, RELIEF) + dz[track], track=track)
    maes = {}
    for sigma in (1.0, 0.0):
        f = train_field(root, model="surface", iters=160, progress=False, anchors=("lola",),
                        lola_track_sigma_m=sigma, **FAST)
        err, _ = dem_errors(f, root)
        maes[sigma] = float(np.nanmean(np.abs(err)))
        if sigma:
            off = f.model.lola_track_offsets.detach().double().numpy() * f.normalization.scale
            assert off.shape == (4,) and np.corrcoef(off, -dz)[0, 1] > 0.7, off
            assert f.model.anchor_report["lola"]["track_offsets_m"]["tracks"] == 4
        else:
            assert f.model.lola_track_offsets.numel() == 0
    assert maes[1.0] < 0.85 * maes[0.0], maes


def test_per_track_lola_shifts_take_up_each_tracks_geolocation_error(tmp_path):
    """Four LOLA tracks across the crater and the hill, each recorded 4 m off its true ground
    track (the heights are those of the true points), the manifest declaring 4 m horizontal
    error: the learned shifts point back (correlation > 0.7 with the negated errors, per axis
    pooled) and the DEM is closer to the truth than with the shifts off (lola_track_shift False,
    where the 4 m is each shot's own error on the slope)."""
    root = make_dataset(tmp_path / "ds", size=32, views=3)
    rng = np.random.default_rng(1)
    e = np.repeat([-30.0, -15.0, 10.0, 25.0], 24) + rng.normal(0, 1, 96)
    n = np.tile(np.linspace(-45, 45, 24), 4)
    track = np.repeat([0, 1, 2, 3], 24)
    shift = np.array([[4.0, -3.0], [-4.0, 3.0], [3.0, 4.0], [-3.0, -4.0]])
    write_shots(root, e + shift[track, 0], n + shift[track, 1], terrain(e, n, EXTENT, RELIEF), track=track)
    m = json.loads((root / "scene.json").read_text())
    m["altimetry_precision"] = {"range_sigma_m": 0.1, "horizontal_sigma_m": 4.0}
    write_manifest(root, {k: v for k, v in m.items() if k not in ("format", "version")})
    maes = {}
    for on in (True, False):
        f = train_field(root, model="surface", iters=160, progress=False, anchors=("lola",), lola_track_shift=on,
                        **FAST)
        err, _ = dem_errors(f, root)
        maes[on] = float(np.nanmean(np.abs(err)))
        got = f.model.lola_track_shifts.detach().double().numpy() * f.normalization.scale
        if on:
            assert got.shape == (4, 2) and np.all(np.isfinite(got))
            assert np.corrcoef(got.ravel(), -shift.ravel())[0, 1] > 0.7, got
            rep = f.model.anchor_report["lola"]["track_shifts_m"]
            assert rep["tracks"] == 4 and rep["prior_sigma"] == pytest.approx(4.0, rel=1e-5)
        else:
            assert got.shape == (0, 2) and "track_shifts_m" not in f.model.anchor_report["lola"]
    assert maes[True] < 0.85 * maes[False], maes
