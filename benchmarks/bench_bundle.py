"""Bundle adjustment: speed, accuracy and scaling -> docs/benchmarks/bundle.md (+ PNGs).

Blocks of pinhole cameras 50 km above a 600 m-relief patch of the Moon look down at 10 deg
field of view; camera 0 is exact and held, the others carry a pointing error (10 px RMS) and a
centre error (5 m); the tie points are the true points seen with Gaussian pixel noise, a
fraction of them replaced by outliers (uniform +-50 px), and every point's height is known to
2 m (a reference DEM), which fixes the datum. Sections:

* **the target of issue 7**: 20 cameras x 2000 points (~23 000 observations, 0.5 px noise, 2 %
  outliers): :func:`cameras.bundle_adjust` against scipy's ``least_squares`` (trf, sparse
  ``jac_sparsity``, soft_l1 and huber losses, the same objective, the same start), in the same
  run; time (wall and process CPU), reprojection RMS over the true inliers, camera error against
  the truth (RMS pixel distance of the two cameras' images of the ground points);
* **accuracy**: the RMS after adjustment over the injected noise, for noise of 0.25, 0.5 and
  1 px, and the camera errors recovered;
* **scaling**: run time against block size, 5 x 1 000 up to 50 x 50 000 (cameras on a grid,
  each point seen by ~5-10 of them), with the power-law exponent of time against observations
  -> ``bundle_scaling.png``;
* **convergence**: reprojection RMS after each iteration against elapsed seconds, ours and
  scipy's (best value so far over its function evaluations) -> ``bundle_convergence.png``.

Times are medians of ``--repeats`` runs (scipy: ``--scipy-repeats``). BLAS is single-threaded
(``--blas-threads``) as in the tests. The machine is shared: compare the ratios measured in the
same run, and see the load averages in the header.

Run from the repository root: ``.venv/bin/python benchmarks/bench_bundle.py`` (several
minutes, most of it scipy); ``--quick`` for a smoke run (small blocks, one repeat, no scipy
huber, nothing written).
"""

from __future__ import annotations

import argparse
import os
import sys


