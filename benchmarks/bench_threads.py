"""A standard build's time with torch's old thread count and with the shared one, alone and two
side by side -> docs/benchmarks/threads.md (+ threads.json, one row per build).

"Before" is what a build did until now: torch's default pool, one thread per core the process
may use (``--threads N`` with N that count reproduces it); "after" is the default now
(:mod:`lunar_satnerf.threads`: the usable cores shared among the builds running on them, checked
again at every training record). Each case runs real ``lunar-dem build`` processes (the standard
quality, default model) on the same simulated dataset, started together when side by side; a
row records each build's wall time, training steps and seconds, its thread count and the
machine's load average (the machine is shared: compare rows of one run).

    nice -n 19 .venv/bin/python benchmarks/bench_threads.py
    nice -n 19 .venv/bin/python benchmarks/bench_threads.py --iters 250    # crowded machine: seconds per step
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DOCS = ROOT / "docs" / "benchmarks"


def _parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", default=str(ROOT / "bench_out" / "threads"))
    p.add_argument("--cases", default="before-pair,after-pair,before-alone,after-alone")
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--timeout", type=float, default=3600.0, help="longest wall time of one case, seconds")
    p.add_argument("--iters", type=int, default=None,
                   help="training steps of each build (default: the standard quality's); on a crowded machine a "
                        "shorter build still gives the seconds per step, which is what the threads change")
    p.add_argument("--report", action="store_true", help="only rewrite the page from --rows")
    p.add_argument("--rows", default=str(DOCS / "threads.json"))
    p.add_argument("--out", default=str(DOCS / "threads.md"))
    return p.parse_args(argv)


def dataset(cache: Path, views: int, size: int) -> Path:
    from lunar_satnerf.scene import simulate

    out = cache / f"large_{views}x{size}"
    if not (out / "scene.json").is_file():
        simulate("large", out, views=views, size=size, overwrite=True)
    return out


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                             "OPENBLAS_NUM_THREADS", "LUNAR_DEM_THREADS")}
    return {**env, "PYTHONPATH": str(ROOT)}


def run_case(case: str, ds: Path, cache: Path, timeout: float, iters: int | None = None) -> list[dict]:
    """``before-pair`` / ``after-pair``: two builds started together; ``-alone``: one."""
    from lunar_satnerf.threads import usable_cores

    mode, layout = case.split("-")
    n = 2 if layout == "pair" else 1
    extra = ["--threads", str(usable_cores())] if mode == "before" else []
    extra += ["--iters", str(int(iters))] if iters else []
    procs, t0, load0 = [], time.perf_counter(), os.getloadavg()[0]
    for k in range(n):
        out = cache / "builds" / f"{case}_{k}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [sys.executable, "-m", "cli.main", "build", str(ds), "--out", str(out), "-q", *extra]
        procs.append((out, subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                                            stderr=subprocess.PIPE, text=True)))
    rows = []
    for out, p in procs:
        try:
            _, err = p.communicate(timeout=max(1.0, timeout - (time.perf_counter() - t0)))
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        wall = time.perf_counter() - t0
        row = {"case": case, "mode": mode, "builds": n, "iters_requested": iters, "wall_s": wall,
               "returncode": p.returncode,
               "load_start": load0, "load_end": os.getloadavg()[0],
               "date": datetime.datetime.now().isoformat(timespec="seconds")}
        rep = out / "report.json"
        if p.returncode == 0 and rep.is_file():
            r = json.loads(rep.read_text())
            row.update(steps=r["training"]["iters"], train_s=r["timings"]["train"], total_s=r["timings"]["total"],
                       s_per_step=r["timings"]["train"] / max(r["training"]["iters"], 1),
                       threads=r.get("threads"), mae_m=(r.get("truth") or {}).get("mae"))
        else:
            row["error"] = (err or "").strip().splitlines()[-1:] or ["timed out"]
        rows.append(row)
    return rows


def write_report(rows: list, path: Path) -> None:
    lines = ["# Threads: a standard build alone and two side by side, before and after", "",
             "Generated by `benchmarks/bench_threads.py`. Every row is one `lunar-dem build` process (standard "
             "quality, default model; `steps` as the row says: a shortened build still gives the seconds "
             "per step) of the same simulated dataset; `before` runs it with torch's old pool "
             "(`--threads` = the usable cores, what torch chose by itself), `after` with the default share "
             "(`lunar_satnerf.threads`; `load-aware`: the share also capped by the cores other work leaves free). "
             "Wall seconds from the start of the case; `load`: the 1-minute load "
             "average at its start and end on this 2-core machine (other engineers' work included).", "",
             "| case | build | threads | steps | train s | s per step | total s | wall s | load | DEM MAE m |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        th = r.get("threads") or {}
        # rows of builds whose share also counted the machine's load say so
        src = f"{th.get('source')}, load-aware" if "machine_load" in th and th.get("source") == "shared" \
            else th.get("source")
        thr = f"{th.get('torch')} ({src})" if th else "-"
        if "error" in r:
            lines.append(f"| {r['case']} | - | - | - | - | - | - | {r['wall_s']:.0f} | "
                         f"{r['load_start']:.1f}-{r['load_end']:.1f} | failed: {r['error'][0]} |")
            continue
        mae = "-" if r.get("mae_m") is None else f"{r['mae_m']:.3f}"
        sps = "-" if r.get("s_per_step") is None else f"{r['s_per_step']:.3f}"
        lines.append(f"| {r['case']} | {r['builds']} | {thr} | {r['steps']} | {r['train_s']:.0f} | {sps} | "
                     f"{r['total_s']:.0f} | {r['wall_s']:.0f} | {r['load_start']:.1f}-{r['load_end']:.1f} | {mae} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    args = _parse(argv)
    rows_path = Path(args.rows)
    rows = json.loads(rows_path.read_text()) if rows_path.is_file() else []
    if args.report:
        write_report(rows, Path(args.out))
        return
    cache = Path(args.cache)
    ds = dataset(cache, args.views, args.size)
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        new = run_case(case, ds, cache, args.timeout, args.iters)
        rows += new
        rows_path.write_text(json.dumps(rows, indent=1) + "\n")
        write_report(rows, Path(args.out))
        for r in new:
            print(case, {k: r.get(k) for k in ("wall_s", "steps", "train_s", "returncode")}, flush=True)


if __name__ == "__main__":
    main()
