"""Training a field on a dataset directory, saving it, loading it back.

>>> field = train_field("data/large", model="snerf", max_seconds=120)   # doctest: +SKIP
>>> field.history[-1]["psnr"], field.extract_dem().heights.shape        # doctest: +SKIP

The loop: every step draws ``batch_rays`` rays uniformly across all training pixels (one
seeded :class:`torch.Generator` draws the batch, the sample jitter, the importance samples and
the occupancy refreshes), renders them, and takes one Adam step on the model's photometric loss
plus its auxiliary terms (and the distortion loss, when ``distortion_weight`` > 0). The learning rate warms up linearly for ``lr_warmup`` steps and then
decays exponentially from ``lr`` to ``lr_final`` over the budget: ``lr(p) = lr (lr_final /
lr)^p`` with ``p`` the share of the budget used, ``max(step / iters, seconds / max_seconds)``.
With ``lr_decay_steps = S > 0`` the decay follows the steps instead, whatever the budget:
``p = min(step / S, 2)``, so a long run does not keep a high rate for longer than a short one
(on `large`, 600 CPU-s, S the steps of a 120-s run: NeRF-RFF 0.26 GSD and S-NeRF 0.25 GSD
against 0.36 and 0.34 GSD with the decay over the budget, whose DEM sank 1.5-1.7 m).

Budgets: ``iters`` (steps) and ``max_seconds`` (training time, not counting callbacks,
checkpoint writes and evaluation); with both, whichever ends first; with neither, the quality
preset's ``iters``.

History: a record after the first step, every ``max(1, planned_steps // 50)`` steps when the step
budget is known, and at least every ``min(2 s, max_seconds / 50)`` of training under a time
budget, so any run of 20 steps or more keeps at least 20 records (and the last step always has
one).

Reproducibility: the same dataset, configuration and seed give the same parameters on the same
machine and thread count. A checkpoint holds the model, the optimiser, the occupancy grid, the
generator's state, the step and the history, so resuming gives the same parameters as a run
that was never interrupted (with an ``iters`` budget; a time budget is not reproducible).

Reproducibility does not cost the caller its random state: the library never reseeds the
global torch generator (initialisation runs under :func:`torch.random.fork_rng`, everything else
draws from the run's own :class:`torch.Generator`).

Stopping: Ctrl-C (SIGINT) or SIGTERM during :func:`train_field` finishes the current step, writes
the checkpoint (when one is configured) and returns the field with ``interrupted = True`` and
``stop_signal`` set; a second signal acts at once (Ctrl-C raises :class:`KeyboardInterrupt`). A
callback returning ``True`` also stops.

Checkpoints are written every ``checkpoint_every`` steps, at least every ``checkpoint_seconds``
(default :data:`CHECKPOINT_SECONDS`, 60 s) of wall time, and at the end, atomically: written to a
temporary name, flushed to disk (``fsync``), renamed, and the folder flushed, so a ``kill -9`` at
any moment leaves the previous or the new checkpoint, never a torn one, and loses at most the
interval. A checkpoint carries the :func:`dataset_fingerprint` of what it was trained on;
resuming refuses another dataset, model or quality (:func:`check_resumable`). Checkpoints and
saved fields are one ``torch.save`` file of plain containers and tensors, loadable with
``torch.load(path, weights_only=True)``.
"""

from __future__ import annotations

import errno
import hashlib
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Callable

import numpy as np
import torch

from .config import FieldConfig, make_config
from .errors import ConfigError, OutputError, SatNerfError
from .models.base import FieldModel, LossContext, SceneInfo
from .models.registry import DEFAULT_MODEL, build_model
from .raysource import RayGate
from .render import RayBatch, distortion_loss, render_chunked

__all__ = ["train_field", "TrainedField", "load_field", "FORMAT_NAME", "FORMAT_VERSION", "learning_rate",
           "CHECKPOINT_SECONDS", "CLOCKS", "dataset_fingerprint", "check_resumable", "read_checkpoint", "write_checkpoint"]

FORMAT_NAME = "lunar-satnerf/field"
FORMAT_VERSION = 1
#: longest wall time between two checkpoints of a run that has a checkpoint path, seconds
CHECKPOINT_SECONDS = 60.0
#: history records over a known step budget (at least 20 are promised)
HISTORY_RECORDS = 50
#: longest training time between two history records of a time-budgeted run, seconds
RECORD_SECONDS = 2.0
#: what a run's training time counts: the wall clock, or the process's CPU time (all threads)
CLOCKS = MappingProxyType({"wall": time.perf_counter, "cpu": time.process_time})


def learning_rate(cfg, step: int, progress: float) -> float:
    """Learning rate at ``step`` with ``progress`` of the budget used (see the module docstring)."""
    tc = cfg.train
    if tc.lr_decay_steps > 0:
        p = min(step / tc.lr_decay_steps, 2.0)
    else:
        p = min(max(progress, 0.0), 1.0)
    lr = tc.lr * (tc.lr_final / tc.lr) ** p
    if tc.lr_warmup > 0 and step < tc.lr_warmup:
        lr *= (step + 1) / tc.lr_warmup
    return lr


def psnr_from_mse(mse: float) -> float:
    """``-10 log10(mse)`` for intensities normalised to a peak of 1 (inf for ``mse = 0``)."""
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


# ---------------------------------------------------------------------------------------------
# the trained field


