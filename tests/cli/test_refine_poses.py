"""lunar-dem refine-poses and build --refine-poses through the CLI: outputs, chaining, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cameras import load_camera
from cli.main import main
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.refine import REPORT_NAME, truth_errors

from tests.cli.conftest import fail_one_line as _fail

#: a short run of the surface model (the CLI's promises, not the accuracy: see test_refine)
FAST = ["--model", "surface", "--quality", "draft", "--iters", "6", "-q"]


@pytest.fixture(scope="module")
def biased_ds(tmp_path_factory):
    """3 views of 24 px of the ``small`` preset with the simulator's pointing bias (and ``true_camera``)."""
    from lunar_satnerf.scene import simulate

    return simulate("small", tmp_path_factory.mktemp("biased") / "ds", views=3, size=24, seed=3,
                    effects="cast_shadows,pointing_bias", output__quicklook=False)


def test_refine_poses_writes_a_dataset_whose_cameras_give_the_reported_errors(biased_ds, tmp_path, capsys):
    tiny_ds = biased_ds
    out = tmp_path / "refined"
    assert main(["refine-poses", str(tiny_ds), "--out", str(out), *FAST, "--register-iters", "3",
                 "--observability-rays", "16", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    report = json.loads((out / REPORT_NAME).read_text())
    assert printed["images"] == report["images"]
    refined, given = load_dataset(out), load_dataset(tiny_ds)
    assert [r.name for r in refined.images] == [r.name for r in given.images]
    mid = float(np.mean(given.altitude_range))
    assert all(r.true_camera is not None for r in given.images)
    for i, e in enumerate(report["images"]):
        assert refined.images[i].camera == out.resolve() / "cameras" / f"{e['name']}_refined.json"
        assert refined.images[i].image == given.images[i].image
        cam = load_camera(refined.images[i].camera)
        again = truth_errors(cam, given.load_camera(i, true=True), mid)
        assert again == pytest.approx(e["truth_error_after_px"], rel=1e-9, abs=1e-12)
        assert e["truth_error_before_px"]["median"] > 0.5  # the simulator's bias was there
    # taken: refused (one line, exit 2) and the earlier output is kept
    before = (out / REPORT_NAME).read_bytes()
    err = _fail(capsys, ["refine-poses", str(tiny_ds), "--out", str(out), *FAST])
    assert "exists" in err and "--overwrite" in err
    assert (out / REPORT_NAME).read_bytes() == before


@pytest.mark.parametrize("flags, message", [
    (["--datum", "image:nope"], "no such image"),
    (["--pointing-sigma-px", "-1"], "pointing_sigma_px"),
    (["--fix", "nope"], "--fix 'nope'"),
    (["--passes", "0"], "passes"),
])
def test_refine_poses_bad_options_exit_2_writing_nothing(tiny_ds, tmp_path, capsys, flags, message):
    out = tmp_path / "r"
    err = _fail(capsys, ["refine-poses", str(tiny_ds), "--out", str(out), *FAST, *flags])
    assert message in err, err
    assert not out.exists()


def test_build_refine_poses_trains_on_the_refined_dataset(tiny_ds, tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["build", str(tiny_ds), "--out", str(out), *FAST, "--refine-poses", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    ref = out / "refined"
    assert (ref / "scene.json").is_file() and (ref / REPORT_NAME).is_file()
    assert load_dataset(ref).images[0].camera.parent == ref.resolve() / "cameras"
    assert Path(report["inputs"]["trained_on"]).resolve() == ref.resolve()
    assert Path(report["refine_poses"]["dataset"]).resolve() == ref.resolve()
    assert "refine_poses" in report["timings"]
    assert len(report["refine_poses"]["images"]) == len(load_dataset(tiny_ds).images)
    runs = report["refine_poses"]["passes"]  # the default: one pass
    assert [r["pass"] for r in runs] == [1] and runs[0]["iters"] == 6


def test_build_refine_options_reach_the_refinement(tiny_ds, tmp_path, capsys):
    out = tmp_path / "b2"
    assert main(["build", str(tiny_ds), "--out", str(out), *FAST, "--refine-poses", "--refine-passes", "2",
                 "--refine-datum", "mean", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["refine_poses"]
    assert [r["pass"] for r in report["passes"]] == [1, 2] and report["datum"]["mode"] == "mean"
    assert json.loads((out / "refined" / REPORT_NAME).read_text())["options"]["passes"] == 2


@pytest.mark.parametrize("flags, message", [(["--refine-passes", "0"], "--refine-passes must be an integer >= 1"),
                                            (["--refine-datum", "medain"], "--refine-datum: option 'datum' must be")])
def test_build_bad_refine_options_exit_2_writing_nothing(tiny_ds, tmp_path, capsys, flags, message):
    out = tmp_path / "b3"
    err = _fail(capsys, ["build", str(tiny_ds), "--out", str(out), *FAST, "--refine-poses", *flags])
    assert message in err, err
    assert not out.exists()


@pytest.mark.parametrize("given, anchors", [([], ("lola",)), (["--anchors", "none"], ()),
                                            (["--anchors", "tiepoints"], ("tiepoints",)),
                                            (["--anchors", "lola", "--anchors", "tiepoints"], ("lola", "tiepoints"))])
def test_refine_poses_flags_keep_the_library_defaults(given, anchors):
    # a tuple option's flag once defaulted to the empty list: the CLI refined without the LOLA
    # anchors RefineOptions() uses, so `refine-poses` and `build --refine-poses` disagreed
    from cli.main import build_parser
    from cli.options import options_from_args
    from lunar_satnerf.pointing import PoseOptions
    from lunar_satnerf.refine import RefineOptions

    args = build_parser().parse_args(["refine-poses", "ds", "--out", "o", *given])
    assert options_from_args(args, RefineOptions) == RefineOptions(anchors=anchors)
    assert options_from_args(args, PoseOptions) == PoseOptions()


def test_refine_poses_none_goes_alone(capsys):
    assert main(["refine-poses", "ds", "--out", "o", "--anchors", "none", "--anchors", "lola"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--anchors none clears the list and goes alone" in err
