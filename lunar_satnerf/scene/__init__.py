"""The synthetic lunar scene simulator: terrain, sun, photometry, sensors, declared effects.

``simulate(spec_or_preset, out_dir, **overrides) -> Path`` writes a dataset directory
(DESIGN.md); ``load_spec(path)`` reads a TOML / JSON scene spec; :class:`SceneSpec` and its parts
are the dataclass specs; ``preset(name)`` gives the ``small``, ``large`` and ``polar`` scenes.
``render_foreign_dataset(ForeignSceneSpec(...), out_dir)`` writes a dataset of a real DEM
rendered by Mitsuba 3 instead (optional, :mod:`.foreign`).

>>> from lunar_satnerf.scene import preset
>>> preset("small").extent_m
(5.0, 5.0)

Public names are imported on first use.
"""

from __future__ import annotations

from cameras.lazy import lazy_package

__all__ = lazy_package(__name__, """
    simulate: simulate resolve_spec
    specfile: load_spec spec_from_dict
    spec: spec_from_plain_dict describe_spec spec_to_dict with_overrides EFFECTS SENSORS RIGS SceneSpec SiteSpec
          TerrainSpec
          RoughnessSpec CraterPopulationSpec FeatureSpec AlbedoSpec ReflectanceSpec SunSpec ViewSpec ViewsSpec
          ShadowSpec ScatteringSpec NoiseSpec PsfSpec JitterSpec PointingBiasSpec AltimetrySpec OutputSpec
    presets: preset PRESETS
    terrain: TerrainHeights
    foreign: render_foreign_dataset ForeignSceneSpec
""")
