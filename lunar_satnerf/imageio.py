"""Single-band image files through OpenImageIO.

Two pitfalls measured here (DESIGN.md): OpenImageIO writes a 2-D ``(H, W)`` array as scrambled
pixels while reporting success, so arrays are always passed as ``(H, W, 1)``; and TIFF keeps
only ``ImageDescription`` of the metadata, so radiometric scales live in ``scene.json``.
Writes go to a temporary name in the same folder and are renamed, so a failed write leaves
nothing behind.

OpenImageIO stamps every TIFF with a ``DateTime`` tag of the current local time (it ignores
``SOURCE_DATE_EPOCH``) unless the spec carries one, which it writes as given; PNGs get no time
unless one is given. :func:`write_image` therefore sets ``DateTime`` itself from its
``datetime`` argument, or from ``SOURCE_DATE_EPOCH`` (reproducible builds), so that the same
pixels and time give byte-identical files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cameras.files import AtomicFile, source_date_epoch, utc_time

from .errors import DatasetError

__all__ = ["read_image", "write_image", "ImageWriter", "image_size", "image_info", "tiff_datetime"]

_FORMATS = {np.dtype(np.uint16): "uint16", np.dtype(np.float32): "float", np.dtype(np.uint8): "uint8"}


def _oiio():
    import OpenImageIO as oiio

    return oiio


def tiff_datetime(when=None) -> str | None:
    """The TIFF ``DateTime`` text ``"YYYY:MM:DD HH:MM:SS"`` (UTC) of a time, or None.

    ``when`` is an ISO 8601 string (``"2024-01-02T03:04:05Z"``; a time without a zone is taken
    as UTC) or a :class:`datetime.datetime`. With ``when=None`` the time of the
    ``SOURCE_DATE_EPOCH`` environment variable (integer seconds since 1970-01-01 UTC) where it is
    set, else None (the writer stamps the current time).

    >>> tiff_datetime("2024-01-02T05:04:05+02:00")
    '2024:01:02 03:04:05'

    Raises :class:`DatasetError` for an unreadable ``when`` or ``SOURCE_DATE_EPOCH``.
    """
    t = source_date_epoch(DatasetError) if when is None else utc_time(when, DatasetError, "image datetime")
    if t is None:
        return None
    return t.strftime("%Y:%m:%d %H:%M:%S")


class ImageWriter:
    """A single-band image written block by block of whole rows, top to bottom, so an image
    larger than memory can be produced (``simulate``'s large views); a context manager::

        with ImageWriter(path, width, height, np.uint16, datetime=t) as w:
            for block in blocks:          # (rows, width) arrays, in order
                w.write_rows(block)

    The file is written under a temporary name beside ``path`` and renamed when the block ends
    with every row written; an error, or a block that ends early, leaves nothing behind.
    ``description`` and ``datetime`` as for :func:`write_image` (which is this writer with one
    block). TIFFs are zip-compressed strips.

    Raises :class:`DatasetError` for an unsupported dtype or size, rows of the wrong width, more
    rows than ``height``, or a write that fails.
    """

    def __init__(self, path, width: int, height: int, dtype, description: str | None = None, datetime=None):
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        if self.dtype not in _FORMATS:
            raise DatasetError(f"images may be uint8, uint16 or float32, got {self.dtype}")
        if int(width) < 1 or int(height) < 1:
            raise DatasetError(f"an image needs at least one row and column, got {width} x {height}")
        self.width, self.height = int(width), int(height)
        self._spec_args = (description, tiff_datetime(datetime))
        self._file = self._out = None
        self.rows_written = 0

    def __enter__(self) -> "ImageWriter":
        oiio = _oiio()
        description, stamp = self._spec_args
        spec = oiio.ImageSpec(self.width, self.height, 1, _FORMATS[self.dtype])
        if description:
            spec.attribute("ImageDescription", description)
        if stamp is not None:
            spec.attribute("DateTime", stamp)
        if self.path.suffix.lower() in (".tif", ".tiff"):
            spec.attribute("compression", "zip")
        self._file = AtomicFile(self.path, None, error_type=DatasetError)
        out = oiio.ImageOutput.create(str(self._file.tmp))
        if out is None:
            self._file.discard()
            raise DatasetError(f"OpenImageIO cannot write {self.path.suffix!r} files: {oiio.geterror()}")
        if not out.open(str(self._file.tmp), spec):
            err = out.geterror()
            self._file.discard()
            raise DatasetError(f"could not write image {self.path}: {err}")
        self._out = out
        return self

    def write_rows(self, block) -> None:
        """Append ``block`` ``(rows, width)`` below the rows written so far."""
        arr = np.asarray(block)
        if arr.ndim != 2 or arr.shape[1] != self.width:
            raise DatasetError(f"rows for a {self.width}-pixel-wide image must be (rows, {self.width}), "
                               f"got shape {arr.shape}")
        if arr.dtype != self.dtype:
            raise DatasetError(f"rows of {self.path.name} must be {self.dtype}, got {arr.dtype}")
        y0, y1 = self.rows_written, self.rows_written + arr.shape[0]
        if y1 > self.height:
            raise DatasetError(f"{self.path.name} has {self.height} rows; a block would end at row {y1}")
        # (rows, width, 1): OpenImageIO scrambles a 2-D array (module docstring)
        if not self._out.write_scanlines(y0, y1, 0, np.ascontiguousarray(arr[:, :, None])):
            raise DatasetError(f"could not write rows {y0}-{y1} of image {self.path}: {self._out.geterror()}")
        self.rows_written = y1

    def __exit__(self, exc_type, exc, tb) -> None:
        ok = self._out.close()
        err = self._out.geterror() if not ok else ""
        if exc_type is not None:
            self._file.discard()
            return
        if self.rows_written != self.height:
            self._file.discard()
            raise DatasetError(f"image {self.path} ended after {self.rows_written} of its {self.height} rows; "
                               "nothing was written")
        if not ok:
            self._file.discard()
            raise DatasetError(f"could not write image {self.path}: {err}")
        self._file.commit()


def write_image(path, array, description: str | None = None, datetime=None) -> Path:
    """Write a ``(H, W)`` uint8 / uint16 / float32 array as a single-band image (TIFF by suffix).

    ``description`` becomes the ``ImageDescription`` tag. ``datetime`` (ISO 8601 string, a
    :class:`datetime.datetime`, or None) is written as the TIFF ``DateTime`` tag in UTC
    (:func:`tiff_datetime`); with None, ``SOURCE_DATE_EPOCH`` is honoured where set, else
    OpenImageIO stamps the current time into TIFFs. Returns the path written.

    Raises :class:`DatasetError` for an unsupported dtype or shape, or an unreadable time.
    """
    arr = np.asarray(array)
    if arr.ndim != 2:
        raise DatasetError(f"write_image wants a (H, W) array, got shape {arr.shape}")
    if arr.dtype not in _FORMATS:
        raise DatasetError(f"write_image supports uint8, uint16 and float32, got {arr.dtype}")
    with ImageWriter(path, arr.shape[1], arr.shape[0], arr.dtype, description, datetime) as w:
        w.write_rows(arr)
    return Path(path)


def _open(path):
    """An OpenImageIO input of a regular file (a FIFO or device is refused: opening one blocks)."""
    oiio = _oiio()
    p = Path(path)
    if p.exists() and not p.is_file():
        raise DatasetError(f"image {path} is not a regular file (a folder, FIFO or device); give an image file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise DatasetError(f"cannot open image {path}: {oiio.geterror()}; check the file exists and is an image")
    return inp


def image_info(path) -> dict:
    """``{"width", "height", "channels", "dtype"}`` of an image file without reading its pixels
    (``dtype`` a numpy name: ``uint16``, ``float32``, ``uint8``, ``int16``, ``float64`` ...)."""
    inp = _open(path)
    try:
        spec = inp.spec()
        fmt = str(spec.format)
        dtype = {"float": "float32", "double": "float64", "half": "float16"}.get(fmt, fmt)
        return {"width": int(spec.width), "height": int(spec.height), "channels": int(spec.nchannels),
                "dtype": dtype}
    finally:
        inp.close()


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image file without reading its pixels."""
    info = image_info(path)
    return info["width"], info["height"]


def read_image(path, dtype=None) -> np.ndarray:
    """Read a single-band image as a ``(H, W)`` array (its own dtype, or ``dtype`` if given).

    A multi-band image keeps its first band. Raises :class:`DatasetError` if unreadable or not
    a regular file.
    """
    inp = _open(path)
    try:
        spec = inp.spec()
        fmt = str(spec.format)
        want = {"uint16": "uint16", "uint8": "uint8"}.get(fmt, "float")
        data = inp.read_image(0, 0, 0, 1, want)
        if data is None:
            raise DatasetError(f"cannot read pixels of {path}: {inp.geterror()}")
    finally:
        inp.close()
    arr = np.asarray(data).reshape(spec.height, spec.width, -1)[:, :, 0]
    return arr.astype(dtype) if dtype is not None else arr
