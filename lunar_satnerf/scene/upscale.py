"""A dataset seen through more pixels: every image enlarged by a whole factor, its camera to match.

For measuring how cost grows with image size without simulating large views: each image pixel
becomes a ``factor x factor`` block of the same value, and each pinhole camera's intrinsics are
multiplied by ``factor`` (``K' = diag(f, f, 1) K``, so a point that projected to ``(u, v)``
projects to ``(f u, f v)``, the same place in the enlarged image; pixel edges stay at integers).
The scene, the truth and the altimetry are unchanged; ``gsd_m`` is divided by the factor where
``scale_gsd`` (so the default DEM posting follows the pixels). Only pinhole cameras are accepted:
a pushbroom's lines are times, not a linear map.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..errors import DatasetError

__all__ = ["upscale_dataset"]


def upscale_dataset(src, dst, factor: int, scale_gsd: bool = True) -> Path:
    """Write the dataset ``src`` enlarged by ``factor`` into the new folder ``dst`` (module docstring)."""
    from ..imageio import read_image, write_image

    src, dst = Path(src), Path(dst)
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise DatasetError(f"upscale factor must be a positive integer, got {factor!r}")
    shutil.copytree(src, dst)
    m = json.loads((dst / "scene.json").read_text())
    for entry in m["images"]:
        cam_path = dst / entry["camera"]
        cam = json.loads(cam_path.read_text())
        if cam.get("kind") != "pinhole":
            raise DatasetError(f"{cam_path}: a {cam.get('kind')} camera; only pinhole datasets can be upscaled")
        img = read_image(dst / entry["image"])
        write_image(dst / entry["image"], np.repeat(np.repeat(img, factor, 0), factor, 1))
        cam["width"], cam["height"] = cam["width"] * factor, cam["height"] * factor
        cam["K"] = [[v * factor for v in cam["K"][0]], [v * factor for v in cam["K"][1]], cam["K"][2]]
        cam_path.write_text(json.dumps(cam))
        entry.pop("shadow_mask", None)  # the masks keep the old size
    m.get("truth", {}).pop("shadow_masks", None)
    if scale_gsd:
        m["gsd_m"] = m["gsd_m"] / factor
    (dst / "scene.json").write_text(json.dumps(m, indent=1))
    return dst
