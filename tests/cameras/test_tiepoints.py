"""Tie points: contrast normalisation, shadows, SIFT matching, camera-consistency check, tracks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, map_coordinates

from cameras import CameraError, ShapeError, triangulate
from cameras.frames import LocalFrame
from cameras.pinhole import PinholeCamera
from cameras.rotations import axis_angle_to_matrix
from cameras.tiepoints import (
    build_tracks,
    correlation_points,
    guided_matches,
    camera_consistency,
    detect_features,
    match_descriptors,
    match_images,
    normalize_image,
    overlapping_pairs,
)
from cameras.triangulation import intersect_surface, project_observations

FRAME = LocalFrame(10.0, 20.0, 0.0)
HALF = 4000.0  # texture half-size, m
CELL = 8.0  # texture cell, m


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    n = int(2 * HALF / CELL)
    t = gaussian_filter(rng.normal(size=(n, n)), 1.5) + 3.0 * gaussian_filter(rng.normal(size=(n, n)), 6.0)
    return (t - t.min()) / (t.max() - t.min())


TEXTURE = _texture()


def _in_shadow(enu):
    return (enu[..., 0] > 300.0) & (enu[..., 1] > -200.0)


def render(cam, rng, shadow=True, scale=30000.0):
    """A 16-bit image of a textured flat patch; the shadow is near-black noise."""
    pg = cam.pixel_grid().reshape(-1, 2)
    o, d = cam.rays(pg)
    enu = FRAME.to_local(intersect_surface(o, d, cam.body, 0.0))
    v = map_coordinates(TEXTURE, [(enu[:, 1] + HALF) / CELL, (enu[:, 0] + HALF) / CELL], order=1, mode="reflect")
    img = 0.02 + 0.1 * v
    if shadow:
        img = np.where(_in_shadow(enu), 0.0004, img)
    img = img.reshape(cam.height, cam.width) + rng.normal(0.0, 0.0004, (cam.height, cam.width))
    return np.clip(img * scale, 0, 65535).astype(np.uint16)


def _cams(offsets, size=320, fov=6.0):
    tgt = FRAME.to_body([0.0, 0.0, 0.0])
    return [PinholeCamera.look_at(FRAME.to_body([x, y, 50_000.0]), FRAME.to_body([0.05 * x, 0.05 * y, 0.0]),
                                  width=size, height=size, fov_deg=fov) if (x, y) != (0, 0) else
            PinholeCamera.look_at(FRAME.to_body([0.0, 0.0, 50_000.0]), tgt, width=size, height=size, fov_deg=fov)
            for x, y in offsets]


def _perturb(cam, px, rng):
    w = rng.normal(0.0, 1.0, 3)
    w[:2] *= px / cam.K[0, 0] / np.linalg.norm(w[:2])
    w[2] = 0.0
    R = axis_angle_to_matrix(w) @ cam.R
    return PinholeCamera(cam.K, R, -R @ cam.center, cam.width, cam.height)


def test_normalize_masks_shadows_and_stretches():
    rng = np.random.default_rng(1)
    cam = _cams([(0, 0)])[0]
    img = render(cam, rng)
    img8, mask = normalize_image(img)
    assert img8.dtype == np.uint8 and mask.dtype == np.uint8 and img8.shape == img.shape
    o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
    shadow = _in_shadow(FRAME.to_local(intersect_surface(o, d, cam.body, 0.0))).reshape(img.shape)
    assert shadow.mean() > 0.2
    assert not np.any(mask[shadow]) and np.all(img8[shadow] == 0)
    assert np.mean(mask[~shadow] > 0) > 0.9  # only an eroded rim of the lit area is lost
    assert img8[~shadow].max() >= 250 and img8[mask > 0].std() > 30
    # the same in I/F (floats) and with NaN: the same mask
    img8f, maskf = normalize_image(np.where(shadow, np.nan, img / 30000.0))
    assert not np.any(maskf[shadow])
    with pytest.raises(ShapeError, match=r"\(H, W\)"):
        normalize_image(np.zeros((4, 4, 3)))
    z8, zm = normalize_image(np.zeros((8, 8)))
    assert not zm.any()


def test_shadows_give_no_features_but_would_without_the_mask():
    rng = np.random.default_rng(2)
    cam = _cams([(0, 0)])[0]
    img = render(cam, rng)
    o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
    shadow = _in_shadow(FRAME.to_local(intersect_surface(o, d, cam.body, 0.0))).reshape(img.shape)
    f = detect_features(img, max_features=2000)
    assert len(f) > 200
    r, c = (f.pix[:, 1] - 0.5).round().astype(int), (f.pix[:, 0] - 0.5).round().astype(int)
    assert not np.any(shadow[r, c])
    assert f.descriptors.shape == (len(f), 128)
    # the guard matters: with no shadow level the stretched noise of the shadow gives features
    f_all = detect_features(img, max_features=2000, shadow_level=0.0, erode_px=0)
    r, c = (f_all.pix[:, 1] - 0.5).round().astype(int), (f_all.pix[:, 0] - 0.5).round().astype(int)
    assert np.sum(shadow[r, c]) > 20


def test_grid_spreads_features():
    rng = np.random.default_rng(3)
    cam = _cams([(0, 0)])[0]
    img = render(cam, rng, shadow=False)
    f = detect_features(img, max_features=320, grid=4)
    assert 250 <= len(f) <= 320
    cells = (np.minimum((f.pix[:, 1] * 4 / cam.height).astype(int), 3) * 4
             + np.minimum((f.pix[:, 0] * 4 / cam.width).astype(int), 3))
    counts = np.bincount(cells, minlength=16)
    assert counts.min() >= 10


def test_match_descriptors_ratio_and_mutual():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(50, 128)).astype(np.float32)
    b = a[::-1] + rng.normal(0, 0.05, (50, 128)).astype(np.float32)
    ia, ib = match_descriptors(a, b)
    assert ia.size == 50 and np.all(ib == 49 - ia)
    # an ambiguous partner (two near-identical candidates) fails the ratio test
    b2 = np.vstack([b, b[:1] + rng.normal(0, 0.01, (1, 128)).astype(np.float32)])
    ia2, ib2 = match_descriptors(a, b2)
    assert 49 not in ia2 and ia2.size == 49
    ia3, _ = match_descriptors(a[:1], b)
    assert ia3.size == 0


def test_camera_consistency_rejects_false_matches_and_keeps_a_pointing_offset():
    rng = np.random.default_rng(5)
    true = _cams([(-6000, 0), (6000, 0)])
    ground = FRAME.to_body(np.c_[rng.uniform(-1500, 1500, (300, 2)), rng.uniform(-100, 100, 300)])
    pa = true[0].project(ground)
    pb = true[1].project(ground)
    ok = true[0].in_image(pa) & true[1].in_image(pb)
    pa, pb = pa[ok], pb[ok]
    biased = _perturb(true[1], 35.0, rng)  # the cameras are off by 35 px: the check must allow it
    bad = rng.choice(len(pa), 40, replace=False)
    pb_obs = pb.copy()
    pb_obs[bad] = rng.uniform(0, 320, (40, 2))
    keep, info = camera_consistency(true[0], biased, pa, pb_obs, (-150.0, 150.0), tolerance_px=2.0)
    truth = np.ones(len(pa), bool)
    truth[bad] = np.linalg.norm(pb_obs[bad] - pb[bad], axis=1) < 2.0
    assert np.all(keep[truth]) or np.mean(keep[truth]) > 0.98
    assert np.sum(keep[~truth]) <= 2
    assert 25.0 < info["offset_px"] < 45.0 and info["parallax_px"] > 1.0
    none, _ = camera_consistency(true[0], biased, pa[:2], pb[:2], (-150.0, 150.0))
    assert not none.any()


def test_build_tracks_chains_and_drops_conflicts():
    pix = [np.arange(10.0).reshape(5, 2) + 100 * k for k in range(3)]
    matches = [(0, 1, np.array([0, 1, 2]), np.array([0, 1, 2])),
               (1, 2, np.array([0, 1, 3]), np.array([0, 1, 4]))]
    ci, pi, p, n = build_tracks([5, 5, 5], matches, pix)
    # tracks {0:0 1:0 2:0}, {0:1 1:1 2:1}, {0:2 1:2}, {1:3 2:4}
    assert n == 4 and sorted(np.bincount(pi).tolist()) == [2, 2, 3, 3]
    for k in range(len(ci)):
        assert any(np.array_equal(p[k], row) for row in pix[ci[k]])
    # 1:2 - 2:0 merges {0:2 1:2} into the first track, which then holds 1:0 and 1:2: dropped
    ci2, pi2, p2, n2 = build_tracks([5, 5, 5], matches + [(1, 2, np.array([2]), np.array([0]))], pix)
    assert n2 == 2 and sorted(np.bincount(pi2).tolist()) == [2, 3]
    for j in range(3):
        for i in range(n2):
            assert np.sum((ci2 == j) & (pi2 == i)) <= 1
    assert build_tracks([5, 5], [], pix[:2])[3] == 0


def test_overlapping_pairs():
    cams = _cams([(0, 0), (3000, 0)])
    far = PinholeCamera.look_at(FRAME.to_body([60_000.0, 0.0, 50_000.0]), FRAME.to_body([60_000.0, 0.0, 0.0]),
                                width=320, height=320, fov_deg=6.0)
    pairs = overlapping_pairs(cams + [far], (0.0, 0.0))
    assert [(a, b) for a, b, _ in pairs] == [(0, 1)]
    assert pairs[0][2] > 0.5


def test_match_images_end_to_end():
    rng = np.random.default_rng(6)
    true = _cams([(-6000, 0), (0, 0), (6000, 2000)])
    imgs = [render(c, rng) for c in true]
    cams = [true[0]] + [_perturb(c, 25.0, rng) for c in true[1:]]
    tp = match_images(imgs, cams, (-60.0, 60.0), max_features=1500, search_px=80.0)
    assert tp.n_points > 300 and tp.n_observations >= 2 * tp.n_points
    assert len(tp.pairs) == 3 and all(p["geometric"] > 100 and p["guided"] > 50 for p in tp.pairs)
    assert tp.track_lengths().min() >= 2 and tp.track_lengths().max() == 3
    # every tie point is right: triangulated with the true cameras it reprojects to < 0.5 px
    x = triangulate(true, tp.cam_idx, tp.pt_idx, tp.pix)
    r = np.linalg.norm(project_observations(true, tp.cam_idx, x[tp.pt_idx]) - tp.pix, axis=1)
    assert np.percentile(r, 99) < 0.5
    enu = FRAME.to_local(x)
    assert not np.any(_in_shadow(enu[np.all(np.isfinite(enu), axis=1)] - np.array([-20.0, -20.0, 0.0])))
    d = tp.to_dict()
    assert d["n_points"] == tp.n_points and len(d["n_features"]) == 3


def test_guided_correlation_matches_to_a_tenth_of_a_pixel():
    rng = np.random.default_rng(7)
    true = _cams([(-7000, 0), (7000, 3000)])
    (a8, am), (b8, bm) = (normalize_image(render(c, rng)) for c in true)
    pts = correlation_points(a8, am, 400, 10)
    assert len(pts) > 100
    # every template is lit: none sits on a shadow edge
    o, d = true[0].rays(pts)
    assert not np.any(_in_shadow(FRAME.to_local(intersect_surface(o, d, true[0].body, 0.0))))
    biased = _perturb(true[1], 20.0, rng)
    idx, pb, score = guided_matches(a8, am, b8, bm, true[0], biased, pts, (-30.0, 30.0), search_px=30.0)
    assert idx.size > 0.7 * len(pts) and np.all(score >= 0.7)
    # the truth: the ground point of each pixel of a, seen by the true b
    want = true[1].project(intersect_surface(*true[0].rays(pts[idx]), true[0].body, 0.0))
    err = np.linalg.norm(pb - want, axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 95) < 0.3
    # without the search radius to cover the 20 px pointing error nothing correct is found
    idx2, pb2, _ = guided_matches(a8, am, b8, bm, true[0], biased, pts, (-30.0, 30.0), search_px=5.0)
    want2 = true[1].project(intersect_surface(*true[0].rays(pts[idx2]), true[0].body, 0.0))
    assert np.sum(np.linalg.norm(pb2 - want2, axis=1) < 0.5) < 0.1 * len(pts)


def test_match_images_bad_input():
    cams = _cams([(0, 0), (3000, 0)])
    with pytest.raises(CameraError, match="one image per camera"):
        match_images([np.zeros((320, 320))], cams, (0, 0))
    with pytest.raises(ShapeError, match=r"\(320, 320\)"):
        match_images([np.zeros((320, 320)), np.zeros((100, 320))], cams, (0, 0))