class TrainedField:
    """A trained (or loaded) field with what it needs to render and make products.

    Attributes
    ----------
    model:
        The :class:`~lunar_satnerf.models.base.FieldModel`.
    config:
        Its :class:`~lunar_satnerf.config.FieldConfig`.
    scene:
        The :class:`~lunar_satnerf.models.base.SceneInfo` (normalisation, suns, images).
    history:
        List of records ``{"iter", "seconds", "loss", "psnr", ...}`` (``psnr`` of the training
        batches since the previous record, in dB for intensities normalised to the 99.9th
        percentile of the training pixels; ``iter`` counts completed steps).
    dataset_dir:
        The dataset it was trained on (renders of held-out views and default grids read it).
    step, seconds:
        Completed steps and training seconds.
    interrupted:
        Training stopped early (Ctrl-C or a callback).
    occupancy:
        The :class:`~lunar_satnerf.sampling.OccupancyGrid` of occupancy-sampled models, else ``None``.
    skipped_steps:
        Steps whose loss was not finite and that were skipped (0 in a healthy run).
    fingerprint:
        :func:`dataset_fingerprint` of the dataset it was trained on (None for old files).
    stop_signal:
        The signal (``signal.SIGINT`` or ``SIGTERM``) that stopped training, else None.
    corrections:
        The learned :class:`~lunar_satnerf.pointing.PointingCorrections` of a run with pose
        refinement (``train_field(poses=...)``), else None; a loaded field keeps the saved
        ``{"options", "fixed", "kinds", "names", "state"}`` in :attr:`pose_state` instead.
    """

    def __init__(self, model: FieldModel, config: FieldConfig, scene: SceneInfo, *, history=None,
                 dataset_dir=None, step: int = 0, seconds: float = 0.0, interrupted: bool = False,
                 occupancy=None, skipped_steps: int = 0, fingerprint: str | None = None):
        self.model = model
        self.config = config
        self.scene = scene
        self.history = list(history or [])
        self.dataset_dir = Path(dataset_dir) if dataset_dir is not None else None
        self.step = int(step)
        self.seconds = float(seconds)
        self.interrupted = bool(interrupted)
        self.occupancy = occupancy
        self.skipped_steps = int(skipped_steps)
        self.fingerprint = fingerprint
        self.stop_signal = None
        self.corrections = None
        self.pose_state = None
        self._dataset = None

    def __repr__(self) -> str:
        return (f"TrainedField(model={self.config.model!r}, quality={self.config.quality!r}, step={self.step}, "
                f"seconds={self.seconds:.1f}, dataset={str(self.dataset_dir)!r})")

    # ---- context ---------------------------------------------------------------------------
    @property
    def normalization(self):
        """The scene's :class:`~lunar_satnerf.rays.SceneNormalization`."""
        return self.scene.normalization

    @property
    def device(self) -> torch.device:
        p = next(iter(self.model.parameters()), None)
        return p.device if p is not None else torch.device("cpu")

    @property
    def dataset(self):
        """The :class:`~lunar_satnerf.dataset.Dataset` it was trained on (loaded on first use)."""
        if self._dataset is None:
            from .dataset import load_dataset

            if self.dataset_dir is None:
                raise SatNerfError("this field does not know its dataset directory; pass cameras and grids explicitly")
            self._dataset = load_dataset(self.dataset_dir)
        return self._dataset

    # ---- rendering ------------------------------------------------------------------------
    def render_rays(self, bundle, sun_direction=None, *, image: int = 0, shadow_free: bool = False,
                    sun_normalized=None, chunk: int | None = None, **kw) -> dict:
        """Render a :class:`~lunar_satnerf.rays.RayBundle` (normalised rays) without gradients.

        ``sun_direction`` is a body-fixed unit vector (or ``sun_normalized`` one in the
        normalised frame, or the mean training sun when both are ``None``); ``image`` the index
        for per-image terms. Returns per-ray numpy arrays: ``radiance`` (I/F), ``depth``
        (metres along the ray from the bundle's origins), ``depth_std`` (m), ``opacity``,
        ``valid`` and whatever other channels the model has (``albedo`` in normalised units
        times the intensity scale, ``visibility``, ...). Invalid rays get NaN.
        """
        from .rays import RayBundle

        if not isinstance(bundle, RayBundle):
            raise SatNerfError(f"render_rays wants a RayBundle, got {type(bundle).__name__}")
        dev = self.device
        t = bundle.to_torch(device=dev)
        n = len(bundle)
        sun = self._sun_tensor(sun_direction, sun_normalized).to(dev)
        rays = RayBatch(t["origins"], t["dirs"], t["near"], t["far"], sun.expand(n, 3).contiguous(),
                        torch.full((n,), int(image), dtype=torch.long, device=dev))
        valid = t["valid"]
        out = {}
        if bool(valid.any()):
            res = render_chunked(self.model, rays.select(valid), self.config.sampling, chunk=chunk,
                                 shadow_free=shadow_free, occupancy=self.occupancy, **kw)
            for k, v in res.items():
                full = torch.full((n, *v.shape[1:]), float("nan"), dtype=torch.float64)
                full[valid.cpu()] = v.double().cpu()
                out[k] = full.numpy()
        else:
            for k in ("radiance", "depth", "depth_var", "opacity", "median_depth"):
                out[k] = np.full(n, np.nan)
        s = self.normalization.scale
        scale = self.scene.intensity_scale
        result = {"valid": bundle.valid.copy()}
        for k, v in out.items():
            if k in ("depth", "median_depth"):
                result[k] = v * s
            elif k == "depth_var":
                result["depth_std"] = np.sqrt(np.clip(v, 0.0, None)) * s
            elif k in ("radiance", "albedo"):
                result[k] = v * scale
            else:
                result[k] = v
        return result

    def _sun_tensor(self, sun_direction, sun_normalized) -> torch.Tensor:
        if sun_normalized is not None:
            v = np.asarray(sun_normalized, dtype=np.float64).reshape(3)
        elif sun_direction is not None:
            v = self.normalization.sun_to_normalized(np.asarray(sun_direction, dtype=np.float64).reshape(1, 3))[0]
        else:
            train = list(self.scene.train_images) or list(range(self.scene.n_images))
            v = self.scene.sun[train].double().mean(0).numpy()
        nv = np.linalg.norm(v)
        if not np.isfinite(nv) or nv < 1e-12:
            raise SatNerfError(f"sun direction {v.tolist()} is not a usable unit vector")
        return torch.tensor(v / nv, dtype=torch.float32)

    def render_view(self, camera, *, sun_direction=None, image: int = 0, shadow_free: bool = False,
                    step: float = 1.0, chunk: int | None = None) -> dict:
        """Render what ``camera`` sees: ``{name: (rows, cols) float64}`` (see :meth:`render_rays`).

        ``step`` > 1 renders every ``step``-th pixel. A novel view is any camera; a relit view
        passes another ``sun_direction`` (body-fixed); a shadow-free view ``shadow_free=True``.
        """
        from .rays import camera_rays

        bundle, shape = camera_rays(camera, self.normalization, step=step, lateral=self.model.lateral_bounds or True)
        out = self.render_rays(bundle, sun_direction, image=image, shadow_free=shadow_free, chunk=chunk)
        return {k: v.reshape(shape) for k, v in out.items()}

    def render_image(self, index: int, *, shadow_free: bool = False, sun_direction=None, step: float = 1.0,
                     chunk: int | None = None) -> dict:
        """Render dataset image ``index`` with its camera and (unless given) its sun."""
        ds = self.dataset
        if not 0 <= index < len(ds.images):
            raise SatNerfError(f"image index {index} is out of range: the dataset has {len(ds.images)} images")
        sun = ds.images[index].sun_direction if sun_direction is None else sun_direction
        return self.render_view(ds.load_camera(index), sun_direction=sun, image=index, shadow_free=shadow_free,
                                step=step, chunk=chunk)

    def evaluate(self, split: str = "test", indices=None, step: float = 1.0) -> dict:
        """PSNR and SSIM of rendered dataset views (see :func:`lunar_satnerf.evaluate.evaluate_views`)."""
        from .evaluate import evaluate_views

        return evaluate_views(self, split=split, indices=indices, step=step)

    # ---- products -------------------------------------------------------------------------
    def default_grid(self):
        """The map grid of the dataset's site and bounds at a posting derived from its GSD."""
        from .products import default_grid

        return default_grid(self)

    def extract_dem(self, grid=None, *, method: str | None = None, min_opacity: float = 0.5,
                    batch_rays: int = 16384, progress: bool = False):
        """Heights on ``grid`` (default :meth:`default_grid`) as a :class:`dem.DEM`.

        See :func:`lunar_satnerf.products.extract_dem` (``method`` ``"expected"`` or
        ``"median"``; cells with opacity below ``min_opacity`` become NaN).
        """
        from .products import extract_dem

        return extract_dem(self, grid, method=method, min_opacity=min_opacity, batch_rays=batch_rays,
                           progress=progress)

    def ortho_products(self, grid=None, *, sun_direction=None, method: str | None = None,
                       min_opacity: float = 0.5, batch_rays: int = 16384, progress: bool = False):
        """Height, albedo, shadow-free, uncertainty and opacity maps on one grid.

        See :func:`lunar_satnerf.products.render_grid`.
        """
        from .products import render_grid

        return render_grid(self, grid, sun_direction=sun_direction, method=method, min_opacity=min_opacity,
                           batch_rays=batch_rays, progress=progress)

    # ---- files ----------------------------------------------------------------------------
    def state(self, optimizer=None, generator=None) -> dict:
        """The checkpoint dictionary (plain containers and tensors)."""
        d = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION,
            "config": self.config.to_dict(), "scene": self.scene.to_dict(),
            "dataset_dir": None if self.dataset_dir is None else str(self.dataset_dir),
            "model_state": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "occupancy": None if self.occupancy is None else {
                "state": {k: v.detach().cpu() for k, v in self.occupancy.state_dict().items()},
                "res": list(self.occupancy.res), "threshold": self.occupancy.threshold,
                "step": self.occupancy.step, "decay": self.occupancy.decay},
            "history": [dict(h) for h in self.history], "step": self.step, "seconds": self.seconds,
            "interrupted": self.interrupted, "skipped_steps": self.skipped_steps,
            "dataset_fingerprint": self.fingerprint,
        }
        if self.corrections is not None:
            d["poses"] = {**self.corrections.options_dict(),
                          "state": {k: v.detach().cpu() for k, v in self.corrections.state_dict().items()}}
        elif self.pose_state is not None:
            d["poses"] = self.pose_state
        if optimizer is not None:
            d["optimizer"] = optimizer.state_dict()
        if generator is not None:
            d["rng"] = generator.get_state()
        return d

    def save(self, path) -> Path:
        """Write the field to ``path`` (a ``torch.save`` file; written to a temporary name and
        renamed). Returns the path."""
        return write_checkpoint(self.state(), path)


