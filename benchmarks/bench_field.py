"""Benchmark of the density and distance fields: what accuracy costs in time.

Writes ``docs/benchmarks/field.md`` (tables), ``field.json`` (every row) and the plots
``field_accuracy.png`` / ``field_throughput.png``; every run's row is also saved as it finishes
under ``--rows`` (one JSON file per run), so the grid can run as several single-thread processes
(disjoint ``--models``) and be collected into one report with ``--collect``.

1. **Throughput** of one training step of each model with the stratified + hierarchical sampler
   of the previous release (48 + 32 samples, PE 4 x 128) and with the proposal sampler of the
   defaults (16 samples): samples per step and steps per second, measured in the same process.
2. **Accuracy against time**: every model of ``--models`` trained through
   :func:`lunar_satnerf.train_field` on each preset of ``--presets`` for each budget of
   ``--budgets`` seconds (a separate run per budget, so the learning-rate schedule spans it; the
   longest run is also scored at ``--snapshots``). Per run: DEM MAE, NMAD and bias against the
   truth (:class:`lunar_satnerf.scoring.TruthScorer`), the least-absolute-deviations and
   least-squares best-fit planes, the *flat start* (the untrained field: the anchors' plane),
   coverage of the central 80 % of the grid, mean signed distance of the DEM's points to the
   truth points (``dem.signed_distance``, the seed paper's metric), held-out PSNR and SSIM,
   samples per step, steps per second, and the training curve's length.
3. **The seed architecture's baseline**: ``nerf`` with ``architecture="seed"`` (PE, 8 x 256,
   64 + 64 samples, learned radiance) trained for ``--baseline-seconds`` (an hour or more; its
   DEM scored every ``--baseline-every`` seconds), and the training time the fastest default
   configuration needs to reach the baseline's final DEM error (the goal: 1/100 of it).
4. **Shadow-free renders** (Sat-NeRF's criterion) of ``snerf`` / ``satnerf`` on ``--shadow-preset``
   after ``--shadow-seconds``: the view with the most cast shadow, rendered with sun visibility 1,
   against its input inside the truth shadow mask (goal > 3x brighter) and on the lit pixels
   (goal within 5 %).

Usage::

    python benchmarks/bench_field.py --quick                      # a minute: check that it runs
    python benchmarks/bench_field.py --models nerf,rff,gaussnerf --threads 1 --skip-baseline &
    python benchmarks/bench_field.py --models snerf,satnerf,neus,neudf --threads 1 --baseline-seconds 3600 &
    python benchmarks/bench_field.py --collect                    # the report from the saved rows

Timings need an otherwise idle machine (one thread per process, at most one process per core).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from lunar_satnerf import train_field  # noqa: E402
from lunar_satnerf.dataset import load_dataset  # noqa: E402
from lunar_satnerf.scoring import TruthScorer  # noqa: E402

MODELS = ("nerf", "rff", "gaussnerf", "snerf", "satnerf", "neus", "neudf")
#: one-budget ablations of the defaults: name -> (model, overrides)
VARIANTS = {
    "snerf, no anchors": ("snerf", {"anchors": ()}),
    "snerf, LOLA only": ("snerf", {"anchors": ("lola",)}),
    "snerf, tie points only": ("snerf", {"anchors": ("tiepoints",)}),
    "snerf, learned radiance": ("snerf", {"shading": "learned"}),
    "neus, no anchors": ("neus", {"anchors": ()}),
    "nerf, squared error": ("nerf", {"photometric_loss": "mse"}),
    "rff, squared error, sigma 6": ("rff", {"photometric_loss": "mse", "rff_sigma": 6.0}),
    "gaussnerf, Cauchy loss": ("gaussnerf", {"photometric_loss": "cauchy", "cauchy_scale": 0.1}),
}
#: the previous release's sampling on the previous default network, for the throughput table
OLD_SAMPLING = {"kind": "pe", "hidden": 128, "layers": 4, "feature_dim": 32, "head_hidden": 64, "sampler": "hierarchical",
                "n_coarse": 48, "n_fine": 32, "shading": "learned", "anchors": (), "distortion_weight": 0.0}


# ---------------------------------------------------------------------------------------------
# data


def simulate_preset(preset: str, data: Path, views: int, size: int, seed: int) -> Path:
    """The preset's dataset (simulated once, with cast shadows as its only effect)."""
    from lunar_satnerf.scene import simulate

    path = data / f"{preset}_{views}v_{size}px_s{seed}"
    if not (path / "scene.json").exists():
        simulate(preset, path, views=views, size=size, seed=seed, effects="cast_shadows", overwrite=True)
    return path


