"""How much the views' stereo geometry says about heights: the image motion of a height change.

A ground point raised by ``dh`` moves in each image by ``m_i dh`` pixels (``m_i``, pixels per
metre, from central differences of the camera's projection in float64). Every view moving it the
same way carries no height information: only the *difference* between two views' motions is
stereo parallax. The largest pairwise ``|m_i - m_j|`` is the scene's best parallax per metre
(for two frame cameras of focal length ``f`` pixels a baseline ``B`` apart at height ``H``, both
aimed at the point, it is ``f B / (H^2 + B^2 / 4)``: about the base-to-height ratio over the
GSD), and its inverse the
height change that separates that pair by one pixel.

Orbital lunar views are often close to nadir and close to each other. On the simulator's presets
(6 views, 128 px) the best pair of ``large`` separates by one pixel per 22 m of height (3.5 GSD)
and that of ``polar`` per 62 m (3.5 GSD), where the laboratory rig of ``small`` does so per 4.5 cm
(1 GSD): on the orbital scenes heights come from the shading and the anchors (LOLA) far more than
from stereo. The build's ``report.json`` gives these numbers under ``stereo_parallax``.

>>> import numpy as np
>>> from cameras import PinholeCamera, lonlat_to_xyz
>>> ground = lonlat_to_xyz(0.0, 0.0, 0.0)
>>> up = ground / np.linalg.norm(ground)
>>> cams = [PinholeCamera.look_at(ground + 1000.0 * up + [0.0, dy, 0.0], ground, width=64, height=64,
...                               focal_px=500.0) for dy in (-100.0, 100.0)]
>>> p = height_parallax(cams, ["a", "b"], 0.0, 0.0, 0.0)
>>> round(p.parallax_px_per_m, 5), p.best_pair     # 500 * 200 / (1000^2 + 100^2)
(0.09901, ('a', 'b'))
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

__all__ = ["HeightParallax", "height_parallax", "dataset_parallax"]


@dataclass(frozen=True)
class HeightParallax:
    """Per view the image motion of a height change, and the best pair's parallax.

    Attributes
    ----------
    names:
        The views, in order.
    motion_px_per_m:
        ``(n, 2)`` image motion (column, row) per metre of height at the point; NaN for a view
        whose projection is not finite there.
    lon, lat, height_m:
        The ground point (degrees, degrees, metres).
    best_pair:
        The two views whose motions differ most (``None`` with fewer than two finite views).
    parallax_px_per_m:
        Their difference, pixels per metre (0 with fewer than two finite views).
    """

    names: tuple
    motion_px_per_m: np.ndarray
    lon: float
    lat: float
    height_m: float
    best_pair: tuple | None
    parallax_px_per_m: float

    @property
    def metres_per_px(self) -> float:
        """The height change that moves the best pair one pixel apart (inf without parallax)."""
        return 1.0 / self.parallax_px_per_m if self.parallax_px_per_m > 0 else math.inf

    def to_dict(self) -> dict:
        """Plain JSON-ready values (``metres_per_px`` ``None`` where there is no parallax)."""
        return {
            "point": {"lon": self.lon, "lat": self.lat, "height_m": self.height_m},
            "motion_px_per_m": {n: [None if not np.isfinite(v) else float(v) for v in m]
                                for n, m in zip(self.names, self.motion_px_per_m)},
            "best_pair": None if self.best_pair is None else list(self.best_pair),
            "parallax_px_per_m": self.parallax_px_per_m,
            "metres_per_px": None if math.isinf(self.metres_per_px) else self.metres_per_px,
        }


def height_parallax(cameras, names, lon: float, lat: float, height_m: float, *, step_m: float = 1.0) -> HeightParallax:
    """:class:`HeightParallax` of ``cameras`` (each with ``project_lonlat``) at one ground point.

    ``step_m`` is the half-step of the central difference in height (metres, > 0).
    """
    step = float(step_m)
    if not (math.isfinite(step) and step > 0):
        raise ConfigError(f"step_m must be a finite number of metres > 0, got {step_m!r}")
    cameras, names = list(cameras), tuple(str(n) for n in names)
    if not cameras or len(names) != len(cameras):
        raise ConfigError(f"height_parallax needs one name per camera and at least one camera, got "
                          f"{len(cameras)} camera(s) and {len(names)} name(s)")
    lon_a, lat_a = np.array([float(lon)]), np.array([float(lat)])
    motion = np.full((len(cameras), 2), np.nan)
    for i, cam in enumerate(cameras):
        up = np.asarray(cam.project_lonlat(lon_a, lat_a, np.array([height_m + step])), dtype=np.float64).reshape(-1)
        down = np.asarray(cam.project_lonlat(lon_a, lat_a, np.array([height_m - step])), dtype=np.float64).reshape(-1)
        m = (up[:2] - down[:2]) / (2.0 * step)
        if np.all(np.isfinite(m)):
            motion[i] = m
    best, pair = 0.0, None
    ok = np.flatnonzero(np.all(np.isfinite(motion), axis=1))
    for a in range(len(ok)):
        for b in range(a + 1, len(ok)):
            d = float(np.hypot(*(motion[ok[a]] - motion[ok[b]])))
            if pair is None or d > best:
                best, pair = d, (names[ok[a]], names[ok[b]])
    return HeightParallax(names, motion, float(lon), float(lat), float(height_m), pair, best)


def dataset_parallax(dataset, split: str = "train", *, step_m: float = 1.0) -> HeightParallax:
    """:func:`height_parallax` of a dataset's ``split`` views at its site (the scene's centre) and
    the middle of its altitude range."""
    idx = dataset.split_indices(split)
    lon, lat = (float(v) for v in dataset.site[:2])
    h = 0.5 * float(sum(dataset.altitude_range))
    return height_parallax([dataset.load_camera(i) for i in idx], [dataset.images[i].name for i in idx],
                           lon, lat, h, step_m=step_m)
