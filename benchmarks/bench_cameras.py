"""Camera-layer speed and accuracy against GDAL (rasterio) and rpcm -> docs/benchmarks/cameras.md.

Rows (each a median of ``--repeats`` runs, every row with the accuracy it reached):

* RPC ``project_lonlat`` of 1e6 points vs GDAL's RPC transformer (and rpcm's projection);
* RPC ``localize`` of 1e6 points to 1e-6 px vs GDAL at the same threshold
  (``RPC_PIXEL_ERROR_THRESHOLD``, ``RPC_MAX_ITERATIONS``) and rpcm's iterative localization;
* a time-versus-accuracy sweep of localization (ours and GDAL's) -> ``cameras_localize.png``;
* ``fit_rpc`` degrees 1, 2, 3 on a pinhole, on the real LRO NAC description, and on synthetic
  NAC-geometry orbital pushbrooms without and with 0.5 px attitude jitter;
* ``PushbroomCamera.project`` of 1e6 points on the full NAC model, with its round-trip error.

BLAS runs single-threaded by default (``--blas-threads``), as GDAL's transformer does: on this
shared 2-core machine OpenBLAS threads make small products several times slower, not faster.

Run from the repository root: ``.venv/bin/python benchmarks/bench_cameras.py`` (about two
minutes); ``--quick`` for a smoke run with 1e5 points and 2 repeats.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--blas-threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="1e5 points, 2 repeats, no markdown written")
    p.add_argument("--out", default="docs/benchmarks/cameras.md")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OPENBLAS_NUM_THREADS"] = str(ARGS.blas_threads)
    os.environ["OMP_NUM_THREADS"] = str(ARGS.blas_threads)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import datetime  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LUNAR_SATNERF_SHARED_DATA", ROOT.parent / "shared" / "data"))


def median_time(fn, repeats, warmup=True):
    """Median wall time of ``repeats`` calls (after one warm-up call) and the last result."""
    result = fn() if warmup else None
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), result


def load_rpcm():
    """rpcm's RPCModel without importing its srtm4 dependency; None if rpcm is absent."""
    try:
        from rpcm.rpc_model import RPCModel

        return RPCModel
    except ModuleNotFoundError as exc:
        if exc.name != "srtm4":
            return None
    spec = importlib.util.find_spec("rpcm")
    shell = types.ModuleType("rpcm")
    shell.__path__ = list(spec.submodule_search_locations)
    sys.modules["rpcm"] = shell
    from rpcm.rpc_model import RPCModel

    return RPCModel


def machine() -> str:
    from machine_info import cpu_model

    cpu = cpu_model(platform.processor() or "unknown CPU")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # nproc obeys it
    nproc = subprocess.run(["nproc"], capture_output=True, text=True, env=env).stdout.strip() or str(os.cpu_count())
    return f"{nproc} cores ({cpu})"


def fmt(x, digits=3):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}g}"


# ---------------------------------------------------------------------------------------------


