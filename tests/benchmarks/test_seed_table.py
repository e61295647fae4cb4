"""benchmarks/seed_table.py end to end on its smoke scenes: every row present, the rows that cannot
run say why, rows saved as they finish, resumed and collected (seconds, not the experiments)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def seed_table():
    spec = importlib.util.spec_from_file_location("seed_table", ROOT / "benchmarks" / "seed_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_smoke_table(seed_table, tmp_path, capsys, monkeypatch):
    from lunar_satnerf.poses import PoseError, load_pycolmap

    try:
        load_pycolmap()            # never a bare import: see load_pycolmap
    except PoseError:
        pytest.skip("the COLMAP rows need pycolmap (pip install 'lunar-satnerf[poses]')")
    # a build without NeUDF (every model is registered now; the row must say so, not crash)
    monkeypatch.setattr(seed_table, "available_models", lambda: {"nerf", "rff", "gaussnerf", "snerf", "satnerf",
                                                                 "neus", "surface"})
    work, docs = tmp_path / "work", tmp_path / "docs"
    args = ["--smoke", "--work", str(work), "--docs", str(docs), "--models", "surface,neudf", "--iters", "2",
            "--seconds", "5"]
    assert seed_table.main(args) == 0
    out = capsys.readouterr().out
    table = json.loads((docs / "seed-table.json").read_text())
    rows = {(r["label"], r["scene"], r["poses"]): r for r in table["rows"]}
    assert len(table["rows"]) == 28 and sum(r["in_paper"] for r in table["rows"]) == 16
    # a model the registry lacks is a row that says so, not a crash
    assert rows[("NeUDF", "small", "true")]["status"] == "not available in this build"
    # the smoke orbital ring (24 px) gives COLMAP nothing to match: its COLMAP rows say why
    assert rows[("surface", "large", "colmap")]["status"].startswith("COLMAP failed: no image pair of large matched")
    for key in (("surface", "small", "colmap"), ("surface", "small", "true"), ("surface", "large", "true")):
        r = rows[key]
        assert r["status"] == "ok", r
        assert r["psnr"] > 0 and 0 < r["ssim"] <= 1 and r["mae_m"] > 0 and r["train_s"] > 0
        assert abs(r["msd_m"]) < 10 * r["mae_m"] + 1e-9 and r["mad_m"] >= abs(r["msd_m"])
    assert rows[("surface", "small", "colmap")]["pose_errors"]["registered"] == 8
    assert rows[("NeRF-PE", "small", "true")]["status"] == "not run"
    assert rows[("NeRF-PE", "small", "true")]["paper"] == {"psnr": 20.149, "msd_m": 0.0036}
    md = (docs / "seed-table.md").read_text()
    for number in ("20.149", "0.0036", "20.419", "0.6460", "21.2", "0.48", "33.24"):
        assert number in md, number
    assert (docs / "seed-table.png").stat().st_size > 10_000 and "smoke configuration" in md
    saved = sorted(p.name for p in (work / "rows").glob("*.json"))
    assert len(saved) == 6 and "small_surface_colmap.json" in saved     # the rows of the models asked for
    # a rerun resumes: nothing is built again (the saved rows are kept as they are)
    before = {p: p.read_text() for p in (work / "rows").glob("*.json")}
    assert seed_table.main(args) == 0
    assert "surface" not in capsys.readouterr().out.split("wrote")[0]
    assert {p: p.read_text() for p in (work / "rows").glob("*.json")} == before
    # --collect writes the report from saved rows alone
    docs2 = tmp_path / "docs2"
    assert seed_table.main(["--collect", str(work), "--docs", str(docs2)]) == 0
    again = json.loads((docs2 / "seed-table.json").read_text())
    assert [r["status"] for r in again["rows"]] == [r["status"] for r in table["rows"]]
    assert out.count(": ok") == 3


def test_full_scenes_are_valid_and_look_at_the_crater(seed_table):
    """The configurations of the real run (not simulated here): valid specs whose cameras see the
    scene centre, with the paper's rig parameters."""
    import numpy as np

    from cameras import LocalFrame
    from lunar_satnerf.scene import preset, with_overrides
    from lunar_satnerf.scene.sensors import build_camera, view_geometry

    for name, cfg in seed_table.SCENES.items():
        spec = with_overrides(preset(cfg["preset"]), **cfg["overrides"])
        spec = with_overrides(spec, terrain__resolution_m=cfg["terrain_gsd"] * spec.nominal_gsd_m)
        views = view_geometry(spec, np.random.default_rng(0))
        frame = LocalFrame(spec.site.lon, spec.site.lat)
        for v in views:
            cam = build_camera(spec, frame, v, target_h=0.0)
            assert cam.in_image(cam.project(frame.to_body([0.0, 0.0, 0.0])))
        assert len({(v.sun_azimuth_deg, v.sun_elevation_deg) for v in views}) == 1     # one Sun
    large = with_overrides(preset("large"), **seed_table.SCENES["large"]["overrides"])
    assert (large.views.count, large.views.size_px, large.views.focal_px) == (20, 1200, 2_055_674.48)
    assert seed_table.SCENES["small"]["overrides"]["views"] == 100


