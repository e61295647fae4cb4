"""Bundle adjustment: convergence to the noise, robustness, gauge and the hard cases of issue 7."""

from __future__ import annotations

import numpy as np
import pytest

from cameras import BundleResult, CameraError, ShapeError, bundle_adjust
from cameras.bundle import BundleOptions, GroundControl, HeightPrior
from cameras.frames import EARTH, MOON, Body, LocalFrame, lonlat_to_xyz, xyz_to_lonlat
from cameras.pinhole import PinholeCamera
from cameras.rotations import axis_angle_to_matrix
from cameras.triangulation import intersect_surface, project_observations

SITE = (10.0, 20.0)


def _frame(body=MOON):
    return LocalFrame(SITE[0], SITE[1], 0.0, body)


def _perturb(cam, rng, px, pos_m=0.0):
    w = rng.normal(0.0, 1.0, 3)
    w *= px / cam.K[0, 0] / np.linalg.norm(w[:2])
    w[2] *= 0.2
    R = axis_angle_to_matrix(w) @ cam.R
    c = cam.center + rng.normal(0.0, pos_m, 3) if pos_m else cam.center
    return PinholeCamera(cam.K, R, -R @ c, cam.width, cam.height, distortion=cam.distortion, body=cam.body)


def _observe(cams, pts, rng, noise):
    ci, pi, pix = [], [], []
    for j, c in enumerate(cams):
        q = c.project(pts)
        ok = c.in_image(q)
        ci.append(np.full(ok.sum(), j))
        pi.append(np.nonzero(ok)[0])
        pix.append(q[ok])
    ci, pi, pix = np.concatenate(ci), np.concatenate(pi), np.concatenate(pix)
    keep = np.bincount(pi, minlength=len(pts))[pi] >= 2
    ci, pi, pix = ci[keep], pi[keep], pix[keep]
    used, pi = np.unique(pi, return_inverse=True)
    return ci, pi, pix + rng.normal(0.0, noise, pix.shape), pts[used]


def make_block(n_cams=6, n_pts=250, noise=0.3, bias_px=10.0, seed=0, relief=300.0, spread=6000.0,
               alt=50_000.0, size=500, fov=8.0, body=MOON, unit=1.0):
    """Pinhole cameras on a line looking at a patch; ``unit`` scales every length (1: metres)."""
    rng = np.random.default_rng(seed)
    fr = _frame(MOON)
    true = []
    for k in range(n_cams):
        x = (k - (n_cams - 1) / 2) * spread / max(n_cams - 1, 1)
        eye = fr.to_body([x * 1.0, 0.3 * x, alt]) * unit
        tgt = fr.to_body([0.05 * x, 0.0, 0.0]) * unit
        true.append(PinholeCamera.look_at(eye, tgt, width=size, height=size, fov_deg=fov, body=body))
    half = alt * np.tan(np.radians(fov / 2)) * 0.9
    pts = fr.to_body(np.c_[rng.uniform(-half, half, (n_pts, 2)), rng.uniform(-relief, relief, n_pts)]) * unit
    ci, pi, pix, pts = _observe(true, pts, rng, noise)
    pert = [true[0]] + [_perturb(c, rng, bias_px) for c in true[1:]]
    return {"true": true, "cams": pert, "ci": ci, "pi": pi, "pix": pix, "pts": pts, "rng": rng}


def camera_error_px(cam, true, pts):
    """RMS pixel distance between a camera's and the truth's images of ground points."""
    q0 = true.project(pts)
    ok = true.in_image(q0)
    e = np.linalg.norm(cam.project(pts[ok]) - q0[ok], axis=1)
    return float(np.sqrt(np.mean(e * e)))


def heights_of(pts, body=MOON, sigma=1.0, rng=None, unit=1.0):
    h = xyz_to_lonlat(pts / unit, body)[2] if unit == 1.0 else np.linalg.norm(pts, axis=1) - body.radius
    if rng is not None:
        h = h + rng.normal(0.0, sigma, h.shape)
    return HeightPrior(np.arange(len(pts)), h, sigma)


def _no_nan(res):
    for cam in res.cameras:
        d = cam.to_dict()
        for key in ("K", "R", "t"):
            if key in d:
                assert np.all(np.isfinite(np.asarray(d[key], dtype=float)))


