"""``lunar-dem simulate``: write a synthetic lunar dataset (images, cameras, LOLA shots, truth)."""

from __future__ import annotations

import argparse
import logging

from lunar_satnerf.scene.spec import RIGS, SENSORS

from .common import UsageError, add_common, emit

log = logging.getLogger("lunar-dem.simulate")

EXAMPLES = """examples:
  lunar-dem simulate --preset large --out data/large
  lunar-dem simulate --preset small --out data/small --views 3 --size 64 --seed 7
  lunar-dem simulate --preset polar --out data/polar --effects cast_shadows,secondary_illumination
  lunar-dem simulate --spec my_scene.toml --out data/mine --effects ""
  lunar-dem simulate --preset small --out data/hemi --rig hemisphere --views 100 --emission 0,70
  lunar-dem simulate --preset large --out data/ring --rig orbital-ring --views 20 --off-nadir 30 \
      --sensor pinhole --distance 617000 --focal-px 2055674.48 --size 1200      (the seed paper's orbital rig)
  lunar-dem simulate --preset small --out data/colmap --rig hemisphere --views 12 --size 512 --sun 135,40

rigs (--rig; default: the scene's):
  stratified    emission spread over the scene's range, azimuths around the circle, jittered
  orbital-ring  every view --off-nadir degrees from the vertical, azimuths evenly around a ring
  hemisphere    an even golden-angle spiral over the cap of --emission MIN,MAX degrees

effects (simulated only when declared; --effects "" for none, default: the preset's):
  cast_shadows, secondary_illumination, sensor_noise, psf_blur, attitude_jitter, pointing_bias
presets:
  small  5 x 5 m, 0.75 m relief, pinhole views from a hemisphere
  large  700 x 700 m crater field, 67.4 m relief, orbital pushbroom views 0-30 deg off nadir
  polar  ~2 km at 89.5 S, a permanently shadowed crater floor, sun <= 1.5 deg, pushbroom views
"""


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        name,
        help="write a synthetic lunar dataset with known truth",
        description=(
            "Simulate a lunar scene (terrain, albedo, sun, reflectance, sensors and the declared "
            "effects) and write its dataset directory: scene.json, images/, cameras/, "
            "altimetry/lola.csv, truth/ (dem.tif, albedo.tif, points.ply, shadow masks) and "
            "quicklook.png. The same seed gives the same files."
        ),
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--preset", choices=("small", "large", "polar"), help="a built-in scene")
    src.add_argument("--spec", metavar="SCENE.toml", help="a scene spec file (TOML or JSON)")
    p.add_argument("--out", metavar="DIR", required=True, help="dataset directory to create")
    p.add_argument("--views", type=int, metavar="N", help="number of views (default: the scene's)")
    p.add_argument("--size", type=int, metavar="PX",
                   help="image width in pixels (samples per line), and its height unless --lines is given")
    p.add_argument("--seed", type=int, metavar="S", help="random seed (default: the scene's)")
    p.add_argument("--effects", metavar="A,B,...",
                   help='comma-separated effects to simulate, "" for none (default: the scene\'s)')
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier `lunar-dem simulate` dataset in --out (only a folder it wrote), once complete")
    g = p.add_argument_group("views (default: the scene's)")
    g.add_argument("--rig", choices=RIGS, help="layout of the views (see below)")
    g.add_argument("--off-nadir", type=float, metavar="DEG", help="orbital-ring: the ring's angle from the vertical")
    g.add_argument("--emission", type=_pair, metavar="MIN,MAX", help="range of emission angles, degrees")
    g.add_argument("--sensor", choices=SENSORS, help="camera model of the views")
    g.add_argument("--distance", type=float, metavar="M",
                   help="pinhole: camera distance from the aim point; pushbroom / rpc: orbit altitude (metres)")
    g.add_argument("--focal-px", type=float, metavar="PX", help="pinhole: focal length in pixels")
    g.add_argument("--lines", type=int, metavar="N",
                   help="pushbroom / rpc: image height in lines (default --size; an LROC NAC frame is 5064 "
                        "samples x up to 52224 lines); simulated and written block by block")
    g.add_argument("--sun", type=_pair, metavar="AZ,EL",
                   help="one Sun for every view: azimuth (clockwise from north) and elevation, degrees")
    add_common(p)
    p.set_defaults(func=run)
    return p


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want two numbers A,B, got {text!r}") from None
    return a, b


#: flag -> scene-spec field path (lunar_satnerf.scene.with_overrides) of the view options
_VIEW_FLAGS = {"rig": "views__rig", "off_nadir": "views__off_nadir_deg", "emission": "views__emission_deg",
               "sensor": "views__sensor", "distance": "views__distance_m", "focal_px": "views__focal_px",
               "lines": "views__lines_px"}


def _view_overrides(args) -> dict:
    out = {path: getattr(args, flag) for flag, path in _VIEW_FLAGS.items() if getattr(args, flag) is not None}
    if args.sun is not None:
        az, el = args.sun
        out["views__sun__azimuth_deg"] = (az, az)
        out["views__sun__elevation_deg"] = (el, el)
    return out


def run(args) -> int:
    from lunar_satnerf.scene import simulate
    from lunar_satnerf.scene.simulate import resolve_spec

    for key in ("views", "size", "lines"):
        v = getattr(args, key)
        if v is not None and v <= 0:
            raise UsageError(f"--{key} must be a positive integer, got {v}")
    spec = resolve_spec(args.preset if args.preset else args.spec)
    if args.spec and not str(args.spec).lower().endswith((".toml", ".json")):
        raise UsageError(f"--spec {args.spec}: give a .toml or .json scene spec")
    from lunar_satnerf.outputs import check_out

    check_out(args.out, subcommand="simulate", overwrite=args.overwrite, inputs=[args.spec] if args.spec else (),
              empty_ok=True)
    overrides = {k: getattr(args, k) for k in ("views", "size", "seed", "effects") if getattr(args, k) is not None}
    overrides.update(_view_overrides(args))
    path = simulate(spec, args.out, overwrite=args.overwrite, **overrides)
    from lunar_satnerf.dataset import load_dataset

    ds = load_dataset(path)
    result = {"out": str(path), "images": len(ds.images), "effects": ds.effects, "effect_seconds": ds.effect_seconds,
              "gsd_m": ds.gsd_m, "altitude_range": list(ds.altitude_range)}
    emit(args, result, f"wrote {len(ds.images)} views to {path} (effects: {', '.join(ds.effects) or 'none'})")
    return 0