def test_budgets_and_the_tables_cost(seed_table):
    """--smoke trains seconds per row unless told otherwise (it once trained the full 600 s), and
    the table's cost is what its saved scenes and rows took, not the collecting run's."""
    assert seed_table.parse([]).seconds == 600.0
    assert seed_table.parse(["--smoke"]).seconds == 5.0
    assert seed_table.parse(["--smoke", "--seconds", "30"]).seconds == 30.0
    rows = [{"wall_s": 100.0}, {"status": "not run"}, {"wall_s": 20.5}]
    scenes = {"a": {"simulate_s": 10.0, "poses": {"seconds": 5.0}}, "b": {"simulate_s": 1.0, "poses": {"error": "x"}}}
    assert seed_table.spent_seconds(rows, scenes) == pytest.approx(136.5)


def test_a_failed_pose_estimation_is_tried_again_and_its_rows_rerun(seed_table, tmp_path, monkeypatch):
    """A saved scene whose COLMAP run failed retries it (the failure may have been ours: COLMAP's
    focal-length guard once stopped the orbital ring), and a row that failed for want of those
    poses is stale once they exist; other saved rows are kept."""
    true = tmp_path / "large"
    true.mkdir()
    record = tmp_path / "scenes" / "large.json"
    record.parent.mkdir()
    record.write_text(json.dumps({"name": "large", "true": str(true), "colmap": None, "poses": {"error": "x"}}))
    calls = []

    def fake_poses(path, threads):
        calls.append(path)
        return path.parent / "large_colmap", {"registered": 20, "seconds": 1.0}

    monkeypatch.setattr(seed_table, "colmap_poses", fake_poses)
    info = seed_table.prepare_scene("large", {}, tmp_path, 1)
    assert calls == [true] and info["colmap"] == str(tmp_path / "large_colmap")
    assert json.loads(record.read_text())["poses"]["registered"] == 20
    assert seed_table.prepare_scene("large", {}, tmp_path, 1) == info and len(calls) == 1   # not again
    failed, ok = tmp_path / "failed.json", tmp_path / "ok.json"
    failed.write_text(json.dumps({"poses": "colmap", "status": "COLMAP failed: could not start"}))
    ok.write_text(json.dumps({"poses": "colmap", "status": "ok"}))
    assert seed_table.stale_row(failed, info) and not seed_table.stale_row(ok, info)
    assert not seed_table.stale_row(failed, {**info, "colmap": None})


def test_a_collected_table_states_the_budgets_its_rows_trained_for(seed_table):
    rows = [{"train_s": 180.1}, {"status": "not run"}, {"train_s": 179.8}, {"train_s": 5.02}]
    assert seed_table.trained_budget(rows) == "5 s, 180 s"
    assert seed_table.trained_budget([{"status": "not run"}]) == "none"