def bench_rpc(name, cam, n, repeats, rpcm_model, rows, sweep):
    from rasterio.rpc import RPC
    from rasterio.transform import RPCTransformer, TransformDirection

    from cameras.rpc_io import rpc_to_gdal_metadata

    rng = np.random.default_rng(0)
    lon = cam.lon_off + rng.uniform(-1, 1, n) * cam.lon_scale
    lat = cam.lat_off + rng.uniform(-1, 1, n) * cam.lat_scale
    h = cam.height_off + rng.uniform(-1, 1, n) * cam.height_scale
    md = rpc_to_gdal_metadata(cam)
    rpc = RPC.from_gdal(md)

    t_ours, pix = median_time(lambda: cam.project_lonlat(lon, lat, h), repeats)
    with RPCTransformer(rpc) as tr:
        t_gdal, g = median_time(lambda: tr._transform(lon, lat, h, transform_direction=TransformDirection.reverse), repeats)
    gpix = np.column_stack(g)
    diff = float(np.max(np.abs(pix - gpix)))
    rows.append((f"RPC project, {name}", f"{n:.0e}", "ours", t_ours, f"max \\|ours - GDAL\\| = {fmt(diff)} px"))
    rows.append((f"RPC project, {name}", f"{n:.0e}", "GDAL", t_gdal, "reference"))
    if rpcm_model is not None:
        ref = rpcm_model(dict(md), dict_format="geotiff")
        t_rpcm, rc = median_time(lambda: ref.projection(lon, lat, h), repeats)
        d = float(np.max(np.abs(np.column_stack(rc) + 0.5 - pix)))
        rows.append((f"RPC project, {name}", f"{n:.0e}", "rpcm", t_rpcm, f"max \\|rpcm + 0.5 - ours\\| = {fmt(d)} px"))

    def reproj(lo, la):
        e = np.linalg.norm(cam.project_lonlat(lo, la, h) - pix, axis=-1)
        ok = np.isfinite(e)
        return float(np.max(e[ok])) if ok.any() else float("nan"), float(ok.mean())

    t_ours, (lo, la, ok) = median_time(lambda: cam.localize(pix, h, return_converged=True), repeats)
    err, frac = reproj(lo, la)
    rows.append((f"RPC localize 1e-6 px, {name}", f"{n:.0e}", "ours", t_ours,
                 f"max reprojection {fmt(err)} px, converged {frac:.4%}, max \\|dlon\\| {fmt(float(np.nanmax(np.abs(lo - lon))))} deg"))
    with RPCTransformer(rpc, RPC_PIXEL_ERROR_THRESHOLD=1e-6, RPC_MAX_ITERATIONS=50) as tr:
        t_gdal, g = median_time(lambda: tr._transform(pix[:, 0].copy(), pix[:, 1].copy(), h,
                                                      transform_direction=TransformDirection.forward), repeats)
    err, frac = reproj(np.asarray(g[0]), np.asarray(g[1]))
    rows.append((f"RPC localize 1e-6 px, {name}", f"{n:.0e}", "GDAL", t_gdal,
                 f"max reprojection {fmt(err)} px (threshold 1e-6, 50 iterations)"))
    if rpcm_model is not None:
        ref = rpcm_model(dict(md), dict_format="geotiff")
        m = min(n, 200_000)  # rpcm takes seconds per 1e5 points: time a subset, scale linearly
        vc, vr, hm = pix[:m, 0] - 0.5, pix[:m, 1] - 0.5, h[:m]
        t_rpcm, (rlo, rla) = median_time(lambda: ref.localization(vc, vr, hm), repeats, warmup=False)
        e = np.linalg.norm(cam.project_lonlat(np.asarray(rlo), np.asarray(rla), hm) - pix[:m], axis=-1)
        rows.append((f"RPC localize 1e-6 px, {name}", f"{n:.0e}", "rpcm", t_rpcm * n / m,
                     f"max reprojection {fmt(float(np.nanmax(e)))} px (its own stop: 1e-9 normalised; "
                     f"timed on {m:.0e} points, scaled)"))

    if sweep is not None:
        m = min(n, 200_000)
        sub_pix, sub_h = pix[:m], h[:m]
        for tol in (1e-2, 1e-4, 1e-6, 1e-8):
            t, (lo, la, ok) = median_time(lambda: cam.localize(sub_pix, sub_h, return_converged=True, tol_px=tol), repeats)
            e = np.linalg.norm(cam.project_lonlat(lo, la, sub_h) - sub_pix, axis=-1)
            sweep.append(("ours", tol, t * n / m, float(np.nanmax(e))))  # may be exactly 0
            with RPCTransformer(rpc, RPC_PIXEL_ERROR_THRESHOLD=tol, RPC_MAX_ITERATIONS=50) as tr:
                t, g = median_time(lambda: tr._transform(sub_pix[:, 0].copy(), sub_pix[:, 1].copy(), sub_h,
                                                         transform_direction=TransformDirection.forward), repeats)
            e = np.linalg.norm(cam.project_lonlat(np.asarray(g[0]), np.asarray(g[1]), sub_h) - sub_pix, axis=-1)
            sweep.append(("GDAL", tol, t * n / m, float(np.nanmax(e))))


def bench_fit(label, cam, heights, repeats, rows):
    from cameras import fit_rpc
    from cameras.rpc_fit import footprint_bounds

    bounds = footprint_bounds(cam, heights)
    for degree in (1, 2, 3):
        t, rpc = median_time(lambda: fit_rpc(cam, bounds, heights, degree=degree), repeats)
        r = rpc.fit_report
        rows.append((label, degree, r.n_fit_points, t, r.rms_px, r.max_px, r.fit_rms_px, r.fit_max_px))