def write_checkpoint(obj: dict, path) -> Path:
    """``torch.save`` to a temporary name, ``fsync``, rename onto ``path``, ``fsync`` the folder
    (:class:`cameras.files.AtomicFile`), so a kill at any moment leaves the old file or the new.

    A write that fails (a full disk, a read-only folder) raises :class:`OutputError` naming the
    reason and leaves the previous file as it was.
    """
    from cameras.files import AtomicFile

    from .outputs import fsync_dir, os_error

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with AtomicFile(path, error_type=OutputError) as target:
            with open(target.tmp, "wb") as f:
                torch.save(obj, f)
        fsync_dir(path.parent)
    except OSError as exc:
        raise os_error(path.parent, exc) from None
    except RuntimeError as exc:  # torch's own writer errors ("enforce fail ...")
        free = shutil.disk_usage(path.parent).free if path.parent.is_dir() else 0
        raise os_error(path.parent, OSError(errno.ENOSPC if free < (1 << 20) else errno.EIO, str(exc))) from None
    return path


def read_checkpoint(path) -> dict:
    """The dictionary of a field file or checkpoint; :class:`SatNerfError` (one line) if it is
    missing, empty, corrupt, not ours or newer than this software."""
    path = Path(path)
    if not path.is_file():
        raise SatNerfError(f"field file {path} does not exist; give the path written by TrainedField.save or "
                           "a training checkpoint")
    if path.stat().st_size == 0:
        raise SatNerfError(f"field file {path} is empty (0 bytes), a write that never finished; delete it and "
                           "train again")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        msg = " ".join(str(exc).split())[:160]
        raise SatNerfError(f"cannot read field file {path} ({type(exc).__name__}: {msg}); it is corrupt or not a "
                           "lunar-satnerf field: delete it and train again") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
        raise SatNerfError(f"{path} is not a lunar-satnerf field file (format {FORMAT_NAME!r})")
    if int(d.get("version", 0)) > FORMAT_VERSION:
        raise SatNerfError(f"{path} has field-file version {d['version']}, newer than this software reads "
                           f"({FORMAT_VERSION}); upgrade lunar-satnerf")
    return d


