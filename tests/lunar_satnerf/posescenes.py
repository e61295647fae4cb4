"""Tiny datasets for the pose-refinement tests: known biases, ``true_camera`` files, LOLA shots.

:func:`biased_dataset` writes a :func:`tests.lunar_satnerf.synthetic.make_dataset` scene (pinhole
views of the analytic terrain) whose delivered cameras are rotated by a chosen number of pixels
(or shifted by a chosen ground translation), the rendering cameras written as ``true_camera``,
and optionally LOLA shots of the analytic terrain. :func:`simulated` runs the scene simulator
(pushbroom or RPC views) at a few dozen pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cameras import LocalFrame, PinholeCamera, load_camera, save_camera
from cameras.rotations import axis_angle_to_matrix
from lunar_satnerf.dataset import write_manifest
from tests.lunar_satnerf.synthetic import make_dataset, terrain


def biased_dataset(root, *, bias_px=None, shift_m=None, lola: bool = False, extent: float = 100.0,
                   relief: float = 12.0, **kw) -> Path:
    """A synthetic dataset whose cameras are biased (see the module docstring).

    ``bias_px``: ``{view index: (col px, row px)}`` rotations of the delivered camera (about its
    x and y axes, so the image moves by about that many pixels); ``shift_m``: a body-fixed
    translation of every delivered camera's centre (the same for all: a pure datum shift);
    ``lola``: write ``altimetry/lola.csv`` with shots of the true terrain on a grid.
    """
    root = Path(make_dataset(root, extent=extent, relief=relief, **kw))
    m = json.loads((root / "scene.json").read_text())
    for k, e in enumerate(m["images"]):
        cam = load_camera(root / e["camera"])
        save_camera(cam, root / "cameras" / f"{e['name']}_true.json")
        e["true_camera"] = f"cameras/{e['name']}_true.json"
        bx, by = (bias_px or {}).get(k, (0.0, 0.0))
        R = axis_angle_to_matrix(np.array([-by, bx, 0.0]) / cam.K[0, 0]) @ cam.R
        centre = cam.center + (np.zeros(3) if shift_m is None else np.asarray(shift_m, dtype=np.float64))
        save_camera(PinholeCamera(cam.K, R, -R @ centre, cam.width, cam.height), root / e["camera"])
    if lola:
        m["altimetry"] = [_write_lola(root, m, extent, relief)]
    write_manifest(root, {k: v for k, v in m.items() if k not in ("format", "version")})
    return root


def _write_lola(root: Path, m: dict, extent: float, relief: float) -> str:
    from dem.altimetry import AltimetryShots, write_lola_csv

    half = 0.45 * extent
    e, n = np.meshgrid(np.linspace(-half, half, 15), np.linspace(-half, half, 15))
    e, n = e.ravel(), n.ravel()
    frame = LocalFrame(m["site"]["lon"], m["site"]["lat"], 0.0)
    # the scene's heights are tangent-plane heights; a shot's height is above the sphere
    lon, lat, height = frame.local_to_lonlat(np.stack([e, n, terrain(e, n, extent, relief)], -1))
    (root / "altimetry").mkdir(exist_ok=True)
    write_lola_csv(root / "altimetry" / "lola.csv", AltimetryShots(lon=lon, lat=lat, height_m=height))
    return "altimetry/lola.csv"


def simulated(root, sensor: str, *, size: int = 24, views: int = 3, effects: str = "pointing_bias",
              altimetry: bool = False, **more) -> Path:
    """A tiny simulated ``large`` scene seen by ``sensor`` views (``pushbroom`` or ``rpc``)."""
    from lunar_satnerf.scene import preset, simulate

    return simulate(preset("large"), root, views=views, size=size, seed=1, effects=effects, views__sensor=sensor,
                    altimetry__enabled=altimetry, output__quicklook=False, **more)


def shift_cameras(root, shift_body) -> Path:
    """Move every delivered pushbroom camera of a dataset by the same body-fixed vector (metres),
    keeping the unmoved one as ``true_camera``: a pure datum error."""
    root = Path(root)
    m = json.loads((root / "scene.json").read_text())
    for e in m["images"]:
        cam = load_camera(root / e["camera"])
        save_camera(cam, root / "cameras" / f"{e['name']}_true.json")
        e["true_camera"] = f"cameras/{e['name']}_true.json"
        off = np.asarray(cam.correction.position_offset) + np.asarray(shift_body, dtype=np.float64)
        save_camera(cam.with_correction(position_offset=off, attitude_offset=cam.correction.attitude_offset),
                    root / e["camera"])
    write_manifest(root, {k: v for k, v in m.items() if k not in ("format", "version")})
    return root
