"""Mitsuba 3 renders of the Apollo 15 DEM as a dataset: the sensor mapping ray by ray, the truth
from Mitsuba's own ray queries against our terrain, Mitsuba's radiometry against Lambert's law,
and ``build`` reading the dataset with its defaults."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from cameras import LocalFrame, PinholeCamera
from lunar_satnerf.errors import SceneSpecError
from tests.conftest import data_file

mi = pytest.importorskip("mitsuba", reason="Mitsuba 3 is not installed (pip install 'lunar-satnerf[foreign]')")

DEM = "dem/USGS_A15_Q111_LRO_NAC_DEM_26N004E_150cmp.30mpp.tif"
#: on Hadley Rille's bend (the DEM's pixel col 92, row 455)
SITE = (3.6048862, 26.0856286)


def _oblique_camera(frame, width=120, height=80, cx=70.3, cy=33.1):
    eye = frame.to_body([1200.0, -3000.0, 48000.0])
    cam = PinholeCamera.look_at(eye, frame.to_body([100.0, 50.0, -1900.0]), width=width, height=height,
                                focal_px=5000.0)
    k = cam.K.copy()
    k[0, 2], k[1, 2] = cx, cy
    return PinholeCamera(k, cam.R, cam.t, width, height)


def test_the_sensor_casts_our_pinhole_rays_ray_by_ray():
    """Mitsuba's ray through film position (col / W, row / H) is our camera's ray through pixel
    (col, row): the same direction (float32: 1e-7 rad) from a point on our ray (1 mm), for an
    oblique camera 50 km up with an off-centre principal point and a non-square image."""
    from lunar_satnerf.scene.mitsuba_scene import load_mitsuba, sensor_dict

    load_mitsuba()
    frame = LocalFrame(*SITE)
    cam = _oblique_camera(frame)
    sensor = mi.load_dict(sensor_dict(cam, frame))
    pix = np.random.default_rng(0).uniform([0.0, 0.0], [cam.width, cam.height], (200, 2))
    pix = np.vstack([pix, [[0.5, 0.5], [cam.width - 0.5, cam.height - 0.5], [cam.K[0, 2], cam.K[1, 2]]]])
    o, d = cam.rays(pix)
    ol, dl = frame.to_local(o), frame.dirs_to_local(d)
    for k, (c, r) in enumerate(pix):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(c / cam.width, r / cam.height), mi.Point2f(0.5, 0.5))
        dm, om = np.array(ray.d, dtype=np.float64), np.array(ray.o, dtype=np.float64)
        assert math.acos(min(1.0, float(dm @ dl[k]) / np.linalg.norm(dm))) < 2e-7, (c, r)
        v = om - ol[k]
        assert np.linalg.norm(v - (v @ dl[k]) * dl[k]) < 1e-3, (c, r)


def test_the_sensor_refuses_what_it_cannot_model():
    from lunar_satnerf.scene.mitsuba_scene import sensor_dict

    frame = LocalFrame(*SITE)
    cam = _oblique_camera(frame)
    k = cam.K.copy()
    k[1, 1] *= 1.01
    with pytest.raises(SceneSpecError, match="square pixels"):
        sensor_dict(PinholeCamera(k, cam.R, cam.t, cam.width, cam.height), frame)
    with pytest.raises(SceneSpecError, match="distortion"):
        sensor_dict(PinholeCamera(cam.K, cam.R, cam.t, cam.width, cam.height, distortion=(0.01, 0, 0, 0)), frame)
    with pytest.raises(SceneSpecError, match="pinhole views only"):
        sensor_dict(object(), frame)


def test_without_mitsuba_the_error_says_how_to_install_it(monkeypatch):
    from lunar_satnerf.scene.mitsuba_scene import load_mitsuba

    monkeypatch.setitem(sys.modules, "mitsuba", None)
    with pytest.raises(SceneSpecError, match=r"pip install 'lunar-satnerf\[foreign\]'"):
        load_mitsuba()


def _spec(**kw):
    from lunar_satnerf.scene.foreign import ForeignSceneSpec
    from lunar_satnerf.scene.spec import SiteSpec, ViewSpec, ViewsSpec

    views = (ViewSpec(emission_deg=0.0, sun_elevation_deg=35.0, sun_azimuth_deg=110.0),
             ViewSpec(emission_deg=20.0, azimuth_deg=250.0, sun_elevation_deg=10.0, sun_azimuth_deg=265.0),
             ViewSpec(emission_deg=15.0, azimuth_deg=120.0, sun_elevation_deg=20.0, sun_azimuth_deg=95.0,
                      split="test"))
    base = dict(dem=str(data_file(DEM)), site=SiteSpec(*SITE), extent_m=(600.0, 600.0), mesh_spacing_m=10.0,
                margin_m=150.0, truth_posting_m=20.0, spp=8, max_depth=3, seed=3,
                views=ViewsSpec(sensor="pinhole", size_px=48, distance_m=50000.0, explicit=views))
    return ForeignSceneSpec(**{**base, **kw})


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    from lunar_satnerf.scene.foreign import render_foreign_dataset

    return render_foreign_dataset(_spec(), tmp_path_factory.mktemp("mitsuba") / "apollo15")


def test_a_dataset_with_no_photometric_hint(foreign):
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.imageio import read_image

    ds = load_dataset(foreign)
    m = ds.manifest
    assert "reflectance" not in m and "effects" not in m and ds.reflectance is None
    assert m["generator"]["software"] == "mitsuba" and m["generator"]["variant"] == "scalar_rgb"
    assert [r.split for r in ds.images] == ["train", "train", "test"]
    for i, rec in enumerate(ds.images):
        raw = read_image(rec.image)
        assert raw.dtype == np.float32 and rec.units == "I/F" and np.all(np.isfinite(raw))
        assert ds.load_camera(i).kind == "pinhole"
        assert 0.005 < float(np.median(raw)) < 0.12        # albedo 0.12 times the sun's sine, at most
    assert set(ds.truth) >= {"dem", "albedo", "points", "shadow_masks", "shadow_fraction", "cast_shadow_fraction"}
    from dem import read_dem

    frac, cast = (read_dem(ds.truth[k]).heights for k in ("shadow_fraction", "cast_shadow_fraction"))
    assert np.all(cast <= frac) and cast.max() > 0 and np.any(frac > cast)    # cast and attached shadows
    np.testing.assert_allclose(frac * 3, np.rint(frac * 3), atol=1e-5)        # a count of the 3 views
    assert ds.altimetry and ds.altimetry[0].is_file()
    # the low Sun (10 deg, from the west) throws shadows, the 35 deg one fewer
    fracs = [read_image(p).mean() for p in ds.truth["shadow_masks"]]
    assert fracs[1] > fracs[0]


def test_the_truth_is_the_rendered_mesh_and_the_usgs_dem(foreign):
    """Two routes to each truth height: Mitsuba's radial ray query on the mesh, and our cubic
    spline of the DEM (the mesh's nodes); and the USGS DEM itself, sampled bilinearly."""
    from dem import read_dem
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.scene.foreign import terrain_from_dem

    ds = load_dataset(foreign)
    truth = read_dem(ds.truth["dem"])
    usgs = read_dem(data_file(DEM))
    lon, lat = truth.grid.lonlat()
    h = truth.heights.astype(np.float64)
    assert np.all(np.isfinite(h)) and np.ptp(h) > 50.0          # the rille's rim is in the scene
    hf = terrain_from_dem(usgs, ds.frame, ds.local_bounds(), 10.0, 150.0)
    enu = ds.frame.lonlat_to_local(lon, lat, h)
    spline = hf.height(enu[..., 0], enu[..., 1])
    d = h - spline
    # a plane through three nodes against the spline through them: cm on the mare, dm on the wall
    assert np.median(np.abs(d)) < 0.05 and np.abs(d).max() < 1.5
    assert np.median(np.abs(h - usgs.sample(lon, lat))) < 0.5


def test_mitsubas_radiometry_is_lamberts_law(foreign):
    """Away from shadows, Mitsuba's I/F is albedo x mu0 (the Sun's irradiance pi, Lambertian
    regolith), mu0 from the normal of the mesh where our camera's pixel ray meets it (a third
    of a percent of light scattered back by the terrain on top)."""
    from dem import read_dem
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.scene.foreign import terrain_from_dem
    from lunar_satnerf.scene.mitsuba_scene import MitsubaTerrain, write_terrain_ply

    ds = load_dataset(foreign)
    cam, img = ds.load_camera(0), ds.load_image(0)
    s = ds.frame.dirs_to_local(ds.images[0].sun_direction)
    hf = terrain_from_dem(read_dem(data_file(DEM)), ds.frame, ds.local_bounds(), 10.0, 150.0)
    albedo = read_dem(ds.truth["albedo"])
    ply = write_terrain_ply(foreign.parent / "mesh.ply", hf, np.full(hf.shape, 0.12))
    terrain = MitsubaTerrain(ply)
    o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
    pts, nrm, hit = terrain.first_hits(ds.frame.to_local(o), ds.frame.dirs_to_local(d))
    lit = hit & terrain.sun_visible(np.nan_to_num(pts), np.nan_to_num(nrm), s)
    lon, lat, _ = ds.frame.local_to_lonlat(np.nan_to_num(pts))
    a = albedo.sample(lon, lat)
    want = a * np.clip(nrm @ s, 0.0, None)
    got = img.ravel()
    ok = lit & np.isfinite(want) & (want > 0.02)
    assert ok.sum() > 500
    ratio = got[ok] / want[ok]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.03)
    assert np.corrcoef(got[ok], want[ok])[0, 1] > 0.9


def test_build_reads_it_with_its_defaults(foreign, tmp_path):
    """``lunar-dem build`` on the dataset, with nothing but a short budget: a DEM that beats the
    best-fit plane, scored against the Mitsuba truth; the report headlines held-out LOLA shots."""
    from lunar_satnerf.pipeline import build

    rep = build(foreign, tmp_path / "b", iters=20, progress=False)
    assert rep["photometry"]["dataset_declares"] is None and rep["photometry"]["model"]
    t = rep["truth"]
    assert t["n"] > 100 and t["mae"] < t["plane"]["mae"]
    assert rep["altimetry"]["shots"] in ("held-out", "all")
