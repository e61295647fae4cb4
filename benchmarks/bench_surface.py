"""Benchmark of the ``surface`` model: DEM accuracy against training time, beside a density model.

For each scene (the simulator's ``large`` and ``polar`` presets, and ``polar`` without secondary
illumination) it trains, in the same run and on the same machine:

* ``surface`` with its default anchors (tie points + LOLA), and without anchors (``anchors=()``);
* the field issue's density / distance model(s) with their defaults (``--density``: names of
  ``benchmarks/bench_field.py``'s ``MODELS``; default ``snerf``);

and records after 30, 60, 120 and 300 s of training (callbacks are not timed) the DEM's error
against the truth DEM on the field's default grid (``TrainedField.extract_dem()``, inside the
scene's bounds), scored by :class:`lunar_satnerf.scoring.TruthScorer`: MAE, NMAD and bias, in
metres and in GSD, beside the best-fit plane to the truth on the same cells (a DEM that does not
beat the plane has learned no terrain). On ``polar`` the errors are split between the
permanently shadowed floor (cells in shadow in every view) and the cells lit in every view. It also
measures the relit novel view (the held-out view under its own sun, never trained on) as PSNR
against its image, and writes error maps and the shadow-free ortho of ``polar``.

Each configuration runs ``--repeats`` times with different seeds; tables give medians. Results
go to ``docs/benchmarks/surface.md`` and PNG plots beside it.

    .venv/bin/python benchmarks/bench_surface.py                     # full run (hours)
    .venv/bin/python benchmarks/bench_surface.py --repeats 1 --seconds 30,60,120
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from lunar_satnerf import train_field  # noqa: E402
from lunar_satnerf.anchors import LOLA_HOLDOUT_EVERY, write_holdout_dataset  # noqa: E402
from lunar_satnerf.dataset import load_dataset  # noqa: E402

DOCS = ROOT / "docs" / "benchmarks"

#: scene name -> (preset, simulator overrides)
SCENES = {
    "large": ("large", {}),
    "polar": ("polar", {}),
    "polar-nosec": ("polar", {"effects": ["cast_shadows", "sensor_noise"]}),
}


def simulate_scene(name: str, cache: Path) -> Path:
    """The scene's dataset directory (simulated once into ``cache``)."""
    from lunar_satnerf.scene import simulate

    out = cache / name
    if (out / "scene.json").is_file():
        return out
    preset, over = SCENES[name]
    t0 = time.perf_counter()
    simulate(preset, out, overwrite=True, **over)
    print(f"simulated {name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


# ---------------------------------------------------------------------------------------------
# scoring (the project's scorer: lunar_satnerf.scoring.TruthScorer)


def score(scorer, dem) -> dict:
    """MAE / NMAD / bias of ``dem`` overall, on cells lit in every view and on cells shadowed in
    every view (the permanently shadowed floor), plus the best-fit plane's MAE."""
    s = scorer.score(dem)
    gsd = s["gsd_m"]
    out = {"plane_mae": s["plane"]["mae"], "beats_plane": s["beats_plane"]}
    for region, st in (("all", s), ("lit", s.get("lit")), ("psr", s.get("shadowed"))):
        if st is None:
            continue
        out[region] = {"mae": st["mae"], "nmad": st["nmad"], "bias": st["median"], "n": st["n"],
                       "mae_gsd": st["mae"] / gsd}
    out["all"]["valid"] = float(s["n"] / max(s["n"] + s["n_excluded"], 1))
    return out


def uncertainty_measures(field_, scorer) -> dict:
    """The surface model's uncertainty layer at the end of a run against the truth errors: its
    Spearman correlation with ``|error|``, the shares inside 1 and 2 sigma as calibrated (on the
    held-out LOLA tracks) and as the Laplace approximation gives it, and the calibration."""
    prods = field_.ortho_products()
    dem = prods.dem()
    cal = prods.uncertainty_calibration or {}
    raw = scorer.calibration(dem, prods.uncertainty / cal.get("scale", 1.0))
    return {"layer": scorer.calibration(dem, prods.uncertainty), "raw_within_1sigma": raw["within_1sigma"],
            "calibration": cal}


# ---------------------------------------------------------------------------------------------
# one training run with checkpoints


def relit_psnr(field_) -> float | None:
    """PSNR (dB, peak = the field's intensity scale) of the held-out view rendered under its sun."""
    ds = field_.dataset
    test = ds.split_indices("test")
    if not test:
        return None
    i = test[0]
    out = field_.render_image(i)
    img = ds.load_image(i)
    ok = np.isfinite(out["radiance"]) & np.isfinite(img)
    mse = float(np.mean((out["radiance"][ok] - img[ok]) ** 2))
    return 10.0 * math.log10(field_.scene.intensity_scale ** 2 / max(mse, 1e-30))


def run(ds_dir: Path, model: str, anchors, seconds: list[float], seed: int, overrides: dict, truths: dict) -> dict:
    marks = sorted(seconds)
    rows = []
    state = {"next": 0}

    def grade(field_, t):
        key = str(ds_dir)
        if key not in truths:
            from lunar_satnerf.scoring import TruthScorer

            truths[key] = TruthScorer(load_dataset(ds_dir))
        t0 = time.perf_counter()
        ev = score(truths[key], field_.extract_dem())
        ev["seconds"] = t
        ev["step"] = field_.step
        ev["extract_s"] = time.perf_counter() - t0
        rows.append(ev)
        all_ = ev.get("all", {})
        print(f"  {model:8s} anchors={'default' if anchors is None else (','.join(anchors) or 'none'):16s} seed={seed} "
              f"t={t:5.0f}s step={field_.step:5d} MAE={all_.get('mae', float('nan')):.2f} m "
              f"NMAD={all_.get('nmad', float('nan')):.2f} bias={all_.get('bias', float('nan')):+.2f} "
              f"(plane {ev['plane_mae']:.2f}) valid={all_.get('valid', 0):.2f}"
              + (f" shadowed-floor MAE={ev['psr']['mae']:.2f} lit MAE={ev['lit']['mae']:.2f}" if "psr" in ev else ""),
              flush=True)

    def callback(rec, field_):
        while state["next"] < len(marks) and rec["seconds"] >= marks[state["next"]] - 1e-9:
            grade(field_, marks[state["next"]])
            state["next"] += 1
        return None

    kw = dict(max_seconds=max(marks), seed=seed, progress=False, callback=callback, **overrides)
    if anchors is not None:
        kw["anchors"] = anchors
    t0 = time.perf_counter()
    f = train_field(ds_dir, model=model, **kw)
    wall = time.perf_counter() - t0
    while state["next"] < len(marks):
        grade(f, marks[state["next"]])
        state["next"] += 1
    result = {"rows": rows, "wall_s": wall, "steps": f.step, "relit_psnr": relit_psnr(f)}
    if model == "surface":
        result["anchor_report"] = f.model.anchor_report
        if anchors is None:
            result["uncertainty"] = uncertainty_measures(f, truths[str(ds_dir)])
    result["field"] = f
    return result


# ---------------------------------------------------------------------------------------------
# reporting


def median_rows(results: list[dict]) -> list[dict]:
    """Element-wise medians over repeats of the checkpoint rows."""
    out = []
    for k in range(len(results[0]["rows"])):
        rows = [r["rows"][k] for r in results if k < len(r["rows"])]
        m = {"seconds": rows[0]["seconds"], "step": float(np.median([r["step"] for r in rows])),
             "plane_mae": rows[0]["plane_mae"]}
        for region in ("all", "psr", "lit"):
            vals = [r[region] for r in rows if region in r]
            if vals:
                m[region] = {key: float(np.median([v[key] for v in vals])) for key in vals[0]}
        out.append(m)
    return out


def fmt(v, nd=2):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def plot_accuracy(all_results: dict, path: Path, gsd: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(all_results)
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 4.2), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        plane = None
        for label, results in all_results[scene].items():
            rows = median_rows(results)
            t = [r["seconds"] for r in rows]
            ax.plot(t, [r["all"]["mae"] / gsd[scene] for r in rows], marker="o", label=label)
            plane = rows[0]["plane_mae"] / gsd[scene]
        if plane is not None:
            ax.axhline(plane, color="k", ls="--", lw=1, label="best-fit plane")
        ax.axhspan(0.2, 0.4, color="0.85", zorder=0, label="stereo bound 0.2-0.4 GSD")
        ax.axhline(0.5, color="tab:red", ls=":", lw=1, label="goal 0.5 GSD")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("DEM MAE (GSD)")
        ax.set_title(scene)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_polar(field_, scorer, path: Path) -> None:
    """Error map with the shadowed floor outlined, an input image, and the shadow-free ortho."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prods = field_.ortho_products()
    dem = prods.dem()
    err = scorer.errors(dem)
    ref, _, shadow = scorer._truth_on(dem.grid)
    floor = (shadow >= 1.0).astype(float) if shadow is not None else np.zeros_like(err)
    ds = scorer.dataset
    img = ds.load_image(ds.split_indices("train")[0])
    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    im = ax[0].imshow(err, cmap="RdBu_r", vmin=-15, vmax=15)
    ax[0].contour(floor, levels=[0.5], colors="k", linewidths=0.8)
    plt.colorbar(im, ax=ax[0], label="DEM - truth (m)")
    ax[0].set_title("surface: DEM error (floor shadowed in every view outlined)")
    ax[1].imshow(img, cmap="gray", vmin=0, vmax=np.nanpercentile(img, 99.5))
    ax[1].set_title("an input image (the floor is dark)")
    sf = prods.shadowfree
    ax[2].imshow(sf, cmap="gray", vmin=0, vmax=np.nanpercentile(sf, 99.5))
    ax[2].contour(floor, levels=[0.5], colors="tab:orange", linewidths=0.8)
    ax[2].set_title("shadow-free ortho (sun visibility 1)")
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_markdown(all_results: dict, args, gsd: dict, path: Path, extras: dict) -> None:
    lines = ["# The surface model: DEM accuracy against training time", "",
             f"Generated by `benchmarks/bench_surface.py {' '.join(sys.argv[1:])}` on "
             f"{time.strftime('%Y-%m-%d %H:%M')} ({platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, torch {torch.__version__} with {torch.get_num_threads()} threads, "
             f"load average at start {extras['load']:.1f}). Medians of {args.repeats} run(s) with seeds "
             f"0..{args.repeats - 1}; every model of a scene trained in the same run on the same machine.", "",
             "DEM errors are `TrainedField.extract_dem()` (the field's default grid over the scene's bounds, "
             "3 GSD posting) minus the simulator's truth DEM, scored by `lunar_satnerf.scoring.TruthScorer`; "
             "`plane` is the best-fit plane to the truth on the same cells; the physical bound of stereo is "
             "about 0.2-0.4 GSD. On `polar`, `shadowed floor` are the cells in shadow in every view and `lit` "
             "the cells lit in every view (`truth/shadow_fraction.tif`). `surface` is the height "
             "field with explicit lunar illumination (default anchors: tie points + LOLA"
             + (f", one LOLA track in {args.lola_holdout} held out as `lunar-dem build` holds them out" if
                args.lola_holdout >= 2 else "") + "); `surface, no "
             "anchors` turns anchoring off; the density / distance model(s) run with their defaults "
             "(`benchmarks/bench_field.py` measures them in full): "
             + ", ".join(f"`{k}`" for k in extras["density"]) + ".", ""]
    for scene, per_model in all_results.items():
        g = gsd[scene]
        lines += [f"## {scene} (GSD {g:.2f} m)", "",
                  "| model | t (s) | steps | MAE (m) | MAE (GSD) | NMAD (m) | bias (m) | plane MAE (m) |"
                  + (" shadowed-floor MAE (m) | lit MAE (m) |" if scene.startswith("polar") else ""),
                  "|---|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if scene.startswith("polar") else "")]
        for label, results in per_model.items():
            for r in median_rows(results):
                a = r.get("all", {})
                row = (f"| {label} | {r['seconds']:.0f} | {r['step']:.0f} | {fmt(a.get('mae'))} | "
                       f"{fmt(a.get('mae_gsd'))} | {fmt(a.get('nmad'))} | {fmt(a.get('bias'))} | "
                       f"{fmt(r['plane_mae'])} |")
                if scene.startswith("polar"):
                    row += f" {fmt(r.get('psr', {}).get('mae'))} | {fmt(r.get('lit', {}).get('mae'))} |"
                lines.append(row)
        lines.append("")
        psnr = {label: [res["relit_psnr"] for res in results if res["relit_psnr"] is not None]
                for label, results in per_model.items()}
        lines.append("Held-out view relit with its own (never trained) sun, PSNR against its image: "
                     + "; ".join(f"{k} {np.median(v):.1f} dB" for k, v in psnr.items() if v) + ".")
        unc = [res["uncertainty"] for res in per_model.get("surface", []) if res.get("uncertainty")]
        if unc:
            u, c = unc[0]["layer"], unc[0]["calibration"]
            scale = (f"scaled by {c['scale']:.2f} on {c['n_shots']} held-out LOLA shots" if c.get("determined")
                     else f"not scaled ({c.get('reason')})")
            lines += ["", f"Uncertainty layer (first surface run, at {max(float(x) for x in args.seconds.split(','))}"
                          f" s; {scale}): Spearman correlation with |error| {u['spearman']:.3f}; "
                          f"{100 * u['within_1sigma']:.1f} % of the errors inside 1 sigma "
                          f"({100 * unc[0]['raw_within_1sigma']:.1f} % with the Laplace layer as it is), "
                          f"{100 * u['within_2sigma']:.1f} % inside 2 sigma; median sigma {u['median_sigma']:.2f} m."]
        rep = [res.get("anchor_report") for res in per_model.get("surface", []) if res.get("anchor_report")]
        if rep:
            lines += ["", "Anchors (first surface run): " + "; ".join(
                f"{k}: " + (f"{v.get('kept')} points, residual median {v['residual_now']['median_m']:+.3f} m, "
                            f"NMAD {v['residual_now']['nmad_m']:.3f} m"
                            if v.get("used") else f"not used ({v.get('reason')})")
                for k, v in rep[0].items()) + "."]
        lines.append("")
    lines += ["![DEM MAE against training time](surface_accuracy.png)", ""]
    if (path.parent / "surface_polar.png").exists():
        lines += ["![polar: error map, an input image, the shadow-free ortho](surface_polar.png)", ""]
    path.write_text("\n".join(lines) + "\n" + _kept_blocks(path))


#: a block another benchmark writes into surface.md (bench_psr.py), kept when this one rewrites it
KEPT_BLOCKS = (("<!-- bench_psr: begin", "<!-- bench_psr: end -->"),)


def _kept_blocks(path: Path) -> str:
    """The generated blocks of other benchmarks in the current ``path`` (:data:`KEPT_BLOCKS`), to
    append after this benchmark's tables (empty if there are none)."""
    text = path.read_text() if path.is_file() else ""
    out = []
    for begin, end in KEPT_BLOCKS:
        i = text.find(begin)
        j = text.find(end, i + 1) if i >= 0 else -1
        if i >= 0 and j >= 0:
            out.append(text[i:j + len(end)])
    return "".join("\n" + b + "\n" for b in out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", default="large,polar,polar-nosec")
    p.add_argument("--seconds", default="30,60,120,300", help="checkpoints, training seconds")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--density", default="snerf",
                   help="density and distance models to run beside it with their defaults (comma-separated "
                        "names of benchmarks/bench_field.py's MODELS; default: snerf)")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--lola-holdout", type=int, default=LOLA_HOLDOUT_EVERY, metavar="K",
                   help="hold every K-th LOLA track out of anchoring, as lunar-dem build does (the uncertainty "
                        f"layer is calibrated on them; default {LOLA_HOLDOUT_EVERY}, 0: none)")
    p.add_argument("--cache", default=str(ROOT / "bench_out" / "surface"), help="simulated scenes and raw results")
    p.add_argument("--out", default=str(DOCS / "surface.md"))
    p.add_argument("--merge", action="store_true",
                   help="keep the scenes of the cache's earlier results.json that this run does not train, and "
                        "report them all (each scene's models still come from one run)")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    seconds = [float(s) for s in args.seconds.split(",")]
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_field import MODELS as DENSITY_MODELS

    configs = [("surface", "surface", None, {}), ("surface, no anchors", "surface", (), {})]
    for name in filter(None, args.density.split(",")):
        if name not in DENSITY_MODELS:
            p.error(f"unknown density model {name!r}; choose from {', '.join(DENSITY_MODELS)}")
        configs.append((f"{name} (density, defaults)", name, None, {}))
    extras_density = {name: (name, {}) for name in filter(None, args.density.split(","))}
    extras = {"load": os.getloadavg()[0], "density": extras_density}
    all_results, gsd = {}, {}
    polar_field = None
    if args.merge and (cache / "results.json").is_file():
        kept = {k: v for k, v in json.loads((cache / "results.json").read_text()).items()
                if k not in args.scenes.split(",")}
        for scene, per_model in kept.items():
            all_results[scene] = per_model
            gsd[scene] = load_dataset(simulate_scene(scene, cache)).gsd_m
            for label in per_model:
                if " (density" in label:
                    name = label.split(" (density")[0]
                    extras_density.setdefault(name, (name, {}))
    for scene in args.scenes.split(","):
        ds_dir = simulate_scene(scene, cache)
        if args.lola_holdout >= 2:  # train as lunar-dem build does: every k-th LOLA track held out
            ds_dir = write_holdout_dataset(ds_dir, cache / f"{scene}-holdout{args.lola_holdout}",
                                           args.lola_holdout, 0) or ds_dir
        gsd[scene] = load_dataset(ds_dir).gsd_m
        truths: dict = {}
        per_model: dict = {}
        print(f"== {scene}", flush=True)
        for rep in range(args.repeats):
            for label, model, anchors, over in configs:
                res = run(ds_dir, model, anchors, seconds, rep, over, truths)
                f = res.pop("field")
                if scene == "polar" and label == "surface" and rep == 0:
                    polar_field = (f, truths[str(ds_dir)])
                per_model.setdefault(label, []).append(res)
        all_results[scene] = per_model
        (cache / "results.json").write_text(json.dumps(
            {s: {k: [{kk: vv for kk, vv in r.items()} for r in v] for k, v in m.items()} for s, m in all_results.items()},
            default=str, indent=1))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_accuracy(all_results, out.parent / "surface_accuracy.png", gsd)
    if polar_field is not None:
        plot_polar(*polar_field, out.parent / "surface_polar.png")
    write_markdown(all_results, args, gsd, out, extras)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
