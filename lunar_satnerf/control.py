"""Control heights: points of the ground whose height is known, with its standard deviation.

A dataset may list one control-height file (``"control_heights"`` in ``scene.json``,
docs/formats.md): a CSV with the header ``lon_deg,lat_deg,height_m,sigma_m`` and one point per
line, longitude and latitude in degrees (east-positive, planetocentric, like the DEMs), the
height in metres above the body's reference sphere (the DEMs' heights) and its standard
deviation in metres (> 0). Every model anchors on them like on LOLA shots (the anchor name
``"control"``): the ``surface`` model as height anchors, the density and distance models as
depth supervision. They are how a user brings ground control from a reference DEM or a survey,
and how the tiles of a tiled build agree in their overlaps (a tile trained after its neighbours
anchors on their heights there, :mod:`lunar_satnerf.tiledbuild`).

Unlike LOLA shots they have no tracks and no hold-out: their ``sigma_m`` is taken as given.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "control.csv"
>>> write_control_heights(p, ControlHeights([3.5], [26.1], [-1850.25], [0.1]))
>>> c = read_control_heights(p)
>>> (len(c), float(c.height_m[0]), float(c.sigma_m[0]))
(1, -1850.25, 0.1)
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DatasetError

__all__ = ["ControlHeights", "CONTROL_COLUMNS", "read_control_heights", "write_control_heights",
           "dataset_control_heights"]

#: the header of a control-height file, in this order
CONTROL_COLUMNS = ("lon_deg", "lat_deg", "height_m", "sigma_m")


@dataclass(frozen=True)
class ControlHeights:
    """Control points: float64 arrays ``lon``, ``lat`` (degrees), ``height_m``, ``sigma_m`` (metres)."""

    lon: np.ndarray
    lat: np.ndarray
    height_m: np.ndarray
    sigma_m: np.ndarray

    def __post_init__(self):
        arrays = [np.asarray(v, dtype=np.float64).reshape(-1) for v in (self.lon, self.lat, self.height_m,
                                                                        self.sigma_m)]
        if len({a.size for a in arrays}) != 1:
            raise DatasetError("control heights: lon, lat, height_m and sigma_m must have one value per point, got "
                               f"{', '.join(str(a.size) for a in arrays)}")
        for name, a in zip(("lon", "lat", "height_m", "sigma_m"), arrays):
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.lon.size)

    def check(self, where: str) -> None:
        """Raise :class:`DatasetError` naming ``where`` and the first bad point."""
        for name, a in (("lon_deg", self.lon), ("lat_deg", self.lat), ("height_m", self.height_m),
                        ("sigma_m", self.sigma_m)):
            bad = np.flatnonzero(~np.isfinite(a))
            if bad.size:
                raise DatasetError(f"{where}: point {bad[0] + 1} has a {name} that is not a finite number; "
                                   "remove the point or give its value")
        bad = np.flatnonzero(np.abs(self.lat) > 90.0)
        if bad.size:
            raise DatasetError(f"{where}: point {bad[0] + 1} has latitude {self.lat[bad[0]]:g}, outside [-90, 90] "
                               "degrees; latitudes are planetocentric degrees")
        bad = np.flatnonzero(self.sigma_m <= 0)
        if bad.size:
            raise DatasetError(f"{where}: point {bad[0] + 1} has sigma_m {self.sigma_m[bad[0]]:g}; a height's "
                               "standard deviation must be > 0 metres (give the survey's or the DEM's error)")


def write_control_heights(path, points: ControlHeights) -> None:
    """Write ``points`` as a control-height CSV (module docstring); degrees to 1e-12 (3e-8 m on the Moon)."""
    points.check(str(path))
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CONTROL_COLUMNS)
        for lon, lat, h, s in zip(points.lon, points.lat, points.height_m, points.sigma_m):
            w.writerow((f"{lon:.12f}", f"{lat:.12f}", f"{h:.6f}", f"{s:.6f}"))


def read_control_heights(path) -> ControlHeights:
    """The points of a control-height CSV; :class:`DatasetError` naming the file, the line and the fix."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"control heights {path}: cannot be read ({exc})") from None
    if not rows or tuple(c.strip() for c in rows[0]) != CONTROL_COLUMNS:
        raise DatasetError(f"control heights {path}: the first line must be the header {','.join(CONTROL_COLUMNS)}")
    values = []
    for k, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(CONTROL_COLUMNS):
            raise DatasetError(f"control heights {path}, line {k}: {len(row)} fields, expected "
                               f"{len(CONTROL_COLUMNS)} ({','.join(CONTROL_COLUMNS)})")
        try:
            values.append([float(c) for c in row])
        except ValueError:
            raise DatasetError(f"control heights {path}, line {k}: {row!r} is not four numbers") from None
    arr = np.asarray(values, dtype=np.float64).reshape(-1, len(CONTROL_COLUMNS))
    points = ControlHeights(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
    points.check(f"control heights {path}")
    return points


def dataset_control_heights(dataset) -> ControlHeights | None:
    """The dataset's control heights (``None`` where it lists none)."""
    path = getattr(dataset, "control_heights", None)
    return None if path is None else read_control_heights(path)
