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
