"""Tiny synthetic datasets for the field's tests: an analytic terrain seen by pinhole cameras.

Independent of the scene simulator on purpose: the hard cases (an all-black view, a sun at
0.5 deg, one training view) need exact control, and these scenes take milliseconds to make.

The terrain is ``h(e, n)`` (metres above the sphere): a tilted plane, a Gaussian hill and a
bowl-shaped crater, with a striped albedo. Pixels are shaded with McEwen's lunar-Lambert
(:mod:`lunar_satnerf.photometry`) and, where asked, cast shadows from marching toward the sun.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cameras import MOON, LocalFrame, PinholeCamera
from cameras.io import save_camera
import json

from dem.altimetry import AltimetryShots, write_plain_csv
from lunar_satnerf.dataset import write_manifest
from lunar_satnerf.imageio import write_image
from lunar_satnerf.photometry import lunar_lambert, photometric_angles


def terrain(e, n, extent: float, relief: float):
    """Heights (m) of the analytic terrain at local east/north ``e``, ``n`` (m)."""
    s = extent / 100.0
    r_hill = np.hypot(e - 20.0 * s, n + 15.0 * s)
    r_crat = np.hypot(e + 18.0 * s, n - 12.0 * s)
    hill = 0.8 * relief * np.exp(-(r_hill / (14.0 * s)) ** 2)
    crater = np.where(r_crat < 16.0 * s, -relief * (1.0 - (r_crat / (16.0 * s)) ** 2), 0.0)
    tilt = 0.05 * relief * e / (50.0 * s)
    return hill + crater + tilt


def albedo(e, n, extent: float):
    s = extent / 100.0
    return 0.12 * (1.0 + 0.25 * np.sin(e / (7.0 * s)) * np.cos(n / (9.0 * s)))


def _gradient(e, n, extent, relief, eps):
    he = (terrain(e + eps, n, extent, relief) - terrain(e - eps, n, extent, relief)) / (2 * eps)
    hn = (terrain(e, n + eps, extent, relief) - terrain(e, n - eps, extent, relief)) / (2 * eps)
    return he, hn


def _intersect(o, d, extent, relief, z_top, z_bot, steps=400):
    """First crossing of local rays with the terrain (tangent-plane heights; curvature is
    below a millimetre for these scenes). Returns points (N, 3) and a hit mask."""
    t_top = (z_top - o[:, 2]) / d[:, 2]
    t_bot = (z_bot - o[:, 2]) / d[:, 2]
    ts = np.linspace(0.0, 1.0, steps)[None, :]
    t = t_top[:, None] + ts * (t_bot - t_top)[:, None]
    p = o[:, None, :] + t[..., None] * d[:, None, :]
    f = p[..., 2] - terrain(p[..., 0], p[..., 1], extent, relief)
    below = f <= 0
    hit = below.any(axis=1)
    k = np.where(hit, below.argmax(axis=1), steps - 1)
    k0 = np.clip(k - 1, 0, steps - 1)
    lo = np.take_along_axis(t, k0[:, None], 1)[:, 0]
    hi = np.take_along_axis(t, k[:, None], 1)[:, 0]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        pm = o + mid[:, None] * d
        fm = pm[:, 2] - terrain(pm[:, 0], pm[:, 1], extent, relief)
        lo = np.where(fm > 0, mid, lo)
        hi = np.where(fm > 0, hi, mid)
    return o + hi[:, None] * d, hit


def _lit(points, sun, extent, relief, z_top, steps=96):
    """1 where the sun direction from the point clears the terrain (cast shadows)."""
    horiz = max(math.hypot(sun[0], sun[1]), 1e-9)
    reach = (z_top - points[:, 2]).clip(0.0) / max(sun[2], 1e-3)
    reach = np.minimum(reach, 1.5 * extent / horiz)
    s = np.linspace(0.02, 1.0, steps)[None, :] * reach[:, None] + 0.05
    q = points[:, None, :] + s[..., None] * sun[None, None, :]
    clear = q[..., 2] > terrain(q[..., 0], q[..., 1], extent, relief) - 1e-6
    return clear.all(axis=1).astype(np.float64)


def make_dataset(root, *, size: int = 32, views: int = 3, extent: float = 100.0, relief: float = 12.0,
                 sun_elevation=40.0, sun_azimuth=120.0, shadows: bool = True, black=(), test_views: int = 0,
                 lon: float = 3.5, lat: float = 26.0, off_nadir: float = 20.0, altitude: float | None = None,
                 alt_pad: float = 0.25, seed: int = 0) -> Path:
    """Write a dataset directory and return it.

    ``views`` training views (plus ``test_views`` held out) from pinhole cameras ``altitude`` m
    (default 6 x extent) above the site, ``off_nadir`` degrees from the vertical at evenly
    spread azimuths, images ``size`` x ``size`` px covering the scene. ``sun_elevation`` /
    ``sun_azimuth`` (degrees, scalars or one per view); ``black`` lists views written all zero
    (permanently shadowed); ``shadows`` marks cast shadows in the images and the manifest.
    """
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "cameras").mkdir(exist_ok=True)
    frame = LocalFrame(lon, lat, 0.0, MOON)
    half = extent / 2.0
    z_top, z_bot = 1.2 * relief, -1.2 * relief
    alt_range = (z_bot - alt_pad * relief, z_top + alt_pad * relief)
    altitude = 6.0 * extent if altitude is None else altitude
    n_all = views + test_views
    sun_el = np.broadcast_to(np.asarray(sun_elevation, dtype=np.float64), (n_all,))
    sun_az = np.broadcast_to(np.asarray(sun_azimuth, dtype=np.float64), (n_all,))
    fov = 2.0 * math.degrees(math.atan(1.05 * half * math.cos(math.radians(off_nadir)) / altitude)) * 1.25
    entries = []
    for k in range(n_all):
        az = math.radians(360.0 * k / n_all + 15.0 * seed)
        off = math.radians(off_nadir)
        eye_local = np.array([altitude * math.tan(off) * math.sin(az), altitude * math.tan(off) * math.cos(az),
                              altitude])
        cam = PinholeCamera.look_at(frame.to_body(eye_local), frame.to_body([0.0, 0.0, 0.0]), width=size,
                                    height=size, fov_deg=fov)
        sun_body = frame.direction(sun_az[k], sun_el[k])
        sun_local = frame.dirs_to_local(sun_body)
        pix = cam.pixel_grid().reshape(-1, 2)
        o_b, d_b = cam.rays(pix)
        o, d = frame.to_local(o_b), frame.dirs_to_local(d_b)
        pts, hit = _intersect(o, d, extent, relief, z_top, z_bot)
        he, hn = _gradient(pts[:, 0], pts[:, 1], extent, relief, 1e-3 * extent)
        normal = np.stack([-he, -hn, np.ones_like(he)], -1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        mu0, mu, alpha = photometric_angles(normal, sun_local[None, :], -d)
        refl = lunar_lambert(mu0, mu, alpha)
        lit = _lit(pts, sun_local, extent, relief, z_top) if shadows else 1.0
        ambient = 0.02
        img = albedo(pts[:, 0], pts[:, 1], extent) * (refl * lit + ambient * (1.0 - lit))
        img = np.where(hit, img, 0.0)
        if k in black:
            img = np.zeros_like(img)
        name = f"view{k:02d}"
        write_image(root / "images" / f"{name}.tif", img.reshape(size, size).astype(np.float32))
        save_camera(cam, root / "cameras" / f"{name}.json")
        entries.append({"name": name, "image": f"images/{name}.tif", "camera": f"cameras/{name}.json",
                        "sun_direction": sun_body.tolist(), "units": "I/F",
                        "split": "train" if k < views else "test"})
    gsd = 2.0 * altitude * math.tan(math.radians(fov / 2.0)) / size
    write_manifest(root, {
        "site": {"lon": lon, "lat": lat}, "bounds": {"east": [-half, half], "north": [-half, half]},
        "altitude_range": list(alt_range), "gsd_m": gsd,
        "effects": ["cast_shadows"] if shadows else [], "reflectance": "lunar-lambert",
        "images": entries, "notes": f"synthetic test scene extent={extent} relief={relief}",
    })
    return root


def write_shots(root, e, n, u, track=None):
    """LOLA-like shots at local ``(e, n, u)`` metres (with a ``track`` column where given),
    written as ``altimetry/lola.csv`` and listed in the manifest of the dataset at ``root``;
    returns ``root``."""
    root = Path(root)
    m = json.loads((root / "scene.json").read_text())
    frame = LocalFrame(m["site"]["lon"], m["site"]["lat"], 0.0)
    lon, lat, h = frame.local_to_lonlat(np.c_[e, n, u])
    (root / "altimetry").mkdir(exist_ok=True)
    track = None if track is None else np.asarray(track, dtype=np.int64)
    write_plain_csv(root / "altimetry" / "lola.csv", AltimetryShots(lon=lon, lat=lat, height_m=h, track=track))
    m["altimetry"] = ["altimetry/lola.csv"]
    write_manifest(root, {k: v for k, v in m.items() if k not in ("format", "version")})
    return root
