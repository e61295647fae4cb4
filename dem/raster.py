"""DEMs and other raster products as lunar Cloud-Optimized GeoTIFFs (rasterio / GDAL).

Layout of every product this module writes (``gdalinfo`` shows it):

* one band (or a few), float32 with NaN as nodata for DEMs and other float products
  (integer products keep their type, with a stated nodata or none);
* DEFLATE compression with the floating-point predictor (``PREDICTOR=3``; 2 for integers),
  512 x 512 tiles, internal overviews (average resampling) down to about 256 pixels, in the
  Cloud-Optimized GeoTIFF layout (``LAYOUT=COG``, written by GDAL's COG driver);
* tags: ``PRODUCT`` (the kind: dem, albedo, shadowfree, uncertainty, hillshade, error ...),
  ``UNITS``, ``VERTICAL_REFERENCE`` (DEMs: height above the 1 737 400 m sphere),
  ``BODY``, ``IAU_2015_CODE`` (a polar stereographic CRS reads back unnamed, so the code is kept
  in a tag too; written only when the CRS equals that code's definition), ``SOFTWARE`` (lunar-satnerf and its version), ``CREATED`` (UTC,
  ``YYYY-MM-DDTHH:MM:SSZ``: a ``CREATED`` tag the caller gives, else the time of
  ``SOURCE_DATE_EPOCH`` where that environment variable is set, as reproducible builds define it,
  else now) and ``INPUTS`` (JSON list of what made the product); the band carries a description
  and its unit. With ``CREATED`` fixed, the same array, grid and tags give byte-identical files;
* written block by block into a temporary tiled GeoTIFF beside the destination, copied to the
  COG layout by GDAL (which streams, so memory stays bounded), then renamed onto the destination:
  a failed run leaves nothing half-written.

Reading (:func:`read_dem`) accepts anything GDAL reads: GeoTIFFs, PDS3 ``.LBL``/``.IMG``, ISIS3
cubes, PDS4. Digital numbers are scaled (``value = DN * scale + offset``), nodata becomes NaN,
and a product that stores planetary radius (an offset or values near the body radius, such as
the LOLA GDR with ``OFFSET = 1737400``) is turned into height above the sphere.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import datetime as _dt
from pathlib import Path

import numpy as np

from cameras.files import atomic_path, source_date_epoch, utc_time
from cameras.frames import MOON, Body

from .errors import DEMError
from .grid import MapGrid, _as_window, iau_family_code, resolve_crs, same_crs

__all__ = [
    "DEM",
    "write_dem",
    "read_dem",
    "write_raster",
    "read_raster",
    "raster_grid",
    "write_heights",
    "RasterWriter",
    "software_version",
    "VERTICAL_REFERENCE",
    "vertical_reference",
    "raster_info",
    "BLOCK_SIZE",
    "created_time",
]

log = logging.getLogger(__name__)

#: tile size of every product (pixels)
BLOCK_SIZE = 512
#: overviews are made until the largest side is at most this (pixels); at least one level
_OVERVIEW_MIN_SIDE = 256

_KIND_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_DESCRIPTIONS = {
    "dem": "height",
    "albedo": "albedo",
    "shadowfree": "shadow-free orthoimage",
    "uncertainty": "height uncertainty",
    "hillshade": "hillshade",
    "error": "DEM minus reference",
}


def vertical_reference(body: Body = MOON) -> str:
    """The ``VERTICAL_REFERENCE`` tag text of DEMs on ``body``."""
    return (f"height above the {body.name} reference sphere of radius {body.radius:.1f} m"
            if body.is_sphere else f"height above the {body.name} ellipsoid (a = {body.radius:.3f} m)")


#: vertical reference tag of lunar DEMs: height above the 1 737 400 m sphere (IAU 2015, LOLA)
VERTICAL_REFERENCE = vertical_reference(MOON)


def software_version() -> str:
    """``"lunar-satnerf <version>"`` from the installed distribution (``unknown`` if not installed)."""
    from importlib import metadata

    try:
        return f"lunar-satnerf {metadata.version('lunar-satnerf')}"
    except metadata.PackageNotFoundError:
        return "lunar-satnerf unknown"


# ---------------------------------------------------------------------------------------------
# the DEM value type


class DEM:
    """Heights on a map grid.

    Parameters
    ----------
    heights:
        ``(rows, cols)`` array of metres above the body's reference sphere (1 737 400 m for the
        Moon); stored as float32 (spacing 1 mm at 10 km) with NaN for nodata.
    grid:
        The :class:`~dem.grid.MapGrid`; its shape must equal ``heights.shape``.
    nodata:
        Value written to files for missing cells (NaN by default). Cells of ``heights`` equal to
        a finite ``nodata`` become NaN in memory.
    tags:
        Free-form metadata (``str -> str``) kept with the DEM and written as GeoTIFF tags.

    >>> from affine import Affine
    >>> g = MapGrid(30110, Affine(10.0, 0, 0.0, 0, -10.0, 20.0), (2, 2))
    >>> d = DEM(np.array([[0.0, 10.0], [20.0, 30.0]]), g)
    >>> lon, lat = g.lonlat()
    >>> round(float(d.sample(lon.mean(), lat.mean())), 6)   # bilinear at the grid centre
    15.0
    """

    def __init__(self, heights, grid: MapGrid, nodata=np.nan, tags=None):
        if not isinstance(grid, MapGrid):
            raise DEMError(f"grid must be a dem.MapGrid, got {type(grid).__name__}")
        try:
            arr = np.asarray(heights)
        except (TypeError, ValueError) as exc:
            raise DEMError(f"heights must be a numeric array: {exc}") from None
        if arr.ndim != 2 or arr.shape != grid.shape:
            raise DEMError(f"heights must have the grid's shape (rows, cols) = {grid.shape}, got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
            raise DEMError(f"heights must be numeric, got dtype {arr.dtype}")
        h = np.array(arr, dtype=np.float32, copy=True)
        try:
            nod = float(nodata) if nodata is not None else math.nan
        except (TypeError, ValueError):
            raise DEMError(f"nodata must be a number or NaN, got {nodata!r}") from None
        if math.isfinite(nod):
            h[h == np.float32(nod)] = np.nan
        h[~np.isfinite(h)] = np.nan
        self.heights = h
        self.grid = grid
        self.nodata = nod
        self.tags = {str(k): str(v) for k, v in (tags or {}).items()}

    # --- properties -------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    @property
    def crs(self):
        return self.grid.crs

    @property
    def transform(self):
        return self.grid.transform

    @property
    def valid_mask(self) -> np.ndarray:
        """``(rows, cols)`` bool, True where the height is known."""
        return np.isfinite(self.heights)

    def __repr__(self) -> str:
        v = self.valid_mask
        rng = (f", heights {np.nanmin(self.heights):.1f}..{np.nanmax(self.heights):.1f} m" if v.any() else "")
        return f"DEM({self.grid!r}, valid {int(v.sum())}/{v.size}{rng})"

    # --- sampling --------------------------------------------------------------------------

    def sample(self, lon, lat) -> np.ndarray:
        """Bilinear heights (m, float64) at geographic points (degrees); NaN outside or on nodata.

        The four cell centres around each point are weighted by the usual bilinear weights
        ``(1 - u)(1 - v), u (1 - v), (1 - u) v, u v``; the result is NaN if any centre with a
        non-zero weight has no data. In the outer half cell of the raster the edge values are
        extended; beyond the raster's edges the result is NaN. A global grid
        (:attr:`MapGrid.wraps_longitude`) is sampled periodically across its seam.
        Inputs broadcast; the output has their broadcast shape.
        """
        lon, lat = np.broadcast_arrays(np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64))
        col, row = self.grid.lonlat_to_pixel(lon, lat)
        return self.sample_pixels(col, row)

    def sample_xy(self, x, y) -> np.ndarray:
        """Like :meth:`sample`, for map coordinates ``(x, y)`` in the grid's CRS."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        inv = ~self.grid.transform
        return self.sample_pixels(inv.a * x + inv.b * y + inv.c, inv.d * x + inv.e * y + inv.f)

    def sample_pixels(self, col, row) -> np.ndarray:
        """Bilinear heights at fractional pixel coordinates ``(col, row)`` (top-left centre 0.5)."""
        col = np.asarray(col, dtype=np.float64)
        row = np.asarray(row, dtype=np.float64)
        rows, cols = self.shape
        wrap = self.grid.wraps_longitude
        out_shape = np.broadcast_shapes(col.shape, row.shape)
        col = np.broadcast_to(col, out_shape).ravel()
        row = np.broadcast_to(row, out_shape).ravel()
        if wrap:
            col = np.mod(col, cols)
        inside = np.isfinite(col) & np.isfinite(row) & (row >= 0.0) & (row <= rows) & (col >= 0.0) & (col <= cols)
        u = np.where(inside, col - 0.5, 0.0)
        v = np.where(inside, row - 0.5, 0.0)
        v = np.clip(v, 0.0, rows - 1.0)
        if not wrap:
            u = np.clip(u, 0.0, cols - 1.0)
        i0 = np.floor(v).astype(np.int64)
        j0 = np.floor(u).astype(np.int64)
        fv = v - i0
        fu = u - j0
        i1 = np.minimum(i0 + 1, rows - 1)
        if wrap:
            j0 = np.mod(j0, cols)
            j1 = np.mod(j0 + 1, cols)
        else:
            j1 = np.minimum(j0 + 1, cols - 1)
        h = self.heights
        acc = np.zeros(col.shape)
        bad = ~inside
        for ii, jj, w in ((i0, j0, (1 - fu) * (1 - fv)), (i0, j1, fu * (1 - fv)), (i1, j0, (1 - fu) * fv), (i1, j1, fu * fv)):
            val = h[ii, jj].astype(np.float64)
            used = w > 0.0
            bad |= used & ~np.isfinite(val)
            acc += np.where(used & np.isfinite(val), w * val, 0.0)
        acc[bad] = np.nan
        return acc.reshape(out_shape)

    def valid_points(self, max_points: int | None = None):
        """``(lon, lat, height)`` float64 1-D arrays of the valid cell centres.

        ``max_points`` keeps an evenly strided subset of at most that many (deterministic).
        """
        idx = np.flatnonzero(self.valid_mask)
        if max_points is not None and idx.size > max_points:
            idx = idx[np.linspace(0, idx.size - 1, int(max_points)).astype(np.int64)]
        r, c = np.unravel_index(idx, self.shape)
        t = self.grid.transform
        x = t.a * (c + 0.5) + t.b * (r + 0.5) + t.c
        y = t.d * (c + 0.5) + t.e * (r + 0.5) + t.f
        lon, lat = self.grid.xy_to_lonlat(x, y)
        return lon, lat, self.heights.ravel()[idx].astype(np.float64)


