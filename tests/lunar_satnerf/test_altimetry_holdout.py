"""LOLA shots held out from anchoring: the rule, the manifest key, the one reader every model
uses, and the build report that headlines the held-out shots, never its own anchors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dem.altimetry import AltimetryShots, write_lola_csv
from lunar_satnerf.anchors import altimetry_shots, altimetry_split, holdout_tracks
from lunar_satnerf.dataset import absolute_manifest, load_dataset, write_manifest
from lunar_satnerf.errors import ConfigError, DatasetError


def _shots(n_tracks: int, per_track: int = 6, lon0: float = 3.5, flag_track: int | None = None) -> AltimetryShots:
    """``n_tracks`` tracks one day apart (the 30 s gap rule splits them), heights = 10 x track."""
    lon, lat, h, utc, flag = [], [], [], [], []
    for t in range(n_tracks):
        for k in range(per_track):
            lon.append(lon0 + 1e-4 * t)
            lat.append(26.0 + 1e-4 * k)
            h.append(10.0 * t)
            utc.append(f"2010-01-{t + 1:02d}T00:00:{k:02d}.000000")
            flag.append(1 if t == flag_track else 0)
    return AltimetryShots(lon=np.array(lon), lat=np.array(lat), height_m=np.array(h), utc=np.array(utc),
                          flag=np.array(flag))


def _dataset(tmp_path, tracks=(5, 3), holdout=None):
    root = tmp_path / "ds"
    (root / "altimetry").mkdir(parents=True)
    (root / "images").mkdir()
    (root / "cameras").mkdir()
    (root / "images" / "a.tif").write_bytes(b"0")
    (root / "cameras" / "a.json").write_text("{}")
    names = []
    for i, n in enumerate(tracks):
        write_lola_csv(root / "altimetry" / f"lola{i}.csv", _shots(n, lon0=3.5 + 0.01 * i, flag_track=1 if i else None))
        names.append(f"altimetry/lola{i}.csv")
    m = {"site": {"lon": 3.5, "lat": 26.0}, "altitude_range": [-100.0, 100.0], "gsd_m": 1.0,
         "images": [{"image": "images/a.tif", "camera": "cameras/a.json", "sun_direction": [1.0, 0.0, 0.0]}],
         "altimetry": names}
    if holdout is not None:
        m["altimetry_holdout"] = holdout
    write_manifest(root, m)
    return root


def test_every_kth_track_from_a_seeded_start(tmp_path):
    """Tracks ranked over the files in order (5 then 3 usable tracks: the second file's track 1
    is flagged, not ground); rank r held out when r % k == start; the same seed, the same tracks."""
    ds = load_dataset(_dataset(tmp_path), check_files=False)
    a, b = ds.altimetry
    starts = set()
    for seed in range(12):
        held = holdout_tracks(ds, 3, seed)
        ranks = [r for r, (p, t) in enumerate([(a, t) for t in range(5)] + [(b, 0), (b, 2)])
                 if t in held.get(p, [])]
        assert ranks and len({r % 3 for r in ranks}) == 1 and ranks == list(range(ranks[0], 7, 3))
        starts.add(ranks[0])
        assert holdout_tracks(ds, 3, seed) == held
    assert starts == {0, 1, 2}
    assert holdout_tracks(ds, 0, 0) == {} and holdout_tracks(ds, 1, 0) == {}
    one = load_dataset(_dataset(tmp_path / "one", tracks=(1,)), check_files=False)
    assert holdout_tracks(one, 4, 0) == {}
    # two tracks and k = 4: one of them is always held out (the start is drawn below min(k, tracks))
    two = load_dataset(_dataset(tmp_path / "two", tracks=(2,)), check_files=False)
    assert all(len(sum(holdout_tracks(two, 4, s).values(), [])) == 1 for s in range(8))


def test_the_models_reader_leaves_the_held_out_tracks_out(tmp_path):
    held = {"altimetry/lola0.csv": [1, 3], "altimetry/lola1.csv": [2]}
    ds = load_dataset(_dataset(tmp_path, holdout={"tracks": held, "every": 2, "seed": 0}), check_files=False)
    lon, lat, h = altimetry_shots(ds)                   # what every model anchors on
    hl, _, hh = altimetry_shots(ds, "holdout")
    al, _, ah = altimetry_shots(ds, "all")
    assert lon.size + hl.size == al.size == 6 * 5 + 6 * 2     # the flagged track is never usable
    # heights encode the track: file 0 keeps tracks 0, 2, 4; file 1 keeps track 0
    assert sorted(set(h.tolist())) == [0.0, 20.0, 40.0] and sorted(set(hh.tolist())) == [10.0, 20.0, 30.0]
    parts = altimetry_split(ds)
    assert [int(m.sum()) for _, _, m in parts] == [12, 6]
    with pytest.raises(ConfigError, match="anchor, holdout, all"):
        altimetry_shots(ds, "train")
    # without the key, every usable shot anchors
    plain = load_dataset(_dataset(tmp_path / "plain"), check_files=False)
    assert altimetry_shots(plain)[0].size == al.size and altimetry_shots(plain, "holdout")[0].size == 0


@pytest.mark.parametrize("holdout, match", [
    ({"tracks": {"altimetry/other.csv": [1]}}, "which 'altimetry' does not list"),
    ({"tracks": {"altimetry/lola0.csv": [-1]}}, r"track numbers \(integers >= 0\)"),
    ({"tracks": {"altimetry/lola0.csv": [True]}}, r"track numbers \(integers >= 0\)"),
    ({"tracks": ["altimetry/lola0.csv"]}, "must be an object"),
    ({"every": 4}, "missing key 'tracks'"),
    ({"tracks": {}, "when": 1}, "unknown key 'when'"),
])
def test_a_bad_holdout_key_is_refused(tmp_path, holdout, match):
    with pytest.raises(DatasetError, match=match):
        _dataset(tmp_path, holdout=holdout)


def test_the_split_survives_a_copy_with_absolute_paths(tmp_path):
    held = {"altimetry/lola0.csv": [0, 4]}
    ds = load_dataset(_dataset(tmp_path, holdout={"tracks": held}), check_files=False)
    other = tmp_path / "elsewhere"
    other.mkdir()
    write_manifest(other, absolute_manifest(ds))
    copy = load_dataset(other, check_files=False)
    assert copy.altimetry == ds.altimetry and copy.altimetry_holdout == ds.altimetry_holdout
    for sub in ("anchor", "holdout"):
        np.testing.assert_array_equal(altimetry_shots(copy, sub)[2], altimetry_shots(ds, sub)[2])


def test_site_height_is_refused(tmp_path):
    root = _dataset(tmp_path)
    m = json.loads((root / "scene.json").read_text())
    m["site"]["h"] = 250.0
    (root / "scene.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"'site.h' is 250 m.*remove 'site.h'"):
        load_dataset(root, check_files=False)
    m["site"]["h"] = 0.0
    (root / "scene.json").write_text(json.dumps(m))
    assert load_dataset(root, check_files=False).site == (3.5, 26.0, 0.0)


@pytest.fixture(scope="module")
def lola_build(tmp_path_factory):
    """A tiny surface build of the ``large`` preset with its (realistic) LOLA shots."""
    from lunar_satnerf.pipeline import build
    from lunar_satnerf.scene import simulate

    base = tmp_path_factory.mktemp("holdout")
    ds = simulate("large", base / "ds", views=2, size=24, effects="", seed=2, output__quicklook=False)
    return ds, build(ds, base / "b", iters=5, anchors=("lola",), progress=False, posting_m=40.0), base


def test_the_report_headlines_the_held_out_shots(lola_build):
    from lunar_satnerf.anchors import LOLA_HOLDOUT_EVERY

    ds_dir, rep, base = lola_build
    hold = rep["altimetry_holdout"]
    assert hold["every_kth_track"] == LOLA_HOLDOUT_EVERY and sum(len(v) for v in hold["held_out_tracks"].values())
    head, anchored = rep["altimetry"], rep["altimetry_anchor_shots"]
    assert head["shots"] == "held-out" and head["anchored"] is False and "note" not in head
    assert anchored["shots"] == "anchor" and anchored["anchored"] is True and "not an independent" in anchored["note"]
    # the model anchored on exactly the shots that were not held out
    train = load_dataset(rep["inputs"]["trained_on"])
    assert train.root.name == "training_dataset"
    n_anchor = altimetry_shots(train)[0].size
    assert rep["constraints"]["lola"]["given"] == n_anchor
    assert n_anchor + altimetry_shots(train, "holdout")[0].size == altimetry_shots(load_dataset(ds_dir), "all")[0].size
    assert head["n"] + head["n_excluded"] + head["n_outliers_excluded"] == altimetry_shots(train, "holdout")[0].size
    assert rep["threads"]["torch"] >= 1 and rep["photometry"]["model"]
    # the uncertainty layer is scaled on those held-out shots (or says why it is not)
    cal = rep["uncertainty_calibration"]
    assert cal["n_shots"] <= head["n"] + head["n_excluded"] + head["n_outliers_excluded"]
    assert cal["determined"] or cal["reason"]


def test_without_a_holdout_the_report_says_the_shots_are_anchors(lola_build):
    from lunar_satnerf.pipeline import build

    ds_dir, _, base = lola_build
    rep = build(ds_dir, base / "b0", iters=2, anchors=("lola",), progress=False, posting_m=40.0, lola_holdout=0)
    assert "altimetry_anchor_shots" not in rep and "reason" in rep["altimetry_holdout"]
    assert rep["altimetry"]["shots"] == "all" and rep["altimetry"]["anchored"] is True
    assert "not an independent" in rep["altimetry"]["note"]
    assert rep["inputs"]["trained_on"] == str(ds_dir)
    assert rep["uncertainty_calibration"]["scale"] == 1.0 and "holds out no altimetry" in rep["uncertainty_calibration"]["reason"]
    with pytest.raises(ConfigError, match="--lola-holdout must be an integer >= 0"):
        build(ds_dir, base / "b1", iters=2, lola_holdout=-1)


def test_a_shot_kilometres_off_does_not_wreck_the_check():
    """The report's comparison drops shots that disagree with their neighbours by kilometres
    (and counts them), so one noise return does not turn a 0.1 m RMSE into 100 m."""
    from dem import DEM, MapGrid
    from lunar_satnerf.pipeline import compare_altimetry_shots

    grid = MapGrid.for_site(3.5, 26.0, (-500.0, 500.0, -500.0, 500.0), 10.0)
    dem = DEM(np.full(grid.shape, -1900.0, dtype=np.float32), grid)
    rng = np.random.default_rng(0)
    from cameras import LocalFrame

    enu = np.c_[rng.uniform(-400, 400, (300, 2)), np.zeros(300)]
    lon, lat, _ = LocalFrame(3.5, 26.0).local_to_lonlat(enu)
    h = -1900.0 + rng.normal(0.0, 0.1, 300)
    h[17] += 3000.0
    rep = compare_altimetry_shots(dem, AltimetryShots(lon=lon, lat=lat, height_m=h), "held-out", False)
    assert rep["n_outliers_excluded"] == 1 and rep["n"] == 299
    assert rep["rmse"] < 0.2 and rep["shots"] == "held-out"


def test_resume_keeps_the_tracks_the_checkpoint_was_anchored_without(lola_build):
    """A --resume with another --seed would draw other tracks: the first run's are kept."""
    from lunar_satnerf.pipeline import build

    ds_dir, _, base = lola_build
    out = base / "resumed"
    first = build(ds_dir, out, iters=2, anchors=("lola",), progress=False, posting_m=40.0, seed=0)
    # seed 1 draws another start than seed 0 for 2 to 5 tracks (numpy default_rng)
    again = build(ds_dir, out, iters=4, anchors=("lola",), progress=False, posting_m=40.0, seed=1, resume=True)
    assert again["altimetry_holdout"]["held_out_tracks"] == first["altimetry_holdout"]["held_out_tracks"]
    from lunar_satnerf.anchors import holdout_tracks

    fresh = holdout_tracks(load_dataset(ds_dir), 4, 1)
    assert {str(p): t for p, t in fresh.items()} != first["altimetry_holdout"]["held_out_tracks"]
    assert again["altimetry_holdout"]["kept_from"].endswith("training_dataset/scene.json")
    assert again["altimetry"]["n"] == first["altimetry"]["n"]


def test_the_report_says_how_much_stereo_fixes_the_heights(lola_build):
    from lunar_satnerf.stereo import dataset_parallax

    ds_dir, rep, _ = lola_build
    ds = load_dataset(ds_dir)
    got = rep["stereo_parallax"]
    assert sorted(got["motion_px_per_m"]) == sorted(ds.images[i].name for i in ds.split_indices("train"))
    want = dataset_parallax(ds)
    assert got["parallax_px_per_m"] == pytest.approx(want.parallax_px_per_m, rel=1e-12)
    if want.parallax_px_per_m > 0:
        assert got["metres_per_px"] == pytest.approx(1.0 / got["parallax_px_per_m"], rel=1e-12)
    else:
        assert got["metres_per_px"] is None and got["best_pair"] is None
