"""Pose refinement of a dataset (lunar_satnerf.refine): the issue's hard cases, the LOLA datum, outputs."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cameras import load_camera
from dem import DEM
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import OutputError
from lunar_satnerf.pointing import PoseOptions, build_corrections
from lunar_satnerf.rays import SceneNormalization
from lunar_satnerf.refine import (REPORT_NAME, RefineError, RefineOptions, datum_shifted_cameras, lola_alignment,
                                  refine_poses, register_views, truth_errors)
from lunar_satnerf.train import train_field
from tests.lunar_satnerf.posescenes import biased_dataset, shift_cameras, simulated

#: what a camera error "recovered" means in these tiny scenes (32-48 px images), pixels
RECOVERED_PX = 0.5
#: a held-out view registered to a field of four 40 px views trained 300 steps: from about 4 px to
#: under this (measured: 0.72 px under a Sun 90 deg away, 1.54 px with 45 % of the view in cast
#: shadow; the field, not the registration, limits it at this size: docs/benchmarks/poses.md has the
#: full-size scenes)
REGISTERED_PX, DARK_REGISTERED_PX = 1.0, 2.0


def _errors(ds, cameras):
    mid = float(np.mean(ds.altitude_range))
    return [truth_errors(c, ds.load_camera(i, true=True), mid)["median"] for i, c in enumerate(cameras)]


# ---- the absolute datum: LOLA ---------------------------------------------------------------


def _shifted_truth_dem(ds, shift_enu):
    """The simulator's truth DEM displaced by ``shift_enu`` (local east, north, up metres): the
    DEM a block of cameras translated by that vector gives."""
    from dem import read_dem

    truth = read_dem(ds.truth["dem"])
    glon, glat = truth.grid.lonlat()
    frame = ds.frame
    enu = frame.lonlat_to_local(glon.ravel(), glat.ravel(), np.zeros(glon.size)) - [shift_enu[0], shift_enu[1], 0]
    lon, lat, _ = frame.local_to_lonlat(enu)
    return DEM((truth.sample(lon, lat) + shift_enu[2]).reshape(glon.shape), truth.grid)


def test_only_lola_fixes_a_pure_datum_shift(tmp_path):
    """Every camera moved by the same ~2 GSD: the images agree with one another, so no
    photometric term can see it; the DEM they give is the truth displaced by the same vector,
    and the 3-D alignment against the LOLA shots finds it and moves the cameras back. The shots
    are exact (no track geolocation or radial errors, no noise returns): with LOLA's ~10 m track
    errors the alignment is only as good as the shots, which is the hold-out test's subject."""
    path = simulated(tmp_path / "ds", "pushbroom", size=32, views=3, effects="", altimetry=True,
                     altimetry__geolocation_m=0.0, altimetry__radial_error_m=0.0, altimetry__outlier_rate=0.0)
    ds = load_dataset(path)
    shift_enu = np.array([1.6, -1.0, 0.5]) * ds.gsd_m
    shift_cameras(path, ds.frame.dirs_to_body(shift_enu))
    ds = load_dataset(path)
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    before = _errors(ds, cams)
    assert min(before) > 1.0  # pixels: a real datum error
    norm = SceneNormalization.from_dataset(ds)
    corr = build_corrections(ds, cams, PoseOptions(), norm, ds.split_indices("train"))
    field = SimpleNamespace(extract_dem=lambda: _shifted_truth_dem(ds, shift_enu), corrections=corr,
                            normalization=norm)
    alignment = lola_alignment(field, ds)
    assert alignment.converged and alignment.horizontal_observable
    np.testing.assert_allclose(alignment.shift, shift_enu, atol=0.05 * ds.gsd_m)
    fixed = datum_shifted_cameras(field, cams, alignment.frame.rotation.T @ alignment.shift)
    assert max(_errors(ds, fixed)) < 0.1
    assert _errors(ds, datum_shifted_cameras(field, cams, None)) == pytest.approx(before, abs=1e-9)