def dataset_fingerprint(dataset) -> str:
    """SHA-256 (hex) of a dataset's ``scene.json`` bytes and its image list (name, file, size).

    What a checkpoint records of the data it was trained on; a copy of the folder elsewhere has
    the same fingerprint, an edited manifest or another image list another.
    """
    h = hashlib.sha256()
    h.update((Path(dataset.root) / "scene.json").read_bytes())
    for rec in dataset.images:
        size = rec.image.stat().st_size if rec.image.is_file() else -1
        h.update(f"\0{rec.name}\0{rec.image.name}\0{size}".encode())
    return h.hexdigest()


def check_resumable(state: dict, path, *, fingerprint: str | None = None, model: str | None = None,
                    quality: str | None = None) -> None:
    """Refuse to resume checkpoint ``state`` (read from ``path``) on another dataset, model or quality.

    ``None`` skips a check. Raises :class:`ConfigError` naming what differs and what to do.
    """
    if "optimizer" not in state or "rng" not in state:
        raise SatNerfError(f"{path} is a saved field, not a training checkpoint (no optimiser state); "
                           "resume from the file given as checkpoint=")
    cfg = state.get("config") or {}
    if model is not None and cfg.get("model") != model:
        raise ConfigError(f"--resume: the checkpoint {path} holds a {cfg.get('model')!r} field, not {model!r}; "
                          "drop --model to continue it, or build without --resume")
    if quality is not None and cfg.get("quality") != quality:
        raise ConfigError(f"--resume: the checkpoint {path} was trained at quality {cfg.get('quality')!r}, not "
                          f"{quality!r}; drop --quality to continue it, or build without --resume")
    saved = state.get("dataset_fingerprint")
    if fingerprint is not None and saved is not None and saved != fingerprint:
        raise ConfigError(f"--resume: the checkpoint {path} was trained on another dataset "
                          f"({state.get('dataset_dir')}, or an edited copy of it); resume with that dataset, "
                          "or build without --resume")


def _seeded_model(cfg: FieldConfig, scene: SceneInfo):
    """``build_model`` with the global torch generator seeded by ``cfg.seed`` and then restored
    (module initialisers draw from it), so the caller's random state is left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(cfg.seed))
        return build_model(cfg, scene)


def _build_from_state(d: dict, device=None, dataset=None) -> TrainedField:
    from .sampling import OccupancyGrid

    cfg = FieldConfig.from_dict(d["config"])
    scene = SceneInfo.from_dict(d["scene"])
    scene.dataset = dataset
    model = _seeded_model(cfg, scene)
    missing, unexpected = model.load_state_dict(d["model_state"], strict=False)
    if missing or unexpected:
        raise SatNerfError(f"the saved field does not match model {cfg.model!r}: missing {list(missing)[:3]}, "
                           f"unexpected {list(unexpected)[:3]}")
    occ = None
    if d.get("occupancy") is not None:
        o = d["occupancy"]
        lo, hi = scene.box
        occ = OccupancyGrid(lo, hi, o["res"], o["threshold"], o["step"], o["decay"])
        occ.load_state_dict(o["state"])
    field_ = TrainedField(model, cfg, scene, history=d.get("history"), dataset_dir=d.get("dataset_dir"),
                          step=d.get("step", 0), seconds=d.get("seconds", 0.0),
                          interrupted=d.get("interrupted", False), occupancy=occ,
                          skipped_steps=d.get("skipped_steps", 0), fingerprint=d.get("dataset_fingerprint"))
    field_.pose_state = d.get("poses")
    if device is not None:
        field_.model.to(device)
        if occ is not None:
            occ.to(device)
    field_.model.eval()
    return field_


def load_field(path, device=None) -> TrainedField:
    """Read a field written by :meth:`TrainedField.save` (or a training checkpoint)."""
    return _build_from_state(read_checkpoint(path), device=device)


# ---------------------------------------------------------------------------------------------
# training


class _StopFlag:
    """SIGINT / SIGTERM handling for the training loop (main thread only): the first signal asks
    the loop to stop after the current step; the handlers that were there before are put back
    at once, so a second signal acts as it would have (Ctrl-C: :class:`KeyboardInterrupt`)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.stop = False
        self.signum = None
        self._previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.getsignal(s)
                signal.signal(s, self._handler)
        return self

    def _restore(self) -> None:
        for s, prev in self._previous.items():
            if prev is None:
                prev = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
            signal.signal(s, prev)

    def _handler(self, signum, frame):
        self.stop = True
        self.signum = signum
        self._restore()

    def __exit__(self, *exc):
        if self._previous:
            self._restore()
            self._previous = {}
        return False


