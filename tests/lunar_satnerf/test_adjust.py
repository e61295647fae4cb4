"""Dataset-level bundle adjustment (lunar_satnerf.adjust) and ``build --bundle-adjust``."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from cameras.losses import LOSSES as BUNDLE_LOSSES
from lunar_satnerf.adjust import LOSSES, AdjustOptions, AdjustResult, adjust_dataset
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import AdjustmentError, DatasetError, OutputError, SatNerfError
from tests.cli.test_bundle_adjust import make_dataset


def _snapshot(root: Path) -> dict:
    """Every file (and folder) under ``root``: relative path -> sha256 (None for folders)."""
    return {p.relative_to(root).as_posix(): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def _hidden(root: Path) -> list:
    """Hidden leftovers (temporaries); the output folder's ``.lunar-dem`` marker is a product."""
    return [p for p in root.rglob(".*") if p.name != ".lunar-dem"]


def test_a_failed_write_leaves_nothing_then_the_adjusted_dataset_loads(tmp_path, monkeypatch):
    ds_dir = make_dataset(tmp_path / "ds", n=3, bias_px=12.0)
    before = _snapshot(ds_dir)
    out, cams = tmp_path / "ba", tmp_path / "elsewhere" / "cams"
    opts = AdjustOptions(max_features=300, fix=("v0",))

    # a failure after the cameras are staged (here: the manifest cannot be written) leaves
    # no camera, no report folder and no temporary file behind (and the progress bar closes)
    import lunar_satnerf.dataset as dataset_mod

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dataset_mod, "write_manifest", full_disk)
    with pytest.raises(OSError, match="No space"):
        adjust_dataset(ds_dir, out, opts, cameras_dir=cams, write_manifest=True, progress=True)
    monkeypatch.undo()
    assert not out.exists() and not (tmp_path / "elsewhere").exists()
    assert _hidden(tmp_path) == []
    assert _snapshot(ds_dir) == before

    res = adjust_dataset(ds_dir, out, opts, cameras_dir=cams, write_manifest=True)
    assert isinstance(res, AdjustResult)
    # the input dataset folder is byte-for-byte as it was
    assert _snapshot(ds_dir) == before
    assert _hidden(tmp_path) == []
    rep = res.report
    assert rep["converged"] is True
    assert rep["rms_before_px"] > 2.0 and rep["rms_after_px"] < 0.5, (rep["rms_before_px"], rep["rms_after_px"])
    assert rep["n_inliers"] > 0.95 * rep["n_observations"] > 150
    assert rep["n_height_anchors"] > 10
    assert json.loads((out / "bundle_report.json").read_text()) == rep
    assert [p.name for p in sorted(out.glob("residuals_*.png"))] == ["residuals_v0.png", "residuals_v1.png",
                                                                     "residuals_v2.png"]

    # the fixed image keeps its camera; the others are written into cameras_dir
    assert [im["status"] for im in rep["images"]] == ["fixed", "adjusted", "adjusted"]
    assert res.camera_paths[0] is None
    assert res.camera_paths[1:] == [cams.resolve() / "v1_ba.json", cams.resolve() / "v2_ba.json"]
    assert sorted(p.name for p in cams.iterdir()) == ["v1_ba.json", "v2_ba.json"]

    # the manifest is a valid dataset from out_dir, with the corrected cameras
    assert res.dataset_dir == out.resolve() and res.out_dir == out.resolve()
    adj = load_dataset(res.dataset_dir)
    orig = load_dataset(ds_dir)
    assert adj.root == out.resolve()
    assert adj.images[0].camera == orig.images[0].camera
    assert [r.camera for r in adj.images[1:]] == res.camera_paths[1:]
    for a, o in zip(adj.images, orig.images):
        assert a.image == o.image and a.true_camera == o.true_camera and a.name == o.name
        assert np.array_equal(a.sun_direction, o.sun_direction)
    assert adj.altimetry == orig.altimetry and adj.altimetry[0].is_absolute()
    raw = json.loads((out / "scene.json").read_text())
    for entry in raw["images"]:
        for key in ("image", "camera", "true_camera"):
            assert Path(entry[key]).is_absolute(), (key, entry[key])
    # the loaded corrected cameras are the result's cameras, and they moved the projections
    pts = adj.frame.to_body(np.array([[0.0, 0.0, 0.0], [500.0, -300.0, 10.0], [-800.0, 600.0, -5.0]]))
    for i in (1, 2):
        cam = adj.load_camera(i)
        np.testing.assert_allclose(cam.project(pts), res.cameras[i].project(pts), atol=1e-9)
        assert np.max(np.abs(cam.project(pts) - orig.load_camera(i).project(pts))) > 1.0
    np.testing.assert_allclose(adj.load_camera(0).project(pts), orig.load_camera(0).project(pts), atol=0)

    # a rerun refuses to replace the report folder
    with pytest.raises(OutputError, match="--overwrite"):
        adjust_dataset(adj, out, opts, cameras_dir=cams, write_manifest=True)