def bench_pushbroom_project(cam, n, repeats, rows):
    rng = np.random.default_rng(1)
    pix = np.column_stack([rng.uniform(0, cam.width, n), rng.uniform(0, cam.height, n)])
    hs = rng.uniform(-2000.0, 2000.0, n)
    xyz = cam.ground_points(pix, hs)
    t, back = median_time(lambda: cam.project(xyz), repeats)
    e = np.linalg.norm(back - pix, axis=-1)
    ok = np.isfinite(e)
    rows.append(("PushbroomCamera.project, full NAC model", f"{n:.0e}", "ours", t,
                 f"ground -> image round trip: max {fmt(float(np.max(e[ok])))} px, median {fmt(float(np.median(e[ok])))} px, "
                 f"{ok.mean():.4%} imaged"))


# ---------------------------------------------------------------------------------------------


def main():
    args = ARGS
    n = 100_000 if args.quick else args.points
    repeats = 2 if args.quick else max(5, args.repeats)
    t_all = time.perf_counter()

    import rasterio

    from cameras import EARTH, LocalFrame, PinholeCamera, lonlat_to_xyz
    from cameras.rpc_io import read_rpc_text, read_rpc_xml

    rpcm_model = load_rpcm()
    rows, fits, sweep, notes = [], [], [], []

    rpc_dir = SHARED / "cameras" / "rpc"
    files = [("IKONOS (rpc_IKONOS.txt)", rpc_dir / "rpc_IKONOS.txt", read_rpc_text),
             ("WorldView-2 (rpc_WV2.xml)", rpc_dir / "rpc_WV2.xml", read_rpc_xml)]
    for i, (name, path, reader) in enumerate(files):
        if not path.exists():
            notes.append(f"{path} is absent: its RPC rows are missing.")
            continue
        cam = reader(path, body=EARTH)
        bench_rpc(name, cam, n, repeats, rpcm_model if i == 0 else None, rows, sweep if i == 0 else None)
    if rpcm_model is None:
        notes.append("rpcm is not installed: its rows are missing (`.venv/bin/pip install --no-deps rpcm geojson`).")

    site = (3.6, 26.1)
    eye = LocalFrame(*site).to_body([-20e3, 10e3, 100e3])
    pin = PinholeCamera.look_at(eye, lonlat_to_xyz(*site, 0.0), width=2048, height=1536, fov_deg=12.0,
                                distortion=(-0.05, 0.01, 2e-4, -1e-4))
    bench_fit("pinhole 2048 x 1536, 12 deg FOV, Brown distortion, 100 km oblique", pin, (-2000.0, 2000.0), repeats, fits)

    nac_path = ROOT / "tests" / "data" / "lro_nac" / "M1121188383LE.json"
    try:
        from cameras.pushbroom import PushbroomCamera
    except ImportError as exc:
        PushbroomCamera = None
        notes.append(f"cameras.pushbroom is not importable ({exc}): the NAC and pushbroom rows are missing.")
    if PushbroomCamera is not None:
        nac = PushbroomCamera.from_isd(nac_path)
        bench_fit("LRO NAC M1121188383LE (real ISD), 5064 x 52224", nac, (-2000.0, 2000.0), repeats, fits)
        gsd, alt = 1.1, 110e3
        smooth = PushbroomCamera.from_orbit(6.6, 14.9, altitude_m=alt, width=5064, height=52224, gsd_m=gsd,
                                            roll_deg=15.0)
        bench_fit("synthetic NAC-geometry orbit (110 km, 15 deg roll), no jitter", smooth, (-2000.0, 2000.0), repeats, fits)
        jitter = [{"axis": "roll", "amplitude_rad": 0.5 * gsd / alt, "frequency_hz": 1.0, "phase_rad": 0.3},
                  {"axis": "pitch", "amplitude_rad": 0.5 * gsd / alt, "frequency_hz": 0.7, "phase_rad": 1.1}]
        jit = PushbroomCamera.from_orbit(6.6, 14.9, altitude_m=alt, width=5064, height=52224, gsd_m=gsd,
                                         roll_deg=15.0, jitter=jitter)
        bench_fit("same orbit, 0.5 px roll (1 Hz) + 0.5 px pitch (0.7 Hz) jitter", jit, (-2000.0, 2000.0), repeats, fits)
        bench_pushbroom_project(nac, n, repeats, rows)

    total = time.perf_counter() - t_all
    text = render(rows, fits, sweep, notes, n, repeats, args.blas_threads, rasterio, rpcm_model, total)
    print(text)
    if not args.quick:
        out = ROOT / args.out
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".md.tmp")
        tmp.write_text(text)
        tmp.replace(out)
        if sweep:
            plot(sweep, out.with_name("cameras_localize.png"), n)
        print(f"wrote {out}")