@dataclass
class _Window:
    """Running sums between history records."""

    loss: float = 0.0
    mse: float = 0.0
    n: int = 0
    terms: dict = field(default_factory=dict)

    def add(self, loss: float, mse: float, terms: dict) -> None:
        self.loss += loss
        self.mse += mse
        self.n += 1
        for k, v in terms.items():
            self.terms[k] = self.terms.get(k, 0.0) + v

    def record(self, step: int, seconds: float, lr: float) -> dict:
        n = max(self.n, 1)
        rec = {"iter": int(step), "seconds": float(seconds), "loss": self.loss / n,
               "psnr": psnr_from_mse(self.mse / n), "lr": float(lr)}
        rec.update({k: v / n for k, v in self.terms.items()})
        self.loss, self.mse, self.n, self.terms = 0.0, 0.0, 0, {}
        return rec


def _resolve_device(device):
    if device is None:
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available; use device='cpu'")
    return dev


@dataclass
class _Run:
    """The state of one training run (what the loop's functions share)."""

    trained: TrainedField
    opt: torch.optim.Optimizer
    gen: torch.Generator
    source: object
    total_iters: int | None
    max_seconds: float | None
    checkpoint: Path | None = None
    checkpoint_seconds: float = CHECKPOINT_SECONDS
    callback: Callable | None = None
    window: _Window = field(default_factory=_Window)
    step: int = 0
    seconds: float = 0.0
    lr: float = 0.0
    last_record: float = 0.0
    last_save: float = 0.0
    #: what ``seconds`` counts (:data:`CLOCKS`)
    clock: Callable[[], float] = time.perf_counter
    _rays_per_image: object = None

    @property
    def net(self) -> FieldModel:
        return self.trained.model

    @property
    def rays_per_image(self) -> torch.Tensor:
        """Training rays per image (the pose prior's weights)."""
        if self._rays_per_image is None:
            self._rays_per_image = self.source.rays_per_image(self.trained.scene.n_images)
        return self._rays_per_image

    @property
    def cfg(self) -> FieldConfig:
        return self.trained.config

    @property
    def record_every(self) -> int | None:
        """Steps between history records when the step budget is known."""
        return None if self.total_iters is None else max(1, self.total_iters // HISTORY_RECORDS)

    @property
    def record_seconds(self) -> float | None:
        """Training seconds between history records under a time budget."""
        return None if self.max_seconds is None else min(RECORD_SECONDS, self.max_seconds / HISTORY_RECORDS)

    def progress(self) -> float:
        parts = []
        if self.total_iters is not None:
            parts.append(self.step / self.total_iters)
        if self.max_seconds is not None:
            parts.append(self.seconds / self.max_seconds)
        return max(parts) if parts else 0.0

    def done(self) -> bool:
        return ((self.total_iters is not None and self.step >= self.total_iters)
                or (self.max_seconds is not None and self.seconds >= self.max_seconds))

    def render(self, rays, **kw):
        kw.setdefault("occupancy", self.trained.occupancy)
        return self.net.render_rays(rays, self.cfg.sampling, train=True, generator=self.gen, **kw)

    def save(self) -> None:
        if self.checkpoint is not None:
            self.trained.step, self.trained.seconds = self.step, self.seconds
            write_checkpoint(self.trained.state(self.opt, self.gen), self.checkpoint)
            self.last_save = time.monotonic()


def _config(model, quality, seed, iters, state, overrides) -> FieldConfig:
    if state is None:
        return make_config(model or DEFAULT_MODEL, quality or "standard", seed=seed,
                           **({"iters": int(iters)} if iters is not None else {}), **overrides)
    if overrides:
        raise ConfigError(f"resume uses the checkpoint's configuration; drop the overrides {sorted(overrides)}")
    cfg = FieldConfig.from_dict(state["config"])
    return cfg.with_changes(iters=int(iters)) if iters is not None else cfg


def _setup(ds, dataset_dir, cfg: FieldConfig, state, dev, fingerprint, poses=None, memory_gb=None) -> tuple:
    """The field to train (new, or from ``state``), its optimiser, generator and ray source (the
    rays stored, or cast per batch where they would not fit ``memory_gb``:
    :mod:`lunar_satnerf.pixelsource`)."""
    from .pixelsource import WindowedRays, choose_rays
    from .rays import SceneNormalization, dataset_rays

    norm = SceneNormalization.from_dataset(ds)
    train_idx = ds.split_indices("train")
    rays = choose_rays(ds, norm, train_idx, memory_gb, cfg.train.max_rays_per_image or None, cfg.seed)
    windowed = isinstance(rays, WindowedRays)
    scene = SceneInfo(normalization=norm, n_images=len(ds.images), sun=rays.sun,
                      effects=tuple(ds.effects) if "effects" in ds.manifest else None,
                      reflectance=ds.reflectance, image_names=tuple(r.name for r in ds.images),
                      train_images=tuple(train_idx), intensity_scale=rays.intensity_scale, gsd_m=ds.gsd_m,
                      dataset=ds)
    field_ = _field_to_train(state, cfg, scene, ds, dataset_dir, rays, dev)
    field_._dataset = ds
    field_.fingerprint = fingerprint
    net = field_.model
    if net.lateral_bounds is not None and not windowed:  # it learns beyond the bounds: the rays of all it covers
        rays = dataset_rays(ds, norm, train_idx, intensity_scale=rays.intensity_scale,
                            max_rays_per_image=cfg.train.max_rays_per_image or None, seed=cfg.seed,
                            lateral=net.lateral_bounds)
    net.train()
    source = _ray_source(field_, ds, norm, rays, poses, state, dev)
    groups = net.param_groups(cfg.train.lr, cfg.train.grid_lr_scale)
    if field_.corrections is not None:
        groups.append(field_.corrections.param_group(cfg.train.lr))
    opt = torch.optim.Adam(groups, lr=cfg.train.lr, betas=(0.9, 0.99), eps=cfg.train.adam_eps)
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["rng"])
    return field_, opt, gen, source


