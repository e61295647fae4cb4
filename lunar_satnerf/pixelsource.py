"""Training rays cast per batch from pixel indices, for images too large to hold their rays.

The stored path (:func:`lunar_satnerf.rays.dataset_rays`) keeps every kept ray as float32
geometry, about :data:`STORED_RAY_BYTES` bytes per pixel: 4 views of 4096 x 4096 px would hold
4.3 GB. :class:`WindowedRays` keeps only each training image's pixel values inside its footprint
window (:func:`~lunar_satnerf.imagesource.footprint_window`), read strip by strip, as float32 (4
bytes per pixel), and casts the rays of a batch from the entries' pixel indices in float64:

* entry ``k`` of image ``i`` (entries numbered image after image) is the pixel
  ``(c0 + (m mod w) s + 1/2, r0 + (m div w) s + 1/2)`` with ``m = k - offset_i``, ``(c0, r0)`` the
  window's corner, ``w`` its width in kept columns and ``s`` the pixel stride (1 unless the
  values themselves exceed the memory budget, then every ``s``-th row and column is kept);
  drawing entries uniformly draws pixels uniformly over all windows, with no per-image pixel list;
* a batch's rays are cast through each image's camera (float64), normalised
  (:meth:`~lunar_satnerf.rays.SceneNormalization.normalize_rays`), and the entries whose ray does
  not see the floor inside the scene, or whose value is not finite, are dropped from the batch.

:class:`WindowedRays` answers as a ray source of the trainer does: ``len``, :meth:`WindowedRays.batch`
(entries in, float32 :class:`~lunar_satnerf.render.RayBatch` and targets out), ``sun``,
``intensity_scale`` and :meth:`WindowedRays.rays_per_image`. :func:`choose_rays` picks the stored
path while the stored rays fit the memory budget (``--memory-gb``), this one otherwise.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from .errors import ConfigError, DatasetError

__all__ = ["WindowedRays", "choose_rays", "default_memory_gb", "footprint_area", "STORED_RAY_BYTES",
           "VALUE_BYTES"]

#: bytes a stored training ray takes while the stored rays are built (float32 geometry, the
#: float64 value and pixel, the int64 image index)
STORED_RAY_BYTES = 64
#: bytes of a cached pixel value (float32)
VALUE_BYTES = 4
#: the share of the machine's memory the default budget takes, and the most it takes (GiB): 1 GiB
#: stores the rays of about 4 views of 2048 x 2048 px; larger images cast rays per batch
DEFAULT_MEMORY_SHARE = 0.25
DEFAULT_MEMORY_MAX_GB = 1.0


def default_memory_gb() -> float:
    """A quarter of the machine's physical memory, at most :data:`DEFAULT_MEMORY_MAX_GB`, GiB."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30
    except (ValueError, OSError, AttributeError):
        total = 4.0 * DEFAULT_MEMORY_MAX_GB
    return min(DEFAULT_MEMORY_MAX_GB, DEFAULT_MEMORY_SHARE * total)


def _windows(dataset, norm, indices) -> list:
    from .imagesource import footprint_window

    out = []
    for i in indices:
        cam = dataset.load_camera(i)
        win = footprint_window(cam, norm.frame, (*norm.east, *norm.north), norm.altitude)
        if win is not None:
            out.append((i, cam, win))
    return out


def footprint_area(dataset, norm, indices) -> int:
    """Pixels inside the footprint windows of images ``indices`` (what the stored path would cast)."""
    return int(sum((w[2] - w[0]) * (w[3] - w[1]) for _, _, w in _windows(dataset, norm, indices)))