def central(shape, share: float = 0.8):
    """Boolean mask of the central ``share`` of a grid along each axis."""
    r, c = shape
    m = np.zeros(shape, bool)
    dr, dc = int(round(r * (1 - share) / 2)), int(round(c * (1 - share) / 2))
    m[dr:r - dr, dc:c - dc] = True
    return m


def flat_start(field, grid) -> np.ndarray:
    """Heights (m) of the untrained field's surface: the anchors' plane it starts on."""
    norm = field.normalization
    lon, lat = grid.lonlat()
    local = norm.frame.lonlat_to_local(lon, lat, np.zeros_like(lon))
    p = norm.to_normalized(local)
    a, b, c = (float(v) for v in field.model.start_plane)
    p[..., 2] = a + b * p[..., 0] + c * p[..., 1]
    return norm.heights(p)


def signed_distance_to_truth(dem, dataset) -> float:
    """Mean signed distance (m) of the DEM's cell points to the truth points (the seed's metric)."""
    from cameras import lonlat_to_xyz
    from dem import read_ply, signed_distance

    truth = dataset.truth.get("points")
    if truth is None:
        return float("nan")
    pts, normals = read_ply(truth)
    if normals is None:
        return float("nan")
    lon, lat = dem.grid.lonlat()
    h = np.asarray(dem.heights, dtype=np.float64)
    ok = np.isfinite(h)
    pred = lonlat_to_xyz(lon[ok], lat[ok], h[ok], dataset.body)
    return float(signed_distance(pred, pts, normals)["mean_signed"])


# ---------------------------------------------------------------------------------------------
# measurements


def score(field, scorer: TruthScorer, dataset) -> dict:
    """The DEM's statistics against the truth, the planes and the flat start."""
    from dem import error_stats

    dem = field.extract_dem()
    s = scorer.score(dem)
    ref = scorer.truth_on(dem.grid)
    flat = error_stats((flat_start(field, dem.grid) - ref)[np.isfinite(ref)])
    h = np.asarray(dem.heights)
    cover = float(np.isfinite(h[central(h.shape)]).mean())
    return {"mae": s["mae"], "nmad": s["nmad"], "bias": s["mean"], "rmse": s["rmse"], "le90": s["le90"],
            "mae_gsd": s["mae_gsd"], "gsd_m": s["gsd_m"], "plane_l1_mae": s["plane_l1"]["mae"],
            "plane_lsq_mae": s["plane"]["mae"], "flat_mae": flat["mae"], "flat_nmad": flat["nmad"],
            "coverage_central": cover, "signed_distance_m": signed_distance_to_truth(dem, dataset)}


def stereo_row(path: Path, preset: str) -> dict:
    """How much the training views' stereo says about heights (:mod:`lunar_satnerf.stereo`)."""
    from lunar_satnerf.stereo import dataset_parallax

    ds = load_dataset(path)
    p = dataset_parallax(ds)
    return {"preset": preset, "views": len(p.names), "gsd_m": ds.gsd_m, "best_pair": " / ".join(p.best_pair or ()),
            "parallax_px_per_m": p.parallax_px_per_m, "metres_per_px": p.metres_per_px,
            "gsd_per_px": p.metres_per_px / ds.gsd_m if ds.gsd_m else float("nan")}


def held_out(field) -> dict:
    if not field.dataset.split_indices("test"):
        return {"test_psnr": float("nan"), "test_ssim": float("nan")}
    ev = field.evaluate("test")
    return {"test_psnr": ev["psnr"], "test_ssim": ev["ssim"]}