def _field_to_train(state, cfg: FieldConfig, scene: SceneInfo, ds, dataset_dir, rays, dev) -> TrainedField:
    """A new field for ``scene``, or the one ``state`` holds (resume)."""
    from .sampling import OccupancyGrid

    if state is not None:
        field_ = _build_from_state(state, device=dev, dataset=ds)
        field_.config = cfg
        field_.scene.dataset = ds
        field_.dataset_dir = Path(dataset_dir)
        field_.interrupted = False
        return field_
    net = _seeded_model(cfg, scene).to(dev)
    occ = None
    if net.uses_occupancy():
        lo, hi = scene.box
        seg = rays.mean_segment() if hasattr(rays, "mean_segment") else float(torch.mean(rays.far - rays.near))
        step = seg / cfg.sampling.n_coarse
        occ = OccupancyGrid(lo, hi, cfg.sampling.occupancy_resolution, cfg.sampling.occupancy_threshold,
                            max(step, 1e-9)).to(dev)
    return TrainedField(net, cfg, scene, dataset_dir=dataset_dir, occupancy=occ)


def _ray_source(field_: TrainedField, ds, norm, rays, poses, state, dev):
    """The training rays: cast once (:class:`~lunar_satnerf.raysource.StoredRays`), or with pose
    refinement rebuilt each batch through the learnable corrections (``field_.corrections``)."""
    from .pixelsource import WindowedRays
    from .raysource import CorrectedRays, StoredRays

    if poses is None:
        return rays if isinstance(rays, WindowedRays) else StoredRays(rays, dev)
    if isinstance(rays, WindowedRays):
        raise ConfigError("pose refinement needs the training rays stored, and they exceed the memory budget; "
                          "raise --memory-gb, or refine on fewer or smaller images")
    from .pointing import build_corrections

    cams = [ds.load_camera(i) for i in range(len(ds.images))]
    lola = bool((field_.model.anchor_report.get("lola") or {}).get("used"))
    corr = build_corrections(ds, cams, poses, norm, field_.scene.train_images, lola_used=lola,
                             saved=None if state is None else state.get("poses"))
    field_.corrections = corr.to(dev)
    field_.pose_state = None
    return CorrectedRays(rays, cams, norm, field_.corrections, dev)


def _schedule(run: _Run) -> None:
    """Before a step: the model's schedules and every group's learning rate."""
    prog = run.progress()
    corr = run.trained.corrections
    run.net.on_step(run.step, prog if corr is None else corr.options.model_progress(prog))
    run.lr = learning_rate(run.cfg, run.step, prog)
    for g in run.opt.param_groups:
        g["lr"] = run.lr * g.get("lr_scale", 1.0)
        if g.get("name") == "pose_corrections" and prog < corr.options.pose_start:
            g["lr"] = 0.0


def _step(run: _Run) -> None:
    """One optimisation step on a random batch of training rays."""
    net, cfg, gen, occ, source = run.net, run.cfg, run.gen, run.trained.occupancy, run.source
    t0 = run.clock()
    _schedule(run)
    idx = torch.randint(0, len(source), (cfg.train.batch_rays,), generator=gen, device=gen.device)
    corr = run.trained.corrections
    gate = RayGate() if corr is not None and corr.options.pose_rays == "lit" else None
    batch, target = source.batch(idx) if gate is None else source.batch(idx, gate)
    result = net.render_rays(batch, cfg.sampling, train=True, generator=gen, occupancy=occ)
    loss, terms = net.photometric_loss(result, target)
    ctx = LossContext(step=run.step, total=run.total_iters or 0, rays=batch, result=result, target=target,
                      scene=run.trained.scene, render=run.render, generator=gen)
    aux = net.auxiliary_losses(ctx)
    if cfg.train.distortion_weight > 0:
        aux["distortion"] = cfg.train.distortion_weight * distortion_loss(result.weights, result.edges)
    if corr is not None:
        aux["pose_prior"] = corr.prior_loss(float(terms.get("mse", loss.detach())), run.rays_per_image).to(loss.dtype)
        if gate is not None:
            gate.weights = corr.ray_weights(result, target)
    total = loss + sum(aux.values()) if aux else loss
    run.opt.zero_grad(set_to_none=True)
    if torch.isfinite(total):
        total.backward()
        if cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.train.grad_clip)
        run.opt.step()
        if corr is not None and corr.datum["mode"] in ("mean", "median"):
            corr.remove_common_translation()
    else:
        run.trained.skipped_steps += 1
    if occ is not None and run.step % cfg.sampling.occupancy_update_every == 0:
        occ.update(net.density, generator=gen)
    run.step += 1
    run.seconds += run.clock() - t0
    run.window.add(float(total.detach()), float(terms.get("mse", loss.detach())),
                   {k: float(v.detach()) for k, v in aux.items()})