def test_lola_moves_image_space_cameras_too(tmp_path):
    """An RPC block: the datum shift becomes the image offset of the scene centre."""
    path = simulated(tmp_path / "rpc", "rpc", effects="", size=24)
    ds = load_dataset(path)
    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    norm = SceneNormalization.from_dataset(ds)
    corr = build_corrections(ds, cams, PoseOptions(), norm, ds.split_indices("train"))
    field = SimpleNamespace(corrections=corr, normalization=norm)
    s = ds.frame.dirs_to_body(np.array([3 * ds.gsd_m, 0.0, 0.0]))
    moved = datum_shifted_cameras(field, cams, s)
    centre = norm.frame.to_body(norm.centre)
    for cam, new in zip(cams, moved):
        assert new.kind == "rpc"
        np.testing.assert_allclose(new.project(centre), cam.project(centre + s), atol=1e-6)


# ---- registration to a field: suns, shadows --------------------------------------------------


def _shadow_fraction(tmp_path, **kw) -> float:
    """Share of the last view's pixels in cast shadow (the image with and without shadows)."""
    from lunar_satnerf.imageio import read_image

    a = load_dataset(biased_dataset(tmp_path / "lit", shadows=False, **kw))
    b = load_dataset(biased_dataset(tmp_path / "dark", shadows=True, **kw))
    i = len(a.images) - 1
    return float(np.mean(np.abs(read_image(a.images[i].image) - read_image(b.images[i].image)) > 1e-6))


def _held_out(root, relief: float, elevation: float):
    """4 training views under suns from azimuth 100-150 deg (their cameras true and held), and two
    held-out views about 4 px off: one under a Sun 90 deg in azimuth from all the others, one under
    a Sun ``elevation`` deg high. The field is trained on the training views only."""
    kw = dict(size=40, views=4, test_views=2, relief=relief, sun_azimuth=[100, 117, 133, 150, 240, 120],
              sun_elevation=[40, 35, 45, 38, 40, elevation])
    ds = biased_dataset(root / "ds", bias_px={4: (3.0, -2.5), 5: (-2.5, -3.0)}, lola=True, **kw)
    field = train_field(ds, "surface", iters=300, batch_rays=512,
                        poses=PoseOptions(fix=("view00", "view01", "view02", "view03")))
    return ds, field, _shadow_fraction(root, **kw)


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    return _held_out(tmp_path_factory.mktemp("held"), 12.0, 40.0)


@pytest.fixture(scope="module")
def held_out_dark(tmp_path_factory):
    """The held-out view under a 2 deg Sun over 40 m of relief on 100 m: about 40 % cast shadow."""
    return _held_out(tmp_path_factory.mktemp("dark"), 40.0, 2.0)


@pytest.mark.slow
def test_a_view_under_a_sun_90_degrees_away_registers(held_out):
    ds_path, field, _ = held_out
    ds = load_dataset(ds_path)
    before = _errors(ds, [ds.load_camera(i) for i in range(len(ds.images))])
    mse = register_views(field, ds, [4], 300)
    assert set(mse) == {4}
    cams = [field.corrections.corrected_camera(i, ds.load_camera(i)) for i in range(len(ds.images))]
    err = _errors(ds, cams)
    assert before[4] > 3.0 and err[4] < REGISTERED_PX, (before[4], err[4])
    assert max(err[:4]) < 1e-6  # the training views (true cameras, corrections held) are untouched


@pytest.mark.slow
def test_a_view_whose_scene_is_40_percent_shadow_registers(held_out_dark):
    ds_path, field, shadow = held_out_dark
    assert 0.35 < shadow < 0.5, shadow
    ds = load_dataset(ds_path)
    before = _errors(ds, [ds.load_camera(i) for i in range(len(ds.images))])[5]
    register_views(field, ds, [5], 300)
    after = _errors(ds, [field.corrections.corrected_camera(5, ds.load_camera(5))] * 6)[5]
    assert before > 3.0 and after < DARK_REGISTERED_PX, (before, after)


