"""lunar-satnerf: shadow-aware neural fields and a learned lunar surface for orbital DEMs.

Public names are imported on first use so ``import lunar_satnerf`` does not load torch.
"""

from __future__ import annotations

from cameras.lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals(), extra=__all__)
