"""Mitsuba 3 as a second, independent renderer of lunar terrain.

Mitsuba (Jakob et al., an open physically based path tracer) is an optional dependency: the
``foreign`` extra of ``setup.cfg``; :func:`load_mitsuba` imports it on first use and selects its
``scalar_rgb`` variant (the ``llvm_ad_*`` variants crash in code generation on this machine,
DESIGN.md). Nothing here shades a pixel: Mitsuba traces every path; this module only hands it
the terrain, the Sun and the cameras, and asks it where rays meet its surface.

Frame. Mitsuba's world is the scene's local East-North-Up frame (metres; float32 inside Mitsuba,
whose spacing is below 1 mm over a few kilometres and 4 mm at a 50 km camera distance).

Terrain. A :class:`~.terrain.TerrainHeights` becomes a triangle mesh: one vertex per node at its
exact surface point (the sphere's curvature included, :meth:`TerrainHeights.surface_points`),
two triangles per cell (split along the south-west to north-east diagonal), flat-shaded, with
the albedo map as a per-vertex colour interpolated across each triangle. The material is
Mitsuba's ``diffuse`` BSDF (Lambertian; Mitsuba 3.9 ships no Hapke or Lommel-Seeliger BSDF).

Sun. A ``directional`` emitter (a point Sun: hard shadows, no penumbra) of irradiance ``pi``, so
that a radiance ``L`` is ``I/F = pi L / F`` with ``F = pi``: the image values are I/F directly
(``A mu0`` on a Lambertian surface of albedo ``A`` lit directly).

Light paths. Mitsuba's ``path`` integrator with ``max_depth`` vertices per path: 2 is direct
sunlight only, 3 adds light scattered once by the terrain, 4 twice, ...

Sensors (:func:`sensor_dict`, verified ray by ray in the tests). Our
:class:`cameras.PinholeCamera` maps body-fixed ``X`` to ``x = R (X - C)``, pixels
``(col, row) = (fx x/z + cx, fy y/z + cy)`` with the image's x right, y down, z forward and the
top-left pixel's centre at ``(0.5, 0.5)``. Mitsuba's ``perspective`` sensor looks along its
local +z with +y up and +x to the image's left, and samples its film at ``(u, v) in [0, 1]^2``
from the top-left corner. So pixel ``(col, row)`` is ``(u, v) = (col / W, row / H)``; the
sensor's camera-to-world matrix has the columns ``(-r1, -r2, r3, C)`` with ``r_k`` the rows of
``R_local = R M^T`` (``M`` the frame's rotation, so ``R_local`` maps local directions into the
camera) and ``C`` the centre in the local frame; ``x_fov = 2 atan(W / (2 fx))`` (square pixels
only: Mitsuba has one focal length); and ``principal_point_offset = (0.5 - cx / W,
0.5 - cy / H)`` (Mitsuba moves the ray of film position ``u`` to that of ``u + offset``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import SceneSpecError

__all__ = ["MITSUBA_VARIANT", "load_mitsuba", "sensor_dict", "write_terrain_ply", "MitsubaTerrain"]

#: the only Mitsuba variant used (the LLVM variants crash here)
MITSUBA_VARIANT = "scalar_rgb"
#: radiance of a film pixel is I/F when the Sun's irradiance is pi
SUN_IRRADIANCE = math.pi
#: how far above the surface (along its normal) a shadow ray starts, metres
SHADOW_RAY_OFFSET_M = 1e-2
#: relative tolerance of "square pixels" (Mitsuba's perspective sensor has one focal length)
SQUARE_PIXEL_RTOL = 1e-9


def load_mitsuba():
    """The ``mitsuba`` module with its ``scalar_rgb`` variant selected.

    Raises :class:`SceneSpecError` (with the install command) where Mitsuba is not installed or
    lacks the variant.
    """
    try:
        import mitsuba as mi
    except ImportError:
        raise SceneSpecError("rendering with Mitsuba needs the optional package mitsuba: "
                             "pip install 'lunar-satnerf[foreign]' (or pip install mitsuba)") from None
    if MITSUBA_VARIANT not in mi.variants():
        raise SceneSpecError(f"this mitsuba build has no {MITSUBA_VARIANT!r} variant (it has "
                             f"{', '.join(mi.variants())}); install the PyPI wheel: pip install mitsuba")
    if mi.variant() != MITSUBA_VARIANT:
        mi.set_variant(MITSUBA_VARIANT)
    return mi


def _camera_to_world(camera, frame) -> np.ndarray:
    """Mitsuba's 4 x 4 camera-to-world matrix of a pinhole camera, in the local frame."""
    r_local = np.asarray(camera.R, dtype=np.float64) @ frame.rotation.T
    m = np.eye(4)
    m[:3, 0] = -r_local[0]
    m[:3, 1] = -r_local[1]
    m[:3, 2] = r_local[2]
    m[:3, 3] = frame.to_local(camera.center)
    return m