def _parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scipy-repeats", type=int, default=1)
    p.add_argument("--blas-threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="small blocks, one repeat, nothing written")
    p.add_argument("--out", default="docs/benchmarks/bundle.md")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OPENBLAS_NUM_THREADS"] = str(ARGS.blas_threads)
    os.environ["OMP_NUM_THREADS"] = str(ARGS.blas_threads)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import datetime  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cameras import bundle_adjust, triangulate  # noqa: E402
from cameras.bundle import HeightPrior  # noqa: E402
from cameras.corrections import PinholeCorrection  # noqa: E402
from cameras.frames import MOON, LocalFrame  # noqa: E402
from cameras.pinhole import PinholeCamera  # noqa: E402
from cameras.rotations import axis_angle_to_matrix  # noqa: E402
from cameras.triangulation import project_observations  # noqa: E402

ALT = 50_000.0
FOV = 10.0
SIZE = 1000
POINTING_SIGMA_RAD = 1e-3
POSITION_SIGMA_M = 100.0
HEIGHT_SIGMA_M = 2.0


def make_block(n_cams, n_pts, noise=0.5, outliers=0.02, bias_px=10.0, pos_m=5.0, seed=0, overlap=10.0):
    """A block of ``n_cams`` cameras on a square grid at ``footprint / overlap`` spacing.

    ``overlap=10`` (all cameras see most of the patch) gives the ~23 000 observations of the
    issue's 20 x 2000 block; the scaling runs use ``overlap=3`` (tracks of 3-6 views, bounded
    as the block grows, as in a long strip or a mosaic).
    """
    rng = np.random.default_rng(seed)
    fr = LocalFrame(10.0, 20.0, 0.0)
    side = int(math.ceil(math.sqrt(n_cams)))
    foot = 2 * ALT * math.tan(math.radians(FOV / 2))  # footprint width, m
    step = foot / overlap
    true = []
    for k in range(n_cams):
        gx, gy = k % side - (side - 1) / 2, k // side - (side - 1) / 2
        e, n = gx * step, gy * step
        eye = fr.to_body([e + 0.1 * ALT * (gx % 2 - 0.5), n, ALT])
        true.append(PinholeCamera.look_at(eye, fr.to_body([e, n, 0.0]), width=SIZE, height=SIZE, fov_deg=FOV))
    half = (side - 1) / 2 * step + 0.45 * foot
    pts = fr.to_body(np.c_[rng.uniform(-half, half, (n_pts, 2)), rng.uniform(-300, 300, n_pts)])
    ci, pi, pix = [], [], []
    for j, c in enumerate(true):
        q = c.project(pts)
        ok = c.in_image(q)
        ci.append(np.full(ok.sum(), j))
        pi.append(np.nonzero(ok)[0])
        pix.append(q[ok])
    ci, pi, pix = np.concatenate(ci), np.concatenate(pi), np.concatenate(pix)
    keep = np.bincount(pi, minlength=n_pts)[pi] >= 2
    ci, pi, pix = ci[keep], pi[keep], pix[keep]
    used, pi = np.unique(pi, return_inverse=True)
    pts = pts[used]
    pix = pix + rng.normal(0.0, noise, pix.shape)
    bad = rng.choice(ci.size, int(outliers * ci.size), replace=False)
    pix[bad] += rng.uniform(-50.0, 50.0, (bad.size, 2))
    cams = [true[0]]
    for c in true[1:]:
        w = rng.normal(0.0, bias_px / c.K[0, 0] / math.sqrt(2), 3)
        w[2] *= 0.2
        R = axis_angle_to_matrix(w) @ c.R
        centre = c.center + rng.normal(0.0, pos_m, 3)
        cams.append(PinholeCamera(c.K, R, -R @ centre, c.width, c.height))
    h = np.linalg.norm(pts, axis=1) - MOON.radius + rng.normal(0.0, HEIGHT_SIGMA_M, len(pts))
    inlier = np.ones(ci.size, bool)
    inlier[bad] = False
    return {"true": true, "cams": cams, "ci": ci, "pi": pi, "pix": pix, "pts": pts, "inlier": inlier,
            "heights": HeightPrior(np.arange(len(pts)), h, HEIGHT_SIGMA_M), "noise": noise}


def camera_errors(cams, true, pts):
    out = []
    for c, t in zip(cams, true):
        q0 = t.project(pts)
        ok = t.in_image(q0)
        e = np.linalg.norm(c.project(pts[ok]) - q0[ok], axis=1)
        out.append(float(np.sqrt(np.mean(e * e))))
    return np.array(out)


def rms_true_inliers(cams, b, points):
    """RMS reprojection error over the true inliers whose point the solver kept."""
    r = project_observations(cams, b["ci"], points[b["pi"]]) - b["pix"]
    use = b["inlier"] & np.all(np.isfinite(r), axis=1)
    e = np.linalg.norm(r[use], axis=1)
    return float(np.sqrt(np.mean(e * e)))


def run_ours(b, trace=False):
    """``bundle_adjust`` on block ``b``; with ``trace`` the RMS over the true inliers after every
    iteration (from the callback, whose own time the history leaves out)."""
    curve = []

    def callback(entry, cams, pts):
        curve.append((entry["seconds"], rms_true_inliers(cams, b, pts)))

    t0, c0 = time.perf_counter(), time.process_time()
    res = bundle_adjust(b["cams"], b["ci"], b["pi"], b["pix"], fixed=[0], heights=b["heights"],
                        pointing_sigma_rad=POINTING_SIGMA_RAD, position_sigma_m=POSITION_SIGMA_M,
                        callback=callback if trace else None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall": wall, "cpu": cpu, "iterations": res.iterations, "rms": rms_true_inliers(res.cameras, b, res.points),
            "cam": camera_errors(res.cameras, b["true"], b["pts"]), "converged": res.converged, "result": res,
            "trace": curve}


def run_scipy(b, loss, ftol=1e-6):
    """scipy least_squares on the same objective: reprojection (robust), priors, heights."""
    import scipy.sparse
    from scipy.optimize import least_squares

    ci, pi, pix = b["ci"], b["pi"], b["pix"]
    n_c = len(b["cams"]) - 1
    m = len(b["pts"])
    corr = [PinholeCorrection(c) for c in b["cams"]]
    sig = np.array([POINTING_SIGMA_RAD] * 3 + [POSITION_SIGMA_M] * 3)
    h_obs = b["heights"].height_m
    groups = [np.nonzero(ci == j)[0] for j in range(len(b["cams"]))]
    trace = []
    t0 = time.perf_counter()

    def unpack(x):
        return [np.zeros(6)] + [x[6 * k: 6 * k + 6] for k in range(n_c)], x[6 * n_c:].reshape(m, 3)

    def fun(x):
        params, pts = unpack(x)
        r = np.empty((ci.size, 2))
        for j, sel in enumerate(groups):
            r[sel] = corr[j].project(params[j], pts[pi[sel]]) - pix[sel]
        r = np.nan_to_num(r, nan=1e3)
        e = np.linalg.norm(r[b["inlier"]], axis=1)
        trace.append((time.perf_counter() - t0, float(np.sqrt(np.mean(e * e)))))
        h = np.linalg.norm(pts, axis=1) - MOON.radius
        return np.concatenate([r.ravel(), x[: 6 * n_c] / np.tile(sig, n_c), (h - h_obs) / HEIGHT_SIGMA_M])

    n_obs = ci.size
    rows, cols = [], []
    k = np.arange(n_obs)
    for comp in range(2):
        for a in range(3):
            rows.append(2 * k + comp)
            cols.append(6 * n_c + 3 * pi + a)
        has_cam = ci > 0
        for a in range(6):
            rows.append((2 * k + comp)[has_cam])
            cols.append(6 * (ci[has_cam] - 1) + a)
    rows.append(2 * n_obs + np.arange(6 * n_c))
    cols.append(np.arange(6 * n_c))
    for a in range(3):
        rows.append(2 * n_obs + 6 * n_c + np.arange(m))
        cols.append(6 * n_c + 3 * np.arange(m) + a)
    r_, c_ = np.concatenate(rows), np.concatenate(cols)
    sparsity = scipy.sparse.csr_matrix((np.ones(r_.size), (r_, c_)), shape=(2 * n_obs + 6 * n_c + m, 6 * n_c + 3 * m))
    # timed from the same start as ours: the triangulation of the initial points
    t0 = time.perf_counter()
    c0 = time.process_time()
    x0 = np.concatenate([np.zeros(6 * n_c), triangulate(b["cams"], ci, pi, pix).ravel()])
    sol = least_squares(fun, x0, method="trf", jac_sparsity=sparsity, loss=loss, f_scale=1.0, x_scale="jac",
                        ftol=ftol, xtol=1e-10, gtol=1e-10, tr_solver="lsmr")
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    params, pts = unpack(sol.x)
    cams = [corr[j].corrected(params[j]) for j in range(len(params))]
    return {"wall": wall, "cpu": cpu, "iterations": int(sol.nfev), "rms": rms_true_inliers(cams, b, pts),
            "cam": camera_errors(cams, b["true"], b["pts"]), "converged": bool(sol.success), "trace": trace}


def median_runs(fn, repeats):
    runs = [fn() for _ in range(max(1, repeats))]
    order = np.argsort([r["wall"] for r in runs])
    best = runs[order[len(runs) // 2]]
    best["wall_all"] = [r["wall"] for r in runs]
    best["cpu_median"] = float(np.median([r["cpu"] for r in runs]))
    return best


def _git(*args):
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def main(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    load0 = os.getloadavg()
    lines = []
    started = time.perf_counter()

    # 1. the target of the issue
    n_cams, n_pts = (8, 600) if args.quick else (20, 2000)
    b = make_block(n_cams, n_pts, seed=1)
    noise_norm = b["noise"] * math.sqrt(2)
    ours = median_runs(lambda: run_ours(b), 1 if args.quick else args.repeats)
    ours_trace = run_ours(b, trace=True)["trace"]
    scipy_runs = {}
    for loss in (("soft_l1",) if args.quick else ("soft_l1", "huber")):
        scipy_runs[loss] = median_runs(lambda: run_scipy(b, loss), args.scipy_repeats)
    rows = [("ours: Schur-complement LM, Cauchy warm start + least-squares outlier rounds", ours)] + [
        (f"scipy least_squares trf, {loss}, jac_sparsity", r) for loss, r in scipy_runs.items()]
    lines += [
        f"## 1. {n_cams} cameras x {n_pts} points: {b['ci'].size} observations, 0.5 px noise, "
        f"{int((~b['inlier']).sum())} outliers (2 %)", "",
        "Same objective (reprojection with a robust loss of scale 1 px, priors of 1 mrad and 100 m on the "
        "corrections, heights to 2 m), same start (zero corrections, triangulated points). RMS over the "
        f"true inliers; the injected noise has an RMS norm of {noise_norm:.3f} px. Camera error: RMS pixel "
        "distance between the adjusted and the true camera's images of the ground points, median / max "
        "over the cameras.", "",
        "| solver | wall s (median) | CPU s | iterations / evaluations | RMS px | RMS / noise | camera error px (median / max) | reports converged | reached the noise |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def reached(r):  # within 1.5x of the injected noise, and the cameras within a pixel
        return r["rms"] <= 1.5 * noise_norm and r["cam"][1:].max() < 1.0

    for name, r in rows:
        lines.append(f"| {name} | {r['wall']:.2f} | {r['cpu_median']:.2f} | {r['iterations']} | {r['rms']:.3f} | "
                     f"{r['rms'] / noise_norm:.2f} | {np.median(r['cam'][1:]):.3f} / {r['cam'][1:].max():.3f} | "
                     f"{r['converged']} | {'yes' if reached(r) else 'no'} |")
    good = [r for r in scipy_runs.values() if reached(r)]
    lines.append("")
    if good:
        fastest = min(good, key=lambda r: r["wall"])
        lines.append(f"Against the fastest scipy run that reached the noise: {fastest['wall'] / ours['wall']:.1f}x "
                     f"faster in wall time, {fastest['cpu_median'] / ours['cpu_median']:.1f}x in CPU time.")
    else:
        lines.append("No scipy run reached the noise level.")
    lines += [f"Wall times of all our runs: {', '.join(f'{w:.2f}' for w in ours['wall_all'])} s "
              f"(target: under 5 s).", ""]

    # convergence plot
    fig, ax = plt.subplots(figsize=(7, 4.5))
    tr_ours = np.array(ours_trace)
    ax.plot(tr_ours[:, 0], tr_ours[:, 1], "o-", ms=3, label="ours (after each iteration, true inliers)")
    for loss, r in scipy_runs.items():
        tr = np.array(r["trace"])
        ax.plot(tr[:, 0], np.minimum.accumulate(tr[:, 1]), label=f"scipy trf {loss} (best so far, true inliers)")
    ax.axhline(noise_norm, color="grey", ls="--", lw=1, label="injected noise (RMS norm)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("elapsed seconds")
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title(f"{n_cams} cameras x {n_pts} points: RMS against time")
    ax.legend(fontsize=8)
    fig.tight_layout()

    # 2. accuracy against noise
    lines += ["## 2. Accuracy against the injected noise (10 cameras x 1000 points, 2 % outliers)", "",
              "RMS over the true inliers of the points kept; with tracks of ~6 views the unknowns absorb "
              "part of the noise, so the ratio sits below 1. Camera error as in section 1.", "",
              "| noise px | RMS after px | RMS / noise norm | camera error px (median / max) | outliers found | iterations |",
              "|---|---|---|---|---|---|"]
    for noise in ((0.5,) if args.quick else (0.25, 0.5, 1.0)):
        ba = make_block(10, 1000, noise=noise, seed=2)
        r = run_ours(ba)
        res = r["result"]
        found = np.sum(~res.inliers & ~ba["inlier"]) / max(1, np.sum(~ba["inlier"]))
        lines.append(f"| {noise} | {r['rms']:.3f} | {r['rms'] / (noise * math.sqrt(2)):.2f} | "
                     f"{np.median(r['cam'][1:]):.3f} / {r['cam'][1:].max():.3f} | {100 * found:.1f} % | {r['iterations']} |")
    lines.append("")

    # 3. scaling
    sizes = [(5, 1000), (10, 4000)] if args.quick else [(5, 1000), (10, 5000), (20, 10_000), (35, 25_000), (50, 50_000)]
    scal = []
    for nc, npt in sizes:
        bs = make_block(nc, npt, seed=3, overlap=3.0)
        r = median_runs(lambda: run_ours(bs), 1 if (args.quick or npt > 20_000) else args.repeats)
        scal.append((nc, npt, bs["ci"].size, r))
    obs = np.array([s[2] for s in scal], dtype=float)
    wall = np.array([s[3]["wall"] for s in scal])
    per_it = np.array([s[3]["wall"] / max(s[3]["iterations"], 1) for s in scal])
    slope = float(np.polyfit(np.log(obs), np.log(wall), 1)[0])
    slope_it = float(np.polyfit(np.log(obs), np.log(per_it), 1)[0])
    lines += ["## 3. Run time against block size", "",
              "Cameras on a grid at a third of a footprint, so a point is seen by 3-6 cameras whatever the "
              "block's size (a mosaic); otherwise as above.", "",
              "| cameras x points | observations | mean track length | wall s | iterations | s per iteration | us per observation-iteration | RMS / noise | camera error px (max) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for nc, npt, nobs, r in scal:
        it = max(r["iterations"], 1)
        lines.append(f"| {nc} x {npt} | {nobs} | {nobs / r['result'].point_valid.size:.1f} | {r['wall']:.2f} | "
                     f"{r['iterations']} | {r['wall'] / it:.3f} | {1e6 * r['wall'] / it / nobs:.2f} | "
                     f"{r['rms'] / noise_norm:.2f} | {r['cam'][1:].max():.3f} |")
    lines += ["", f"Power law fitted to wall time against observations: exponent {slope:.2f} (time per "
              f"iteration: {slope_it:.2f}); 1 is linear, 2 quadratic.", ""]
    fig2, ax2 = plt.subplots(figsize=(6, 4.5))
    ax2.loglog(obs, wall, "o-", label=f"wall time (exponent {slope:.2f})")
    ax2.loglog(obs, per_it, "s-", label=f"per iteration (exponent {slope_it:.2f})")
    ax2.loglog(obs, wall[0] * obs / obs[0], "k:", lw=1, label="linear from the smallest block")
    for (nc, npt, nobs, _), w in zip(scal, wall):
        ax2.annotate(f"{nc}x{npt // 1000}k", (nobs, w), fontsize=7, xytext=(3, -10), textcoords="offset points")
    ax2.set_xlabel("observations")
    ax2.set_ylabel("seconds")
    ax2.set_title("bundle_adjust run time against block size")
    ax2.legend(fontsize=8)
    fig2.tight_layout()

    load1 = os.getloadavg()
    header = [
        "# Bundle adjustment benchmark", "",
        "Generated by `benchmarks/bench_bundle.py` (do not edit by hand): "
        f"{datetime.datetime.now().isoformat(timespec='seconds')}, commit {_git('rev-parse', '--short', 'HEAD')}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}, BLAS threads {args.blas_threads}; load average {load0[0]:.1f} at the start, "
        f"{load1[0]:.1f} at the end; {time.perf_counter() - started:.0f} s in all.", "",
        "Blocks: pinhole cameras 50 km above a 600 m-relief patch, 10 deg field of view, 1000 x 1000 px; "
        "camera 0 exact and held, the others off by 10 px RMS of pointing and 5 m of position; outliers "
        "uniform in +-50 px; heights of the points known to 2 m.", "",
        "![convergence](bundle_convergence.png) ![scaling](bundle_scaling.png)", "",
    ]
    text = "\n".join(header + lines) + "\n"
    print(text)
    if not args.quick:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out.parent / "bundle_convergence.png", dpi=110)
        fig2.savefig(out.parent / "bundle_scaling.png", dpi=110)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, out)
        print(f"wrote {out}")


if __name__ == "__main__":
    main(ARGS)