def run_one(path: Path, preset: str, model: str, budget: float, snapshots: list[float], seed: int,
            name: str | None = None, **over) -> list[dict]:
    """One training run of ``budget`` seconds; a row at each snapshot time and at the end
    (rows are labelled ``name``, default the model)."""
    ds = load_dataset(path)
    scorer = TruthScorer(ds)
    marks = sorted(t for t in snapshots if t < budget)
    rows = []

    def row(field, seconds, tag):
        hist = field.history
        return {"preset": preset, "model": name or model, "budget_s": budget, "at_s": seconds, "kind": tag,
                "steps": field.step, "train_s": field.seconds, "steps_per_s": field.step / max(field.seconds, 1e-9),
                "samples_per_step": field.config.train.batch_rays * (field.config.sampling.n_samples if
                                                                     field.config.sampler == "proposal" else
                                                                     field.config.sampling.n_coarse +
                                                                     field.config.sampling.n_fine),
                "history": len(hist), "loss_first": hist[0]["loss"] if hist else None,
                "loss_last": hist[-1]["loss"] if hist else None, **score(field, scorer, ds)}

    def snapshot(rec, field):
        while marks and rec["seconds"] >= marks[0]:
            t = marks.pop(0)
            rows.append(row(field, t, "snapshot"))
            print(f"  {preset} {model} @ {t:.0f} s of {budget:.0f}: MAE {rows[-1]['mae']:.2f} m "
                  f"NMAD {rows[-1]['nmad']:.2f} m", flush=True)

    field = train_field(path, model, max_seconds=budget, seed=seed, progress=False, callback=snapshot, **over)
    if field.interrupted:  # a run stopped by a signal did not train for its budget: no row claims it did
        raise SystemExit(f"{preset} {model} {budget:.0f} s: training was interrupted after {field.step} steps; "
                         "no row written for it")
    end = row(field, budget, "final")
    end.update(held_out(field))
    rows.append(end)
    print(f"  {preset} {model} {budget:.0f} s: {field.step} steps, MAE {end['mae']:.2f} m ({end['mae_gsd']:.2f} GSD), "
          f"NMAD {end['nmad']:.2f} m, L1 plane {end['plane_l1_mae']:.2f} m, flat NMAD {end['flat_nmad']:.2f} m, "
          f"PSNR {end['test_psnr']:.2f} dB", flush=True)
    return rows


def throughput(path: Path, models, steps: int, seed: int, clock: str = "wall") -> list[dict]:
    """Seconds per step and samples per step of each model, old sampling and the defaults."""
    rows = []
    for model in models:
        for tag, over in (("previous (hierarchical 48+32, PE 4x128)", OLD_SAMPLING), ("default (proposal 16)", {})):
            f = train_field(path, model, iters=2, seed=seed, progress=False, **over)   # warm-up, anchors built
            times = []
            for _ in range(3):
                f = train_field(path, model, iters=steps, seed=seed, progress=False, clock=clock, **over)
                times.append(f.seconds / steps)
            dt = statistics.median(times)
            c = f.config
            n = c.sampling.n_samples if c.sampler == "proposal" else c.sampling.n_coarse + c.sampling.n_fine
            rows.append({"model": model, "sampling": tag, "s_per_step": dt, "steps_per_s": 1.0 / dt,
                         "samples_per_step": c.train.batch_rays * n})
            print(f"  {model:9s} {tag:42s} {dt * 1e3:7.0f} ms/step {1 / dt:6.2f} steps/s", flush=True)
    return rows


def _baseline_rows(path, preset, seconds, snaps, seed, clock="wall"):
    """The seed architecture (``nerf``, ``architecture="seed"``) to its plateau, scored at ``snaps``."""
    rows = run_one(path, preset, "nerf", seconds, snaps, seed, architecture="seed", clock=clock)
    for r in rows:
        r["model"] = "nerf (seed architecture)"
    return rows