def _record_due(run: _Run, stopping: bool) -> bool:
    if stopping or run.done() or run.step == 1:
        return True
    if run.record_every is not None and run.step % run.record_every == 0:
        return True
    return run.record_seconds is not None and run.seconds - run.last_record >= run.record_seconds


def _record(run: _Run, bar) -> bool:
    """Append a history record and call the callback; True when the callback asks to stop."""
    f = run.trained
    rec = run.window.record(run.step, run.seconds, run.lr)
    if f.occupancy is not None:
        rec["occupied"] = f.occupancy.fraction()
    f.history.append(rec)
    f.step, f.seconds = run.step, run.seconds
    run.last_record = run.seconds
    if bar is not None:
        bar.set_postfix(loss=f"{rec['loss']:.4g}", psnr=f"{rec['psnr']:.2f}")
    if run.callback is None:
        return False
    run.net.eval()
    try:
        stop = run.callback(rec, f)
    finally:
        run.net.train()
    if stop is True:
        f.interrupted = True
        return True
    return False


def _checkpoint_due(run: _Run) -> bool:
    if run.checkpoint is None:
        return False
    return (run.step % run.cfg.train.checkpoint_every == 0
            or time.monotonic() - run.last_save >= run.checkpoint_seconds)


def _loop(run: _Run, bar) -> None:
    """Steps until a budget ends, a signal arrives or the callback stops the run."""
    with _StopFlag() as flag:
        while not run.done():
            if flag.stop:
                run.trained.interrupted = True
                run.trained.stop_signal = flag.signum
                break
            _step(run)
            if _record_due(run, flag.stop) and _record(run, bar):
                break
            if bar is not None:
                bar.update(1 if run.total_iters is not None else 0)
                if run.total_iters is None:
                    bar.n = int(min(run.seconds, run.max_seconds))
                    bar.refresh()
            if _checkpoint_due(run):
                run.save()
        if flag.stop and not run.trained.interrupted:  # the signal came with the last step
            run.trained.interrupted = True
            run.trained.stop_signal = flag.signum