def _check_history(res):
    """One history entry per iteration, accepted (with its step) or rejected (without), plus one at
    the start of each stage that repeats the count; the last entry is the last iteration."""
    its = [h["iteration"] for h in res.history]
    stages = [h["stage"] for h in res.history]
    assert its[0] == 0 and its[-1] == res.iterations > 0
    assert all(b - a == (0 if s1 != s0 else 1) for a, b, s0, s1 in zip(its, its[1:], stages, stages[1:])), its
    assert len(res.history) == res.iterations + len(set(stages))
    return sum(1 for h0, h1 in zip(res.history, res.history[1:])
               if h1["stage"] == h0["stage"] and not np.isfinite(h1["step_px"]))


def test_rejected_steps_are_counted_and_recorded():
    # whether a given block's path has a step the gain ratio refuses depends on the last bits of
    # the platform's linear algebra (seed 5 has one on one machine and none on another): every
    # block's history must be consistent, and some of these blocks must have a refused step
    rejected = 0
    for seed in range(5, 13):
        b = make_block(n_cams=3, n_pts=40, seed=seed)
        res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
        assert res.converged, res.message
        rejected += _check_history(res)
    assert rejected >= 1


def test_block_converges_to_the_noise_and_recovers_the_cameras():
    b = make_block(seed=1)
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
    assert isinstance(res, BundleResult)
    assert res.converged, res.message
    assert res.rms_before > 5.0
    # 0.3 px per axis: the RMS norm is 0.3 sqrt(2) = 0.42 less what the unknowns absorb
    assert 0.3 < res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    assert res.inliers.mean() > 0.99
    errs = [camera_error_px(c, t, b["pts"]) for c, t in zip(res.cameras, b["true"])]
    assert errs[0] == 0.0 and res.cameras[0] is b["cams"][0]
    assert max(errs) < 0.15, errs
    # the report's numbers are what they say
    r = project_observations(res.cameras, b["ci"], res.points[b["pi"]]) - b["pix"]
    e = np.linalg.norm(r[res.inliers], axis=1)
    np.testing.assert_allclose(res.rms_after, np.sqrt(np.mean(e * e)), rtol=1e-9)
    np.testing.assert_allclose(res.max_after, e.max(), rtol=1e-9)
    assert [pc["status"] for pc in res.per_camera] == ["fixed"] + ["adjusted"] * 5
    assert res.history[0]["rms_px"] > res.history[-1]["rms_px"]
    assert all(h1["seconds"] >= h0["seconds"] for h0, h1 in zip(res.history, res.history[1:]))
    _check_history(res)
    d = res.to_dict()
    assert {"rms_before_px", "rms_after_px", "converged", "n_observations", "n_inliers"} <= set(d)


def test_outliers_are_found_and_reported():
    b = make_block(seed=2, n_pts=300)
    rng = b["rng"]
    pix = b["pix"].copy()
    bad = rng.choice(len(pix), int(0.2 * len(pix)), replace=False)
    pix[bad] += rng.uniform(8.0, 60.0, (bad.size, 2)) * rng.choice([-1, 1], (bad.size, 2))
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], pix, fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
    assert res.converged, res.message
    truth = np.zeros(len(pix), bool)
    truth[bad] = True
    assert np.sum(~res.inliers & truth) >= 0.98 * truth.sum()
    assert res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    errs = [camera_error_px(c, t, b["pts"]) for c, t in zip(res.cameras, b["true"])]
    assert max(errs) < 0.2, errs


def test_fifty_pixel_bias_on_one_camera():
    b = make_block(seed=3, bias_px=0.0)
    rng = np.random.default_rng(30)
    cams = list(b["true"])
    cams[3] = _perturb(cams[3], rng, 50.0)
    res = bundle_adjust(cams, b["ci"], b["pi"], b["pix"], fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
    assert res.converged
    assert res.per_camera[3]["rms_before"] > 20.0
    assert res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    assert camera_error_px(res.cameras[3], b["true"][3], b["pts"]) < 0.5


def test_camera_without_valid_matches_is_reported_and_left_alone():
    b = make_block(seed=4)
    rng = b["rng"]
    pix = b["pix"].copy()
    sel = b["ci"] == 2
    pix[sel] = rng.uniform(0.0, 500.0, (sel.sum(), 2))  # garbage matches
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], pix, fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
    pc = res.per_camera[2]
    assert pc["status"] == "too few inliers" and not pc["adjusted"]
    assert res.cameras[2] is b["cams"][2]
    assert not res.inliers[sel].any()
    assert res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    for j in (1, 3, 4, 5):
        assert res.per_camera[j]["status"] == "adjusted"
        assert camera_error_px(res.cameras[j], b["true"][j], b["pts"]) < 0.2
    _no_nan(res)


