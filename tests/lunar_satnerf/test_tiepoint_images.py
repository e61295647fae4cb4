"""Which training images tie points are matched between: all up to a limit, else the views
nearest nadir, so a 100-view rig costs tens of pairs, not thousands."""

from __future__ import annotations

import numpy as np
import pytest

from lunar_satnerf.anchors import tiepoint_images, triangulated_tiepoints, view_emission_deg
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import ConfigError

from tests.lunar_satnerf.synthetic import make_dataset


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """Two rigs over the same site: 8 views 30 deg off nadir and 6 views 8 deg off nadir."""
    tmp = tmp_path_factory.mktemp("rigs")
    steep = load_dataset(make_dataset(tmp / "steep", size=8, views=6, off_nadir=8.0))
    oblique = load_dataset(make_dataset(tmp / "oblique", size=8, views=8, off_nadir=30.0))
    return steep, oblique


def test_emission_of_views_that_look_at_the_centre(rigs):
    steep, oblique = rigs
    cams = [oblique.load_camera(i) for i in range(8)]
    np.testing.assert_allclose(view_emission_deg(oblique, cams), 30.0, atol=0.5)
    cams = [steep.load_camera(i) for i in range(6)]
    np.testing.assert_allclose(view_emission_deg(steep, cams), 8.0, atol=0.5)


def test_the_views_nearest_nadir_are_kept(rigs):
    steep, oblique = rigs
    # 8 oblique cameras (dataset indices 0-7) and 6 steep ones (8-13), in one list over one site
    cams = [oblique.load_camera(i) for i in range(8)] + [steep.load_camera(i) for i in range(6)]
    idx = list(range(14))
    assert tiepoint_images(oblique, idx, cams, max_images=14) == idx
    assert tiepoint_images(oblique, idx, cams, max_images=8) == [0, 1, 8, 9, 10, 11, 12, 13]
    # equal emission: the lowest indices, in order
    assert tiepoint_images(oblique, idx[:8], cams[:8], max_images=3) == [0, 1, 2]


def test_fewer_than_two_images_to_match_is_refused(rigs):
    _, oblique = rigs
    with pytest.raises(ConfigError, match="at least 2 images to match"):
        triangulated_tiepoints(oblique, range(8), max_images=1)
