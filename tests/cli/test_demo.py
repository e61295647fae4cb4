"""lunar-dem demo: the layout it writes and the table it prints (on a shrunken scene)."""

from __future__ import annotations

import json

from cli import demo
from cli.main import main


def test_demo_writes_dataset_and_build_and_states_its_goals(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo, "DEMO_SCENE", {"preset": "large", "views": 3, "size": 32, "seed": 0})
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--max-seconds", "3", "--quality", "draft", "-q"]) == 0
    table = capsys.readouterr().out
    assert (out / "dataset" / "scene.json").is_file() and (out / "build" / "dem.tif").is_file()
    for row in ("DEM vs truth MAE", "DEM vs LOLA bias", "best-fit plane MAE", "goal: under 5 min",
                "goal: MAE < 1 GSD", "stage seconds"):
        assert row in table, table
    # the JSON form carries the goals as numbers; a refused --out is exit 2
    assert main(["demo", "--out", str(out), "--max-seconds", "3", "--quality", "draft", "-q", "--overwrite",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["goals"]["seconds"]["limit"] == 300.0 and res["goals"]["seconds"]["value"] > 0
    assert res["goals"]["mae_gsd"]["met"] == (res["goals"]["mae_gsd"]["value"] < 1.0)
    assert main(["demo", "--out", str(out), "-q"]) == 2