# ---------------------------------------------------------------------------------------------
# writing


def _overview_count(shape) -> int:
    """Halvings until the largest side is <= 256 pixels; at least one if the raster allows it."""
    n, hi, lo = 0, max(shape), min(shape)
    while lo >= 2 and (hi > _OVERVIEW_MIN_SIDE or n == 0):
        hi, lo, n = math.ceil(hi / 2), math.ceil(lo / 2), n + 1
    return n


def _tag_value(v) -> str:
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v, default=str)
    return str(v)


def created_time(value=None) -> str:
    """The ``CREATED`` tag text, UTC ``YYYY-MM-DDTHH:MM:SSZ``.

    ``value`` (an ISO 8601 string such as ``"2024-01-01T00:00:00Z"``, or a
    :class:`datetime.datetime`; a time without a zone is taken as UTC) is converted to UTC. Without
    one, the time of the ``SOURCE_DATE_EPOCH`` environment variable (integer seconds since
    1970-01-01 UTC) is used where it is set, so reruns are byte-identical, else the current time.

    >>> created_time("2024-01-01T02:00:00+02:00")
    '2024-01-01T00:00:00Z'

    Raises :class:`DEMError` for an unreadable ``value`` or ``SOURCE_DATE_EPOCH``.
    """
    if value is None:
        when = source_date_epoch(DEMError) or _dt.datetime.now(_dt.timezone.utc)
    else:
        when = utc_time(value, DEMError, "tag CREATED")
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


