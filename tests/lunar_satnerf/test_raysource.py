"""The ray source: corrected rays are exactly the corrected cameras' rays; gradients are exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cameras.rotations import axis_angle_to_matrix
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.pointing import PoseOptions, build_corrections
from lunar_satnerf.rays import SceneNormalization, camera_rays, dataset_rays
from lunar_satnerf.raysource import CorrectedRays, StoredRays, rotate
from tests.lunar_satnerf.posescenes import biased_dataset, simulated

#: float64 geometry: metres on the ground, radians of direction
F64_GROUND_M = 1e-6
F64_DIR = 1e-12


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("kinds")
    return {"pinhole": biased_dataset(root / "pinhole", size=20, views=3, bias_px={1: (2.0, -1.0)}),
            "pushbroom": simulated(root / "pushbroom", "pushbroom"),
            "rpc": simulated(root / "rpc", "rpc", effects="")}


def _source(path, opts, seed=0, scale=3.0):
    ds = load_dataset(path)
    norm = SceneNormalization.from_dataset(ds)
    train = ds.split_indices("train")
    rays = dataset_rays(ds, norm, train, max_rays_per_image=120, seed=seed)
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    corr = build_corrections(ds, cams, opts, norm, train)
    with torch.no_grad():
        corr.theta.copy_(torch.as_tensor(np.random.default_rng(seed).normal(0.0, scale, corr.theta.shape)))
    return ds, norm, rays, cams, corr, CorrectedRays(rays, cams, norm, corr)


@pytest.mark.parametrize("kind", ["pinhole", "pushbroom", "rpc"])
def test_corrected_rays_are_the_corrected_cameras_rays(datasets, kind):
    """Every slot on (drift, affine), random multi-pixel corrections: the source's float64 rays
    and the rays cast by the corrected camera that cameras.corrections writes agree."""
    ds, norm, rays, cams, corr, src = _source(datasets[kind], PoseOptions(position=True, drift=True, affine=True,
                                                                          datum="none"))
    o, d = (v.detach().numpy() for v in src.local_rays(torch.arange(len(src))))
    img = rays.image.numpy()
    # a full affine RPC correction is a refitted RPC (fit_rpc): its rays agree to its fit error
    ground_tol, dir_tol = (1e-4 * ds.gsd_m, 1e-6) if kind == "rpc" else (F64_GROUND_M, F64_DIR)
    for j in ds.split_indices("train"):
        sel = img == j
        ob, db = corr.corrected_camera(j, cams[j]).rays(rays.pixels[sel])
        o2, d2 = norm.frame.to_local(ob), norm.frame.dirs_to_local(db)
        z = 0.5 * sum(ds.altitude_range)
        g1 = o[sel] + ((z - o[sel, 2]) / d[sel, 2])[:, None] * d[sel]
        g2 = o2 + ((z - o2[:, 2]) / d2[:, 2])[:, None] * d2
        assert np.max(np.abs(g1 - g2)) < ground_tol
        assert np.max(np.abs(d[sel] - d2)) < dir_tol
    # and the corrections moved the rays by pixels, not by nothing
    assert np.abs(corr.physical().detach().numpy()).max() > 0


def test_zero_corrections_give_the_stored_rays(datasets):
    ds, norm, rays, cams, corr, src = _source(datasets["pushbroom"], PoseOptions(), scale=0.0)
    idx = torch.arange(len(src))
    a, ta = StoredRays(rays).batch(idx)
    b, tb = src.batch(idx)
    assert torch.equal(ta, tb)
    for k in ("origins", "dirs", "near", "far"):
        torch.testing.assert_close(getattr(b, k), getattr(a, k), atol=2e-6, rtol=0)
    assert torch.equal(a.image, b.image) and torch.equal(a.sun, b.sun)


def test_normalize_torch_is_the_numpy_normalisation():
    norm = SceneNormalization(lon=3.5, lat=26.0, east=(-350.0, 350.0), north=(-300.0, 350.0), altitude=(-60.0, 25.0))
    rng = np.random.default_rng(4)
    o = rng.uniform(-2000, 2000, (400, 3)) * [1, 1, 0] + [0, 0, 50_000.0]
    target = rng.uniform(-450, 450, (400, 3)) * [1, 1, 0]
    d = target - o
    ref = norm.normalize_rays_local(o, d)
    got = norm.normalize_torch(torch.as_tensor(o), torch.as_tensor(d))
    assert got[0].dtype == torch.float64
    np.testing.assert_array_equal(got[5].numpy(), ref.floor)
    assert ref.floor.any() and not ref.floor.all()  # some rays leave through the sides
    v = ref.valid
    np.testing.assert_allclose(got[0].numpy()[v], ref.origins[v], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got[1].numpy(), ref.dirs, atol=1e-15, rtol=0)
    np.testing.assert_allclose(got[2].numpy()[v], ref.near[v], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got[3].numpy()[v], ref.far[v], atol=1e-12, rtol=0)


def test_rotate_is_rodrigues_and_smooth_at_zero():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(50, 3)) * np.r_[np.full(25, 1e-6), np.full(25, 0.7)][:, None]
    v = rng.normal(size=(50, 3))
    ref = np.einsum("nij,nj->ni", axis_angle_to_matrix(w), v)
    np.testing.assert_allclose(rotate(torch.as_tensor(v), torch.as_tensor(w)).numpy(), ref, atol=1e-14, rtol=0)
    w0 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    v0 = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    rotate(v0, w0)[0, 0].backward()
    # d (Exp(w) v)_x / dw = [0, 1, 0] at w = 0 for v = z: finite, no NaN from the sqrt
    np.testing.assert_allclose(w0.grad.numpy(), [[0.0, 1.0, 0.0]], atol=1e-15)


@pytest.mark.parametrize("kind", ["pinhole", "pushbroom", "rpc"])
def test_gradients_of_the_corrections_are_exact(datasets, kind):
    """float64 gradcheck of the corrected rays in every active slot (image-space: the ray is cast
    again at each evaluation, its gradient comes from central differences of 1e-3 px)."""
    ds, norm, rays, cams, corr, src = _source(datasets[kind], PoseOptions(position=True, drift=True, affine=True,
                                                                          datum="none"), scale=1.0)
    j = ds.split_indices("train")[1]
    idx = torch.nonzero(src.image == j).squeeze(-1)[:6]
    act = torch.nonzero(corr.active[j] > 0).squeeze(-1)
    base = corr.theta.detach().clone()

    def rays(values):
        theta = base.index_put((torch.full_like(act, j), act), values)
        return src.local_rays(idx, theta * corr.active * corr.units)

    x = base[j, act].clone().requires_grad_(True)
    # physical kinds: the numerical side differences origins ~5e4 m away at eps = 1e-6 (5e4 * 2e-16 /
    # 1e-6 = 1e-5 m); RPC: localisation is iterative (its noise needs a wider step, the analytic side's)
    eps, atol, rtol = (1e-3, 1e-4, 1e-5) if kind == "rpc" else (1e-6, 5e-5, 1e-6)
    assert torch.autograd.gradcheck(rays, (x,), eps=eps, atol=atol, rtol=rtol)


def test_a_render_sends_finite_gradients_to_every_kind(datasets, tiny):
    """Through the surface model's rendering of a batch, every active slot of every training
    camera gets a finite gradient (nonzero for the attitude slots)."""
    from lunar_satnerf.train import train_field

    for kind in ("pinhole", "pushbroom", "rpc"):
        f = train_field(datasets[kind], "surface", iters=2, poses=PoseOptions(datum="none"), anchors=(),
                        batch_rays=256)
        corr = f.corrections
        ds = load_dataset(datasets[kind])
        rays = dataset_rays(ds, f.normalization, ds.split_indices("train"), intensity_scale=f.scene.intensity_scale)
        src = CorrectedRays(rays, [ds.load_camera(i) for i in range(len(ds.images))], f.normalization, corr)
        f.model.train()
        batch, target = src.batch(torch.arange(len(src)))
        loss, _ = f.model.photometric_loss(f.model.render_rays(batch, f.config.sampling, train=False), target)
        corr.theta.grad = None
        loss.backward()
        g = corr.theta.grad
        act = corr.active > 0
        assert torch.isfinite(g).all(), kind
        for j in ds.split_indices("train"):
            assert (g[j, :2].abs() > 0).all(), (kind, j, g[j])
        assert (g[~act] == 0).all()