def test_camera_with_no_observations():
    b = make_block(seed=5)
    extra = PinholeCamera.look_at(lonlat_to_xyz(50.0, 0.0, 5e4), lonlat_to_xyz(50.0, 0.0, 0.0), width=100,
                                  height=100, fov_deg=5.0)
    cams = b["cams"] + [extra]
    res = bundle_adjust(cams, b["ci"], b["pi"], b["pix"], fixed=[0])
    assert res.per_camera[-1]["status"] == "no observations"
    assert res.cameras[-1] is extra and res.converged


def test_two_views_at_five_degrees():
    # 5 deg convergence at 50 km: a 4.4 km baseline
    b = make_block(n_cams=2, spread=4370.0, seed=6, n_pts=200, bias_px=8.0)
    ang = 2 * np.degrees(np.arctan2(4370.0 / 2, 50_000.0))
    assert 4.9 < ang < 5.1
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], heights=heights_of(b["pts"], sigma=5.0))
    assert res.converged, res.message
    _no_nan(res)
    assert np.all(np.isfinite(res.points[res.point_valid]))
    # 2 views x 2 coordinates - 3 point unknowns: 1 degree of freedom per point
    assert res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    assert camera_error_px(res.cameras[1], b["true"][1], b["pts"]) < 0.5


def test_points_on_a_near_plane():
    b = make_block(seed=7, relief=0.5)
    free = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0])
    assert free.converged and free.rms_after < 1.5 * 0.3 * np.sqrt(2)
    _no_nan(free)
    # a plane and one fixed camera leave a scale / tilt family that only an anchor removes
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], heights=heights_of(b["pts"], sigma=1.0))
    assert res.converged
    errs = [camera_error_px(c, t, b["pts"]) for c, t in zip(res.cameras, b["true"])]
    assert max(errs) < 0.2, errs


def test_ground_control_points_fix_the_datum():
    b = make_block(seed=8)
    cams = [_perturb(c, np.random.default_rng(80 + k), 10.0) for k, c in enumerate(b["true"])]
    gcp_idx = np.arange(0, len(b["pts"]), 25)
    gcps = GroundControl(gcp_idx, b["pts"][gcp_idx], 0.5)
    res = bundle_adjust(cams, b["ci"], b["pi"], b["pix"], gcps=gcps)
    assert res.converged
    errs = [camera_error_px(c, t, b["pts"]) for c, t in zip(res.cameras, b["true"])]
    assert max(errs) < 0.3, errs
    # without any anchor the block is free to drift by the mean error: worse
    free = bundle_adjust(cams, b["ci"], b["pi"], b["pix"])
    assert max(camera_error_px(c, t, b["pts"]) for c, t in zip(free.cameras, b["true"])) > max(errs)


def test_result_does_not_depend_on_units():
    km = Body("moon-km", MOON.radius / 1000.0, 0.0)
    b_m = make_block(seed=9)
    b_km = make_block(seed=9, body=km, unit=1e-3)
    # the same cameras, in kilometres
    for cm, ck in zip(b_m["cams"], b_km["cams"]):
        np.testing.assert_allclose(ck.center * 1000.0, cm.center, rtol=1e-12, atol=1e-6)
    r_m = bundle_adjust(b_m["cams"], b_m["ci"], b_m["pi"], b_m["pix"], fixed=[0],
                        heights=HeightPrior(np.arange(len(b_m["pts"])), np.linalg.norm(b_m["pts"], axis=1) - MOON.radius, 2.0))
    r_km = bundle_adjust(b_km["cams"], b_km["ci"], b_km["pi"], b_km["pix"], fixed=[0],
                         heights=HeightPrior(np.arange(len(b_km["pts"])),
                                             np.linalg.norm(b_km["pts"], axis=1) - km.radius, 2e-3))
    assert r_m.iterations == r_km.iterations
    np.testing.assert_allclose(r_km.rms_after, r_m.rms_after, rtol=1e-6)
    np.testing.assert_array_equal(r_km.inliers, r_m.inliers)
    for pm, pk in zip(r_m.params, r_km.params):
        np.testing.assert_allclose(pk[:3], pm[:3], rtol=1e-4, atol=1e-12)  # radians
        # centre shifts (km vs m): pointing and position trade off along a weak direction, where
        # rounding differs; to 1e-4 of their size
        np.testing.assert_allclose(pk[3:] * 1000.0, pm[3:], rtol=0, atol=1e-4 * np.abs(pm[3:]).max() + 1e-9)
    # what the cameras do agrees to a small fraction of a pixel
    for cm, ck in zip(r_m.cameras, r_km.cameras):
        np.testing.assert_allclose(ck.project(b_km["pts"]), cm.project(b_m["pts"]), rtol=0, atol=1e-4)
    np.testing.assert_allclose(r_km.points * 1000.0, r_m.points, rtol=0, atol=1e-3)


