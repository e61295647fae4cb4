"""Scene simulator: the cost of each effect per view -> docs/benchmarks/simulator.md (+ PNG).

Measured on the presets at their default image sizes (``large`` 512 x 512, ``polar`` 384 x 384):

* **base render**: rays, exact terrain intersection, normals, photometry, albedo -- what every
  view costs with no effect declared (the baseline of the ratios);
* each effect on its own, as the simulator runs it: ``cast_shadows`` (the once-per-scene shadow
  lookups, then solar-disc visibility per view), ``secondary_illumination`` (form factors once,
  then the scattered irradiance per view; with shadowed sources, as ``polar`` declares it),
  ``sensor_noise`` (exposure, Poisson and read noise, ADC), ``psf_blur``, ``attitude_jitter``
  (building the jittered orbital camera), ``pointing_bias`` (the perturbed camera);
* the speed target of issue 4: one 512 x 512 view of ``large`` with cast shadows (base render +
  shadow visibility) in under 5 s;
* what each further bounce of ``secondary_illumination`` costs (``scattering.bounces`` = 1 ... 4
  on ``polar``: the scattered irradiance per view, the form factors being shared) and what it adds
  on the permanently shadowed floor (mean scattered irradiance of the floor's patches, in units of
  the solar irradiance: the light the floor's I/F is made of).

Every number is a median over the views and ``--repeats`` runs, process CPU seconds (the
machine loses up to half its CPU to its host at times, so wall time is also reported, and the
ratios to the base render measured in the same run are what to compare). BLAS is single-
threaded (``--blas-threads``) as in the tests.

Run from the repository root: ``.venv/bin/python benchmarks/bench_simulator.py`` (a few
minutes); ``--quick`` for a smoke run at 128 px with one repeat, writing nothing.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--blas-threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="128 px, 1 repeat, nothing written")
    p.add_argument("--out", default="docs/benchmarks/simulator.md")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:
    os.environ["OPENBLAS_NUM_THREADS"] = str(ARGS.blas_threads)
    os.environ["OMP_NUM_THREADS"] = str(ARGS.blas_threads)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import datetime  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


class _Clock:
    """CPU and wall seconds of a block."""

    def __enter__(self):
        self.c0, self.w0 = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.cpu = time.process_time() - self.c0
        self.wall = time.perf_counter() - self.w0


def _median(xs):
    return float(statistics.median(xs)) if xs else float("nan")


def bench_preset(name: str, size: int, views: int, repeats: int, effects) -> dict:
    """Per-view and once-per-scene costs of ``effects`` on preset ``name``."""
    from lunar_satnerf.scene import sensors
    from lunar_satnerf.scene.noise import apply_sensor_noise, choose_exposure
    from lunar_satnerf.scene.presets import preset
    from lunar_satnerf.scene.psf import apply_psf
    from lunar_satnerf.scene.render import render_view
    from lunar_satnerf.scene.scattering import FormFactors
    from lunar_satnerf.scene.shadows import ShadowCaster
    from lunar_satnerf.scene.simulate import _rng, build_scene
    from lunar_satnerf.scene.spec import with_overrides

    spec = with_overrides(preset(name), views=views, size=size, effects=list(effects))
    with _Clock() as c:
        built = build_scene(spec)
    scene, frame, hf = built.scene, built.frame, built.hf
    out = {"preset": name, "size": size, "views": views, "terrain_nodes": hf.shape, "build_scene": c.cpu,
           "once": {}, "per_view": {}, "wall_per_view": {}}
    cams = []
    for v in built.views:
        v.sun_body = frame.direction(v.sun_azimuth_deg, v.sun_elevation_deg)
        th = float(hf.height(v.target_east_m, v.target_north_m))
        cams.append((v, sensors.build_camera(spec, frame, v, th), th))

    def per_view(key, fn):
        cpu, wall = [], []
        for _ in range(repeats):
            for v, cam, th in cams:
                with _Clock() as k:
                    fn(v, cam, th)
                cpu.append(k.cpu)
                wall.append(k.wall)
        out["per_view"][key] = _median(cpu)
        out["wall_per_view"][key] = _median(wall)

    images = {}

    def base(v, cam, th):
        images[v.index] = render_view(scene, cam, v.sun_body)

    per_view("base render", base)

    if "cast_shadows" in effects:
        from lunar_satnerf.scene.raytrace import intersect

        with _Clock() as k:
            scene.caster = ShadowCaster(hf)
        out["once"]["cast_shadows"] = k.cpu
        hits = {}
        for v, cam, th in cams:   # the hit points and normals of each view (the base render's work)
            o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
            o, d = frame.to_local(o), frame.dirs_to_local(d)
            t, hit = intersect(hf, o, d)
            p = o[hit] + t[hit, None] * d[hit]
            hits[v.index] = (p, hf.normals(p))

        def shadows(v, cam, th):
            p, nrm = hits[v.index]
            scene.caster.visibility(p, frame.dirs_to_local(v.sun_body), spec.shadows.solar_disc_deg, normals=nrm)

        per_view("cast_shadows", shadows)

    if "secondary_illumination" in effects:
        e0, e1, n0, n1 = built.bounds
        m = 0.25 * max(e1 - e0, n1 - n0)
        with _Clock() as k:
            ff = FormFactors(hf, built.albedo, spec.scattering.patches, spec.scattering.azimuths,
                             region=(e0 - m, e1 + m, n0 - m, n1 + m))
        out["once"]["secondary_illumination"] = k.cpu
        caster = scene.caster

        def secondary(v, cam, th):
            s = frame.dirs_to_local(v.sun_body)
            vis = None if caster is None else (lambda p, n: caster.visibility(p, s, spec.shadows.solar_disc_deg, normals=n))
            ff.irradiance(s, scene.model, scene.params, vis)

        per_view("secondary_illumination", secondary)
        out["bounces"] = bounce_rows(ff, scene, spec, cams, caster, per_view, repeats)

    def noise(v, cam, th):
        img = images[v.index]
        shadowed = (img.shadow_mask > 0) & img.hit
        t = choose_exposure(spec.noise, v.exposure, img.i_over_f, shadowed)
        apply_sensor_noise(spec.noise, img.i_over_f, t, _rng(0, 7, v.index))

    per_view("sensor_noise", noise)
    per_view("psf_blur", lambda v, cam, th: apply_psf(images[v.index].i_over_f, spec.psf.sigma_px))
    if spec.views.sensor in ("pushbroom", "rpc"):
        def jitter(v, cam, th):
            terms = sensors.jitter_terms(spec, v, _rng(0, 5, v.index))
            sensors.build_camera(spec, frame, v, th, jitter=terms)

        per_view("attitude_jitter", jitter)
    per_view("pointing_bias", lambda v, cam, th: sensors.bias_camera(spec, cam, v, _rng(0, 6, v.index)))
    return out


#: the permanently shadowed floor of ``polar``: the 800 m crater's centre and a radius inside its floor
POLAR_FLOOR = (60.0, -40.0, 250.0)


def bounce_rows(ff, scene, spec, cams, caster, per_view, repeats, max_bounces: int = 4) -> list[dict]:
    """Per bounce count: the per-view cost of the scattered irradiance and its mean on the floor."""
    ce, cn, radius = POLAR_FLOOR
    floor = np.hypot(ff.east - ce, ff.north - cn) < radius
    rows = []
    for b in range(1, max_bounces + 1):
        floor_e = []

        def run(v, cam, th, b=b):
            s = scene.frame.dirs_to_local(v.sun_body)
            vis = None if caster is None else (lambda p, n: caster.visibility(p, s, spec.shadows.solar_disc_deg, normals=n))
            e = ff.irradiance(s, scene.model, scene.params, vis, bounces=b)
            floor_e.append(float(e.ravel()[floor].mean()) if floor.any() else float("nan"))

        key = f"secondary_illumination, {b} bounce{'s' if b > 1 else ''}"
        per_view(key, run)
        rows.append({"bounces": b, "key": key, "floor_irradiance": float(np.median(floor_e)),
                     "floor_patches": int(floor.sum()),
                     "further_s": _further_bounces_s(ff, b) if b > 1 else None})
    return rows


def _further_bounces_s(ff, bounces: int, repeats: int = 20) -> float:
    """CPU seconds of bounces 2 ... ``bounces`` alone (:func:`multiple_bounces` on the scene's form
    factors), median of ``repeats``: the part of a view's cost that grows with ``bounces``, too
    small to see beside the shadow visibility of the sources in one view's time. It includes one
    float64 copy of the form factors, made whatever the count."""
    from lunar_satnerf.scene.scattering import multiple_bounces

    first = np.ones(ff.form.shape[0])
    times = []
    for _ in range(repeats):
        with _Clock() as k:
            multiple_bounces(ff.form, ff.albedo.ravel(), first, bounces)
        times.append(k.cpu)
    return _median(times)


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def _bounce_table(r) -> list[str]:
    rows = r["bounces"]
    base = r["per_view"]["base render"]
    first = rows[0]["floor_irradiance"]
    out = [f"### `{r['preset']}`: each bounce of `secondary_illumination` (`scattering.bounces`)", "",
           f"Per view: the scattered irradiance with `bounces` scatterings (the once-per-scene form factors are "
           f"shared; mostly the solar visibility of the source patches); `bounces 2 ... n alone`: the CPU time of "
           f"the further bounces by themselves (one product with the form factors each, after one float64 copy of "
           f"them; median of 20); on the permanently shadowed floor ({rows[0]['floor_patches']} patches within "
           f"{POLAR_FLOOR[2]:.0f} m of the 800 m crater's centre), the mean scattered irradiance (solar "
           "irradiance units: the floor's I/F is albedo x this), median over the views.", "",
           "| bounces | per view (s) | bounces 2 ... n alone (ms) | per view / base render | floor irradiance | "
           "vs 1 bounce | added by the last bounce |", "|---:|---:|---:|---:|---:|---:|---:|"]
    prev_e = None
    for row in rows:
        t = r["per_view"][row["key"]]
        e = row["floor_irradiance"]
        dt = "-" if row.get("further_s") is None else f"{1e3 * row['further_s']:.2f}"
        de = "-" if prev_e is None else f"{100.0 * (e - prev_e) / prev_e:+.1f} %"
        out.append(f"| {row['bounces']} | {t:.3f} | {dt} | {t / base:.2f} | {e:.3e} | {e / first:.3f} | {de} |")
        prev_e = e
    return out + [""]


def write_report(results, path: Path, target_s: float = 5.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = ["# Scene simulator: cost of each effect per view", "",
             f"Generated by `benchmarks/bench_simulator.py` on {datetime.date.today().isoformat()} ({_machine()}).",
             "Process CPU seconds, medians over the views and repeats; wall seconds in brackets (the host",
             "takes CPU at times: compare ratios, measured in the same run, to the base render).", ""]
    large = next(r for r in results if r["preset"] == "large")
    pv = large["per_view"]
    view_time = pv["base render"] + pv.get("cast_shadows", 0.0)
    verdict = "meets" if view_time < target_s else "misses"
    once = large["once"].get("cast_shadows", 0.0)
    lines += [f"**Speed target**: one {large['size']} x {large['size']} view of `large` with cast shadows "
              f"(base render + shadow visibility) takes **{view_time:.2f} s** "
              f"(render {pv['base render']:.2f} s + shadows {pv.get('cast_shadows', 0.0):.2f} s), which {verdict} the "
              f"{target_s:.0f} s target; {view_time + once:.2f} s with the once-per-scene shadow lookups "
              f"({once:.2f} s) charged to that one view.", ""]
    for r in results:
        base = r["per_view"]["base render"]
        lines += [f"## `{r['preset']}` at {r['size']} x {r['size']} px ({r['views']} views, terrain "
                  f"{r['terrain_nodes'][0]} x {r['terrain_nodes'][1]} nodes; scene built in {r['build_scene']:.2f} s)", "",
                  "| effect | once per scene (s) | per view (s) | per view / base render |", "|---|---|---|---|"]
        for key, val in r["per_view"].items():
            if ", " in key and "bounce" in key:       # in the bounce table below
                continue
            once = r["once"].get(key)
            once_s = f"{once:.3f}" if once is not None else "-"
            wall = r["wall_per_view"].get(key, float("nan"))
            lines.append(f"| {key} | {once_s} | {val:.3f} ({wall:.3f}) | {val / base:.2f} |")
        lines.append("")
        if r.get("bounces"):
            lines += _bounce_table(r)
    lines += ["Notes: `cast_shadows` per view is the solar-disc visibility of every hit point (the render",
              "itself is the base); `secondary_illumination` per view includes the shadow visibility of",
              "its source samples (the `polar` preset declares both); `attitude_jitter` and `pointing_bias`",
              "cost only the construction of the perturbed camera (the image costs the base render)."]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, len(results), figsize=(5.5 * len(results), 3.6))
    axes = np.atleast_1d(axes)
    for ax, r in zip(axes, results):
        keys = [k for k in r["per_view"] if not (", " in k and "bounce" in k)]
        vals = [r["per_view"][k] for k in keys]
        ax.barh(keys, vals, color="0.45")
        ax.set_xscale("log")
        ax.set_xlabel("CPU seconds per view")
        ax.set_title(f"{r['preset']} {r['size']} px")
        if r["preset"] == "large":
            ax.axvline(target_s, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=110)


def main():
    size_large, size_polar = (128, 128) if ARGS.quick else (512, 384)
    repeats = 1 if ARGS.quick else ARGS.repeats
    results = [
        bench_preset("large", size_large, ARGS.views, repeats, ("cast_shadows",)),
        bench_preset("polar", size_polar, ARGS.views, repeats, ("cast_shadows", "secondary_illumination")),
    ]
    for r in results:
        print(r["preset"], {k: round(v, 3) for k, v in r["per_view"].items()}, {k: round(v, 3) for k, v in r["once"].items()})
    if not ARGS.quick:
        write_report(results, Path(ARGS.out))
        print("wrote", ARGS.out)


if __name__ == "__main__":
    main()