# ---- joint refinement ---------------------------------------------------------------------


@pytest.mark.slow
def test_one_biased_camera_is_corrected_and_the_others_stay(tmp_path):
    """5 px on one camera, none on the others, LOLA shots of the terrain: the joint refinement
    (the default, the LOLA datum: the shots hold the field, the cameras follow it; the ``median``
    datum does it too, where the ``mean`` datum moved the true cameras by a quarter of the bias
    each: after three passes they were 0.3-1.8 px off and the biased one 2.4) brings the biased
    camera back and leaves the true ones true, to RECOVERED_PX against the truth. (With the surface
    model's footprint margin of a build, 0.5, the biased camera stays at 2.2 px: the refinement
    trains on the bounds only, REFINE_FOOTPRINT_MARGIN.)"""
    ds_path = biased_dataset(tmp_path / "ds", size=48, views=4, bias_px={3: (4.0, -3.0)},
                             sun_azimuth=[90, 150, 210, 270], lola=True)
    r = refine_poses(ds_path, tmp_path / "out", RefineOptions(register_iters=0, observability_rays=64),
                     iters=400, overrides={"batch_rays": 512})
    ds = load_dataset(ds_path)
    before = _errors(ds, [ds.load_camera(i) for i in range(4)])
    after = _errors(ds, r.cameras)
    assert before[3] == pytest.approx(5.0, rel=0.05) and max(before[:3]) < 1e-6
    assert r.report["datum"]["mode"] == "lola"
    assert max(after) < RECOVERED_PX, after
    assert r.report["images"][3]["status"] == "refined"


@pytest.mark.slow
def test_a_single_view_of_a_flat_area_is_held_by_the_prior(tmp_path):
    """One view of flat, textured ground, 12 px off: nothing but the prior says where it points.
    Even with no datum (the correction free to follow the field), the Laplace fusion returns it
    to the prior's mean, and the report says unobservable."""
    from tests.cli.test_bundle_adjust import make_dataset

    ds_path = make_dataset(tmp_path / "flat", n=1, bias_px=12.0, altimetry=True)
    r = refine_poses(ds_path, tmp_path / "out", RefineOptions(register_iters=0, observability_rays=64),
                     PoseOptions(datum="none", pose_start=0.0, pose_warmup=0.0), iters=30,
                     overrides={"batch_rays": 512})
    e = r.report["images"][0]
    assert e["status"] == "unobservable" and e["shared_fraction"] == 0.0
    assert e["posterior_sigma_px"] == pytest.approx(e["prior_sigma_px"])
    assert max(abs(v) for v in e["learned_px"].values()) > 1e-3  # training did move it ...
    assert max(abs(v) for v in e["correction_px"].values()) == 0.0  # ... the prior holds it
    # the refined camera is the given one, up to the LOLA datum shift (a fraction of the 3.4 m GSD)
    assert e["truth_error_after_px"]["median"] == pytest.approx(e["truth_error_before_px"]["median"], abs=0.5)


@pytest.mark.slow
def test_jitter_is_not_absorbed_and_the_residual_is_reported(tmp_path):
    """A pushbroom whose attitude jitters (sinusoids of 1.5 px the constant correction cannot
    follow) and is delivered without it: the refined correction stays below the jitter, the error
    against the truth does not grow by more than half a pixel, and the report carries the
    residual (the jitter left against the truth, and the photometric RMS)."""
    path = simulated(tmp_path / "jit", "pushbroom", size=32, views=3, effects="attitude_jitter",
                     jitter__amplitude_px=1.5)
    r = refine_poses(path, tmp_path / "out", RefineOptions(register_iters=0, observability_rays=64),
                     iters=150, overrides={"batch_rays": 512})
    for e in r.report["images"]:
        b, a = e["truth_error_before_px"], e["truth_error_after_px"]
        assert b["max"] > 1.0 and a["max"] > 1.0  # the jitter is there, and left there
        assert a["median"] < b["median"] + 0.5, e["name"]
        assert max(abs(v) for v in e["correction_px"].values()) < 1.0, e["correction_px"]
        assert e["photometric_rms"] > 0