def test_agrees_with_scipy_least_squares():
    """The reference solver on the same (linear-loss) objective reaches the same cameras."""
    from scipy.optimize import least_squares

    from cameras.corrections import PinholeCorrection

    b = make_block(n_cams=3, n_pts=60, seed=10, bias_px=5.0)
    sig_rot, sig_pos = 1e-3, 200.0
    hp = heights_of(b["pts"], sigma=3.0)
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], loss="linear", heights=hp,
                        pointing_sigma_rad=sig_rot, position_sigma_m=sig_pos, max_outlier_rounds=0)
    corr = [PinholeCorrection(c) for c in b["cams"]]
    sig = np.array([sig_rot] * 3 + [sig_pos] * 3)
    m = len(b["pts"])
    x0_pts = res.points.copy()  # start scipy near, from the triangulated points of the input

    def fun(x):
        params = [np.zeros(6)] + [x[6 * k: 6 * k + 6] for k in range(2)]
        pts = x[12:].reshape(m, 3)
        r = np.empty((len(b["ci"]), 2))
        for j in range(3):
            s = b["ci"] == j
            r[s] = corr[j].project(params[j], pts[b["pi"][s]]) - b["pix"][s]
        h = np.linalg.norm(pts, axis=1) - MOON.radius
        return np.concatenate([r.ravel(), np.concatenate(params[1:]) / np.tile(sig, 2), (h - hp.height_m) / 3.0])

    from cameras.triangulation import triangulate

    x0 = np.concatenate([np.zeros(12), triangulate(b["cams"], b["ci"], b["pi"], b["pix"]).ravel()])
    n_obs = len(b["ci"])
    sparsity = np.zeros((2 * n_obs + 12 + m, 12 + 3 * m), bool)
    for k in range(n_obs):
        j, i = b["ci"][k], b["pi"][k]
        if j > 0:
            sparsity[2 * k: 2 * k + 2, 6 * (j - 1): 6 * j] = True
        sparsity[2 * k: 2 * k + 2, 12 + 3 * i: 15 + 3 * i] = True
    sparsity[2 * n_obs + np.arange(12), np.arange(12)] = True
    for i in range(m):
        sparsity[2 * n_obs + 12 + i, 12 + 3 * i: 15 + 3 * i] = True
    ref = least_squares(fun, x0, method="trf", x_scale="jac", jac_sparsity=sparsity, xtol=1e-12, ftol=1e-12,
                        gtol=1e-12)
    cost_ours = 0.5 * np.sum(fun(np.concatenate([res.params[1], res.params[2], x0_pts.ravel()])) ** 2)
    assert cost_ours <= ref.cost * (1 + 1e-6)
    for k in (1, 2):
        ref_cam = corr[k].corrected(ref.x[6 * (k - 1): 6 * k])
        assert camera_error_px(res.cameras[k], ref_cam, b["pts"]) < 1e-3


