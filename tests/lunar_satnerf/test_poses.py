"""Poses from images (COLMAP via pycolmap): registration, the report, the failure modes, Umeyama."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest

from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.poses import PoseError, estimate_poses, rotation_angle_deg, umeyama

#: a hemisphere of pinhole views under one sun: features match (tiny: 2 s to simulate)
HEMISPHERE = dict(views__rig="hemisphere", views__distance_m=10.0, views__emission_deg=(5.0, 45.0),
                  views__sun__azimuth_deg=(135.0, 135.0), views__sun__elevation_deg=(40.0, 40.0),
                  altimetry__enabled=False, output__quicklook=False, effects="", terrain__resolution_m=0.04)


def _pycolmap():
    from lunar_satnerf.poses import load_pycolmap

    try:
        return load_pycolmap()
    except PoseError:
        pytest.skip("pycolmap is not installed (pip install 'lunar-satnerf[poses]')")


def _simulate(path, views=8, size=192, **changes):
    from lunar_satnerf.scene import simulate

    return simulate("small", path, views=views, size=size, **{**HEMISPHERE, **changes})


@pytest.fixture(scope="module")
def hemisphere(tmp_path_factory):
    _pycolmap().logging.minloglevel = 2
    return _simulate(tmp_path_factory.mktemp("poses") / "hemi")


@pytest.fixture(scope="module")
def estimated(hemisphere, tmp_path_factory):
    return estimate_poses(hemisphere, tmp_path_factory.mktemp("poses") / "hemi_colmap", threads=1)


def test_every_view_is_registered_close_to_its_camera(hemisphere, estimated):
    r = estimated.report
    assert (r["registered"], r["total"]) == (8, 8)
    # 192 px images: 0.16 deg and 0.8 GSD measured; the benchmark's 512 px set is 5x tighter
    assert r["max_rotation_error_deg"] < 0.4 and r["max_centre_error_gsd"] < 1.5, r
    assert 0.1 < r["mean_reprojection_px"] < 0.8 and r["matching"]["points"] > 100
    ds, new = load_dataset(hemisphere), load_dataset(estimated.dataset_dir)
    assert [rec.name for rec in new.images] == [rec.name for rec in ds.images]
    assert (estimated.dataset_dir / "poses_report.json").is_file() and "dem" in new.truth
    assert new.manifest["generator"]["command"] == "poses"
    # the estimated camera images the scene where the true one does, to ~a pixel
    grid = np.stack(np.meshgrid(np.linspace(-2, 2, 5), np.linspace(-2, 2, 5)), -1).reshape(-1, 2)
    pts = ds.frame.to_body(np.c_[grid, np.zeros(len(grid))])
    for i, row in enumerate(r["images"]):
        est, true = new.load_camera(i), new.load_camera(i, true=True)
        assert np.array_equal(true.R, ds.load_camera(i).R)
        assert np.max(np.linalg.norm(est.project(pts) - true.project(pts), axis=1)) < 3.0
        # the report's errors are those of the written cameras
        assert rotation_angle_deg(est.R, true.R) == pytest.approx(row["rotation_error_deg"], abs=1e-9)
        assert np.linalg.norm(est.center - true.center) == pytest.approx(row["centre_error_m"], abs=1e-9)
        assert "vs_true" not in row        # no pointing bias: the cameras it replaced are the truth


def test_a_telephoto_rig_registers_although_colmap_calls_its_focal_length_bogus(tmp_path, monkeypatch):
    """f / size = 67 (the seed's orbital ring: 1713), past COLMAP's bound of 10 on focal length /
    image size: with the bound widened every view registers; with COLMAP's own no reconstruction
    starts (measured: "could not start a reconstruction" on 26 verified pairs)."""
    import lunar_satnerf.poses as poses

    _pycolmap().logging.minloglevel = 2
    tele = _simulate(tmp_path / "tele", views__distance_m=200.0, views__focal_px=12800.0)
    cams = [load_dataset(tele).load_camera(i) for i in range(8)]
    assert poses.focal_length_ratio_bound(cams) == pytest.approx(2 * 12800.0 / 192)
    r = estimate_poses(tele, tmp_path / "tele_colmap", threads=1).report
    # 0.11 deg measured; the centres are fixed only along the image plane at this near-affine
    # geometry (21.6 GSD along the line of sight)
    assert (r["registered"], r["total"]) == (8, 8) and r["max_rotation_error_deg"] < 0.3, r
    assert r["mean_reprojection_px"] < 0.5 and r["mapper"] == "incremental"     # 0.86 deg: not affine
    assert poses.field_of_view_deg(cams[0]) == pytest.approx(np.degrees(2 * np.arctan(96 / 12800.0)))
    # the affine start (what auto picks for orbital frame cameras) does as well here: 0.12 deg
    a = estimate_poses(tele, tmp_path / "tele_affine", threads=1, mapper="affine").report
    assert (a["registered"], a["mapper"]) == (8, "affine") and a["max_rotation_error_deg"] < 0.3, a
    assert a["mean_reprojection_px"] < 0.5 and a["matching"]["points"] > 100
    assert poses.resolve_mapper("auto", cams) == "incremental"
    monkeypatch.setattr(poses, "AFFINE_FOV_DEG", 1.0)
    assert poses.resolve_mapper("auto", cams) == "affine"
    with pytest.raises(PoseError, match="mapper must be"):
        estimate_poses(tele, tmp_path / "x", mapper="global")
    monkeypatch.setattr(poses, "focal_length_ratio_bound", lambda cams: 10.0)
    with pytest.raises(PoseError, match="could not start a reconstruction"):
        estimate_poses(tele, tmp_path / "tele_colmap10", threads=1, mapper="incremental")


def test_the_cli_reports_per_image_and_refuses_an_existing_output(hemisphere, estimated, tmp_path, capsys):
    from cli.main import main

    out = tmp_path / "again"
    assert main(["poses", str(hemisphere), "--out", str(out), "--threads", "1", "--json", "-q"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["registered"] == 8 and len(report["images"]) == 8 and report["out"] == str(out)
    assert main(["poses", str(hemisphere), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err and err.count("\n") == 1
    assert main(["poses", str(hemisphere), "--out", str(out), "--threads", "1", "--overwrite", "-q"]) == 0
    text = capsys.readouterr().out
    assert "registered 8 of 8 images" in text and "view_007" in text


def _with_images(src, dst, keep=None, fill=None):
    """A copy of dataset ``src`` keeping images ``keep`` (indices), their pixels set to ``fill``."""
    from lunar_satnerf.imageio import read_image, write_image

    shutil.copytree(src, dst)
    manifest = json.loads((dst / "scene.json").read_text())
    if keep is not None:
        manifest["images"] = [manifest["images"][i] for i in keep]
    if fill is not None:
        for entry in manifest["images"]:
            img = read_image(dst / entry["image"])
            write_image(dst / entry["image"], np.full_like(img, fill))
    (dst / "scene.json").write_text(json.dumps(manifest))
    return dst


def test_too_few_images(hemisphere, tmp_path):
    ds = _with_images(hemisphere, tmp_path / "two", keep=[0, 1])
    with pytest.raises(PoseError, match="has 2 images; pose estimation needs at least 3"):
        estimate_poses(ds, tmp_path / "out", threads=1)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_no_matches_names_the_likely_causes(hemisphere, tmp_path, capsys):
    from cli.main import main

    ds = _with_images(hemisphere, tmp_path / "flat", fill=0.1)
    with pytest.raises(PoseError, match=r"no image pair of flat matched: .*texture too low .*\[0, 0, 0, 0, 0, 0, 0, 0\]"):
        estimate_poses(ds, tmp_path / "out", threads=1)
    assert main(["poses", str(ds), "--out", str(tmp_path / "out"), "--threads", "1", "-q"]) == 2
    assert "sun directions are too different" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_a_reconstruction_in_pieces_is_an_error(hemisphere, tmp_path):
    """Two groups of views of different terrain (another seed) share no point: two pieces."""
    other = _simulate(tmp_path / "other", seed=11)
    ds = _with_images(hemisphere, tmp_path / "mixed", keep=[0, 1, 2, 3])
    manifest = json.loads((ds / "scene.json").read_text())
    extra = json.loads((other / "scene.json").read_text())["images"][:4]
    for entry in extra:
        for key in ("image", "camera"):
            name = entry[key].replace("view_", "other_")
            shutil.copy2(other / entry[key], ds / name)
            entry[key] = name
        entry["name"] = entry["name"].replace("view_", "other_")
        entry.pop("shadow_mask", None)
    manifest["images"] += extra
    (ds / "scene.json").write_text(json.dumps(manifest))
    with pytest.raises(PoseError, match=r"split into 2 pieces of \[4, 4\] images"):
        estimate_poses(ds, tmp_path / "out", threads=1)


def test_non_pinhole_cameras_and_a_missing_pycolmap(tmp_path, monkeypatch):
    from lunar_satnerf.scene import simulate

    ds = simulate("large", tmp_path / "large", views=3, size=16, effects="", altimetry__enabled=False,
                  output__quicklook=False)
    with pytest.raises(PoseError, match="has a pushbroom camera; COLMAP estimates frame"):
        estimate_poses(ds, tmp_path / "out")
    small = simulate("small", tmp_path / "small", views=3, size=16, effects="", altimetry__enabled=False,
                     output__quicklook=False)
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    with pytest.raises(PoseError, match=r"needs pycolmap: pip install 'lunar-satnerf\[poses\]'"):
        estimate_poses(small, tmp_path / "out")
    with pytest.raises(PoseError, match="unknown pose method 'orb'"):
        estimate_poses(small, tmp_path / "out", method="orb")


def test_umeyama_agrees_with_colmaps_sim3d_and_refuses_a_line():
    pycolmap = _pycolmap()
    rng = np.random.default_rng(5)
    src = rng.normal(size=(12, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = 3.7 * src @ q.T + [1e5, -2e5, 6e5] + rng.normal(0.0, 1e-3, (12, 3))
    s, rot, t = umeyama(src, dst)
    sim = pycolmap.estimate_sim3d(src, dst)
    np.testing.assert_allclose(s, sim.scale, rtol=1e-9)
    np.testing.assert_allclose(rot, sim.rotation.matrix(), atol=1e-9)
    np.testing.assert_allclose(t, sim.translation, atol=1e-6)
    np.testing.assert_allclose(s, 3.7, rtol=1e-3)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(PoseError, match="on one line"):
        umeyama(line, line)
    with pytest.raises(PoseError, match=">= 3 pairs"):
        umeyama(src[:2], dst[:2])


def test_rotation_angle_is_accurate_for_tiny_angles():
    from cameras.rotations import axis_angle_to_matrix

    for angle in (1e-9, 1e-5, 0.05, 2.0):
        r = axis_angle_to_matrix(np.radians(angle) * np.array([0.6, 0.0, 0.8]))
        assert rotation_angle_deg(r, np.eye(3)) == pytest.approx(angle, rel=1e-6)


def test_pycolmap_is_loaded_so_that_libz_keeps_its_own_symbols():
    """pycolmap's wheel exports zlib-ng's deflate symbols: loaded first, it captures the system
    libz's internal calls and OpenImageIO's next compressed write aborts. load_pycolmap() must
    leave libz bound to itself (the dynamic linker's binding log shows which)."""
    import os
    import subprocess

    _pycolmap()

    def captured(code: str) -> bool:
        env = dict(os.environ, LD_DEBUG="bindings")
        err = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stderr
        return any("libz.so" in line.split(" to ")[0] and "pycolmap" in line.split(" to ")[-1]
                   for line in err.splitlines() if "binding file" in line and " to " in line)

    assert captured("import pycolmap")                      # the hazard is real
    assert not captured("from lunar_satnerf.poses import load_pycolmap; load_pycolmap()")
