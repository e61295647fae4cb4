"""Fixtures of the field's tests: tiny synthetic datasets and tiny model settings."""

from __future__ import annotations

import pytest

from tests.lunar_satnerf.synthetic import make_dataset

#: a field small enough to train in milliseconds per step (override of any model's config)
TINY = {"hidden": 16, "layers": 2, "feature_dim": 8, "head_hidden": 8, "n_coarse": 8, "n_fine": 8,
        "batch_rays": 64, "pe_frequencies": 4, "rff_features": 16, "hash_levels": 4, "hash_log2_size": 12,
        "hash_max_resolution": 64, "planar_levels": 3, "planar_max_resolution": 32, "height_frequencies": 2,
        "occupancy_resolution": (8, 8, 4), "solar_samples": 8, "eval_rays": 512,
        "lr_warmup": 0}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """3 training views + 1 test view of 24 x 24 px, with cast shadows."""
    return make_dataset(tmp_path_factory.mktemp("tiny"), size=24, views=3, test_views=1)


@pytest.fixture(scope="session")
def tiny():
    return dict(TINY)


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op torch thread for a module's tests (the test machine is shared: runs stay fast
    and steady); the caller's count is restored after."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
