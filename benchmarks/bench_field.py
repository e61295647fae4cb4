"""Benchmark of the neural field: throughput per encoding, and accuracy against training time.

Writes ``docs/benchmarks/field.md`` (tables) and ``docs/benchmarks/field_accuracy.png`` (plot).

1. **Throughput** of one training step (forward, backward, Adam) of each encoding with the
   MLP it is used with, on rays of a simulated ``large`` scene: rays/s and evaluated
   samples/s, median of ``--repeats`` timings of ``--steps`` steps, the PE baseline
   (8 x 512) timed in the same run.
2. **Accuracy against time**: every configuration of ``--configs`` trains on each preset of
   ``--presets`` (simulated with ``--views`` views of ``--size`` px) up to the largest of
   ``--times`` seconds; at each time a snapshot measures the DEM against the truth DEM
   (:class:`lunar_satnerf.scoring.TruthScorer`: MAE, NMAD, bias) with the best-fit plane's MAE
   beside it, and the held-out views' PSNR. Snapshot time is training time (evaluation is not counted).

Usage::

    python benchmarks/bench_field.py                 # the full run (hours; a quiet machine)
    python benchmarks/bench_field.py --quick         # a minute or two, to check it runs

The machine's load changes timings: throughput is reported with the baseline measured in the
same run, and the accuracy runs should be made on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from dem import DEM  # noqa: E402
from lunar_satnerf import train_field  # noqa: E402
from lunar_satnerf.config import make_config  # noqa: E402
from lunar_satnerf.dataset import load_dataset  # noqa: E402
from lunar_satnerf.models import SceneInfo, build_model  # noqa: E402
from lunar_satnerf.rays import SceneNormalization, dataset_rays  # noqa: E402
from lunar_satnerf.render import RayBatch  # noqa: E402
from lunar_satnerf.sampling import OccupancyGrid  # noqa: E402
from lunar_satnerf.scoring import TruthScorer  # noqa: E402

#: configurations of the accuracy runs: name -> (model, overrides)
CONFIGS = {
    "nerf": ("nerf", {}),
    "rff": ("rff", {}),
    "gaussnerf": ("gaussnerf", {}),
    "snerf": ("snerf", {}),
    "satnerf": ("satnerf", {}),
    "snerf-lunar-lambert": ("snerf", {"shading": "lunar-lambert", "lr": 0.02, "batch_rays": 512}),
    "satnerf-baseline": ("satnerf", {"kind": "pe", "hidden": 512, "layers": 8, "skips": (4,), "n_coarse": 64,
                                     "n_fine": 64, "lr": 5e-4, "lr_final": 5e-5}),
    "fast": ("snerf", {"kind": "planar", "hidden": 64, "layers": 2, "shading": "lunar-lambert", "lr": 0.02,
                       "batch_rays": 512}),
}

#: configurations whose held-out view is not rendered for PSNR: the 8 x 512 MLP evaluates ~2k
#: samples/s on one core, so one 128 x 128 test view (128 samples per ray) would take ~15 minutes
#: per snapshot; their DEMs (37 x 37 cells) are still scored
NO_TEST_RENDER = {"satnerf-baseline"}

#: throughput cases: name -> (encoding overrides, MLP overrides)
THROUGHPUT = {
    "pe 8x512 (baseline)": {"kind": "pe", "hidden": 512, "layers": 8, "skips": (4,)},
    "pe 4x128": {"kind": "pe"},
    "rff 4x128": {"kind": "rff"},
    "none+gaussian 4x128": {"kind": "none", "activation": "gaussian"},
    "hash 16x2^19 2x64": {"kind": "hash", "hidden": 64, "layers": 2},
    "hash 8x2^17 2x64": {"kind": "hash", "hash_levels": 8, "hash_log2_size": 17, "hash_max_resolution": 1024,
                          "hidden": 64, "layers": 2},
    "planar 8x4 2x64": {"kind": "planar", "hidden": 64, "layers": 2},
}


# ---------------------------------------------------------------------------------------------
# datasets and DEM scoring


def simulate_preset(preset: str, out: Path, views: int, size: int) -> Path:
    from lunar_satnerf.scene import simulate

    path = out / f"{preset}_{views}v_{size}px"
    if not (path / "scene.json").exists():
        simulate(preset, path, views=views, size=size, overwrite=True)
    return path


class DemScorer:
    """Scores DEMs of one dataset with :class:`lunar_satnerf.scoring.TruthScorer` (the project's one
    DEM-vs-truth scorer, best-fit plane beside it)."""

    def __init__(self, dataset_dir: Path):
        self.ds = load_dataset(dataset_dir)
        self.scorer = TruthScorer(self.ds)

    def score(self, dem: DEM) -> dict:
        s = self.scorer.score(dem)
        return {"mae": s["mae"], "nmad": s["nmad"], "bias": s["mean"], "n": s["n"], "plane_mae": s["plane"]["mae"],
                "mae_gsd": s["mae_gsd"], "beats_plane": s["beats_plane"]}


# ---------------------------------------------------------------------------------------------
# 1. throughput


def throughput(dataset_dir: Path, steps: int, repeats: int, batch: int) -> list[dict]:
    ds = load_dataset(dataset_dir)
    norm = SceneNormalization.from_dataset(ds)
    rays = dataset_rays(ds, norm, ds.split_indices("train"))
    scene = SceneInfo(norm, len(ds.images), rays.sun, effects=tuple(ds.effects), train_images=tuple(
        ds.split_indices("train")), intensity_scale=rays.intensity_scale)
    g = torch.Generator().manual_seed(0)
    rows = []
    for name, over in THROUGHPUT.items():
        cfg = make_config("snerf", batch_rays=batch, **over)
        torch.manual_seed(0)
        net = build_model(cfg, scene)
        opt = torch.optim.Adam(net.param_groups(1e-3, 4.0), lr=1e-3, eps=1e-12)
        occ = None
        if cfg.sampler == "occupancy":
            lo, hi = scene.box
            occ = OccupancyGrid(lo, hi, cfg.sampling.occupancy_resolution, step=float(
                torch.mean(rays.far - rays.near)) / cfg.sampling.n_coarse)
        evaluated = []

        def step():
            idx = torch.randint(0, len(rays), (batch,), generator=g)
            b = RayBatch(rays.origins[idx], rays.dirs[idx], rays.near[idx], rays.far[idx],
                         rays.sun[rays.image[idx]], rays.image[idx])
            out = net.render_rays(b, cfg.sampling, train=True, generator=g, occupancy=occ)
            loss, _ = net.photometric_loss(out, rays.target[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            evaluated.append(int((out.samples["sigma"] != 0).sum()) if occ is not None else out.t.numel())

        for _ in range(2):
            step()
        if occ is not None:  # a trained-looking grid: refresh it from the warmed-up field
            occ.update(net.density)
        times = []
        for _ in range(repeats):
            evaluated.clear()
            t0 = time.perf_counter()
            for _ in range(steps):
                step()
            times.append((time.perf_counter() - t0) / steps)
        dt = statistics.median(times)
        rows.append({"config": name, "step_ms": 1e3 * dt, "rays_per_s": batch / dt,
                     "samples_per_s": statistics.mean(evaluated) / dt,
                     "params": sum(p.numel() for p in net.parameters())})
        print(f"  {name:24s} {1e3 * dt:8.1f} ms/step {batch / dt:9.0f} rays/s "
              f"{statistics.mean(evaluated) / dt / 1e3:8.0f}k samples/s", flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# 2. accuracy against time


def accuracy_run(dataset_dir: Path, scorer: DemScorer, name: str, model: str, overrides: dict, times: list[float],
                 seed: int) -> list[dict]:
    marks = sorted(times)
    rows = []

    def snapshot(rec, field):
        while marks and rec["seconds"] >= marks[0]:
            t_mark = marks.pop(0)
            dem = field.extract_dem(min_opacity=0.0)
            s = scorer.score(dem)
            ev = field.evaluate("test") if name not in NO_TEST_RENDER else {"psnr": float("nan")}
            row = {"config": name, "time_s": t_mark, "seconds": rec["seconds"], "iter": rec["iter"],
                   "train_psnr": rec["psnr"], "test_psnr": ev["psnr"], **s}
            rows.append(row)
            print(f"  {name:22s} t={t_mark:5.0f}s it={rec['iter']:6d} MAE {s['mae']:6.2f} m "
                  f"(plane {s['plane_mae']:5.2f}) NMAD {s['nmad']:5.2f} bias {s['bias']:6.2f} "
                  f"test PSNR {ev['psnr']:5.2f}", flush=True)
        return not marks

    over = dict(overrides)
    over.setdefault("log_every", 5)
    field = train_field(dataset_dir, model, max_seconds=max(times) + 1e-3, seed=seed, progress=False,
                        callback=snapshot, **over)
    if rows and getattr(field.model, "has_sun_terms", False) and not getattr(field.model, "physical", False):
        rows[-1]["shadow_free"] = shadow_free_check(field)
    return rows


def shadow_free_check(field) -> dict:
    """Shadow-free render of the training view with the most cast shadow against its input:
    mean I/F in the truth shadow mask and in the lit pixels (S-NeRF's visibility set to 1)."""
    from lunar_satnerf.evaluate import shadow_free_gain
    from lunar_satnerf.imageio import read_image

    ds = field.dataset
    best, frac = None, -1.0
    for i in ds.split_indices("train"):
        if ds.images[i].shadow_mask is None:
            continue
        m = read_image(ds.images[i].shadow_mask) > 0.5
        if m.mean() > frac:
            best, frac, mask = i, float(m.mean()), m
    if best is None or frac <= 0.0:
        return {}  # no cast shadow in any training view (e.g. `large` at a high sun): nothing to compare
    g = shadow_free_gain(field, best, mask)
    return {"view": ds.images[best].name, "shadow_share": frac, **g,
            "shadow_gain": g["shadow_render"] / g["shadow_input"] if g["shadow_input"] > 0 else float("nan")}


# ---------------------------------------------------------------------------------------------
# report


def _md_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in cols:
            v = r.get(key)
            cells.append("" if v is None else (fmt.format(v) if isinstance(v, (int, float)) else str(v)))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *body])