def train_field(dataset_dir, model: str | None = None, *, max_seconds: float | None = None,
                iters: int | None = None, seed: int = 0, quality: str | None = None, anchors=None,
                progress: bool | None = None, callback: Callable | None = None, checkpoint=None, resume=None,
                device=None, checkpoint_seconds: float = CHECKPOINT_SECONDS, fingerprint: str | None = None,
                poses=None, clock: str = "wall", memory_gb: float | None = None, **overrides) -> TrainedField:
    """Train a field on the dataset directory ``dataset_dir``.

    Parameters
    ----------
    dataset_dir:
        A dataset directory (``scene.json``; see ``docs/formats.md``).
    model:
        A registered model name (:data:`lunar_satnerf.models.registry.MODELS`): ``nerf``,
        ``rff``, ``gaussnerf``, ``snerf``, ``satnerf``, ``neus``, ``neudf``, ``surface`` (default
        for a new run: :data:`~lunar_satnerf.models.registry.DEFAULT_MODEL`, as ``lunar-dem build``). With
        ``resume``: None takes the checkpoint's; another name is refused.
    max_seconds, iters:
        Budgets (see the module docstring); ``iters`` also sets the schedule's length.
    seed:
        Seeds initialisation, batching and sampling (the caller's global torch generator is
        left as it was).
    quality:
        ``draft``, ``standard`` (default) or ``fine`` (:data:`lunar_satnerf.config.QUALITY_CHANGES`);
        with ``resume``, None takes the checkpoint's and another value is refused.
    anchors:
        The absolute anchors the model trains with (names from
        :data:`lunar_satnerf.anchors.ANCHOR_NAMES`, ``()`` for none; ``None``: the model's
        default). They are the model's option ``anchors``, saved in the checkpoint: a resumed
        run trains with the checkpoint's, and another value is refused.
    progress:
        Show a tqdm progress bar with loss and PSNR (None: only when stderr is a terminal).
    callback:
        ``callback(record, field)`` after every history record (``field`` is the
        :class:`TrainedField` being trained); a return value of ``True`` stops training. Its
        time is not counted in ``seconds``.
    checkpoint:
        Path of a checkpoint file rewritten every ``checkpoint_every`` steps, at least every
        ``checkpoint_seconds`` of wall time, at the end and on interruption (atomically).
    resume:
        Path of a checkpoint to continue from (its configuration is used; ``iters`` may extend
        it, other overrides are refused; :func:`check_resumable` refuses another dataset).
    device:
        ``"cpu"`` (default) or a CUDA device.
    checkpoint_seconds:
        Longest wall time between checkpoints (default :data:`CHECKPOINT_SECONDS`).
    fingerprint:
        What the checkpoint records as the dataset's identity (default: :func:`dataset_fingerprint`
        of ``dataset_dir``; ``build`` passes its input dataset's when it trains on an adjusted copy).
    poses:
        Refine the cameras' pointing with the field: a :class:`~lunar_satnerf.pointing.PoseOptions`
        (``True``: the defaults). Each batch's rays then pass through learnable per-camera
        corrections (:mod:`lunar_satnerf.raysource`), optimised with the field and held by their
        priors; they are :attr:`TrainedField.corrections` and part of the checkpoint. With
        ``resume``: None takes the checkpoint's; other options are refused.
    clock:
        What ``max_seconds`` and ``seconds`` count (:data:`CLOCKS`): ``"wall"`` (default), or
        ``"cpu"``, the process's CPU time, a budget that does not shrink when other programs
        share the cores (with one torch thread about what the wall time of a quiet machine is).
    memory_gb:
        Budget of the training rays, GiB (None: a quarter of the machine's memory, at most 1 GiB): within it every
        ray is cast once and stored; beyond it only the pixel values are kept and each batch's rays
        are cast from its pixels (:mod:`lunar_satnerf.pixelsource`).
    **overrides:
        Flat configuration changes (:func:`lunar_satnerf.config.make_config`), e.g.
        ``kind="hash"``, ``hidden=64``, ``batch_rays=2048``, ``shading="lunar-lambert"``.

    Returns
    -------
    :class:`TrainedField`.

    Raises
    ------
    ConfigError, DatasetError, SatNerfError
        Bad options, a bad dataset, an unusable or foreign checkpoint.
    OutputError
        A checkpoint that cannot be written (a full disk, a read-only folder).
    """
    from .dataset import load_dataset

    if max_seconds is not None and not max_seconds > 0:
        raise ConfigError(f"max_seconds must be > 0, got {max_seconds}")
    if iters is not None and (isinstance(iters, bool) or int(iters) != iters or iters < 1):
        raise ConfigError(f"iters must be a positive integer, got {iters!r}")
    if not checkpoint_seconds > 0:
        raise ConfigError(f"checkpoint_seconds must be > 0, got {checkpoint_seconds!r}")
    if clock not in CLOCKS:
        raise ConfigError(f"unknown clock {clock!r}; use one of {', '.join(CLOCKS)}")
    dev = _resolve_device(device)
    ds = load_dataset(dataset_dir)
    fingerprint = fingerprint or dataset_fingerprint(ds)
    state = None
    if resume is not None:
        state = read_checkpoint(resume)
        check_resumable(state, resume, fingerprint=fingerprint, model=model, quality=quality)
    if anchors is not None:
        anchors = tuple(anchors)
        if state is None:
            overrides["anchors"] = anchors
        elif tuple(state["config"]["options"].get("anchors", ())) != anchors:
            raise ConfigError(f"--resume: the checkpoint {resume} was trained with anchors "
                              f"{tuple(state['config']['options'].get('anchors', ()))!r}, not {anchors!r}; drop "
                              "--anchors to continue it, or build without --resume")
    cfg = _config(model, quality, seed, iters, state, overrides)
    poses = _pose_options(poses, state, resume)
    field_, opt, gen, source = _setup(ds, dataset_dir, cfg, state, dev, fingerprint, poses, memory_gb)
    resumed = state is not None
    total_iters = cfg.train.iters if (iters is not None or max_seconds is None or resumed) else None
    run = _Run(field_, opt, gen, source, total_iters, max_seconds, checkpoint=None if checkpoint is None else
               Path(checkpoint), checkpoint_seconds=float(checkpoint_seconds), callback=callback,
               step=field_.step, seconds=field_.seconds, lr=learning_rate(cfg, field_.step, 0.0),
               last_record=field_.seconds, last_save=time.monotonic(), clock=CLOCKS[clock])
    bar = _progress_bar(progress, total_iters, max_seconds)
    try:
        _loop(run, bar)
    finally:
        if bar is not None:
            bar.close()
    field_.step, field_.seconds = run.step, run.seconds
    if field_.history and field_.history[-1]["iter"] != run.step and run.window.n:
        field_.history.append(run.window.record(run.step, run.seconds, run.lr))
    run.save()
    field_.model.eval()
    return field_


def _pose_options(poses, state, resume):
    """The run's :class:`~lunar_satnerf.pointing.PoseOptions` (or None); a resumed run keeps the
    checkpoint's and refuses others."""
    from .pointing import PoseOptions

    if poses is True:
        poses = PoseOptions()
    if poses is not None and poses is not False and not isinstance(poses, PoseOptions):
        raise ConfigError(f"poses must be a PoseOptions (or True / None), got {type(poses).__name__}")
    poses = poses or None
    if state is None:
        return poses
    saved = state.get("poses")
    saved_opts = None if saved is None else PoseOptions.from_dict(saved["options"])
    if poses is not None and poses != saved_opts:
        what = "without pose refinement" if saved_opts is None else f"with pose options {saved_opts}"
        raise ConfigError(f"--resume: the checkpoint {resume} was trained {what}; resume it with the same "
                          "pose options (or none), or train without --resume")
    return saved_opts


def _progress_bar(enabled, total_iters, max_seconds):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm.auto import tqdm

    if total_iters is not None:
        return tqdm(total=total_iters, desc="training", unit="step", leave=False)
    return tqdm(total=int(math.ceil(max_seconds)), desc="training", unit="s", leave=False)
