"""lunar-satnerf: shadow-aware neural fields and a learned lunar surface for orbital DEMs.

Public names are imported on first use so ``import lunar_satnerf`` does not load torch.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "SatNerfError": "errors",
    "DatasetError": "errors",
    "SceneSpecError": "errors",
    "ConfigError": "errors",
    "OutputError": "errors",
    "AdjustmentError": "errors",
    "BuildInterrupted": "errors",
    "Dataset": "dataset",
    "load_dataset": "dataset",
    "train_field": "train",
    "TrainedField": "train",
    "load_field": "train",
    "build": "pipeline",
    "BuildOptions": "pipeline",
    "adjust_dataset": "adjust",
    "AdjustOptions": "adjust",
    "TruthScorer": "scoring",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'lunar_satnerf' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