def test_build_with_bundle_adjust_trains_on_the_corrected_cameras(tmp_path, tiny):
    from lunar_satnerf.pipeline import build

    ds = make_dataset(tmp_path / "ds", n=2, bias_px=10.0)
    before = _snapshot(ds)
    out = tmp_path / "build"
    report = build(ds, out, bundle_adjust=True, model="snerf", iters=2, quality="draft", progress=False,
                   posting_m=250.0, overrides=dict(tiny))
    assert _snapshot(ds) == before  # build never writes into its input dataset
    ba = report["bundle_adjust"]
    assert ba["rms_before_px"] > 1.0 and ba["rms_after_px"] < 0.5, (ba["rms_before_px"], ba["rms_after_px"])
    assert "bundle_adjust" in report["timings"] and report["timings"]["bundle_adjust"] > 0, report["timings"]
    trained_on = Path(report["inputs"]["trained_on"])
    assert trained_on == (out / "bundle_adjust").resolve()
    adj = load_dataset(trained_on)
    assert all(r.camera.parent == trained_on / "cameras" for r in adj.images)
    assert (out / "dem.tif").is_file() and json.loads((out / "report.json").read_text())["bundle_adjust"] == ba
    # on resume the adjusted folder exists: it is reused as it is, not adjusted again
    stamp = {p: p.stat().st_mtime_ns for p in trained_on.rglob("*")}
    again = build(ds, out, bundle_adjust=True, resume=True, iters=4, progress=False, posting_m=250.0)
    assert Path(again["inputs"]["trained_on"]) == trained_on and again["bundle_adjust"] == ba
    assert again["training"]["iters"] == 4
    assert {p: p.stat().st_mtime_ns for p in trained_on.rglob("*")} == stamp


@pytest.mark.parametrize("change, message", [
    ({"max_features": 0}, "--max-features must be > 0, got 0"),
    ({"max_features": 2.5}, "--max-features must be an integer > 0, got 2.5"),
    ({"ratio": 0.0}, r"--ratio must be in \(0, 1\], got 0.0"),
    ({"ratio": 1.5}, r"--ratio must be in \(0, 1\], got 1.5"),
    ({"search_px": float("nan")}, "--search-px must be a finite number > 0, got nan"),
    ({"loss_scale_px": -1.0}, "--loss-scale-px must be > 0, got -1.0"),
    ({"anchor_radius_m": 0.0}, "--anchor-radius-m must be > 0, got 0.0"),
    ({"position_sigma_m": float("inf")}, "--position-sigma-m must be a finite number > 0, got inf"),
    ({"pointing_sigma_urad": -3.0}, "--pointing-sigma-urad must be > 0, got -3.0"),
    ({"loss": "tukey"}, "--loss must be one of .*cauchy.*, got 'tukey'"),
    ({"suffix": ""}, "--suffix must be a non-empty file-name suffix"),
    ({"suffix": "a/b"}, "without a path separator, got 'a/b'"),
])
def test_bad_options_raise_naming_the_flag(change, message):
    with pytest.raises(AdjustmentError, match=message) as exc:
        AdjustOptions(**change)
    assert isinstance(exc.value, SatNerfError)


