"""lunar-satnerf: shadow-aware neural fields and a learned lunar surface for orbital DEMs.

Public names are imported on first use so ``import lunar_satnerf`` does not load torch.
"""

from __future__ import annotations

from cameras.lazy import lazy_package

__version__ = "0.1.0"

__all__ = lazy_package(__name__, """
    errors: SatNerfError DatasetError SceneSpecError ConfigError OutputError AdjustmentError BuildInterrupted
    dataset: Dataset load_dataset
    train: train_field TrainedField load_field
    pipeline: BuildOptions
    tiledbuild: build
    tiles: TileOptions
    adjust: adjust_dataset AdjustOptions
    scoring: TruthScorer
""", extra=["__version__"])
