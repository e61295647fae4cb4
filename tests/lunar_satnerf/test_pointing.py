"""Learnable camera corrections: units, priors, the datum, the trainer hook, exact resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cameras.triangulation import intersect_surface
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.pointing import PoseOptions, build_corrections
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.raysource import CorrectedRays, StoredRays
from lunar_satnerf.train import load_field, train_field
from tests.lunar_satnerf.posescenes import biased_dataset, simulated


@pytest.fixture(scope="module")
def pushbroom(tmp_path_factory):
    return simulated(tmp_path_factory.mktemp("pb") / "ds", "pushbroom", views=4)


@pytest.fixture(scope="module")
def pinhole(tmp_path_factory):
    return biased_dataset(tmp_path_factory.mktemp("ph") / "ds", size=20, views=3, bias_px={2: (2.0, 1.0)})


def _corrections(path, opts=PoseOptions()):
    ds = load_dataset(path)
    norm = SceneNormalization.from_dataset(ds)
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    return ds, norm, cams, build_corrections(ds, cams, opts, norm, ds.split_indices("train"))


@pytest.mark.parametrize("change, message", [
    ({"pointing_sigma_px": 0}, "pointing_sigma_px' must be > 0"),
    ({"pose_warmup": 1.0}, r"pose_warmup' must be in \[0, 1\), got 1.0"),
    ({"datum": "moon"}, "datum"),
    ({"datum": "image:"}, "datum"),
])
def test_bad_pose_options_raise_naming_the_option(change, message):
    with pytest.raises(ConfigError, match=message):
        PoseOptions(**change)


def test_datum_names_are_checked_against_the_images(pinhole):
    ds = load_dataset(pinhole)
    norm = SceneNormalization.from_dataset(ds)
    cams = [ds.load_camera(i) for i in range(3)]
    with pytest.raises(ConfigError, match="no such image; the dataset's images are view00, view01, view02"):
        build_corrections(ds, cams, PoseOptions(datum="image:nope"), norm, [0, 1, 2])
    with pytest.raises(ConfigError, match="--datum lola: the model does not anchor on LOLA shots"):
        build_corrections(ds, cams, PoseOptions(datum="lola"), norm, [0, 1, 2])
    with pytest.raises(ConfigError, match="--fix 'v9'"):
        build_corrections(ds, cams, PoseOptions(fix=("v9",)), norm, [0, 1, 2])
    # --fix cameras hold the scene: the mean gauge (which would take a lone free camera's whole
    # correction away each step) is not applied
    corr = build_corrections(ds, cams, PoseOptions(fix=("view00", "view01")), norm, [0, 1, 2])
    assert corr.datum == {"mode": "fixed", "image": None} and corr.fixed == (0, 1)
    corr = build_corrections(ds, cams, PoseOptions(datum="image:view01"), norm, [0, 1, 2])
    assert corr.fixed == (1,) and corr.datum == {"mode": "image", "image": "view01"}
    assert torch.all(corr.active[1] == 0) and torch.all(corr.active[0, :3] == 1)


def test_one_unit_moves_the_image_by_at_most_one_pixel(pushbroom):
    """The learnable units: a roll or pitch unit moves some ground point's image by 1 px (the
    IFOV); the yaw unit is capped at its prior (20 IFOV), which moves the image edge by less."""
    ds, norm, cams, corr = _corrections(pushbroom, PoseOptions(position=True))
    j = 0
    cam = cams[j]
    u = (np.arange(9) + 0.5) / 9
    cc, rr = np.meshgrid(u * cam.width, u * cam.height)
    o, d = cam.rays(np.stack([cc.ravel(), rr.ravel()], -1))
    g = intersect_surface(o, d, cam.body, float(np.mean(ds.altitude_range)))
    base = cam.project(g)
    motion = []
    for k in range(6):
        with torch.no_grad():
            corr.theta.zero_()
            corr.theta[j, k] = 1e-3
        motion.append(np.max(np.linalg.norm(corr.corrected_camera(j, cam).project(g) - base, axis=1)) / 1e-3)
    np.testing.assert_allclose(motion[:2], 1.0, rtol=1e-3)
    assert motion[2] < 0.5  # yaw: capped at one prior sigma per unit
    assert corr.units[j, 2] == pytest.approx(20.0 * cam.ifov_rad, rel=1e-9)
    assert all(m <= 1.0 + 1e-3 for m in motion[3:6])  # position: 1 px, or one prior sigma


def test_the_mean_datum_removes_a_common_translation_only(pushbroom):
    """Corrections that translate the scene as a whole are removed entirely; a correction of
    one camera alone is mostly kept (the rest of the block is not moved by more than its share)."""
    ds, norm, cams, corr = _corrections(pushbroom, PoseOptions(datum="mean"))
    assert corr.datum["mode"] == "mean"
    T = torch.tensor([30.0, -12.0, 5.0], dtype=torch.float64)
    K = corr._gauge_solve()[1]
    with torch.no_grad():
        corr.theta.copy_(torch.einsum("nka,a->nk", K, T))
    torch.testing.assert_close(corr.common_translation(), T, atol=1e-6, rtol=1e-9)
    corr.remove_common_translation()
    assert float(corr.effective().detach().abs().max()) < 1e-9
    with torch.no_grad():
        corr.theta.zero_()
        corr.theta[1, 0] = 4.0
    corr.remove_common_translation()
    eff = corr.effective().detach()
    n = int(corr.in_gauge.sum())
    assert float(eff[1, 0]) == pytest.approx(4.0 * (n - 1) / n, rel=0.2)
    assert float(eff[[0, 2]].abs().max()) < 4.0 / n * 1.5
    assert float(torch.linalg.vector_norm(corr.common_translation())) < 1e-9


def test_the_median_datum_leaves_one_camera_far_off_to_itself(pushbroom):
    """The ``median`` datum: a common translation is removed as by the mean; one camera
    moved alone keeps its whole correction and the others stay at zero (the mean would move them
    by its share); a common translation plus one camera far off: the translation found is the
    common one, to the Weiszfeld floor."""
    ds, norm, cams, corr = _corrections(pushbroom, PoseOptions(datum="median"))
    assert corr.datum["mode"] == "median" and int(corr.in_gauge.sum()) == 4
    T = torch.tensor([30.0, -12.0, 5.0], dtype=torch.float64)
    K = corr._gauge_solve()[1]
    with torch.no_grad():
        corr.theta.copy_(torch.einsum("nka,a->nk", K, T))
    corr.remove_common_translation()
    assert float(corr.effective().detach().abs().max()) < 1e-6
    with torch.no_grad():
        corr.theta.zero_()
        corr.theta[1, 0] = 4.0
    before = corr.effective().detach().clone()
    corr.remove_common_translation()
    torch.testing.assert_close(corr.effective().detach(), before, atol=1e-3, rtol=0)
    with torch.no_grad():
        corr.theta.copy_(torch.einsum("nka,a->nk", K, T))
        corr.theta[1, 0] += 4.0
    mean_T = corr.common_translation(robust=False)
    median_T = corr.common_translation()
    # the ground translation of the image motion at the scene centre: compare as image motion
    def motion(t):
        return torch.einsum("nia,a->ni", corr.ground[corr.in_gauge], t)
    assert float(torch.linalg.vector_norm(motion(median_T - T), dim=-1).max()) < 1e-2
    assert float(torch.linalg.vector_norm(motion(mean_T - T), dim=-1).max()) > 0.5


def test_the_trainer_refines_through_the_same_hook_for_a_density_model(pinhole, tiny):
    """``snerf`` (a density model) with ``poses``: the corrections are an optimiser group of
    their own, receive finite gradients and move; without ``poses`` the stored rays are used."""
    f = train_field(pinhole, "snerf", iters=6, poses=PoseOptions(datum="none", pose_start=0.0), **tiny)
    corr = f.corrections
    assert corr is not None and torch.isfinite(corr.theta).all()
    assert float(corr.effective().detach().abs().max()) > 1e-4
    plain = train_field(pinhole, "snerf", iters=2, **tiny)
    assert plain.corrections is None


def test_exact_resume_keeps_the_corrections(tmp_path, pinhole, tiny):
    """Corrections and their Adam state are part of the checkpoint: 4 + 4 steps = 8 steps."""
    opts = PoseOptions(datum="first", pose_start=0.0, pose_warmup=0.0)
    kw = dict(tiny, anchors=())
    full = train_field(pinhole, "surface", iters=8, poses=opts, **kw)
    ck = tmp_path / "ck.pt"
    stopped = train_field(pinhole, "surface", iters=8, poses=opts, checkpoint=ck,
                          callback=lambda rec, f: rec["iter"] >= 4, **kw)
    assert stopped.step == 4 and float(stopped.corrections.effective().detach().abs().max()) > 0
    resumed = train_field(pinhole, "surface", iters=8, resume=ck)
    assert resumed.corrections is not None
    assert torch.equal(resumed.corrections.theta, full.corrections.theta)
    for (k, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(ConfigError, match="trained with pose options"):
        train_field(pinhole, "surface", iters=8, resume=ck, poses=PoseOptions(datum="none"))
    saved = load_field(ck)
    assert saved.pose_state["datum"] == {"mode": "image", "image": "view00"}
    assert saved.pose_state["state"]["theta"].shape == (3, 12)


def test_resuming_a_run_without_poses_refuses_pose_options(tmp_path, pinhole, tiny):
    ck = tmp_path / "plain.pt"
    train_field(pinhole, "surface", iters=2, checkpoint=ck, anchors=(), **tiny)
    with pytest.raises(ConfigError, match="trained without pose refinement"):
        train_field(pinhole, "surface", iters=4, resume=ck, poses=PoseOptions())


def test_the_prior_is_the_map_term(pinhole):
    ds, norm, cams, corr = _corrections(pinhole, PoseOptions(datum="none", pointing_sigma_px=2.0))
    with torch.no_grad():
        corr.theta.zero_()
        corr.theta[0, 0] = 4.0  # two sigma of omega_x
    rays = torch.tensor([100.0, 50.0, 10.0])
    # the prior is the pointing sigma as an angle: 2 IFOVs of this camera, whatever the units
    sigma_rad = float(corr.sigma[0, 0] * corr.units[0, 0])
    assert sigma_rad == pytest.approx(2.0 / cams[0].K[0, 0], rel=1e-12)
    # (mse / n_j) (theta / sigma)^2
    expected = 0.01 / 100 * (4.0 / float(corr.sigma[0, 0])) ** 2
    assert float(corr.prior_loss(0.01, rays).detach()) == pytest.approx(expected, rel=1e-12)


def test_image_space_kinds_keep_their_own_source_path(tmp_path):
    """An RPC dataset trains through the image-space path (each batch cast again)."""
    path = simulated(tmp_path / "rpc", "rpc", effects="", size=16)
    ds, norm, cams, corr = _corrections(path)
    assert set(corr.kinds) == {"image"}
    assert corr.pixels(0) == {"t_col": 0.0, "t_row": 0.0}
    from lunar_satnerf.rays import dataset_rays

    rays = dataset_rays(ds, norm, ds.split_indices("train"))
    src = CorrectedRays(rays, cams, norm, corr)
    assert src.any_image
    b, t = src.batch(torch.arange(50))
    a, _ = StoredRays(rays).batch(torch.arange(50))
    torch.testing.assert_close(b.dirs, a.dirs, atol=2e-6, rtol=0)