# ---- outputs --------------------------------------------------------------------------------


def test_passes_are_refinements_chained_on_the_cameras_before(tmp_path):
    """``passes=2`` gives the cameras of a one-pass refinement run again on the one-pass output
    (same seed, fresh field), and the report has one entry per pass, the last one's error the
    final cameras'; a camera's total correction is its motion from the given camera."""
    ds_path = biased_dataset(tmp_path / "ds", size=24, views=3, bias_px={1: (2.0, 0.0)}, lola=True)
    kw = {"iters": 20, "overrides": {"batch_rays": 256}}
    one = RefineOptions(register_iters=0, observability_rays=32, passes=1)
    first = refine_poses(ds_path, tmp_path / "p1", one, **kw)
    again = refine_poses(tmp_path / "p1", tmp_path / "p1p1", one, **kw)
    both = refine_poses(ds_path, tmp_path / "p2", dataclasses.replace(one, passes=2), **kw)
    ds = load_dataset(ds_path)
    mid = float(np.mean(ds.altitude_range))
    for j in range(len(ds.images)):
        d = truth_errors(both.cameras[j], again.cameras[j], mid)
        assert d["max"] < 1e-9, (j, d)
        moved = truth_errors(both.cameras[j], ds.load_camera(j), mid)
        assert both.report["images"][j]["total_correction_px"] == pytest.approx(moved, rel=1e-9, abs=1e-12)
    runs = both.report["passes"]
    assert [r["pass"] for r in runs] == [1, 2] and len(first.report["passes"]) == 1
    assert runs[0]["truth_error_after_px"] == pytest.approx(first.report["summary"]["truth_error_after_px"])
    assert runs[1]["truth_error_after_px"] == pytest.approx(both.report["summary"]["truth_error_after_px"])
    with pytest.raises(RefineError, match="passes"):
        RefineOptions(passes=0)



def test_refined_dataset_loads_and_reproduces_its_report(tmp_path):
    """The written cameras load with load_camera and give the reported errors; the manifest is a
    dataset like any other; --out rules: refused when taken, replaced with overwrite only."""
    ds_path = biased_dataset(tmp_path / "ds", size=24, views=3, test_views=1, bias_px={1: (2.0, 0.0), 3: (1.0, 1.0)})
    out = tmp_path / "refined"
    r = refine_poses(ds_path, out, RefineOptions(register_iters=20, observability_rays=32), iters=20,
                     overrides={"batch_rays": 256})
    rep = json.loads((out / REPORT_NAME).read_text())
    assert rep == json.loads(json.dumps(r.report))
    refined = load_dataset(out)
    orig = load_dataset(ds_path)
    mid = float(np.mean(orig.altitude_range))
    for i, e in enumerate(rep["images"]):
        cam = load_camera(e["refined_camera"])
        assert refined.images[i].camera == out.resolve() / "cameras" / f"{e['name']}_refined.json"
        again = truth_errors(cam, orig.load_camera(i, true=True), mid)
        assert again == pytest.approx(e["truth_error_after_px"], rel=1e-9, abs=1e-12)
        assert refined.images[i].image == orig.images[i].image
    assert [e["status"] for e in rep["images"]][3] in ("refined", "partly observed")  # the held-out view
    assert "view03" in rep["registered"]
    with pytest.raises(OutputError, match="exists; pass --overwrite"):
        refine_poses(ds_path, out, iters=2)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(OutputError, match="did not write"):
        refine_poses(ds_path, tmp_path / "mine", overwrite=True, iters=2)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