def shadow_free(path: Path, preset: str, models, seconds: float, seed: int, clock: str = "wall") -> list[dict]:
    """Sat-NeRF's shadow-free criterion on the view with the most cast shadow."""
    from lunar_satnerf.evaluate import shadow_free_gain
    from lunar_satnerf.imageio import read_image

    out = []
    for model in models:
        field = train_field(path, model, max_seconds=seconds, seed=seed, progress=False, clock=clock)
        ds = field.dataset
        best, mask, share = None, None, -1.0
        for i in ds.split_indices("train"):
            if ds.images[i].shadow_mask is None:
                continue
            m = read_image(ds.images[i].shadow_mask) > 0.5
            if m.mean() > share:
                best, mask, share = i, m, float(m.mean())
        if best is None or share <= 0:
            continue
        g = shadow_free_gain(field, best, mask)
        ratio = g["shadow_render"] / g["shadow_input"] if g["shadow_input"] > 0 else float("inf")
        out.append({"preset": preset, "model": model, "seconds": seconds, "steps": field.step,
                    "view": ds.images[best].name, "shadow_share": share, **g, "shadow_ratio": ratio,
                    "met": bool(ratio > 3.0 and abs(g["lit_change"]) < 0.05)})
        print(f"  shadow-free {model}: shadow x{ratio:.2f}, lit {100 * g['lit_change']:+.1f} %", flush=True)
    return out


# ---------------------------------------------------------------------------------------------
# rows on disk, and the report


def save_rows(rows_dir: Path, name: str, rows) -> None:
    rows_dir.mkdir(parents=True, exist_ok=True)
    (rows_dir / f"{name}.json").write_text(json.dumps(rows, indent=1, default=float))


def load_rows(rows_dir: Path) -> dict:
    out = {"accuracy": [], "throughput": [], "baseline": [], "shadow_free": [], "variant": [], "meta": []}
    for p in sorted(rows_dir.glob("*.json")):
        kind = p.stem.split("__")[0]
        data = json.loads(p.read_text())
        out.setdefault(kind, []).extend(data if isinstance(data, list) else [data])
    return out


