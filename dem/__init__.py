"""lunar-satnerf DEM products: map grids, lunar GeoTIFFs, LOLA altimetry and comparisons.

Public names are imported on first use.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "DEMError": "errors",
    "MapGrid": "grid",
    "DEM": "raster",
    "write_dem": "raster",
    "read_dem": "raster",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dem' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