def test_pushbroom_linear_attitude_drift_is_removed():
    from cameras.pushbroom import PushbroomCamera

    rng = np.random.default_rng(11)
    lon, lat = 5.0, 15.0
    fr = LocalFrame(lon, lat, 0.0)
    true = [PushbroomCamera.from_orbit(lon, lat, 0.0, altitude_m=50_000, width=300, height=500, gsd_m=2.0,
                                       roll_deg=r) for r in (-8.0, 0.0, 8.0)]
    pts = fr.to_body(np.c_[rng.uniform(-260, 260, (80, 2)), rng.uniform(-40, 40, 80)])
    ci, pi, pix, pts = _observe(true, pts, rng, 0.2)
    span = true[1].time_span[1] - true[1].time_span[0]
    # drifts of 6 to 10 pixels over the image, offsets of a few pixels
    ifov = true[1].ifov_rad
    pert = [true[0]] + [c.with_correction(attitude_offset=(3 * ifov * k, -2 * ifov, 0.0),
                                          attitude_drift=(6 * ifov / span, 10 * ifov * (-1) ** k / span, 0.0))
                        for k, c in enumerate(true) if k > 0]
    before = [camera_error_px(c, t, pts) for c, t in zip(pert, true)]
    assert min(before[1:]) > 3.0
    hp = HeightPrior(np.arange(len(pts)), xyz_to_lonlat(pts)[2] + rng.normal(0, 0.5, len(pts)), 0.5)
    res = bundle_adjust(pert, ci, pi, pix, fixed=[0], adjust_drift=True, loss_scale_px=0.5, heights=hp)
    assert res.converged, res.message
    assert res.corrections[1].n_params == 12
    after = [camera_error_px(c, t, pts) for c, t in zip(res.cameras, true)]
    assert max(after) < 0.15, after
    assert res.cameras[1].correction.attitude_drift != (0.0, 0.0, 0.0)
    # a constant-offset model cannot remove a drift
    const = bundle_adjust(pert, ci, pi, pix, fixed=[0], loss_scale_px=0.5, heights=hp, max_outlier_rounds=1)
    assert max(camera_error_px(c, t, pts) for c, t in zip(const.cameras, true)) > 5 * max(after)


def test_real_rpc_with_a_synthetic_bias(rpc_dir, tmp_path):
    """IKONOS RPC plus a second view fitted from a pinhole; the IKONOS bias is recovered."""
    from cameras import load_camera, save_camera
    from cameras.rpc_fit import fit_rpc

    ikonos = load_camera(rpc_dir / "rpc_IKONOS.txt", body=EARTH)
    rng = np.random.default_rng(12)
    lon0, lat0 = ikonos.lon_off, ikonos.lat_off
    fr = LocalFrame(lon0, lat0, ikonos.height_off, EARTH)
    eye = fr.to_body([-150_000.0, 100_000.0, 680_000.0])
    pin = PinholeCamera.look_at(eye, fr.to_body([0.0, 0.0, 0.0]), width=4000, height=4000, fov_deg=1.0, body=EARTH)
    box = (lon0 - 0.5 * abs(ikonos.lon_scale), lat0 - 0.5 * abs(ikonos.lat_scale),
           lon0 + 0.5 * abs(ikonos.lon_scale), lat0 + 0.5 * abs(ikonos.lat_scale))
    other = fit_rpc(pin, box, ikonos.altitude_range)
    lon = rng.uniform(box[0], box[2], 200)
    lat = rng.uniform(box[1], box[3], 200)
    h = rng.uniform(*ikonos.altitude_range, 200)
    pts = lonlat_to_xyz(lon, lat, h, EARTH)
    true = [other, ikonos]
    ci, pi, pix, pts = _observe(true, pts, rng, 0.2)
    bias = np.array([23.5, -17.25])
    biased = ikonos.copy(samp_off=ikonos.samp_off + bias[0], line_off=ikonos.line_off + bias[1])
    cams = [other, biased]
    hp = HeightPrior(np.arange(len(pts)), xyz_to_lonlat(pts, EARTH)[2], 1.0)
    res = bundle_adjust(cams, ci, pi, pix, fixed=[0], heights=hp)
    assert res.converged
    t = res.params[1]
    np.testing.assert_allclose(t, -bias, atol=0.1)
    assert camera_error_px(res.cameras[1], ikonos, pts) < 0.1
    path = save_camera(res.cameras[1], tmp_path / "ikonos_ba_rpc.txt")
    back = load_camera(path, body=EARTH)
    assert camera_error_px(back, ikonos, pts) < 0.1