def sensor_dict(camera, frame, *, spp: int = 64, far_clip: float | None = None) -> dict:
    """The Mitsuba ``perspective`` sensor (``mi.load_dict`` form) that sees what ``camera`` sees.

    ``camera`` is an undistorted :class:`cameras.PinholeCamera` with square pixels; ``frame`` the
    scene's :class:`cameras.LocalFrame`. The film integrates each pixel's area (box filter) with
    ``spp`` paths. Raises :class:`SceneSpecError` for another camera.
    """
    from cameras import PinholeCamera

    if not isinstance(camera, PinholeCamera):
        raise SceneSpecError(f"Mitsuba renders pinhole views only, got a {type(camera).__name__}; "
                             "set views.sensor = 'pinhole'")
    if camera.distortion is not None:
        raise SceneSpecError("Mitsuba's perspective sensor has no lens distortion; give an undistorted camera")
    k = np.asarray(camera.K, dtype=np.float64)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    if abs(fx - fy) > SQUARE_PIXEL_RTOL * abs(fx) or k[0, 1] != 0.0:
        raise SceneSpecError(f"Mitsuba's perspective sensor has square pixels and no skew; this camera has "
                             f"fx = {fx:g}, fy = {fy:g}, skew {k[0, 1]:g}")
    w, h = int(camera.width), int(camera.height)
    centre_dist = float(np.linalg.norm(frame.to_local(camera.center)))
    mi = load_mitsuba()
    return {
        "type": "perspective",
        "fov": math.degrees(2.0 * math.atan(0.5 * w / fx)),
        "fov_axis": "x",
        "principal_point_offset_x": 0.5 - cx / w,
        "principal_point_offset_y": 0.5 - cy / h,
        "near_clip": 1.0,
        "far_clip": float(far_clip) if far_clip is not None else 4.0 * centre_dist + 1e5,
        "to_world": mi.ScalarTransform4f(_camera_to_world(camera, frame).tolist()),
        "sampler": {"type": "independent", "sample_count": int(spp)},
        "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"},
                 "pixel_format": "rgb", "component_format": "float32"},
    }


def write_terrain_ply(path, hf, albedo_values) -> Path:
    """The terrain mesh of the module docstring as a binary PLY (float32 local metres, per-vertex
    colour ``r g b`` = albedo, triangles as ``vertex_indices``); returns the path."""
    rows, cols = hf.shape
    ee, nn = np.meshgrid(hf.east_coords(), hf.north_coords())
    pts = hf.surface_points(ee.ravel(), nn.ravel())
    alb = np.asarray(albedo_values, dtype=np.float64).reshape(rows * cols)
    vert = np.empty(rows * cols, dtype=[("p", "<f4", 3), ("c", "<f4", 3)])
    vert["p"] = pts
    vert["c"] = alb[:, None]
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (i * cols + j).ravel()
    b, c, d = a + 1, a + cols, a + cols + 1            # east, north, north-east neighbours
    tri = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])   # counter-clockwise from above
    face = np.empty(tri.shape[0], dtype=[("n", "u1"), ("v", "<i4", 3)])
    face["n"] = 3
    face["v"] = tri
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"comment lunar-satnerf terrain mesh, local ENU metres\nelement vertex {rows * cols}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float r\nproperty float g\nproperty float b\n"
              f"element face {tri.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n")
    path = Path(path)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
    return path


class MitsubaTerrain:
    """A terrain mesh loaded into Mitsuba: renders views and answers ray queries on that surface.

    Parameters
    ----------
    ply:
        The mesh (:func:`write_terrain_ply`).
    max_depth:
        Longest light path of the ``path`` integrator (2: direct light only).
    """

    def __init__(self, ply, max_depth: int = 4):
        self.mi = mi = load_mitsuba()
        self.max_depth = int(max_depth)
        self.mesh = mi.load_dict({"type": "ply", "filename": str(ply), "face_normals": True,
                                  "bsdf": {"type": "diffuse",
                                           "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}}})
        self.geometry = mi.load_dict({"type": "scene", "terrain": self.mesh})

    def render(self, camera, frame, sun_local, *, spp: int, seed: int = 0) -> np.ndarray:
        """The I/F image ``(H, W)`` float64 of ``camera`` under the Sun toward ``sun_local``."""
        mi = self.mi
        s = np.asarray(sun_local, dtype=np.float64)
        s = s / np.linalg.norm(s)
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "path", "max_depth": self.max_depth, "hide_emitters": True},
            "terrain": self.mesh,
            "sun": {"type": "directional", "direction": (-s).tolist(),
                    "irradiance": {"type": "rgb", "value": SUN_IRRADIANCE}},
        })
        sensor = mi.load_dict(sensor_dict(camera, frame, spp=spp))
        img = np.asarray(mi.render(scene, sensor=sensor, spp=int(spp), seed=int(seed)), dtype=np.float64)
        return img[..., :3].mean(axis=-1)

    def first_hits(self, origins, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where rays ``(N, 3)`` (local) first meet the mesh: points, unit normals ``(N, 3)``
        (NaN where a ray misses) and the hit mask ``(N,)``."""
        mi = self.mi
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        pts = np.full(o.shape, np.nan)
        nrm = np.full(o.shape, np.nan)
        hit = np.zeros(o.shape[0], dtype=bool)
        scene = self.geometry
        for k in range(o.shape[0]):
            si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o[k]), mi.Vector3f(*d[k])))
            if si.is_valid():
                hit[k] = True
                # Mitsuba's point (float32 local metres: 0.1 mm at 2 km), not o + t d: t is float32
                # too, and 50 km away its rounding (3 mm) would put the point under the surface
                pts[k] = np.asarray(si.p, dtype=np.float64)
                nrm[k] = np.asarray(si.n, dtype=np.float64)
        return pts, nrm, hit

    def sun_visible(self, points, normals, sun_local) -> np.ndarray:
        """Bool ``(N,)``: the Sun (a point, toward ``sun_local``) is above the tangent plane of
        each surface point and no terrain lies on the ray toward it."""
        mi = self.mi
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(sun_local, dtype=np.float64)
        s = s / np.linalg.norm(s)
        out = (n @ s) > 0.0
        scene = self.geometry
        sv = mi.Vector3f(*s)
        for k in np.flatnonzero(out):
            # start a hair (1 cm) above the surface, along its normal: 100 times float32's
            # rounding of the point a few km from the origin
            o = p[k] + SHADOW_RAY_OFFSET_M * n[k]
            out[k] = not scene.ray_test(mi.Ray3f(mi.Point3f(*o), sv))
        return out
