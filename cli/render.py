"""lunar-dem render: novel, shadow-free and relit views from a trained field."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import UsageError, add_common, emit, prepare_out_dir

EXAMPLES = """examples:
  lunar-dem render data/large_build --out renders                      # every dataset view, as imaged
  lunar-dem render data/large_build --out renders --view view_002 --shadow-free
  lunar-dem render data/large_build --out renders --sun-azimuth 90 --sun-elevation 1.5
  lunar-dem render data/large_build --out renders --camera other_view.json

BUILD is a `lunar-dem build` output directory (its checkpoints/field.pt is read) or a field file.
Each render is written as a float32 I/F TIFF and a PNG quick-look; --json lists them.
"""


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="render novel, shadow-free and relit views from a trained field",
                              description=__doc__, epilog=EXAMPLES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("build", help="build directory (or a saved field .pt file)")
    p.add_argument("--out", required=True, help="output directory (refused if it exists, unless --overwrite)")
    p.add_argument("--view", action="append", default=None, metavar="NAME",
                   help="dataset view to render (name or index; repeatable; default all)")
    p.add_argument("--camera", action="append", default=None, metavar="FILE",
                   help="render through this camera file instead (repeatable)")
    p.add_argument("--shadow-free", action="store_true", help="render with sun visibility 1 (no cast shadows)")
    p.add_argument("--sun-azimuth", type=float, default=None, metavar="DEG",
                   help="relight: sun azimuth, degrees clockwise from north at the site")
    p.add_argument("--sun-elevation", type=float, default=None, metavar="DEG", help="relight: sun elevation, degrees")
    p.add_argument("--step", type=float, default=1.0, help="render every STEP-th pixel (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    add_common(p)
    p.set_defaults(func=run)
    return p


def _field_path(build: Path) -> Path:
    if build.is_file():
        return build
    ckpt = build / "checkpoints" / "field.pt"
    if not ckpt.is_file():
        raise UsageError(f"{build} holds no trained field ({ckpt} is missing); give a build directory or a field file")
    return ckpt


def _view_indices(ds, views) -> list[int]:
    if not views:
        return list(range(len(ds.images)))
    names = {r.name: i for i, r in enumerate(ds.images)}
    out = []
    for v in views:
        if v in names:
            out.append(names[v])
        elif v.isdigit() and int(v) < len(ds.images):
            out.append(int(v))
        else:
            raise UsageError(f"--view {v!r}: no such view; the dataset has {', '.join(names)}")
    return out


def _save(out: Path, stem: str, image) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from lunar_satnerf.imageio import write_image

    arr = np.asarray(image, dtype=np.float64)
    tif = write_image(out / f"{stem}.tif", np.nan_to_num(arr, nan=0.0).astype(np.float32),
                      description=f"lunar-satnerf render {stem} (I/F)")
    finite = arr[np.isfinite(arr)]
    vmax = float(np.percentile(finite, 99.5)) if finite.size else 1.0
    png = out / f"{stem}.png"
    plt.imsave(png, np.nan_to_num(arr, nan=0.0), cmap="gray", vmin=0.0, vmax=vmax if vmax > 0 else 1.0)
    return {"tif": tif.name, "png": png.name, "mean_if": float(finite.mean()) if finite.size else None}


def run(args) -> int:
    from cameras import load_camera
    from lunar_satnerf.train import load_field

    build = Path(args.build)
    if not build.exists():
        raise UsageError(f"{build} does not exist; give a lunar-dem build output directory")
    if (args.sun_azimuth is None) != (args.sun_elevation is None):
        raise UsageError("give both --sun-azimuth and --sun-elevation to relight, or neither")
    if args.step < 1:
        raise UsageError(f"--step must be >= 1, got {args.step}")
    field_ = load_field(_field_path(build))
    ds = field_.dataset
    sun = None
    if args.sun_azimuth is not None:
        sun = ds.frame.direction(args.sun_azimuth, args.sun_elevation)
    out = prepare_out_dir(args.out, args.overwrite)
    out.mkdir(parents=True)
    renders = []
    if args.camera:
        if sun is None:
            raise UsageError("a --camera render needs a sun: give --sun-azimuth and --sun-elevation")
        for k, path in enumerate(args.camera):
            cam = load_camera(path, body=ds.body)
            img = field_.render_view(cam, sun_direction=sun, shadow_free=args.shadow_free, step=args.step)
            renders.append({"camera": str(path), **_save(out, f"camera_{k:02d}", img["radiance"])})
    else:
        for i in _view_indices(ds, args.view):
            img = field_.render_image(i, shadow_free=args.shadow_free, sun_direction=sun, step=args.step)
            tag = ("_shadowfree" if args.shadow_free else "") + ("_relit" if sun is not None else "")
            renders.append({"view": ds.images[i].name, **_save(out, f"{ds.images[i].name}{tag}", img["radiance"])})
    result = {"out": str(out), "renders": renders,
              "sun_direction": None if sun is None else [float(v) for v in sun.ravel()]}
    emit(args, result, "\n".join(f"wrote {out / r['tif']}" for r in renders))
    return 0