def test_cli_flags_map_one_to_one_onto_the_options():
    from cli.bundle_adjust import options_from_args
    from cli.main import build_parser

    args = build_parser().parse_args(["bundle-adjust", "DS"])
    assert options_from_args(args) == AdjustOptions()
    args = build_parser().parse_args(["bundle-adjust", "DS", "--no-correlation", "--no-altimetry", "--fix", "a",
                                      "--fix", "b", "--drift", "--loss", "huber", "--anchor-radius-m", "7"])
    opts = options_from_args(args)
    assert (opts.guided, opts.use_altimetry, opts.fix, opts.drift, opts.loss, opts.anchor_radius_m) == (
        False, False, ("a", "b"), True, "huber", 7.0)


def _bundle_adjust_parser():
    from cli.bundle_adjust import add_parser

    return add_parser(argparse.ArgumentParser().add_subparsers(), "bundle-adjust")


def test_every_cli_default_and_help_is_the_library_s(monkeypatch):
    """The flags are generated from AdjustOptions: a default or help typed again in the CLI would differ."""
    monkeypatch.setenv("COLUMNS", "2000")  # help lines unwrapped, so each doc stands whole
    p = _bundle_adjust_parser()
    helptext = " ".join(p.format_help().split())
    for f in dataclasses.fields(AdjustOptions):
        default = p.get_default(f.name)
        assert (tuple(default) if isinstance(f.default, tuple) else default) == f.default, f.name
        assert " ".join(f.metadata["doc"].split()) in helptext, f.name
    assert "{" + ",".join(LOSSES) + "}" in helptext
    assert set(LOSSES) == set(BUNDLE_LOSSES)


def test_bad_input_raises_before_anything_is_written(tmp_path):
    ds = make_dataset(tmp_path / "ds", n=2, altimetry=False)
    with pytest.raises(DatasetError, match="does not exist"):
        adjust_dataset(tmp_path / "missing")
    with pytest.raises(AdjustmentError, match="no such image"):
        adjust_dataset(ds, options=AdjustOptions(fix=("nope",)))
    (tmp_path / "taken").mkdir()
    with pytest.raises(OutputError, match="exists; pass --overwrite"):
        adjust_dataset(ds, tmp_path / "taken")
    (ds / "cameras" / "v1_ba.json").write_text("{}")
    with pytest.raises(OutputError, match="v1_ba.json exists"):
        adjust_dataset(ds, tmp_path / "out")
    (ds / "cameras" / "v1_ba.json").unlink()
    # suffix "x" turns v0.json into v0x.json, which is image v1's camera: refused
    (ds / "cameras" / "v0x.json").write_bytes((ds / "cameras" / "v1.json").read_bytes())
    m = json.loads((ds / "scene.json").read_text())
    m["images"][1]["camera"] = "cameras/v0x.json"
    (ds / "scene.json").write_text(json.dumps(m))
    before = _snapshot(ds)
    with pytest.raises(AdjustmentError, match="replace the original"):
        adjust_dataset(ds, tmp_path / "out", AdjustOptions(suffix="x"))
    assert _snapshot(ds) == before
    assert not (tmp_path / "out").exists() and not (ds / "bundle_adjust").exists()


def test_two_images_sharing_a_camera_file(tmp_path):
    ds_dir = make_dataset(tmp_path / "ds", n=2, altimetry=False)
    m = json.loads((ds_dir / "scene.json").read_text())
    m["images"][1]["camera"] = m["images"][0]["camera"]
    (ds_dir / "scene.json").write_text(json.dumps(m))
    ds = load_dataset(ds_dir)
    # beside the originals both corrected cameras would be cameras/v0_ba.json: refused
    with pytest.raises(AdjustmentError, match="would both write"):
        adjust_dataset(ds, tmp_path / "out")
    # in a cameras folder they are told apart by the image name
    r = adjust_dataset(ds, tmp_path / "out", AdjustOptions(max_features=300), cameras_dir=tmp_path / "c")
    assert r.camera_paths == [tmp_path / "c" / "v0_v0_ba.json", tmp_path / "c" / "v1_v0_ba.json"]
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["v0_v0_ba.json", "v1_v0_ba.json"]