def _standard_tags(grid: MapGrid, kind: str, units: str, tags) -> dict:
    body = grid.body
    out = {
        "PRODUCT": kind,
        "UNITS": units,
        "BODY": body.name,
        "BODY_RADIUS_M": f"{body.radius:.3f}",
        "SOFTWARE": software_version(),
    }
    code = grid.exact_iau_code  # only a code the CRS equals (DESIGN.md pitfall: lat_ts 26 is not 30110)
    if code is not None:
        out["IAU_2015_CODE"] = str(code)
    created = None
    for k, v in (tags or {}).items():
        key = str(k).upper()
        if not re.match(r"^[A-Z0-9_.\-]+$", key):
            raise DEMError(f"tag name {k!r} must hold only letters, digits, '_', '.', '-'")
        if key == "CREATED":
            created = v
            continue
        out[key] = _tag_value(v)
    out["CREATED"] = created_time(created)
    return out


class RasterWriter:
    """Write a product block by block, then finish it as a COG and rename it into place.

    Parameters
    ----------
    path:
        Destination ``.tif``; its folder must exist. Nothing appears there until :meth:`close`.
    grid:
        :class:`~dem.grid.MapGrid` of the product.
    kind:
        Product kind (``"dem"``, ``"albedo"``, ``"shadowfree"``, ``"uncertainty"``,
        ``"hillshade"``, ``"error"``, or another lower-case identifier), the ``PRODUCT`` tag.
    units:
        Units of the values (``"metre"``, ``"I/F"``, ``"1"``...), the ``UNITS`` tag and band unit.
    dtype:
        Stored type; float32 by default. Float data are written with NaN as nodata unless
        ``nodata`` says otherwise; integer data have no nodata unless given.
    count:
        Number of bands.
    tags:
        Extra tags (names upper-cased; lists and dicts stored as JSON). A ``CREATED`` tag (ISO
        8601 or a datetime) replaces the creation time (:func:`created_time`).
    descriptions:
        Band descriptions (default from the kind).

    Use as a context manager; an exception inside the block removes the temporary file::

        with RasterWriter("dem.tif", grid, kind="dem", units="metre") as w:
            for r0 in range(0, grid.height, 512):
                w.write(block, row_off=r0)
    """

    def __init__(self, path, grid: MapGrid, *, kind: str, units: str, dtype="float32", nodata=None,
                 count: int = 1, tags=None, descriptions=None):
        import rasterio
        from rasterio.crs import CRS as RioCRS

        if not isinstance(grid, MapGrid):
            raise DEMError(f"grid must be a dem.MapGrid, got {type(grid).__name__}")
        if not isinstance(kind, str) or not _KIND_RE.match(kind):
            raise DEMError(f"kind must be a lower-case identifier such as 'dem' or 'albedo', got {kind!r}")
        if not isinstance(units, str) or not units:
            raise DEMError(f"units must be a non-empty string such as 'metre', got {units!r}")
        self.path = Path(path)
        folder = self.path.parent if str(self.path.parent) else Path(".")
        if not folder.is_dir():
            raise DEMError(f"cannot write {self.path}: folder {folder} does not exist; create it first")
        self.dtype = np.dtype(dtype)
        if self.dtype == np.float64:
            self.dtype = np.dtype(np.float32)
        if self.dtype == bool:
            self.dtype = np.dtype(np.uint8)
        if not (np.issubdtype(self.dtype, np.floating) or np.issubdtype(self.dtype, np.integer)):
            raise DEMError(f"dtype must be a float or integer type, got {dtype!r}")
        self.is_float = np.issubdtype(self.dtype, np.floating)
        if nodata is None and self.is_float:
            nodata = math.nan
        self.nodata = nodata
        self.grid = grid
        self.count = int(count)
        self.kind = kind
        self.tags = _standard_tags(grid, kind, units, tags)
        self.units = units
        desc = descriptions or [_DESCRIPTIONS.get(kind, kind)] * self.count
        if len(desc) != self.count:
            raise DEMError(f"descriptions must have one entry per band ({self.count}), got {len(desc)}")
        self._tmp = folder / f".{self.path.name}.{os.getpid()}.{id(self):x}.part.tif"
        profile = dict(
            driver="GTiff", width=grid.width, height=grid.height, count=self.count, dtype=self.dtype.name,
            crs=RioCRS.from_wkt(grid.crs.to_wkt()), transform=grid.transform, nodata=nodata,
            tiled=True, blockxsize=BLOCK_SIZE, blockysize=BLOCK_SIZE, compress="deflate",
            predictor=3 if self.is_float else 2, BIGTIFF="IF_SAFER",
        )
        self._ds = rasterio.open(self._tmp, "w", **profile)
        self._closed = False
        try:
            self._ds.update_tags(**self.tags)
            for b in range(1, self.count + 1):
                self._ds.set_band_description(b, desc[b - 1])
                self._ds.set_band_unit(b, units)
        except Exception:
            self.abort()
            raise

    def write(self, block, row_off: int = 0, col_off: int = 0) -> None:
        """Write ``block`` ((rows, cols) or (bands, rows, cols)) with its top-left cell at
        ``(row_off, col_off)``. Non-finite values become the nodata value of float products."""
        from rasterio.windows import Window

        arr = np.asarray(block)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[0] != self.count:
            raise DEMError(f"block must have shape (rows, cols) or ({self.count}, rows, cols), got {np.shape(block)}")
        r0, c0 = int(row_off), int(col_off)
        if r0 < 0 or c0 < 0 or r0 + arr.shape[1] > self.grid.height or c0 + arr.shape[2] > self.grid.width:
            raise DEMError(f"block of shape {arr.shape[1:]} at (row {r0}, col {c0}) does not fit the grid {self.grid.shape}")
        if self.is_float:
            out = arr.astype(self.dtype)
            if self.nodata is not None and not math.isnan(self.nodata):
                out = np.where(np.isfinite(out), out, self.dtype.type(self.nodata))
        else:
            if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
                if self.nodata is None:
                    raise DEMError(f"{self.kind} block holds NaN but the integer product has no nodata; pass nodata=")
                arr = np.where(np.isfinite(arr), arr, self.nodata)
            info = np.iinfo(self.dtype)
            if arr.size and (np.nanmin(arr) < info.min or np.nanmax(arr) > info.max):
                raise DEMError(f"values {np.nanmin(arr)}..{np.nanmax(arr)} do not fit {self.dtype.name}; rescale them first")
            out = arr.astype(self.dtype)
        self._ds.write(out, window=Window(c0, r0, out.shape[2], out.shape[1]))

    def close(self) -> Path:
        """Finish: copy to the COG layout with overviews, rename onto the destination; return it."""
        import rasterio.shutil

        if self._closed:
            return self.path
        self._ds.close()
        try:
            n_ov = _overview_count(self.grid.shape)
            opts = dict(COMPRESS="DEFLATE", PREDICTOR="YES", BLOCKSIZE=BLOCK_SIZE, BIGTIFF="IF_SAFER",
                        OVERVIEW_RESAMPLING="AVERAGE", RESAMPLING="AVERAGE")
            if n_ov > 0:
                opts["OVERVIEW_COUNT"] = n_ov
            else:
                opts["OVERVIEWS"] = "NONE"
            with atomic_path(self.path, ".cog.tif", error_type=DEMError) as cog_tmp:
                rasterio.shutil.copy(str(self._tmp), str(cog_tmp), driver="COG", **opts)
        except Exception as exc:
            if isinstance(exc, DEMError):
                raise
            raise DEMError(f"GDAL could not write {self.path}: {exc}") from exc
        finally:
            if self._tmp.exists():
                self._tmp.unlink()
            self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop everything written so far; the destination is left untouched."""
        if not self._closed:
            try:
                self._ds.close()
            finally:
                if self._tmp.exists():
                    self._tmp.unlink()
                self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def _rows_per_block(cols: int, bands: int) -> int:
    # about 64 MiB of float32 per window, in whole tiles
    rows = max(BLOCK_SIZE, (64 * 2 ** 20) // max(1, 4 * cols * bands))
    return (rows // BLOCK_SIZE) * BLOCK_SIZE


def write_raster(path, array, grid: MapGrid, *, kind: str, units: str, tags=None, nodata=None,
                 descriptions=None) -> Path:
    """Write a product on ``grid`` (albedo, shadowfree, uncertainty, hillshade, error ...).

    Parameters
    ----------
    path:
        Destination ``.tif`` (its folder must exist).
    array:
        ``(rows, cols)`` or ``(bands, rows, cols)``; anything sliceable (an ``np.memmap`` keeps
        memory bounded: the raster is written in windows of whole 512-row tiles, ~64 MiB each).
        float64 is stored as float32; integer and bool types are kept (bool as uint8).
    grid:
        :class:`~dem.grid.MapGrid` whose shape equals the array's last two axes.
    kind, units:
        The ``PRODUCT`` and ``UNITS`` tags (see :class:`RasterWriter`).
    tags:
        Extra tags; ``INPUTS`` may be a list (stored as JSON).
    nodata:
        Nodata value; NaN by default for float products, none for integer ones.

    Returns the destination path. See the module docstring for the layout.
    """
    arr = array if hasattr(array, "shape") and hasattr(array, "dtype") else np.asarray(array)
    shape = tuple(arr.shape)
    if len(shape) not in (2, 3) or shape[-2:] != grid.shape:
        raise DEMError(f"array must have shape {grid.shape} or (bands, {grid.shape[0]}, {grid.shape[1]}) "
                       f"to match the grid, got {shape}")
    bands = 1 if len(shape) == 2 else shape[0]
    dtype = np.dtype(arr.dtype)
    if not (np.issubdtype(dtype, np.number) or dtype == bool):
        raise DEMError(f"array must be numeric, got dtype {dtype}")
    step = _rows_per_block(grid.width, bands)
    with RasterWriter(path, grid, kind=kind, units=units, dtype=dtype, nodata=nodata, count=bands,
                      tags=tags, descriptions=descriptions) as w:
        for r0 in range(0, grid.height, step):
            block = np.asarray(arr[..., r0:r0 + step, :])
            w.write(block, row_off=r0)
    return Path(path)


def write_dem(dem: DEM, path, tags=None) -> Path:
    """Write a :class:`DEM` as a lunar COG (float32, NaN or ``dem.nodata`` as nodata).

    Tags: the DEM's own, then ``tags`` (e.g. ``{"INPUTS": [...], "METHOD": "expected depth"}``),
    plus ``PRODUCT=dem``, ``UNITS=metre``, ``VERTICAL_REFERENCE`` (height above the body's
    sphere), ``IAU_2015_CODE``, ``SOFTWARE``, ``CREATED``. A ``CREATED`` in ``tags`` is kept
    (:func:`created_time`; fix it for byte-identical reruns); one among the DEM's own tags (read
    from an older file) is replaced by the time of writing. Returns the path.
    """
    if not isinstance(dem, DEM):
        raise DEMError(f"write_dem needs a dem.DEM, got {type(dem).__name__}")
    return write_heights(path, dem.heights, dem.grid, own_tags=dem.tags, tags=tags, nodata=dem.nodata)


def write_heights(path, heights, grid: MapGrid, *, own_tags=None, tags=None, nodata=math.nan) -> Path:
    """:func:`write_dem` of heights that need not be in memory: ``heights`` is anything of the
    grid's shape that slices into arrays (an ``np.memmap``, :class:`dem.mosaic.TileStack`), written
    in windows of rows (:func:`write_raster`). ``own_tags`` are the heights' own tags (a DEM's,
    sanitised; their ``CREATED`` dropped), ``tags`` the caller's, as for :func:`write_dem`."""
    # tags inherited from a foreign file (a PDS label, an ISIS cube) may have any name: make them
    # valid GDAL metadata keys; the caller's own tags are checked strictly
    merged = {re.sub(r"[^A-Z0-9_.\-]", "_", str(k).upper()): v for k, v in (own_tags or {}).items()}
    # the DEM's own CREATED (read from an older file) is stale: the file written now is new
    merged.pop("PRODUCT", None)
    merged.pop("CREATED", None)
    merged.update({str(k).upper(): v for k, v in (tags or {}).items()})
    merged.setdefault("VERTICAL_REFERENCE", vertical_reference(grid.body))
    for k in ("UNITS", "SOFTWARE", "BODY", "BODY_RADIUS_M", "IAU_2015_CODE", "AREA_OR_POINT"):
        merged.pop(k, None)
    nodata = None if math.isnan(nodata) else nodata
    return write_raster(path, heights, grid, kind="dem", units="metre", tags=merged, nodata=nodata)