class WindowedRays:
    """Pixel values of footprint windows, rays cast per batch (module docstring).

    Parameters
    ----------
    dataset, norm, indices:
        The dataset, its :class:`~lunar_satnerf.rays.SceneNormalization`, the training images.
    budget_bytes:
        Most bytes the cached values may take; above it a pixel stride thins them.
    intensity_scale:
        I/F of a normalised intensity of 1 (None: the 99.9th percentile of the cached values).
    """

    def __init__(self, dataset, norm, indices, budget_bytes: float, intensity_scale: float | None = None):
        from .imagesource import WindowedImage, strip_rows

        self.norm = norm
        wins = _windows(dataset, norm, list(indices))
        if not wins:
            raise DatasetError("no training image sees the scene's box; check the cameras, 'bounds' and "
                               "'altitude_range' in scene.json")
        area = sum((w[2] - w[0]) * (w[3] - w[1]) for _, _, w in wins)
        self.stride = max(1, math.ceil(math.sqrt(area * VALUE_BYTES / max(1.0, float(budget_bytes)))))
        s = self.stride
        self.images, self.cameras, self.corners, self.cols, self.values = [], [], [], [], []
        for i, cam, (c0, r0, c1, r1) in wins:
            rec = dataset.images[i]
            parts = []
            with WindowedImage(rec.image, rec.radiometric_scale, rec.radiometric_offset) as img:
                if (img.width, img.height) != (cam.width, cam.height):
                    raise DatasetError(f"image {rec.name!r}: {rec.image.name} is {img.width} x {img.height} px but its "
                                       f"camera {rec.camera.name} is {cam.width} x {cam.height}; fix the camera file "
                                       "or the image")
                rows = max(s, strip_rows(c1 - c0, VALUE_BYTES * 4) // s * s)
                for _, strip in img.strips((c0, r0, c1, r1), rows):
                    parts.append(strip[::s, ::s].astype(np.float32))
            vals = np.concatenate(parts)
            self.images.append(i)
            self.cameras.append(cam)
            self.corners.append((c0, r0))
            self.cols.append(vals.shape[1])
            self.values.append(vals.reshape(-1))
        self.offsets = np.concatenate([[0], np.cumsum([v.size for v in self.values])]).astype(np.int64)
        if intensity_scale is None:
            finite = np.concatenate([v[np.isfinite(v)] for v in self.values])
            q = float(np.percentile(finite, 99.9)) if finite.size else 0.0
            intensity_scale = q if q > 0 else 1.0
        self.intensity_scale = float(intensity_scale)
        self.sun = torch.as_tensor(norm.sun_to_normalized(np.stack([r.sun_direction for r in dataset.images])),
                                   dtype=torch.float32)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def nbytes(self) -> int:
        """Bytes the cached values hold."""
        return int(sum(v.nbytes for v in self.values))

    def rays_per_image(self, n_images: int) -> torch.Tensor:
        """``(n_images,)`` entries per image (before the floor test)."""
        out = torch.zeros(n_images, dtype=torch.int64)
        for i, v in zip(self.images, self.values):
            out[i] = v.size
        return out

    def pixels(self, idx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(slot, pixel (col, row) float64, value float64)`` of entries ``idx``; ``slot`` indexes
        :attr:`images`."""
        k = np.asarray(idx, dtype=np.int64)
        if k.size and (k.min() < 0 or k.max() >= len(self)):
            raise ConfigError(f"entries must lie in [0, {len(self)}), got {k.min()} ... {k.max()}")
        slot = np.searchsorted(self.offsets, k, side="right") - 1
        local = k - self.offsets[slot]
        cols = np.asarray(self.cols, dtype=np.int64)[slot]
        corner = np.asarray(self.corners, dtype=np.float64)[slot]
        pix = np.stack([corner[:, 0] + (local % cols) * self.stride + 0.5,
                        corner[:, 1] + (local // cols) * self.stride + 0.5], axis=-1)
        vals = np.empty(k.size, dtype=np.float64)
        for j in np.unique(slot):
            m = slot == j
            vals[m] = self.values[j][local[m]]
        return slot, pix, vals

    def batch(self, idx):
        """The rays (float32, normalised) and targets of entries ``idx`` ``(B,)``, without the
        entries that do not see the floor (so possibly fewer than ``B``)."""
        from .render import RayBatch

        dev = idx.device if isinstance(idx, torch.Tensor) else torch.device("cpu")
        slot, pix, vals = self.pixels(idx.cpu().numpy() if isinstance(idx, torch.Tensor) else idx)
        parts = []
        for j in np.unique(slot):
            m = np.flatnonzero(slot == j)
            o, d = self.cameras[j].rays(pix[m])
            b = self.norm.normalize_rays(o, d)
            keep = b.floor & np.isfinite(vals[m])
            parts.append((m[keep], b, keep))
        order = np.concatenate([p[0] for p in parts])

        def cat(key):
            return torch.as_tensor(np.concatenate([getattr(b, key)[k] for _, b, k in parts]), dtype=torch.float32,
                                   device=dev)

        image = torch.as_tensor(np.asarray(self.images, dtype=np.int64)[slot[order]], device=dev)
        target = torch.as_tensor(vals[order] / self.intensity_scale, dtype=torch.float32, device=dev)
        return RayBatch(cat("origins"), cat("dirs"), cat("near"), cat("far"), self.sun.to(dev)[image], image), target

    def mean_segment(self, n: int = 4096) -> float:
        """Mean slab segment length (normalised units) over ``n`` evenly spaced entries."""
        idx = np.linspace(0, len(self) - 1, min(n, len(self))).astype(np.int64)
        b, _ = self.batch(torch.as_tensor(idx))
        return float(torch.mean(b.far - b.near)) if len(b.near) else 0.0


def choose_rays(dataset, norm, indices, memory_gb: float | None, max_rays_per_image: int | None, seed: int):
    """The stored rays (:func:`~lunar_satnerf.rays.dataset_rays`) where they fit ``memory_gb``
    (None: :func:`default_memory_gb`), else a :class:`WindowedRays`."""
    from .rays import dataset_rays

    budget = (default_memory_gb() if memory_gb is None else float(memory_gb)) * 2 ** 30
    if not (math.isfinite(budget) and budget > 0):
        raise ConfigError(f"--memory-gb must be a positive number of GiB, got {memory_gb!r}")
    area = footprint_area(dataset, norm, indices)
    if max_rays_per_image:
        area = min(area, int(max_rays_per_image) * len(list(indices)))
    if area * STORED_RAY_BYTES <= budget:
        return dataset_rays(dataset, norm, indices, max_rays_per_image=max_rays_per_image, seed=seed)
    return WindowedRays(dataset, norm, indices, budget)