def plot(acc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(acc)
    fig, axes = plt.subplots(2, len(presets), figsize=(6 * len(presets), 8), squeeze=False)
    for j, preset in enumerate(presets):
        rows = acc[preset]
        for name in dict.fromkeys(r["config"] for r in rows):
            rr = [r for r in rows if r["config"] == name]
            t = [r["time_s"] for r in rr]
            axes[0, j].plot(t, [r["mae"] for r in rr], "o-", label=name)
            axes[1, j].plot(t, [r["test_psnr"] for r in rr], "o-", label=name)
        if rows:
            axes[0, j].axhline(rows[0]["plane_mae"], color="k", ls="--", label="best-fit plane")
        for i, ylabel in enumerate(("DEM MAE vs truth (m)", "held-out PSNR (dB)")):
            ax = axes[i, j]
            ax.set_xscale("log")
            ax.set_xlabel("training time (s)")
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
        axes[0, j].set_title(f"preset {preset}")
        axes[0, j].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, meta: dict, thr: list[dict], acc: dict, png: Path | None, shadow_rows=()) -> Path:
    lines = ["# Neural field benchmark", "",
             f"Generated by `benchmarks/bench_field.py {' '.join(meta['argv'])}` on {meta['date']} "
             f"({meta['threads']} torch threads, torch {meta['torch']}). Not edited by hand.", ""]
    lines += ["## Training throughput per encoding", "",
              f"One training step (render, loss, backward, Adam) of {meta['batch']} rays from the "
              f"`{meta['throughput_preset']}` dataset; median of {meta['repeats']} timings of {meta['steps']} steps. "
              "`samples/s` counts the samples the field evaluated (occupancy-grid models skip empty ones).", ""]
    base = thr[0]["step_ms"] if thr else float("nan")
    for r in thr:
        r["speedup"] = base / r["step_ms"]
    lines.append(_md_table(thr, [("config", "encoding + MLP", "{}"), ("step_ms", "ms / step", "{:.1f}"),
                                 ("rays_per_s", "rays / s", "{:.0f}"), ("samples_per_s", "samples / s", "{:.0f}"),
                                 ("speedup", "x baseline", "{:.1f}"), ("params", "parameters", "{:d}")]))
    lines += ["", "## Accuracy against training time", "",
              "DEM error against the simulated truth DEM (`lunar_satnerf.scoring.TruthScorer`, DEM minus truth, metres) "
              "with the MAE of the best-fit plane to the truth beside it: a DEM that does not beat the plane has "
              "learned no terrain. PSNR of the held-out views (peak = the 99.9th percentile of the training I/F); "
              "`nan` for " + ", ".join(f"`{c}`" for c in sorted(NO_TEST_RENDER)) + ", whose test view is not "
              "rendered (about 15 minutes per snapshot on one core).", ""]
    if png is not None:
        lines += [f"![accuracy against time]({png.name})", ""]
    for preset, rows in acc.items():
        lines += [f"### `{preset}` ({meta['views']} views of {meta['size']} px)", ""]
        lines.append(_md_table(rows, [("config", "configuration", "{}"), ("time_s", "time (s)", "{:.0f}"),
                                      ("iter", "steps", "{:d}"), ("mae", "DEM MAE (m)", "{:.2f}"),
                                      ("plane_mae", "plane MAE (m)", "{:.2f}"), ("nmad", "NMAD (m)", "{:.2f}"),
                                      ("bias", "bias (m)", "{:.2f}"), ("test_psnr", "test PSNR (dB)", "{:.2f}"),
                                      ("train_psnr", "train PSNR (dB)", "{:.2f}")]))
        lines.append("")
        base = [r for r in rows if r["config"] == "satnerf-baseline"]
        if base:
            final = base[-1]
            lines.append(f"Sat-NeRF-like baseline after {final['time_s']:.0f} s: MAE {final['mae']:.2f} m. "
                         "First time each configuration reached it:")
            lines.append("")
            for name in dict.fromkeys(r["config"] for r in rows):
                hit = [r for r in rows if r["config"] == name and r["mae"] <= final["mae"]]
                lines.append(f"- `{name}`: " + (f"{hit[0]['time_s']:.0f} s" if hit else "not reached"))
            lines.append("")
    sf = [(p, r) for p, rows in acc.items() for r in rows if r.get("shadow_free")]
    sf += [(r["preset"], r) for r in shadow_rows]
    if sf:
        lines += ["## Shadow-free renders", "",
                  "The last snapshot of each model with a sun-visibility term, rendered with visibility 1 on the "
                  "training view with the most cast shadow; mean I/F inside the simulator's shadow mask and on the "
                  "lit pixels, against the input image. Rows of the shadow preset come from a separate run of "
                  "the same length (its DEM errors are not in the tables above).", "",
                  "| preset | configuration | view | shadowed share | shadow: input | shadow: render | "
                  "render / input in shadow | lit: input | lit: render | lit change |", "|---|---|---|---|---|---|---|---|---|---|"]
        for preset, r in sf:
            g = r["shadow_free"]
            lines.append(f"| {preset} | {r['config']} | {g['view']} | {100 * g['shadow_share']:.1f} % | "
                         f"{g['shadow_input']:.4f} | {g['shadow_render']:.4f} | {g['shadow_gain']:.2f} | "
                         f"{g['lit_input']:.4f} | {g['lit_render']:.4f} | {100 * g['lit_change']:+.1f} % |")
        lines.append("")
    lines += ["## Configurations", "", "```json", json.dumps({k: CONFIGS[k] for k in meta["configs"]}, indent=1,
                                                                 default=list), "```", ""]
    out.write_text("\n".join(lines) + "\n")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny sizes and times: check that the script runs")
    p.add_argument("--presets", default="large,small")
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--times", default="30,60,120,300,600")
    p.add_argument("--views", type=int, default=6)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--steps", type=int, default=10, help="steps per throughput timing")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: PyTorch's default)")
    p.add_argument("--data", type=Path, default=Path("/tmp/lunar_satnerf_bench"))
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--shadow-preset", default="polar",
                   help="preset with cast shadows on which --shadow-configs train for the shadow-free check")
    p.add_argument("--shadow-configs", default="snerf,satnerf")
    args = p.parse_args(argv)
    if args.quick:
        args.times, args.views, args.size, args.steps, args.repeats, args.batch = "4,8", 4, 48, 2, 2, 256
        if args.configs == ",".join(CONFIGS):
            args.configs = "snerf,fast,satnerf-baseline"
    if args.threads:
        torch.set_num_threads(args.threads)
    times = [float(t) for t in args.times.split(",")]
    presets = [s for s in args.presets.split(",") if s]
    configs = [c for c in args.configs.split(",") if c]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        p.error(f"unknown configuration(s) {unknown}; choose from {sorted(CONFIGS)}")
    args.data.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"argv": list(argv if argv is not None else sys.argv[1:]), "date": time.strftime("%Y-%m-%d %H:%M"),
            "threads": torch.get_num_threads(), "torch": torch.__version__, "views": args.views, "size": args.size,
            "batch": args.batch, "steps": args.steps, "repeats": args.repeats, "configs": configs,
            "throughput_preset": presets[0] if presets else "large"}
    thr = []
    if not args.skip_throughput:
        print("throughput:", flush=True)
        thr = throughput(simulate_preset(meta["throughput_preset"], args.data, args.views, args.size), args.steps,
                         args.repeats, args.batch)
    acc: dict = {}
    shadow_rows: list = []

    def save():
        """Write the report from what has been measured so far (a long run can be read as it goes)."""
        png = None
        if acc:
            png = args.out / "field_accuracy.png"
            plot(acc, png)
        (args.out / "field.json").write_text(json.dumps({"meta": meta, "throughput": thr, "accuracy": acc,
                                                         "shadow_free": shadow_rows}, indent=1, default=float))
        return write_report(args.out / "field.md", meta, thr, acc, png, shadow_rows)

    if not args.skip_accuracy:
        for preset in presets:
            path = simulate_preset(preset, args.data, args.views, args.size)
            scorer = DemScorer(path)
            print(f"accuracy on {preset}:", flush=True)
            acc[preset] = []
            for name in configs:
                model, over = CONFIGS[name]
                acc[preset] += accuracy_run(path, scorer, name, model, over, times, args.seed)
                save()
    if args.shadow_preset and args.shadow_configs:
        path = simulate_preset(args.shadow_preset, args.data, args.views, args.size)
        scorer = DemScorer(path)
        print(f"shadow-free check on {args.shadow_preset}:", flush=True)
        for name in filter(None, args.shadow_configs.split(",")):
            model, over = CONFIGS[name]
            rows = accuracy_run(path, scorer, name, model, over, [max(times)], args.seed)
            shadow_rows += [{**r, "preset": args.shadow_preset} for r in rows if r.get("shadow_free")]
    report = save()
    print(f"wrote {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