# ---------------------------------------------------------------------------------------------
# reading


class _DropInfo(logging.Filter):
    """Drops rasterio's INFO echo of a GDAL open failure; the DEMError raised says it once."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING


def _open(path):
    import rasterio
    from rasterio.errors import RasterioIOError

    p = Path(path)
    if not p.exists():
        raise DEMError(f"raster {p} does not exist; check the path")
    env_log = logging.getLogger("rasterio._env")
    quiet = _DropInfo()
    env_log.addFilter(quiet)
    try:
        return rasterio.open(p)
    except RasterioIOError as exc:
        raise DEMError(f"GDAL cannot read {p} as a raster ({exc}); give a GeoTIFF, a PDS3 .LBL, an ISIS3 .cub ...") from None
    finally:
        env_log.removeFilter(quiet)


def _grid_from_dataset(ds, path, tags) -> MapGrid:
    if ds.crs is None:
        code = str(tags.get("IAU_2015_CODE", "")).strip()
        hint = (f"gdal_edit.py -a_srs IAU_2015:{code}, the code it carries" if code.isdigit() else
                "gdal_edit.py -a_srs with the CRS it was made in, as WKT or a code")
        raise DEMError(f"{path} has no CRS; assign the CRS it was made in ({hint}) and retry")
    crs = resolve_crs(ds.crs.to_wkt(version="WKT2_2019"))
    code = tags.get("IAU_2015_CODE")
    if code is not None and str(code).strip().isdigit():
        try:
            named = resolve_crs(int(code))
        except DEMError:
            named = None
        if named is not None and same_crs(named, crs):
            crs = named
    else:
        fam = iau_family_code(crs)
        if fam is not None:
            named = resolve_crs(fam)
            if same_crs(named, crs):
                crs = named
    if ds.transform.is_identity:
        raise DEMError(f"{path} has no georeferencing (identity transform); georeference it first")
    return MapGrid(crs, ds.transform, (ds.height, ds.width))


def _read_band(path, band: int, window=None):
    """``(scaled DN as float64 with NaN for no data, offset, unit, grid, tags)`` of one band (of a
    ``window`` ``(row_off, col_off, height, width)`` of it, and that window's grid, if given)."""
    from rasterio.windows import Window

    p = Path(path)
    with _open(p) as ds:
        if not 1 <= int(band) <= ds.count:
            raise DEMError(f"{p} has {ds.count} band(s); band {band} does not exist")
        tags = dict(ds.tags())
        tags.update(ds.tags(int(band)))
        grid = _grid_from_dataset(ds, p, tags)
        win = None
        if window is not None:
            r0, c0, h, w = _as_window(window, grid.shape)
            grid = grid.subgrid((r0, c0, h, w))
            win = Window(c0, r0, w, h)
        data = ds.read(int(band), masked=True, window=win)
        scale = ds.scales[int(band) - 1] if ds.scales else None
        offset = ds.offsets[int(band) - 1] if ds.offsets else None
        unit = (ds.units[int(band) - 1] if ds.units else None) or ""
    values = np.ma.filled(data.astype(np.float64), np.nan)
    values[~np.isfinite(values)] = np.nan
    scale = 1.0 if scale is None else float(scale)
    if scale != 1.0:
        values *= scale
    return values, (0.0 if offset is None else float(offset)), unit, grid, tags


def read_raster(path, band: int = 1, window=None):
    """Read one band of any GDAL raster: ``(values, grid, tags)``.

    ``values`` is float64 ``(rows, cols)``, ``DN * scale + offset``, with NaN where the mask
    (nodata, alpha, or a non-finite value) says no data; ``tags`` merges the dataset's and the
    band's metadata. ``window`` ``(row_off, col_off, height, width)`` (or a rasterio Window)
    reads only that block of cells, and ``grid`` is then the block's.
    """
    values, offset, _, grid, tags = _read_band(path, band, window)
    return values + offset, grid, tags


def raster_grid(path) -> MapGrid:
    """The :class:`~dem.grid.MapGrid` of a raster, without reading its cells."""
    p = Path(path)
    with _open(p) as ds:
        return _grid_from_dataset(ds, p, dict(ds.tags()))


_KM_UNITS = {"km", "kilometre", "kilometer", "kilometres", "kilometers"}


def read_dem(path, band: int = 1) -> DEM:
    """Read a DEM from anything GDAL reads (GeoTIFF, PDS3 ``.LBL``, ISIS3, PDS4) as a :class:`DEM`.

    Values become ``DN * scale + offset`` metres (a band unit of km is converted). A product that
    stores planetary radius is turned into height above the body's sphere: when its offset is
    within 5 % of the body radius (the LOLA GDR labels ``OFFSET = 1737400``), ``offset - R`` is
    added instead of the offset (so 16-bit DNs keep their precision); when the values themselves
    lie within 5 % of the radius, the radius is subtracted. The tag ``HEIGHT_FROM_RADIUS``
    records either. Nodata becomes NaN. The CRS is the file's; when the file holds an
    ``IAU_2015_CODE`` tag, or its CRS belongs to an IAU_2015 family, and the named CRS gives the
    same coordinates, the named CRS is used (so a polar stereographic GeoTIFF reads back as
    IAU_2015:30135, not as an unnamed copy). The whole band is read into memory (float32 heights
    plus a float64 working copy).
    """
    values, offset, unit, grid, tags = _read_band(path, band)
    body = grid.body
    factor = 1000.0 if unit.strip().lower() in _KM_UNITS else 1.0
    offset_m = offset * factor
    note = None
    if abs(offset_m - body.radius) < 0.05 * body.radius:
        heights = values * factor + (offset_m - body.radius)
        note = f"offset {offset_m:.1f} m is a radius; height = radius - {body.radius:.1f} m"
    else:
        heights = values * factor + offset_m
        finite = heights[np.isfinite(heights)]
        if finite.size and abs(float(np.median(finite)) - body.radius) < 0.05 * body.radius:
            heights = heights - body.radius
            note = f"values are radii; height = radius - {body.radius:.1f} m"
    if note is not None:
        tags["HEIGHT_FROM_RADIUS"] = note
        log.info("%s: %s", path, note)
    tags.setdefault("VERTICAL_REFERENCE", vertical_reference(body))
    return DEM(heights, grid, tags=tags)


def raster_info(path) -> dict:
    """Layout facts of a raster (for tests and reports): driver, dtype, block shape, overviews,
    compression, predictor, layout, nodata, tags."""
    with _open(path) as ds:
        return {
            "driver": ds.driver, "dtype": ds.dtypes[0], "count": ds.count, "shape": (ds.height, ds.width),
            "block_shape": ds.block_shapes[0], "overviews": ds.overviews(1), "nodata": ds.nodata,
            "compression": ds.tags(ns="IMAGE_STRUCTURE").get("COMPRESSION"),
            "predictor": ds.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR"),
            "layout": ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT"),
            "tags": ds.tags(), "units": ds.units, "descriptions": ds.descriptions,
        }
