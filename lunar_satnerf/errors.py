"""Exceptions a user of :mod:`lunar_satnerf` can cause."""

from __future__ import annotations


class SatNerfError(ValueError):
    """Base class of every user-facing error raised by :mod:`lunar_satnerf`."""


class DatasetError(SatNerfError):
    """A dataset directory or its ``scene.json`` is missing, malformed or inconsistent."""


class SceneSpecError(SatNerfError):
    """A simulator scene spec is invalid; the message names the offending key."""


class ConfigError(SatNerfError):
    """A model / training configuration value is invalid."""


class OutputError(SatNerfError):
    """Outputs cannot be written (an existing directory, no permission, a full disk)."""


class AdjustmentError(SatNerfError):
    """Dataset-level bundle adjustment cannot run: bad options, no tie points, clashing outputs."""


class BuildInterrupted(KeyboardInterrupt):
    """A build stopped by the user (Ctrl-C) after its checkpoint was saved; outputs were not written."""

    def __init__(self, checkpoint):
        super().__init__(f"interrupted; the training checkpoint is kept at {checkpoint}: rerun with --resume to continue")
        self.checkpoint = checkpoint
