"""Depth supervision: anchor rays from LOLA shots, the DS-NeRF loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.depth import anchor_edges, anchor_rays, depth_loss
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.rays import SceneNormalization

from tests.lunar_satnerf.synthetic import make_dataset, terrain, write_shots

EXTENT, RELIEF = 100.0, 12.0


@pytest.fixture(scope="module")
def shots_dataset(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("depth"), size=16, views=2)
    e = np.array([0.0, 10.0, -20.0, 30.0, 0.0])
    n = np.array([0.0, -15.0, 5.0, 20.0, 0.0])
    u = terrain(e, n, EXTENT, RELIEF)
    u[4] = -40.0  # a shot below the slab: its depth lies outside every ray's segment
    return write_shots(root, e, n, u)


def test_anchor_rays_hit_their_shots(shots_dataset):
    ds = load_dataset(shots_dataset)
    norm = SceneNormalization.from_dataset(ds)
    rays = anchor_rays(ds, norm, ("lola",), ds.split_indices("train"))
    info = rays.info["lola"]
    assert info["given"] == 5 and info["dropped_depth_outside_slab"] >= 1
    assert len(rays) == info["rays"] and len(rays) >= 4  # 4 good shots, each seen by >= 1 of 2 cameras
    pts = (rays.origins + rays.depth[:, None] * rays.dirs).double().numpy()
    local = norm.to_local(pts)
    # every anchor ray's target point is one of the good shots, to float32 precision of the frame
    good = np.c_[[0.0, 10.0, -20.0, 30.0], [0.0, -15.0, 5.0, 20.0],
                 terrain(np.array([0.0, 10.0, -20.0, 30.0]), np.array([0.0, -15.0, 5.0, 20.0]), EXTENT, RELIEF)]
    dist = np.min(np.linalg.norm(local[:, None, :] - good[None], axis=-1), axis=1)
    assert np.all(dist < 1e-3)
    assert torch.all((rays.depth >= rays.near) & (rays.depth <= rays.far))
    assert torch.all(rays.sigma >= 0.5 * ds.gsd_m / norm.scale - 1e-9)


def test_a_shot_no_camera_sees_is_counted_not_used(tmp_path):
    root = make_dataset(tmp_path / "ds", size=16, views=2)
    write_shots(root, np.array([0.0, 5000.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    ds = load_dataset(root)
    norm = SceneNormalization.from_dataset(ds)
    rays = anchor_rays(ds, norm, ("lola",), ds.split_indices("train"))
    assert rays.info["lola"]["outside_scene"] == 1 and rays.info["lola"]["points"] == 1
    assert len(rays) >= 1
    none = anchor_rays(ds, norm, (), ds.split_indices("train"))
    assert len(none) == 0
    with pytest.raises(ConfigError, match="unknown anchor 'gps'"):
        anchor_rays(ds, norm, ("gps",), ds.split_indices("train"))


def test_depth_loss_is_smallest_with_the_weight_on_the_target():
    edges = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)[None].repeat(3, 1)
    depth = torch.full((3,), 0.55, dtype=torch.float64)
    sigma = torch.full((3,), 0.005, dtype=torch.float64)  # 10 sigma inside the target interval
    w = torch.zeros(3, 10, dtype=torch.float64)
    w[0, 5] = 1.0        # all on the target's interval
    w[1, 2] = 1.0        # all elsewhere
    w[2] = 0.1           # spread out
    per_ray = [float(depth_loss(w[i:i + 1], edges[i:i + 1], depth[:1], sigma[:1])) for i in range(3)]
    assert per_ray[0] == pytest.approx(-math.log(1.0 + 1e-5), abs=1e-9)
    assert per_ray[0] < per_ray[2] < per_ray[1]
    # the normal's mass normalised over the rendered intervals: a target past the last edge
    far = depth_loss(w[:1], edges[:1], torch.tensor([3.0], dtype=torch.float64), sigma[:1])
    assert math.isfinite(float(far))
    empty = depth_loss(w[:0], edges[:0], depth[:0], sigma[:0])
    assert float(empty) == 0.0


def test_anchor_edges_bracket_the_target_inside_the_segment():
    d = torch.tensor([0.2, 0.95])
    e = anchor_edges(d, torch.tensor([0.05, 0.05]), torch.zeros(2), torch.ones(2), n=6)
    assert e.shape == (2, 7)
    torch.testing.assert_close(e[0], torch.linspace(0.05, 0.35, 7))
    assert float(e[1].max()) == 1.0 and torch.all(e[:, 1:] >= e[:, :-1])


@pytest.mark.parametrize("model", ["snerf", "satnerf"])
def test_every_density_model_trains_its_proposal_and_its_depth_term(model, shots_dataset, tiny):
    """Sat-NeRF adds its solar correction to S-NeRF's losses, it does not replace them (it once did:
    its proposal never learned and its surface drifted 6.6 m above the truth on ``large``)."""
    from lunar_satnerf import train_field

    over = dict(tiny, batch_rays=64, n_samples=8, proposal_samples=(12,), depth_rays=16)
    field = train_field(shots_dataset, model, iters=3, progress=False, sun_visibility="on", **over)
    assert {"proposal", "depth"} <= set(field.history[-1])
    assert all(math.isfinite(field.history[-1][k]) for k in ("proposal", "depth"))
    if model == "satnerf":
        assert {"solar_T", "solar_w"} <= set(field.history[-1])


def _stub_tiepoints(calls):
    """A stand-in for the matcher: three points on the synthetic terrain, 2 m sigma."""
    def tiepoints(dataset, images, gsd_m):
        calls.append(len(images))
        e, n = np.array([5.0, -10.0, 15.0]), np.array([5.0, 10.0, -15.0])
        from cameras import lonlat_to_xyz
        from lunar_satnerf.rays import SceneNormalization as SN

        frame = SN.from_dataset(dataset).frame
        lon, lat, h = frame.local_to_lonlat(np.c_[e, n, terrain(e, n, EXTENT, RELIEF)])
        return lonlat_to_xyz(lon, lat, h, dataset.body), np.full(3, 2.0), {"given": 3}
    return tiepoints


def test_tie_points_supervise_the_depth_only_where_lola_does_not(shots_dataset, tmp_path, monkeypatch):
    import lunar_satnerf.depth as depth

    calls = []
    monkeypatch.setattr(depth, "_tiepoint_points", _stub_tiepoints(calls))
    ds = load_dataset(shots_dataset)
    norm = SceneNormalization.from_dataset(ds)
    train = ds.split_indices("train")
    # LOLA anchors the scene: the tie points are left out, with the reason, and never matched
    rays = anchor_rays(ds, norm, ("tiepoints", "lola"), train)
    assert rays.kinds == ("lola",) and rays.info["tiepoints"]["rays"] == 0
    assert rays.info["tiepoints"]["reason"] == depth.TIEPOINTS_WITH_LOLA_REASON and calls == []
    # asked for: both
    both = anchor_rays(ds, norm, ("lola", "tiepoints"), train, tiepoints_with_lola=True)
    assert both.kinds == ("lola", "tiepoints") and len(both) == len(rays) + both.info["tiepoints"]["rays"]
    assert both.info["tiepoints"]["rays"] >= 3 and calls == [len(train)]
    # no LOLA shot inside the scene: the tie points are the anchors
    root = make_dataset(tmp_path / "far", size=16, views=2)
    write_shots(root, np.array([5000.0, 6000.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    far = load_dataset(root)
    only = anchor_rays(far, SceneNormalization.from_dataset(far), ("lola", "tiepoints"), far.split_indices("train"))
    assert only.kinds == ("tiepoints",) and only.info["lola"]["rays"] == 0 and only.info["tiepoints"]["rays"] >= 3
