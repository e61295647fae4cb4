"""The image motion of a height change and the views' stereo parallax (lunar_satnerf.stereo)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import PinholeCamera, lonlat_to_xyz
from lunar_satnerf.errors import SatNerfError
from lunar_satnerf.stereo import height_parallax

GROUND = lonlat_to_xyz(0.0, 0.0, 0.0)
UP = GROUND / np.linalg.norm(GROUND)
EAST = np.array([0.0, 1.0, 0.0])  # at lon 0, lat 0


def aimed(offset_east: float, height: float = 1000.0, focal: float = 500.0) -> PinholeCamera:
    return PinholeCamera.look_at(GROUND + height * UP + offset_east * EAST, GROUND, width=64, height=64,
                                 focal_px=focal)


@settings(max_examples=25, deadline=None)
@given(base=st.floats(10.0, 800.0), height=st.floats(300.0, 5000.0), focal=st.floats(100.0, 5000.0))
def test_two_aimed_cameras_give_the_base_to_height_parallax(base, height, focal):
    p = height_parallax([aimed(-base / 2, height, focal), aimed(base / 2, height, focal)], ["w", "e"], 0.0, 0.0, 0.0)
    expected = focal * base / (height ** 2 + base ** 2 / 4)
    # central differences over +-1 m of a projection that is not linear in height: their error is
    # of order (1 m / H)^2 (1.1e-5 at 300 m); float64 adds ~1e-9
    rel = 3.0 / height ** 2 + 1e-8
    assert p.parallax_px_per_m == pytest.approx(expected, rel=rel)
    assert p.best_pair == ("w", "e")
    assert p.metres_per_px == pytest.approx(1.0 / expected, rel=rel)


def test_views_that_move_together_have_no_parallax():
    cam = aimed(200.0)
    p = height_parallax([cam, cam], ["a", "b"], 0.0, 0.0, 0.0)
    assert np.abs(p.motion_px_per_m[0]).max() > 0.05          # each view sees the point move ...
    assert p.parallax_px_per_m == pytest.approx(0.0, abs=1e-9)  # ... the same way: no height information
    assert p.to_dict()["metres_per_px"] is None or p.to_dict()["metres_per_px"] > 1e8


def test_the_best_pair_is_the_widest_and_one_view_has_none():
    p = height_parallax([aimed(-50.0), aimed(10.0), aimed(300.0)], ["a", "b", "c"], 0.0, 0.0, 0.0)
    assert p.best_pair == ("a", "c")
    one = height_parallax([aimed(100.0)], ["a"], 0.0, 0.0, 0.0)
    assert one.best_pair is None and one.parallax_px_per_m == 0.0 and math.isinf(one.metres_per_px)
    d = one.to_dict()
    assert d["metres_per_px"] is None and d["best_pair"] is None


def test_a_view_behind_the_point_is_left_out_not_nan():
    class Blind:
        def project_lonlat(self, lon, lat, h):
            return np.full((1, 2), np.nan)

    p = height_parallax([aimed(-100.0), Blind(), aimed(100.0)], ["a", "x", "b"], 0.0, 0.0, 0.0)
    assert np.isnan(p.motion_px_per_m[1]).all() and p.best_pair == ("a", "b")
    assert math.isfinite(p.parallax_px_per_m) and p.to_dict()["motion_px_per_m"]["x"] == [None, None]


@pytest.mark.parametrize("kw, match", [({"step_m": 0.0}, "step_m"), ({"step_m": float("nan")}, "step_m")])
def test_a_bad_step_is_refused(kw, match):
    with pytest.raises(SatNerfError, match=match):
        height_parallax([aimed(0.0)], ["a"], 0.0, 0.0, 0.0, **kw)


def test_names_must_match_the_cameras():
    with pytest.raises(SatNerfError, match="one name per camera"):
        height_parallax([aimed(0.0)], ["a", "b"], 0.0, 0.0, 0.0)
    with pytest.raises(SatNerfError, match="at least one camera"):
        height_parallax([], [], 0.0, 0.0, 0.0)
