"""Rays from cameras into the field's normalised frame, and the altitude slab they cross.

The chain, every step in float64 until the last::

    camera.rays(pix)            body-fixed origins / unit directions, metres
      -> LocalFrame.to_local    East-North-Up metres at the scene's site
      -> (p - centre) / scale   the normalised frame (the scene box fits in [-1, 1]^3)
      -> float32 tensors        what the field sees

Casting before the scene offset is removed loses ~0.1 m at lunar radius (float32 spacing is
0.125 m at 1.7e6 m); here the cast comes after re-centring, where float32 resolves ~1e-7 of
the scene size (0.1 mm for a 700 m scene).

The normalisation is a similarity (one isotropic scale), so directions, angles and normals are
the same in metres and in normalised units and a sun direction only needs the rotation into the
local frame. Its centre and scale depend only on the manifest's lateral bounds and altitude
range, so a scene and a scaled copy of it (the 5 m and 700 m versions of one scene) give the same
normalised rays.

Each ray's origin is moved to the point of the ray closest to the box centre (finite for every
ray, orbit or grazing), and ``near`` / ``far`` are the ray parameters, in normalised units from
that origin, where the ray enters and leaves the **altitude slab**: the shell between the spheres
of radius ``R + h_min`` and ``R + h_max`` (heights above the reference sphere, as the manifest
states them), clipped to the lateral bounds. The shell intersection is solved in local
coordinates in float64 with cancellation-free forms (see :func:`slab_interval`); no truth DEM is
involved.

>>> from cameras import MOON
>>> box = SceneNormalization(lon=3.0, lat=26.0, east=(-350.0, 350.0), north=(-350.0, 350.0),
...                          altitude=(-60.0, 40.0), body=MOON)
>>> round(box.scale, 9)  # 1.1 x the largest half extent, metres per unit
385.0
>>> bundle = box.normalize_rays_local([[0.0, 0.0, 5000.0]], [[0.0, 0.0, -1.0]])
>>> bundle.origins.round(9).tolist()  # the ray point closest to the box centre (0, 0, -10 m)
[[0.0, 0.0, 0.0]]
>>> [round(float(v) * box.scale, 6) for v in (bundle.near[0], bundle.far[0])]  # h = 40 m .. -60 m
[-50.0, 50.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch

from .errors import ConfigError, DatasetError

__all__ = [
    "RayBundle",
    "SceneNormalization",
    "slab_interval",
    "camera_rays",
    "dataset_rays",
    "ImageRays",
]


# ---------------------------------------------------------------------------------------------
# the slab intersection (torch, any float dtype; float64 in practice)


def _sphere_roots(ox, oy, oz, dx, dy, dz, radius: float, height: float):
    """Ray parameters where ``o + t d`` crosses the sphere of radius ``radius + height``.

    The sphere is centred at ``(0, 0, -radius)`` (the body centre seen from a local frame whose
    origin is on the reference sphere). With ``q = o - C`` and a unit ``d`` the roots of
    ``t^2 + 2 b t + c = 0`` are wanted, ``b = q . d`` and
    ``c = |q|^2 - (radius + height)^2 = ox^2 + oy^2 + (oz - height) (oz + height + 2 radius)``
    (the factored form avoids subtracting two numbers of size ``radius^2``). The smaller root is
    ``-b - sign(b) sqrt(b^2 - c)`` or ``c / (...)``, whichever avoids cancellation.

    Returns ``(t0, t1, hit)``, ``t0 <= t1``; where the ray misses, ``hit`` is False and both
    roots are 0.
    """
    b = ox * dx + oy * dy + (oz + radius) * dz
    c = ox * ox + oy * oy + (oz - height) * (oz + height + 2.0 * radius)
    disc = b * b - c
    hit = disc >= 0
    sq = torch.sqrt(torch.clamp(disc, min=0.0))
    sign = torch.where(b >= 0, torch.ones_like(b), -torch.ones_like(b))
    q = -(b + sign * sq)  # never a difference of like-signed terms
    safe_q = torch.where(q == 0, torch.ones_like(q), q)
    r_a = q
    r_b = torch.where(q == 0, torch.zeros_like(q), c / safe_q)
    t0 = torch.minimum(r_a, r_b)
    t1 = torch.maximum(r_a, r_b)
    zero = torch.zeros_like(t0)
    return torch.where(hit, t0, zero), torch.where(hit, t1, zero), hit


def slab_interval(origins, dirs, radius: float, altitude: tuple[float, float],
                  lateral: tuple[float, float, float, float] | None = None, t_min=None):
    """Where rays first cross the altitude slab, in local metres (torch, float64 advised).

    Parameters
    ----------
    origins, dirs:
        ``(N, 3)`` local ENU ray origins (metres) and unit directions, in a frame whose origin
        lies on the reference sphere of radius ``radius`` (body centre at ``(0, 0, -radius)``).
    radius:
        Reference sphere radius, metres.
    altitude:
        ``(h_min, h_max)``, heights above the sphere bounding the slab, metres.
    lateral:
        ``(e_min, e_max, n_min, n_max)``: the segment is also clipped to this east/north box.
    t_min:
        ``(N,)`` or scalar: no part of the ray before this parameter counts (the camera
        position, so a camera inside the slab never samples behind itself). Default: none.

    Returns
    -------
    ``(near, far, valid, floor)``, each ``(N,)``: the first segment of the ray inside the slab
    (and inside ``lateral``), in metres along the ray; ``valid`` where it is not empty;
    ``floor`` where the segment ends on the inner sphere ``h_min`` (the ray reaches the bottom of
    the slab inside the lateral box), as a ray that sees the ground does. Invalid rays get
    ``near = far = 0``.

    The segment is the part of the ray inside the outer sphere up to the first hit of the inner
    sphere (the ground is opaque, so the segment after re-emerging is never used).
    """
    h_min, h_max = float(altitude[0]), float(altitude[1])
    ox, oy, oz = origins.unbind(-1)
    dx, dy, dz = dirs.unbind(-1)
    a0, a1, hit_out = _sphere_roots(ox, oy, oz, dx, dy, dz, radius, h_max)
    b0, b1, hit_in = _sphere_roots(ox, oy, oz, dx, dy, dz, radius, h_min)
    big = torch.full_like(a0, math.inf)
    # the shells are nested, so along a ray that meets both: a0 <= b0 <= b1 <= a1; the ground
    # (inner sphere) ends the first segment at b0
    near = a0
    far = torch.where(hit_in, b0, a1)
    floor = hit_in.clone()
    valid = hit_out & (far > near)
    if t_min is not None:
        t_min = torch.as_tensor(t_min, dtype=near.dtype, device=near.device)
        near = torch.maximum(near, t_min)
        valid = valid & (far > near)
    if lateral is not None:
        e0, e1, n0, n1 = (float(v) for v in lateral)
        for o, d, lo, hi in ((ox, dx, e0, e1), (oy, dy, n0, n1)):
            parallel = d.abs() < 1e-15
            safe = torch.where(parallel, torch.ones_like(d), d)
            ta = (lo - o) / safe
            tb = (hi - o) / safe
            enter = torch.where(parallel, torch.where((o >= lo) & (o <= hi), -big, big), torch.minimum(ta, tb))
            leave = torch.where(parallel, torch.where((o >= lo) & (o <= hi), big, -big), torch.maximum(ta, tb))
            floor = floor & (leave >= far)
            near = torch.maximum(near, enter)
            far = torch.minimum(far, leave)
        valid = valid & (far > near)
    zero = torch.zeros_like(near)
    floor = floor & valid
    return torch.where(valid, near, zero), torch.where(valid, far, zero), valid, floor


# ---------------------------------------------------------------------------------------------
# ray bundles


@dataclass
class RayBundle:
    """Rays in the normalised frame, float64 numpy (``to_torch`` casts).

    Attributes
    ----------
    origins, dirs:
        ``(N, 3)``: origin (the ray point closest to the box centre) and unit direction.
    near, far:
        ``(N,)``: the slab segment (see :func:`slab_interval`) in normalised units from
        ``origins``.
    valid:
        ``(N,)`` bool: the segment is not empty.
    floor:
        ``(N,)`` bool: the segment ends on the bottom of the slab inside the lateral box (the ray
        sees the ground inside the scene); training uses these rays only.
    """

    origins: np.ndarray
    dirs: np.ndarray
    near: np.ndarray
    far: np.ndarray
    valid: np.ndarray
    floor: np.ndarray

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def to_torch(self, dtype=torch.float32, device=None) -> dict[str, torch.Tensor]:
        """``origins``, ``dirs``, ``near``, ``far`` cast to ``dtype``; ``valid``, ``floor`` bool."""
        out = {k: torch.as_tensor(np.ascontiguousarray(getattr(self, k)), dtype=dtype, device=device)
               for k in ("origins", "dirs", "near", "far")}
        out["valid"] = torch.as_tensor(self.valid, dtype=torch.bool, device=device)
        out["floor"] = torch.as_tensor(self.floor, dtype=torch.bool, device=device)
        return out


@dataclass(frozen=True)
class SceneNormalization:
    """The map between a scene's local ENU metres and the field's normalised frame.

    ``normalised = (local - centre) / scale`` with ``centre`` the middle of the lateral bounds
    and of the altitude range, and ``scale = (1 + margin) * max(half extents)``: the scene fits
    in ``[-1, 1]^3`` with ``margin`` to spare on its longest axis.

    Parameters
    ----------
    lon, lat:
        The site, degrees; the local frame is :class:`cameras.LocalFrame` ``(lon, lat, 0)``
        (origin on the reference sphere, as :attr:`lunar_satnerf.dataset.Dataset.frame`).
    east, north:
        Lateral bounds ``(min, max)`` in local metres.
    altitude:
        ``(h_min, h_max)``, heights above the reference sphere in metres, bounding the scene.
    body:
        :data:`cameras.MOON` by default. On an ellipsoid (Earth test data) the slab shells use a
        sphere of the equatorial radius, an approximation.
    margin:
        Relative margin of the normalised box, default 0.1.
    """

    lon: float
    lat: float
    east: tuple[float, float]
    north: tuple[float, float]
    altitude: tuple[float, float]
    body: object = None
    margin: float = 0.1

    def __post_init__(self):
        from cameras import MOON

        if self.body is None:
            object.__setattr__(self, "body", MOON)
        vals = (*self.east, *self.north, *self.altitude, self.lon, self.lat, self.margin)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ConfigError(f"scene bounds must be finite numbers, got east={self.east}, north={self.north}, "
                              f"altitude={self.altitude}")
        for name, (lo, hi) in (("east", self.east), ("north", self.north), ("altitude", self.altitude)):
            if not float(lo) < float(hi):
                raise ConfigError(f"scene {name} range must have min < max, got {(lo, hi)}; fix the "
                                  "manifest's bounds / altitude_range")
        if self.margin < 0:
            raise ConfigError(f"margin must be >= 0, got {self.margin}")
        object.__setattr__(self, "east", (float(self.east[0]), float(self.east[1])))
        object.__setattr__(self, "north", (float(self.north[0]), float(self.north[1])))
        object.__setattr__(self, "altitude", (float(self.altitude[0]), float(self.altitude[1])))

    # ---- construction --------------------------------------------------------------------
    @classmethod
    def from_dataset(cls, dataset, margin: float = 0.1) -> "SceneNormalization":
        """From a :class:`~lunar_satnerf.dataset.Dataset`: its site, bounds, altitude range."""
        e0, e1, n0, n1 = dataset.local_bounds()
        lon, lat, _ = dataset.site
        return cls(lon=lon, lat=lat, east=(e0, e1), north=(n0, n1), altitude=tuple(dataset.altitude_range),
                   body=dataset.body, margin=margin)

    def to_dict(self) -> dict:
        """Plain floats and strings (for checkpoints and JSON)."""
        return {"lon": float(self.lon), "lat": float(self.lat), "east": list(self.east), "north": list(self.north),
                "altitude": list(self.altitude), "body": self.body.name, "margin": float(self.margin)}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneNormalization":
        from cameras import body_from_name

        return cls(lon=float(d["lon"]), lat=float(d["lat"]), east=tuple(d["east"]), north=tuple(d["north"]),
                   altitude=tuple(d["altitude"]), body=body_from_name(d.get("body", "moon")),
                   margin=float(d.get("margin", 0.1)))

    # ---- the similarity ------------------------------------------------------------------
    @cached_property
    def frame(self):
        """The local ENU :class:`cameras.LocalFrame` at the site, origin on the sphere."""
        from cameras import LocalFrame

        return LocalFrame(self.lon, self.lat, 0.0, self.body)

    @property
    def radius(self) -> float:
        """Radius (m) of the reference sphere the slab's shells are built on."""
        return float(self.body.radius)

    @cached_property
    def centre(self) -> np.ndarray:
        """``(3,)`` float64: the box centre in local metres."""
        return np.array([0.5 * (self.east[0] + self.east[1]), 0.5 * (self.north[0] + self.north[1]),
                         0.5 * (self.altitude[0] + self.altitude[1])])

    @cached_property
    def scale(self) -> float:
        """Metres per normalised unit."""
        half = max(self.east[1] - self.east[0], self.north[1] - self.north[0],
                   self.altitude[1] - self.altitude[0]) / 2.0
        return float(half * (1.0 + self.margin))

    @cached_property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` normalised corners of the region the encodings cover.

        The lateral bounds and the altitude range, with the sphere's drop below the tangent
        plane at the far corners added below, padded by ``margin`` of each axis's extent
        (at least 1 % of the scale) on every side.
        """
        e0, e1 = self.east
        n0, n1 = self.north
        r2 = max(e0 * e0, e1 * e1) + max(n0 * n0, n1 * n1)
        rad = self.radius + self.altitude[0]
        drop = r2 / (math.sqrt(max(rad * rad - r2, 0.0)) + rad)  # rad - sqrt(rad^2 - r2), stable
        lo = np.array([e0, n0, self.altitude[0] - drop])
        hi = np.array([e1, n1, self.altitude[1]])
        pad = np.maximum(0.5 * self.margin * (hi - lo), 0.01 * self.scale)
        return self.to_normalized(lo - pad), self.to_normalized(hi + pad)

    def to_normalized(self, local) -> np.ndarray:
        """Local ENU metres ``(..., 3)`` -> normalised ``(..., 3)``, float64."""
        return (np.asarray(local, dtype=np.float64) - self.centre) / self.scale

    def to_local(self, normalized) -> np.ndarray:
        """Normalised ``(..., 3)`` -> local ENU metres ``(..., 3)``, float64."""
        return np.asarray(normalized, dtype=np.float64) * self.scale + self.centre

    def heights(self, normalized) -> np.ndarray:
        """Height above the reference surface (m, float64) of normalised points ``(..., 3)``.

        Computed as ``|p - C| - R`` in the factored form
        ``(x^2 + y^2 + z^2 + 2 R z) / (|p - C| + R)`` with ``C = (0, 0, -R)`` on a sphere (no
        cancellation), and through body-fixed coordinates on an ellipsoid.
        """
        p = self.to_local(normalized)
        if not self.body.is_sphere:
            return self.frame.local_to_lonlat(p)[2]
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        r = self.radius
        return (x * x + y * y + z * z + 2.0 * r * z) / (np.sqrt(x * x + y * y + (z + r) ** 2) + r)

    def sun_to_normalized(self, sun_body) -> np.ndarray:
        """Body-fixed unit vectors toward the Sun ``(..., 3)`` -> normalised-frame unit vectors.

        A similarity with one scale leaves directions unchanged but for the rotation into the
        local frame.
        """
        d = self.frame.dirs_to_local(sun_body)
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        if np.any(n < 1e-12):
            raise DatasetError("a sun direction is the zero vector; give body-fixed unit vectors toward the Sun")
        return d / n

    def sun_from_normalized(self, sun_norm) -> np.ndarray:
        """Inverse of :meth:`sun_to_normalized`: normalised-frame directions -> body-fixed."""
        d = self.frame.dirs_to_body(sun_norm)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    # ---- rays ----------------------------------------------------------------------------
    def normalize_rays_local(self, origins, dirs, lateral=True) -> RayBundle:
        """Local-frame rays (metres, unit or not) -> :class:`RayBundle` in the normalised frame.

        ``lateral`` clips the segments to the scene's bounds plus 2 % (``True``), to a given
        ``(e_min, e_max, n_min, n_max)`` box in local metres, or not at all (``False``: rays that
        leave the scene through its sides are bounded by the slab only).
        """
        from cameras._checks import as_points

        o = as_points(origins, "origins").reshape(-1, 3)
        d = as_points(dirs, "dirs").reshape(-1, 3)
        if o.shape != d.shape:
            raise DatasetError(f"origins {o.shape} and dirs {d.shape} must have the same shape (N, 3)")
        norm = np.linalg.norm(d, axis=-1, keepdims=True)
        bad = ~np.isfinite(norm[:, 0]) | (norm[:, 0] < 1e-12) | ~np.all(np.isfinite(o), axis=-1)
        d = np.where(bad[:, None], np.array([0.0, 0.0, -1.0]), d / np.where(norm > 0, norm, 1.0))
        o = np.where(bad[:, None], 0.0, o)
        # the ray point closest to the box centre becomes the origin: t_cam is the camera's place
        t_shift = np.sum((self.centre - o) * d, axis=-1)
        o2 = o + t_shift[:, None] * d
        to = torch.from_numpy(np.ascontiguousarray(o2))
        td = torch.from_numpy(np.ascontiguousarray(d))
        near, far, valid, floor = slab_interval(to, td, self.radius, self.altitude, self.lateral_box(lateral),
                                                t_min=torch.from_numpy(-t_shift))
        valid = valid.numpy() & ~bad
        floor = floor.numpy() & valid
        return RayBundle(origins=self.to_normalized(o2), dirs=d,
                         near=np.where(valid, near.numpy() / self.scale, 0.0),
                         far=np.where(valid, far.numpy() / self.scale, 0.0), valid=valid, floor=floor)

    @cached_property
    def east_pad(self) -> tuple[float, float]:
        """Lateral east range (m) that rays are clipped to: the bounds plus 2 % of their extent."""
        w = 0.02 * (self.east[1] - self.east[0])
        return (self.east[0] - w, self.east[1] + w)

    @cached_property
    def north_pad(self) -> tuple[float, float]:
        """Lateral north range (m) that rays are clipped to: the bounds plus 2 % of their extent."""
        w = 0.02 * (self.north[1] - self.north[0])
        return (self.north[0] - w, self.north[1] + w)

    def normalize_torch(self, origins, dirs, lateral=True):
        """:meth:`normalize_rays_local` in torch: differentiable in the rays, float64 throughout.

        ``origins``, ``dirs``: ``(N, 3)`` float64 local ENU metres (finite; ``dirs`` need not be
        unit). Returns ``(origins, dirs, near, far, valid, floor)``: the normalised origins (the
        ray point closest to the box centre) and unit directions, float64 and carrying gradients;
        the slab segment ``near``, ``far`` (normalised units, detached: they bound the samples)
        and the masks, as :class:`RayBundle` has them. The values equal the numpy route's.
        """
        d = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
        c = torch.as_tensor(self.centre, dtype=origins.dtype, device=origins.device)
        t_shift = ((c - origins) * d).sum(-1)
        o2 = origins + t_shift[:, None] * d
        lat = self.lateral_box(lateral)
        near, far, valid, floor = slab_interval(o2.detach(), d.detach(), self.radius, self.altitude, lat,
                                                t_min=-t_shift.detach())
        floor = floor & valid
        return (o2 - c) / self.scale, d, near / self.scale, far / self.scale, valid, floor

    def lateral_box(self, lateral) -> tuple[float, float, float, float] | None:
        """The east/north clipping box (local metres) that ``lateral`` names: ``True`` the bounds
        plus 2 %, ``False`` none, or an explicit ``(e_min, e_max, n_min, n_max)``."""
        if lateral is True:
            return (*self.east_pad, *self.north_pad)
        if lateral is False or lateral is None:
            return None
        box = tuple(float(v) for v in lateral)
        if len(box) != 4 or not (box[0] < box[1] and box[2] < box[3]):
            raise ConfigError(f"a lateral box is (e_min, e_max, n_min, n_max) with min < max, got {lateral!r}")
        return box

    def normalize_rays(self, origins_body, dirs_body, lateral=True) -> RayBundle:
        """Body-fixed rays (metres, float64) -> :class:`RayBundle` in the normalised frame."""
        frame = self.frame
        return self.normalize_rays_local(frame.to_local(origins_body), frame.dirs_to_local(dirs_body), lateral)

    def vertical_rays(self, lon, lat, clearance: float | None = None) -> RayBundle:
        """Rays straight down the local vertical at geographic points (for height maps).

        Each ray starts ``clearance`` metres (default 5 % of the altitude range) above
        ``h_max`` at ``(lon, lat)`` and points along the inward surface normal, so it crosses the
        slab along one vertical. ``lon``, ``lat`` are degrees of any (same) shape; the bundle is
        flattened. The rays are not clipped laterally.
        """
        from cameras import lonlat_to_xyz

        lon = np.asarray(lon, dtype=np.float64).ravel()
        lat = np.asarray(lat, dtype=np.float64).ravel()
        if clearance is None:
            clearance = 0.05 * (self.altitude[1] - self.altitude[0])
        top = lonlat_to_xyz(lon, lat, self.altitude[1] + clearance, self.body)
        down = lonlat_to_xyz(lon, lat, 0.0, self.body) - lonlat_to_xyz(lon, lat, 1.0, self.body)
        return self.normalize_rays(top, down, lateral=False)

    def points_to_lonlat(self, normalized):
        """Normalised points ``(..., 3)`` -> ``(lon, lat, h)`` (degrees, degrees, metres)."""
        return self.frame.local_to_lonlat(self.to_local(normalized))


def slab_interval_normalized(norm: SceneNormalization, origins, dirs, lateral: bool = True):
    """:func:`slab_interval` for normalised torch rays (any dtype): returns normalised near/far.

    The rays go to local metres in float64, cross the slab there, and come back: used for rays
    made during training (the solar-correction rays toward the Sun).
    """
    o = origins.detach().to(torch.float64) * norm.scale + torch.as_tensor(norm.centre, dtype=torch.float64,
                                                                             device=origins.device)
    d = dirs.detach().to(torch.float64)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    near, far, valid, floor = slab_interval(o, d, norm.radius, norm.altitude, norm.lateral_box(lateral))
    s = norm.scale
    return (near / s).to(origins.dtype), (far / s).to(origins.dtype), valid, floor


# ---------------------------------------------------------------------------------------------
# rays of a camera / a dataset


def camera_rays(camera, norm: SceneNormalization, step: float = 1.0, pix=None,
                lateral=True) -> tuple[RayBundle, tuple[int, int]]:
    """Rays of every pixel centre of ``camera`` (or of ``pix`` ``(..., 2)``), normalised.

    Returns the bundle (rows-major order) and the ``(rows, cols)`` shape of the pixel grid
    (``step`` > 1 renders a reduced image). ``lateral``: the clipping box
    (:meth:`SceneNormalization.lateral_box`).
    """
    if pix is None:
        pix = camera.pixel_grid(step)
    pix = np.asarray(pix, dtype=np.float64)
    shape = pix.shape[:-1]
    o, d = camera.rays(pix.reshape(-1, 2))
    return norm.normalize_rays(o, d, lateral), tuple(int(s) for s in shape)


@dataclass
class ImageRays:
    """All training rays of a dataset, as float32 tensors (what the trainer batches from).

    Attributes
    ----------
    origins, dirs:
        ``(N, 3)`` normalised ray origins and unit directions.
    near, far:
        ``(N,)`` slab segment, normalised units.
    target:
        ``(N,)`` pixel I/F divided by :attr:`intensity_scale`.
    image:
        ``(N,)`` int64 index of the image (into the dataset's image list).
    sun:
        ``(n_images, 3)`` normalised-frame unit vectors toward the Sun, per image.
    intensity_scale:
        I/F of a normalised intensity of 1 (the 99.9th percentile of the training pixels, or 1
        for all-black data).
    pixels:
        ``(N, 2)`` float64 pixel (col, row) of each ray.
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    target: torch.Tensor
    image: torch.Tensor
    sun: torch.Tensor
    intensity_scale: float
    pixels: np.ndarray = field(repr=False, default=None)
    #: how many rays these stand for: ``len(self)`` unless ``max_rays_per_image`` thinned the
    #: images, then each image's kept rays scaled by its window's pixels over those it sampled
    population: float | None = None

    def __len__(self) -> int:
        return int(self.origins.shape[0])


def _window_rays(dataset, i: int, norm: SceneNormalization, cap: int | None, rng, lateral=True) -> tuple:
    """The kept rays of image ``i``: its footprint window (of the lateral box, the whole image
    without one) read strip by strip, rays cast per strip, only the rays that see the floor
    kept (float32 geometry, float64 values and pixels)."""
    from .imagesource import WindowedImage, footprint_window, strip_rows

    rec, cam = dataset.images[i], dataset.load_camera(i)
    box = norm.lateral_box(lateral)
    window = (0, 0, cam.width, cam.height) if box is None else footprint_window(cam, norm.frame, box, norm.altitude)
    if window is None:
        return i, [], 1.0
    c0, r0, c1, r1 = window
    with WindowedImage(rec.image, rec.radiometric_scale, rec.radiometric_offset) as img:
        if (img.width, img.height) != (cam.width, cam.height):
            raise DatasetError(f"image {rec.name!r}: {rec.image.name} is {img.width} x {img.height} px but its camera "
                               f"{rec.camera.name} is {cam.width} x {cam.height}; fix the camera file or the image")
        area, cols = (c1 - c0) * (r1 - r0), c1 - c0
        sel = np.sort(rng.choice(area, size=cap, replace=False)) if cap is not None and area > cap else None
        chunks = []
        for row0, strip in img.strips(window, strip_rows(cols)):
            flat = np.arange((row0 - r0) * cols, (row0 - r0 + strip.shape[0]) * cols)
            if sel is not None:
                flat = sel[(sel >= flat[0]) & (sel <= flat[-1])]
                if flat.size == 0:
                    continue
            pix = np.stack([c0 + flat % cols + 0.5, r0 + flat // cols + 0.5], axis=-1).astype(np.float64)
            vals = strip.reshape(-1)[flat - (row0 - r0) * cols]
            bundle, _ = camera_rays(cam, norm, pix=pix, lateral=lateral)
            keep = bundle.floor & np.isfinite(vals)
            chunks.append({"origins": bundle.origins[keep].astype(np.float32), "dirs": bundle.dirs[keep].astype(np.float32),
                           "near": bundle.near[keep].astype(np.float32), "far": bundle.far[keep].astype(np.float32),
                           "vals": vals[keep], "pix": pix[keep]})
    return i, chunks, (area / sel.size if sel is not None else 1.0)


def dataset_rays(dataset, norm: SceneNormalization, indices, intensity_scale: float | None = None,
                 max_rays_per_image: int | None = None, seed: int = 0, lateral=True) -> ImageRays:
    """Rays of the images ``indices`` of ``dataset`` that see the ground inside the scene.

    Each image is read only inside the window where the lateral box can appear
    (:func:`lunar_satnerf.imagesource.footprint_window`), strip by strip, and its rays are cast
    per strip, so the float64 working memory is one strip's, not one image's. Pixels whose ray
    misses the slab, leaves through the sides of the lateral box (``lateral``: the scene's bounds
    plus 2 % by default, or a box of :meth:`SceneNormalization.lateral_box`), or whose value is
    not finite are dropped. ``intensity_scale`` defaults to the 99.9th percentile of the kept
    pixels (1 where they are all 0). ``max_rays_per_image`` keeps a random subset (seeded) of
    each image's window.
    """
    indices = list(indices)
    if not indices:
        raise DatasetError("no images to train on: the dataset's 'train' split is empty; mark some images "
                           "'split': 'train' in scene.json")
    rng = np.random.default_rng(seed)
    parts = [_window_rays(dataset, i, norm, max_rays_per_image, rng, lateral) for i in indices]
    population = sum(sum(len(c["vals"]) for c in chunks) * thinning for _, chunks, thinning in parts)
    parts = [(i, {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}) for i, chunks, _ in parts if chunks]
    kept_vals = np.concatenate([p["vals"] for _, p in parts]) if parts else np.zeros(0)
    if kept_vals.size == 0:
        raise DatasetError("no pixel of the training images sees the scene's altitude slab inside its bounds; "
                           "check the cameras, 'bounds' and 'altitude_range' in scene.json")
    if intensity_scale is None:
        q = float(np.percentile(kept_vals, 99.9))
        intensity_scale = q if q > 0 else 1.0
    sun = torch.as_tensor(norm.sun_to_normalized(np.stack([r.sun_direction for r in dataset.images])),
                          dtype=torch.float32)

    def cat(key):
        return torch.from_numpy(np.concatenate([p[key] for _, p in parts]))

    return ImageRays(
        origins=cat("origins"), dirs=cat("dirs"), near=cat("near"), far=cat("far"),
        target=torch.as_tensor(kept_vals / intensity_scale, dtype=torch.float32),
        image=torch.as_tensor(np.concatenate([np.full(len(p["vals"]), i) for i, p in parts]), dtype=torch.int64),
        sun=sun,
        intensity_scale=float(intensity_scale),
        pixels=np.concatenate([p["pix"] for _, p in parts]),
        population=float(population),
    )
