"""Exceptions a user of :mod:`dem` can cause (bad raster, wrong CRS, no overlap, bad CSV)."""

from __future__ import annotations


class DEMError(ValueError):
    """Base class of every user-facing error raised by :mod:`dem`; says what to do."""
