"""The permanently shadowed floor of the ``polar`` scene: does the shadow-free product show its albedo?

Trains the ``surface`` model on the simulator's ``polar`` preset (a crater whose floor no view's
Sun reaches; it is seen only by light scattered from the lit walls) for ``--seconds`` and measures,
on the field's default map grid:

* the recovered albedo against the simulator's truth albedo on the floor cells (in shadow in every
  view, from ``truth/shadow_fraction.tif``) and on the cells lit in every view: the median ratio
  recovered / truth (a floor ratio equal to the lit ratio means the floor's albedo came back at the
  right level relative to the rest of the scene) and the correlation with the truth;
* the shadow-free ortho (sun visibility 1) on the floor against the lit cells, and in image space
  the shadow-free render of the training view with the most shadow against its input, inside the
  simulator's shadow mask (dark in the input) and outside it;
* relighting: the held-out views rendered under their own Sun directions, never trained on,
  against the simulator's renders of those suns (PSNR, peak = the field's intensity scale).

Writes ``docs/benchmarks/psr.md`` and ``docs/benchmarks/psr.png``.

    .venv/bin/python benchmarks/bench_psr.py --seconds 120 --threads 1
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
from lunar_satnerf.dataset import load_dataset  # noqa: E402
from lunar_satnerf.evaluate import psnr, shadow_free_gain  # noqa: E402
from lunar_satnerf.imageio import read_image  # noqa: E402
from lunar_satnerf.scoring import TruthScorer  # noqa: E402

DOCS = ROOT / "docs" / "benchmarks"


def dataset(cache: Path) -> Path:
    from lunar_satnerf.scene import simulate

    out = cache / "polar"
    if not (out / "scene.json").is_file():
        simulate("polar", out, overwrite=True)
    return out


def albedo_stats(est: np.ndarray, truth: np.ndarray, sel: np.ndarray) -> dict:
    ok = sel & np.isfinite(est) & np.isfinite(truth) & (truth > 0)
    if ok.sum() < 3:
        return {"n": int(ok.sum())}
    return {"n": int(ok.sum()), "ratio": float(np.median(est[ok] / truth[ok])),
            "corr": float(np.corrcoef(est[ok], truth[ok])[0, 1]),
            "truth_mean": float(truth[ok].mean()), "est_mean": float(est[ok].mean())}


def measure(field_, ds) -> dict:
    from dem import read_dem

    scorer = TruthScorer(ds)
    prods = field_.ortho_products()
    dem = prods.dem()
    _, _, shadow = scorer._truth_on(dem.grid)
    lon, lat = dem.grid.lonlat()
    truth_albedo = read_dem(ds.truth["albedo"]).sample(lon, lat)
    floor, lit = shadow >= 1.0, shadow <= 0.0
    out = {"dem": scorer.score(dem), "albedo_floor": albedo_stats(prods.albedo, truth_albedo, floor),
           "albedo_lit": albedo_stats(prods.albedo, truth_albedo, lit),
           "shadowfree_floor": float(np.nanmean(prods.shadowfree[floor])) if floor.any() else None,
           "shadowfree_lit": float(np.nanmean(prods.shadowfree[lit])) if lit.any() else None}
    best, share, mask = None, -1.0, None
    for i in ds.split_indices("train"):
        m = read_image(ds.images[i].shadow_mask) > 0.5
        if m.mean() > share:
            best, share, mask = i, float(m.mean()), m
    out["image"] = {"view": ds.images[best].name, "shadow_share": share, **shadow_free_gain(field_, best, mask)}
    relit = []
    for i in ds.split_indices("test"):
        img = ds.load_image(i)
        pred = field_.render_image(i)["radiance"]
        relit.append({"view": ds.images[i].name, "sun_elevation_deg": ds.images[i].extra.get("sun_elevation_deg"),
                      "sun_azimuth_deg": ds.images[i].extra.get("sun_azimuth_deg"),
                      "psnr": psnr(pred, img, field_.scene.intensity_scale)})
    out["relit"] = relit
    out["_arrays"] = (prods, truth_albedo, floor)
    return out


def plot(res: dict, ds, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prods, truth_albedo, floor = res["_arrays"]
    img = ds.load_image(ds.split_indices("train")[0])
    fig, ax = plt.subplots(1, 4, figsize=(20, 5))
    panels = [(img, "an input image (the floor is dark)"), (prods.shadowfree, "shadow-free ortho"),
              (prods.albedo, "recovered albedo"), (truth_albedo, "truth albedo")]
    for a, (arr, title) in zip(ax, panels):
        a.imshow(arr, cmap="gray", vmin=np.nanpercentile(arr, 0.5), vmax=np.nanpercentile(arr, 99.5))
        a.set_title(title)
        a.set_xticks([])
        a.set_yticks([])
    for a in ax[1:]:
        a.contour(floor.astype(float), levels=[0.5], colors="tab:orange", linewidths=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_markdown(res: dict, meta: dict, path: Path) -> None:
    f, li, im = res["albedo_floor"], res["albedo_lit"], res["image"]
    d = res["dem"]
    lines = ["# The permanently shadowed floor of `polar`", "",
             f"Generated by `benchmarks/bench_psr.py {' '.join(meta['argv'])}` on {meta['date']} ({meta['machine']}); "
             "not edited by hand. The `surface` model trained "
             f"{meta['seconds']:.0f} s ({meta['steps']} steps) on the simulator's `polar` preset "
             f"({meta['views']} views, GSD {meta['gsd']:.2f} m).", "",
             "![input, shadow-free ortho, recovered and truth albedo; the floor in shadow in every view outlined]"
             "(psr.png)", "",
             "## Albedo where no view has direct sunlight", "",
             "Recovered albedo against the simulator's truth albedo on the map grid. The ratio is the median of "
             "recovered / truth (the model's albedo is in its own I/F units, so compare the floor's ratio with the "
             "lit cells' ratio); the correlation is across cells.", "",
             "| cells | n | median recovered / truth | correlation with truth |", "|---|---|---|---|"]
    for name, s in (("floor, in shadow in every view", f), ("lit in every view", li)):
        if s.get("n", 0) >= 3:
            lines.append(f"| {name} | {s['n']} | {s['ratio']:.3f} | {s['corr']:.3f} |")
        else:
            lines.append(f"| {name} | {s.get('n', 0)} | - | - |")
    lines += ["", f"Shadow-free ortho (I/F with sun visibility 1): floor {res['shadowfree_floor']:.4f}, "
              f"lit cells {res['shadowfree_lit']:.4f}.", "",
              f"In image space, view `{im['view']}` ({100 * im['shadow_share']:.1f} % of its pixels in cast shadow): "
              f"inside the shadow mask the input averages I/F {im['shadow_input']:.4f} and the shadow-free render "
              f"{im['shadow_render']:.4f}; on the lit pixels {im['lit_input']:.4f} and {im['lit_render']:.4f} "
              f"({100 * im['lit_change']:+.1f} %).", "",
              "## Relighting", "",
              "Held-out views rendered under their own Sun (never trained on) against the simulator's render "
              "of the same Sun:", "",
              "| view | sun elevation (deg) | sun azimuth (deg) | PSNR (dB) |", "|---|---|---|---|"]
    for r in res["relit"]:
        lines.append(f"| {r['view']} | {r['sun_elevation_deg']:.2f} | {r['sun_azimuth_deg']:.1f} | {r['psnr']:.2f} |")
    lines += ["", "## The DEM", "",
              f"MAE {d['mae']:.2f} m ({d['mae_gsd']:.2f} GSD), NMAD {d['nmad']:.2f} m, bias {d['mean']:+.2f} m; "
              f"best-fit plane {d['plane']['mae']:.2f} m"
              + (f"; shadowed floor MAE {d['shadowed']['mae']:.2f} m" if d.get("shadowed") else "")
              + (f"; lit MAE {d['lit']['mae']:.2f} m" if d.get("lit") else "") + ".", ""]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=120.0, help="training seconds")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--cache", default=str(ROOT / "bench_out" / "psr"))
    p.add_argument("--out", default=str(DOCS))
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    path = dataset(Path(args.cache))
    ds = load_dataset(path)
    t0 = time.perf_counter()
    field_ = train_field(path, model="surface", max_seconds=args.seconds, progress=False)
    wall = time.perf_counter() - t0
    res = measure(field_, ds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"argv": list(argv if argv is not None else sys.argv[1:]), "date": time.strftime("%Y-%m-%d %H:%M"),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                       f"{torch.get_num_threads()} threads", "seconds": args.seconds, "wall_s": wall,
            "steps": field_.step, "views": len(ds.images), "gsd": float(ds.gsd_m)}
    plot(res, ds, out / "psr.png")
    write_markdown(res, meta, out / "psr.md")
    (Path(args.cache) / "psr.json").write_text(json.dumps({"meta": meta, **{k: v for k, v in res.items()
                                                                           if k != "_arrays"}}, indent=1,
                                                          default=lambda o: None if isinstance(o, float) and
                                                          math.isnan(o) else str(o)))
    print((out / "psr.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
