"""The built-in scenes: ``small``, ``large`` and ``polar``.

* ``small`` -- the reference small-scale scene: 5 x 5 m with 0.75 m of relief (max - min of the
  truth DEM, exactly), fresh small craters on a rough regolith, imaged by frame (pinhole)
  cameras from a hemisphere of viewpoints 20 m away, under varied sun.
* ``large`` -- the reference large-scale scene: a 700 x 700 m crater field whose truth DEM has a
  relief of exactly 67.4 m, near Hadley Rille (3.5 E, 26 N), imaged by orbital pushbroom views
  from 50 km, 0-30 deg off nadir in several azimuths (pairs converge at 10-45 deg, as LROC NAC
  stereo pairs do).
* ``polar`` -- ~2 x 2 km near 89.5 S with an 800 m fresh crater whose floor is permanently
  shadowed: every view's Sun is at most 1.5 deg high (it circles the horizon), so only light
  scattered by the sunlit rim reaches the floor; pushbroom views, even ones with normal and odd
  ones with long (ShadowCam-like) exposures.

>>> spec = preset("large")
>>> spec.extent_m, spec.terrain.relief_m
((700.0, 700.0), 67.4)
"""

from __future__ import annotations

from ..errors import SceneSpecError
from .spec import (
    AltimetrySpec, CraterPopulationSpec, FeatureSpec, RoughnessSpec, SceneSpec, SiteSpec, SunSpec,
    TerrainSpec, ViewsSpec,
)

__all__ = ["PRESETS", "preset"]


def _small() -> SceneSpec:
    return SceneSpec(
        name="small",
        site=SiteSpec(lon=3.63, lat=26.13),
        extent_m=(5.0, 5.0),
        seed=0,
        effects=("cast_shadows", "sensor_noise"),
        terrain=TerrainSpec(
            relief_m=0.75,
            roughness=RoughnessSpec(rms_m=0.02, hurst=0.85),
            craters=CraterPopulationSpec(count=30, d_min_m=0.15, d_max_m=1.6, sfd_slope=2.8,
                                         degradation=(0.0, 0.8)),
            features=(FeatureSpec(east_m=0.4, north_m=-0.2, diameter_m=3.6, degradation=0.05),),
        ),
        views=ViewsSpec(count=8, size_px=256, sensor="pinhole", emission_deg=(5.0, 45.0), distance_m=20.0,
                        coverage=1.15, sun=SunSpec(elevation_deg=(25.0, 55.0), azimuth_deg=(60.0, 300.0))),
        # a laboratory scene: altimetry scaled down to it (a 1 mm range noise, where LOLA's 10 cm
        # would be 2 GSD of these images), without LOLA's geolocation errors
        altimetry=AltimetrySpec(tracks=4, along_track_m=0.125, spot_offset_m=0.1, heading_deg=(-10.0, 10.0),
                                altitude_m=50000.0, noise_m=0.001, geolocation_m=0.0, radial_error_m=0.0,
                                outlier_rate=0.0),
    )


def _large() -> SceneSpec:
    return SceneSpec(
        name="large",
        site=SiteSpec(lon=3.5, lat=26.0),
        extent_m=(700.0, 700.0),
        seed=0,
        effects=("cast_shadows", "sensor_noise"),
        terrain=TerrainSpec(
            relief_m=67.4,
            roughness=RoughnessSpec(rms_m=0.6, hurst=0.8),
            craters=CraterPopulationSpec(count=600, d_min_m=5.0, d_max_m=160.0, sfd_slope=2.0,
                                         degradation=(0.0, 0.95)),
            features=(
                FeatureSpec(east_m=-80.0, north_m=60.0, diameter_m=345.0, degradation=0.05),
                FeatureSpec(east_m=185.0, north_m=-160.0, diameter_m=150.0, degradation=0.05),
                FeatureSpec(east_m=120.0, north_m=210.0, diameter_m=90.0, degradation=0.6),
            ),
        ),
        views=ViewsSpec(count=5, size_px=512, sensor="pushbroom", emission_deg=(0.0, 30.0), distance_m=50000.0,
                        coverage=1.15, sun=SunSpec(elevation_deg=(25.0, 55.0), azimuth_deg=(60.0, 300.0))),
        altimetry=AltimetrySpec(),                 # LOLA as flown: seven years of passes, its error budget
    )


def _polar() -> SceneSpec:
    return SceneSpec(
        name="polar",
        site=SiteSpec(lon=45.0, lat=-89.5),
        extent_m=(2000.0, 2000.0),
        seed=0,
        effects=("cast_shadows", "secondary_illumination", "sensor_noise"),
        terrain=TerrainSpec(
            roughness=RoughnessSpec(rms_m=1.5, hurst=0.8),
            craters=CraterPopulationSpec(count=40, d_min_m=30.0, d_max_m=300.0, sfd_slope=2.0,
                                         degradation=(0.1, 0.95)),
            features=(FeatureSpec(east_m=60.0, north_m=-40.0, diameter_m=800.0, depth_ratio=0.2, degradation=0.1),),
        ),
        views=ViewsSpec(count=5, size_px=384, sensor="pushbroom", emission_deg=(0.0, 30.0), distance_m=50000.0,
                        coverage=1.15, exposure="alternate",
                        sun=SunSpec(elevation_deg=(0.5, 1.5), azimuth_deg=(0.0, 360.0))),
        # LOLA's error budget, but only ~250 orbits of data: near the pole seven years of passes
        # would lay a track every few metres (the spacing shrinks with cos(lat))
        altimetry=AltimetrySpec(orbits=250),
    )


#: preset name -> factory of its :class:`~lunar_satnerf.scene.spec.SceneSpec`
PRESETS = {"small": _small, "large": _large, "polar": _polar}


def preset(name: str) -> SceneSpec:
    """The named preset's spec (a fresh, validated :class:`SceneSpec`)."""
    if name not in PRESETS:
        raise SceneSpecError(f"preset: unknown preset {name!r}; use one of {', '.join(PRESETS)}")
    return PRESETS[name]()