def _table(rows, cols) -> list[str]:
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        cells = []
        for key, _, fmt in cols:
            v = r.get(key)
            cells.append("" if v is None else (fmt.format(v) if isinstance(v, (int, float)) else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


#: metres to three significant figures: `small`'s errors are millimetres, `large`'s metres
ACC_COLS = [("model", "model", "{}"), ("budget_s", "budget (s)", "{:.0f}"), ("at_s", "scored at (s)", "{:.0f}"),
            ("steps", "steps", "{:d}"), ("steps_per_s", "steps/s", "{:.2f}"),
            ("samples_per_step", "samples/step", "{:d}"), ("mae", "MAE (m)", "{:.3g}"),
            ("mae_gsd", "MAE (GSD)", "{:.2f}"), ("nmad", "NMAD (m)", "{:.3g}"), ("bias", "bias (m)", "{:+.3g}"),
            ("plane_l1_mae", "L1 plane MAE (m)", "{:.3g}"), ("flat_nmad", "flat-start NMAD (m)", "{:.3g}"),
            ("coverage_central", "coverage", "{:.3f}"), ("signed_distance_m", "mean signed dist. (m)", "{:+.3g}"),
            ("test_psnr", "test PSNR (dB)", "{:.2f}"), ("test_ssim", "test SSIM", "{:.3f}"),
            ("history", "curve records", "{:d}")]


def criteria(r: dict) -> str:
    """The issue's criteria for a 120-s run: < 1 GSD and < 0.5 L1 plane MAE; NMAD < 0.5 flat start's."""
    ok = (r["mae_gsd"] < 1.0 and r["mae"] < 0.5 * r["plane_l1_mae"] and r["nmad"] < 0.5 * r["flat_nmad"]
          and r["coverage_central"] > 0.9 and r["history"] >= 20 and r["loss_last"] < r["loss_first"])
    return "met" if ok else "MISSED"


def plot_accuracy(rows, path: Path) -> None:
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    presets = sorted({r["preset"] for r in rows})
    fig = Figure(figsize=(6.5 * len(presets), 4.5))
    FigureCanvasAgg(fig)
    for j, preset in enumerate(presets):
        ax = fig.add_subplot(1, len(presets), j + 1)
        rr = [r for r in rows if r["preset"] == preset]
        for model in dict.fromkeys(r["model"] for r in rr):
            m = sorted((r for r in rr if r["model"] == model), key=lambda r: r["train_s"])
            ax.plot([r["train_s"] for r in m], [r["mae_gsd"] for r in m], "o-", label=model)
        if rr:
            ax.axhline(rr[0]["plane_l1_mae"] / rr[0]["gsd_m"], color="k", ls="--", label="L1 best-fit plane")
        ax.set_xscale("log")
        ax.set_xlabel("training time (s, one thread)")
        ax.set_ylabel("DEM MAE against truth (GSD)")
        ax.set_title(f"{preset}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def time_to_baseline(base, acc) -> list[str]:
    if not base:
        return []
    final = max(base, key=lambda r: r["train_s"])
    preset = final["preset"]
    lines = [f"The seed architecture (`nerf`, `architecture=\"seed\"`) on `{preset}` after {final['train_s']:.0f} s "
             f"({final['steps']} steps): DEM MAE {final['mae']:.2f} m, NMAD {final['nmad']:.2f} m. "
             "First training time at which each default configuration's DEM is at least as good (MAE):", ""]
    for model in MODELS:
        hit = sorted((r for r in acc if r["preset"] == preset and r["model"] == model and r["mae"] <= final["mae"]),
                     key=lambda r: r["train_s"])
        if hit:
            lines.append(f"- `{model}`: {hit[0]['train_s']:.0f} s = 1/{final['train_s'] / hit[0]['train_s']:.0f} "
                         "of the baseline's time (the earliest run or snapshot that did)")
        else:
            lines.append(f"- `{model}`: not within the budgets measured")
    return lines + [""]


#: how the report names each ``--clock``
CLOCK_WORDS = {"wall": "wall-clock seconds",
               "cpu": "the training process's CPU seconds (the machine was shared: a wall-clock budget would "
                      "have shrunk with the others' load; a shared core's hyperthread still runs slower than an "
                      "idle one, so these budgets give fewer steps than a quiet machine's)"}


def write_report(out: Path, data: dict) -> Path:
    meta = data["meta"][-1] if data["meta"] else {}
    acc, thr = data["accuracy"], data["throughput"]
    lines = ["# Density and distance fields", "",
             f"Written by `benchmarks/bench_field.py` (collected {time.strftime('%Y-%m-%d %H:%M')} UTC; runs on "
             f"{meta.get('machine', '?')}, torch {meta.get('torch', '?')}, {meta.get('threads', '?')} torch thread per "
             f"process; budgets count {CLOCK_WORDS.get(meta.get('clock', 'wall'), '?')}). Not edited by hand.", ""]
    if thr:
        lines += ["## Throughput: previous sampling against the proposal sampler", "",
                  "One training step of 1024 rays (median of 3 runs), the same process and machine for both rows.", ""]
        lines += _table(thr, [("model", "model", "{}"), ("sampling", "sampling", "{}"),
                              ("samples_per_step", "samples/step", "{:d}"), ("s_per_step", "s/step", "{:.3f}"),
                              ("steps_per_s", "steps/s", "{:.2f}")]) + [""]
    if data.get("stereo"):
        lines += ["## How much the views' stereo says about heights", "",
                  "Per preset, the training views' best pair (`lunar_satnerf.stereo`): the difference of their image "
                  "motions per metre of height at the scene's centre, and the height change that moves them one "
                  "pixel apart. Where that is several GSD, heights come from the shading and the anchors (depth "
                  "supervision from LOLA), not from stereo.", ""]
        lines += _table(sorted(data["stereo"], key=lambda r: r["preset"]),
                        [("preset", "preset", "{}"), ("views", "training views", "{:d}"), ("gsd_m", "GSD (m)", "{:.3g}"),
                         ("best_pair", "best pair", "{}"), ("parallax_px_per_m", "parallax (px per m)", "{:.3g}"),
                         ("metres_per_px", "m of height per px", "{:.3g}"), ("gsd_per_px", "GSD per px", "{:.2f}")]) + [""]
    if acc:
        lines += ["## Accuracy against training time", "",
                  "DEM minus the simulated truth on the default grid (3 x GSD posting); the L1 plane is the "
                  "least-absolute-deviations best-fit plane to the truth (the MAE baseline), the flat start the "
                  "untrained field's surface (the anchors' plane). `criteria` applies the issue's test to the "
                  "120-s runs: MAE < 1 GSD and < 0.5 x the L1 plane's, NMAD < 0.5 x the flat start's, > 90 % of the "
                  "central 80 % covered, >= 20 curve records, the loss falls.", "",
                  "![accuracy against time](field_accuracy.png)", ""]
        for preset in sorted({r["preset"] for r in acc}):
            rr = sorted((r for r in acc if r["preset"] == preset), key=lambda r: (MODELS.index(r["model"])
                        if r["model"] in MODELS else 99, r["budget_s"], r["at_s"]))
            for r in rr:
                r["criteria"] = criteria(r) if r["budget_s"] == 120 and r["kind"] == "final" else ""
            lines += [f"### `{preset}`", ""] + _table(rr, ACC_COLS + [("criteria", "criteria (120 s)", "{}")]) + [""]
    if data["variant"]:
        lines += ["### Ablations of the defaults (anchors, radiance, loss)", "",
                  "The same data and budget with one default changed: without absolute anchors (no depth "
                  "supervision, the flat start at the slab's middle), with LOLA or tie points alone, with "
                  "S-NeRF's learned (sun-conditioned) radiance instead of lunar-Lambert shading, NeRF-PE and "
                  "NeRF-RFF with the squared error instead of their Cauchy loss (c = 0.1; RFF also with "
                  "sigma 6 instead of 1), GaussNeRF with the Cauchy loss instead of the squared error.", ""]
        lines += _table(sorted(data["variant"], key=lambda r: (r["preset"], r["model"])),
                        [("preset", "preset", "{}")] + ACC_COLS) + [""]
    lines += time_to_baseline(data["baseline"], acc)
    if data["baseline"]:
        lines += ["### The seed architecture's curve", ""] + _table(sorted(data["baseline"], key=lambda r: r["at_s"]),
                                                                      ACC_COLS) + [""]
    if data["shadow_free"]:
        lines += ["## Shadow-free renders (Sat-NeRF's criterion)", "",
                  "The training view with the most cast shadow rendered with sun visibility 1, against its input: mean "
                  "I/F inside the truth shadow mask (goal: > 3x) and on the lit pixels (goal: within 5 %).", ""]
        lines += _table(data["shadow_free"], [("preset", "preset", "{}"), ("model", "model", "{}"),
                                              ("seconds", "seconds", "{:.0f}"), ("steps", "steps", "{:d}"),
                                              ("view", "view", "{}"), ("shadow_share", "shadowed share", "{:.3f}"),
                                              ("shadow_input", "shadow: input", "{:.4f}"),
                                              ("shadow_render", "shadow: render", "{:.4f}"),
                                              ("shadow_ratio", "ratio", "{:.2f}"), ("lit_input", "lit: input", "{:.4f}"),
                                              ("lit_render", "lit: render", "{:.4f}"), ("lit_change", "lit change", "{:+.3f}"),
                                              ("met", "met", "{}")]) + [""]
    path = out / "field.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "field.json").write_text(json.dumps(data, indent=1, default=float))
    if acc:
        plot_accuracy(acc + data["baseline"], out / "field_accuracy.png")
    return path


# ---------------------------------------------------------------------------------------------
# main


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny sizes and budgets: check that the script runs")
    p.add_argument("--presets", default="large,small")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--budgets", default="60,120,600", help="seconds; a separate run per budget")
    p.add_argument("--variants", default="", help=f"ablations at --variant-seconds: any of {'; '.join(VARIANTS)}, "
                                                   "separated by semicolons (the names hold commas), or 'all'")
    p.add_argument("--variant-seconds", type=float, default=120.0)
    p.add_argument("--snapshots", default="300", help="extra scoring times inside the longest run")
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--seed", type=int, default=2, help="the scenes' simulation seed (the issue's: 2)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--clock", default="wall", choices=("wall", "cpu"),
                   help="what the budgets count: wall time (a quiet machine) or the process's CPU time (a "
                        "machine others share: the budget then does not shrink when they run)")
    p.add_argument("--throughput-steps", type=int, default=10)
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--skip-baseline", action="store_true")
    p.add_argument("--baseline-seconds", type=float, default=3600.0)
    p.add_argument("--baseline-every", type=float, default=300.0)
    p.add_argument("--shadow-preset", default="polar")
    p.add_argument("--shadow-models", default="snerf,satnerf")
    p.add_argument("--shadow-seconds", type=float, default=300.0)
    p.add_argument("--data", type=Path, default=Path("/tmp/lunar_satnerf_bench"))
    p.add_argument("--rows", type=Path, default=ROOT / "docs" / "benchmarks" / "field_rows")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks")
    p.add_argument("--collect", action="store_true", help="only write the report from the saved rows")
    args = p.parse_args(argv)
    args.variant_names = (list(VARIANTS) if args.variants == "all"
                          else [v.strip() for v in args.variants.split(";") if v.strip()])
    unknown = [v for v in args.variant_names if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variant {unknown[0]!r}; choose from {'; '.join(VARIANTS)}")
    if args.quick:
        args.presets, args.budgets, args.snapshots, args.views, args.size = "large", "6", "3", 4, 48
        args.baseline_seconds, args.baseline_every, args.shadow_seconds, args.throughput_steps = 8.0, 4.0, 6.0, 2
        args.rows = args.data / "quick_rows"
        args.out = args.data / "quick_report"
    return args


def main(argv=None) -> int:
    from machine_info import cpu_model

    args = parse(argv)
    if not args.collect:
        torch.set_num_threads(args.threads)
        models = [m for m in args.models.split(",") if m]
        budgets = [float(b) for b in args.budgets.split(",") if b]
        snaps = [float(s) for s in args.snapshots.split(",") if s]
        args.data.mkdir(parents=True, exist_ok=True)
        tag = "_".join(models) or "none"
        meta_name = f"meta__{args.presets.replace(',', '_')}_{tag}"
        save_rows(args.rows, meta_name, {"machine": cpu_model("unknown CPU"), "torch": torch.__version__,
                                         "threads": args.threads, "clock": args.clock, "argv": sys.argv[1:]})
        for preset in [p for p in args.presets.split(",") if p]:
            path = simulate_preset(preset, args.data, args.views, args.size, args.seed)
            save_rows(args.rows, f"stereo__{preset}", stereo_row(path, preset))
            if not args.skip_throughput and preset == "large":
                save_rows(args.rows, f"throughput__{tag}", throughput(path, models, args.throughput_steps, 0,
                                                                      args.clock))
            if not args.skip_accuracy:
                for model in models:
                    for b in budgets:
                        rows = run_one(path, preset, model, b, snaps if b == max(budgets) else [], 0,
                                       clock=args.clock)
                        save_rows(args.rows, f"accuracy__{preset}_{model}_{b:.0f}", rows)
            for name in args.variant_names:
                model, over = VARIANTS[name]
                rows = run_one(path, preset, model, args.variant_seconds, [], 0, name=name, clock=args.clock, **over)
                save_rows(args.rows, f"variant__{preset}_{name.replace(' ', '').replace(',', '_')}", rows)
            if not args.skip_baseline and preset == "large":
                save_rows(args.rows, "baseline__large", _baseline_rows(
                    path, preset, args.baseline_seconds, list(np.arange(args.baseline_every, args.baseline_seconds,
                                                                        args.baseline_every)), 0, args.clock))
        shadow = [m for m in args.shadow_models.split(",") if m and m in models]
        if args.shadow_preset and shadow:
            path = simulate_preset(args.shadow_preset, args.data, args.views, args.size, args.seed)
            save_rows(args.rows, f"stereo__{args.shadow_preset}", stereo_row(path, args.shadow_preset))
            save_rows(args.rows, f"shadow_free__{'_'.join(shadow)}_{args.shadow_seconds:.0f}",
                      shadow_free(path, args.shadow_preset, shadow, args.shadow_seconds, 0, args.clock))
    args.out.mkdir(parents=True, exist_ok=True)
    report = write_report(args.out, load_rows(args.rows))
    print(f"wrote {report}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