def test_real_nac_pair_adjusted_from_simulated_tie_points(nac_isd_paths):
    from cameras import load_camera

    a, b = (load_camera(p) for p in nac_isd_paths)
    rng = np.random.default_rng(13)
    # ground points over the overlap: cast a grid of image-a pixels to a rough surface
    cols = rng.uniform(50, a.width - 50, 120)
    rows = rng.uniform(500, a.height - 500, 120)
    o, d = a.rays(np.c_[cols, rows])
    pts = intersect_surface(o, d, a.body, rng.uniform(-1500.0, -500.0, 120))
    ci, pi, pix, pts = _observe([a, b], pts, rng, 0.3)
    assert len(pts) > 60  # the stereo pair overlaps
    ifov = b.ifov_rad
    biased = b.with_correction(attitude_offset=(8 * ifov, -5 * ifov, 0.0))
    assert camera_error_px(biased, b, pts) > 5.0
    hp = HeightPrior(np.arange(len(pts)), xyz_to_lonlat(pts)[2] + rng.normal(0, 1.0, len(pts)), 1.0)
    res = bundle_adjust([a, biased], ci, pi, pix, fixed=[0], heights=hp)
    assert res.converged and res.rms_after < 1.5 * 0.3 * np.sqrt(2)
    assert camera_error_px(res.cameras[1], b, pts) < 0.3


def test_degenerate_input_fails_clearly():
    b = make_block(seed=14)
    # a single camera sees every point once: nothing to adjust, no NaN
    sel = b["ci"] == 1
    res = bundle_adjust(b["cams"], b["ci"][sel], b["pi"][sel], b["pix"][sel])
    assert not res.converged and "no usable observations" in res.message
    _no_nan(res)
    assert all(c is o for c, o in zip(res.cameras, b["cams"]))


def test_bad_arguments():
    b = make_block(n_cams=3, n_pts=30, seed=15)
    args = (b["cams"], b["ci"], b["pi"], b["pix"])
    with pytest.raises(CameraError, match="loss"):
        bundle_adjust(*args, loss="tukey")
    with pytest.raises(CameraError, match="loss_scale_px"):
        bundle_adjust(*args, loss_scale_px=-1.0)
    with pytest.raises(CameraError, match="fixed"):
        bundle_adjust(*args, fixed=[7])
    with pytest.raises(ShapeError, match="points"):
        bundle_adjust(*args, points=np.zeros((2, 3)))
    with pytest.raises(ShapeError):
        bundle_adjust(b["cams"], b["ci"], b["pi"][:-1], b["pix"])
    with pytest.raises(CameraError, match="point_index"):
        bundle_adjust(*args, heights=HeightPrior(np.array([10_000]), np.zeros(1), 1.0))
    with pytest.raises(ShapeError, match="GroundControl"):
        bundle_adjust(*args, gcps=GroundControl(np.array([0, 1]), np.zeros((3, 3)), 1.0))


def test_options_object_and_keywords_are_one_interface():
    """``bundle_adjust(..., BundleOptions(...))`` and the keyword form run the same adjustment."""
    b = make_block(n_cams=3, n_pts=60, seed=17)
    args = (b["cams"], b["ci"], b["pi"], b["pix"])
    opts = BundleOptions(fixed=[0], loss="huber", max_outlier_rounds=1, prior_sigma_px=15.0)
    by_options = bundle_adjust(*args, None, opts)
    by_keywords = bundle_adjust(*args, fixed=[0], loss="huber", max_outlier_rounds=1, prior_sigma_px=15.0)
    over = bundle_adjust(*args, None, BundleOptions(fixed=[0], loss="huber"), max_outlier_rounds=1, prior_sigma_px=15.0)
    for other in (by_keywords, over):
        np.testing.assert_array_equal(other.points, by_options.points)
        assert other.iterations == by_options.iterations and other.loss == "huber"
    assert by_options.outlier_rounds == 1
    with pytest.raises(TypeError, match="unexpected keyword arguments \\['fixd'\\]"):
        bundle_adjust(*args, fixd=[0])
    with pytest.raises(CameraError, match="options must be a BundleOptions"):
        bundle_adjust(*args, None, {"fixed": [0]})
    with pytest.raises(CameraError, match="option 'max_outlier_rounds' must be >= 0, got -1"):
        BundleOptions(max_outlier_rounds=-1)