def plot(sweep, path, n):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for who, marker in (("ours", "o"), ("GDAL", "s")):
        pts = [(t, max(e, 1e-12), tol) for w, tol, t, e in sweep if w == who]  # 0 plotted at 1e-12
        ax.plot([p[1] for p in pts], [p[0] for p in pts], marker=marker, label=who)
        for t, e, tol in pts:
            ax.annotate(f"tol {tol:g}", (e, t), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("max reprojection error reached (px; exact 0 drawn at 1e-12)")
    ax.set_ylabel(f"seconds per {n:.0e} points")
    ax.set_title("RPC localization (IKONOS): time vs accuracy")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)


def render(rows, fits, sweep, notes, n, repeats, blas_threads, rasterio, rpcm_model, total):
    import numpy

    lines = [
        "# Camera benchmarks",
        "",
        "Generated by `benchmarks/bench_cameras.py`; do not edit by hand.",
        "",
        f"- date: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}",
        f"- machine: {machine()}, Python {platform.python_version()}, numpy {numpy.__version__}, "
        f"rasterio {rasterio.__version__} (GDAL {rasterio.__gdal_version__})"
        + (", rpcm installed" if rpcm_model is not None else ", rpcm absent"),
        f"- BLAS threads: {blas_threads}; every time is the median of {repeats} runs after a warm-up; "
        f"the whole run took {total:.0f} s",
        "- pixels: (col, row), top-left pixel centre at (0.5, 0.5) (GDAL's convention; rpcm's is 0.5 px less)",
        "- rpcm's localization is timed on 2e5 points without a warm-up call and scaled to 1e6 (it takes seconds)",
        "- localization accuracy: ours stops when the Euclidean reprojection error is <= the threshold; "
        "GDAL's threshold is not a Euclidean bound (its results exceed it slightly)",
        "",
        "## Projection and localization",
        "",
        "RPC rows: points uniform in the RPC's normalisation cube (longitude, latitude, height). Pushbroom row: random pixels over the whole image, cast to random heights in -2000..2000 m, projected back.",
        "",
        "| task | points | code | seconds | accuracy |",
        "|---|---|---|---|---|",
    ]
    for task, npts, who, t, acc in rows:
        lines.append(f"| {task} | {npts} | {who} | {t:.3f} | {acc} |")
    ratios = {}
    for task, _, who, t, _ in rows:
        ratios.setdefault(task, {})[who] = t
    lines += ["", "Speed-up over GDAL (GDAL seconds / ours):", ""]
    for task, d in ratios.items():
        if "ours" in d and "GDAL" in d:
            lines.append(f"- {task}: {d['GDAL'] / d['ours']:.2f}x")
    if sweep:
        lines += ["", "## Localization: time against accuracy (IKONOS)", "",
                  f"Seconds scaled to {n:.0e} points from runs on at most 2e5.", "",
                  "| code | threshold (px) | seconds | max reprojection error (px) |", "|---|---|---|---|"]
        for who, tol, t, e in sweep:
            lines.append(f"| {who} | {tol:g} | {t:.3f} | {fmt(e)} |")
        lines += ["", "![time vs accuracy](cameras_localize.png)"]
    lines += ["", "## fit_rpc", "",
              "Box: the camera's footprint over heights -2000..2000 m; default grids (7x7x3, 11x11x5, 21x21x11). "
              "Check grid: the cell centres of the fit grid (offset by half a step).", "",
              "| camera | degree | fit points | seconds | check RMS (px) | check max (px) | fit RMS (px) | fit max (px) |",
              "|---|---|---|---|---|---|---|---|"]
    for label, deg, npts, t, rms, mx, frms, fmx in fits:
        lines.append(f"| {label} | {deg} | {npts} | {t:.3f} | {fmt(rms)} | {fmt(mx)} | {fmt(frms)} | {fmt(fmx)} |")
    if notes:
        lines += ["", "## Missing rows", ""] + [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
