"""Error statistics: hand-worked values, robustness of NMAD, the empty case."""

from __future__ import annotations

import numpy as np
import pytest

from dem import DEMError, error_stats
from dem.stats import STAT_KEYS


def test_hand_worked_values():
    e = np.array([-2.0, -1.0, 0.0, 1.0, 7.0, np.nan])
    s = error_stats(e)
    assert tuple(s) == STAT_KEYS
    assert s["n"] == 5
    assert s["mean"] == pytest.approx(1.0)
    assert s["median"] == 0.0
    assert s["std"] == pytest.approx(np.sqrt(((-3) ** 2 + 2 ** 2 + 1 + 0 + 36) / 4.0))
    assert s["rmse"] == pytest.approx(np.sqrt((4 + 1 + 0 + 1 + 49) / 5.0))
    assert s["mae"] == pytest.approx(11.0 / 5.0)
    assert s["nmad"] == pytest.approx(1.4826 * 1.0)  # |e - 0| = 2 1 0 1 7 -> median 1
    assert s["le90"] == pytest.approx(np.percentile([2, 1, 0, 1, 7], 90))
    assert s["max"] == 7.0


def test_nmad_is_the_sigma_of_normal_errors_and_ignores_outliers():
    rng = np.random.default_rng(3)
    e = rng.normal(0.5, 2.0, 20000)
    e[:500] = 1e4  # 2.5 % blunders
    s = error_stats(e)
    assert s["nmad"] == pytest.approx(2.0, rel=0.05)
    assert s["std"] > 100.0  # the non-robust spread is ruined


def test_single_value_and_empty():
    assert error_stats([3.0])["std"] == 0.0
    with pytest.raises(DEMError, match="overlap"):
        error_stats([np.nan, np.inf])