def test_sloped_reference_surface_anchors_the_block_in_plan():
    """Heights alone leave a free block to slide horizontally; a DEM's slopes hold it."""
    rng = np.random.default_rng(16)
    fr = _frame()
    true = [PinholeCamera.look_at(fr.to_body([x, 0.3 * x, 50_000.0]), fr.to_body([0.05 * x, 0.0, 0.0]),
                                  width=500, height=500, fov_deg=8.0) for x in (-6000.0, -2000.0, 2000.0, 6000.0)]

    def surface(e, n):
        return 250.0 * np.sin(e / 500.0) * np.cos(n / 650.0)

    def slope(e, n):
        return np.stack([0.5 * np.cos(e / 500.0) * np.cos(n / 650.0),
                         -250.0 / 650.0 * np.sin(e / 500.0) * np.sin(n / 650.0)], axis=-1)

    en = rng.uniform(-3000.0, 3000.0, (400, 2))
    pts = fr.to_body(np.c_[en, surface(en[:, 0], en[:, 1])])
    ci, pi, pix, pts = _observe(true, pts, rng, 0.2)
    cams = [_perturb(c, rng, 8.0) for c in true]
    enu = fr.to_local(pts)
    # the reference DEM sampled where the (biased) cameras put each point at first
    from cameras.triangulation import triangulate

    x0 = triangulate(cams, ci, pi, pix)
    e0 = fr.to_local(x0)
    h_ref = surface(e0[:, 0], e0[:, 1])
    flat = HeightPrior(np.arange(len(pts)), h_ref, 0.5)
    sloped = HeightPrior(np.arange(len(pts)), h_ref, 0.5, slope=slope(e0[:, 0], e0[:, 1]), reference_xyz=x0)
    r_flat = bundle_adjust(cams, ci, pi, pix, heights=flat)
    r_slope = bundle_adjust(cams, ci, pi, pix, heights=sloped)
    assert r_flat.converged and r_slope.converged
    err_flat = max(camera_error_px(c, t, pts) for c, t in zip(r_flat.cameras, true))
    err_slope = max(camera_error_px(c, t, pts) for c, t in zip(r_slope.cameras, true))
    assert err_slope < 0.5 * err_flat and err_slope < 1.0, (err_slope, err_flat)
    assert np.median(np.linalg.norm(fr.to_local(r_slope.points)[:, :2] - enu[:, :2], axis=1)) < 5.0


def test_the_three_routes_to_the_reduced_system_agree(monkeypatch):
    """Dense BLAS product, per-camera-pair products of observation pairs, and the sparse LU."""
    import cameras.bundle as ba

    b = make_block(n_cams=4, n_pts=120, seed=17)
    args = (b["cams"], b["ci"], b["pi"], b["pix"])
    kw = dict(fixed=[0], heights=heights_of(b["pts"], sigma=2.0))
    blas = bundle_adjust(*args, **kw)
    monkeypatch.setattr(ba, "_DENSE_PRODUCT_MAX", 0)  # the observation-pair route
    pairs = bundle_adjust(*args, **kw)
    monkeypatch.setattr(ba, "_DENSE_LIMIT", 6)  # 4 cameras x 6 parameters: a sparse S, LU
    sparse = bundle_adjust(*args, **kw)
    assert blas.iterations == pairs.iterations == sparse.iterations
    for cd, cp, cs in zip(blas.cameras, pairs.cameras, sparse.cameras):
        np.testing.assert_allclose(cp.project(b["pts"]), cd.project(b["pts"]), rtol=0, atol=1e-6)
        np.testing.assert_allclose(cs.project(b["pts"]), cd.project(b["pts"]), rtol=0, atol=1e-6)


def test_callback_sees_every_accepted_iteration():
    b = make_block(n_cams=3, n_pts=80, seed=18)
    seen = []

    def cb(entry, cams, pts):
        assert len(cams) == 3 and pts.shape == (len(b["pts"]), 3)
        seen.append((entry, cams, pts))

    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], callback=cb)
    assert 3 <= len(seen) <= len(res.history)
    assert [e["iteration"] for e, _, _ in seen] == sorted(e["iteration"] for e, _, _ in seen)
    # the last state reported is the result
    _, cams, pts = seen[-1]
    for c, r in zip(cams, res.cameras):
        np.testing.assert_allclose(c.project(b["pts"]), r.project(b["pts"]), rtol=0, atol=1e-9)
    ok = res.point_valid
    np.testing.assert_allclose(pts[ok], res.points[ok], rtol=0, atol=1e-9)
