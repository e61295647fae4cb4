"""lunar-satnerf DEM products: map grids, lunar GeoTIFFs, LOLA altimetry and comparisons.

* :class:`MapGrid` (``grid``): CRS + affine transform + shape, and the automatic grid of a site
  (equirectangular at low latitudes, polar stereographic poleward of 60 degrees);
* :class:`DEM`, :func:`write_dem`, :func:`read_dem`, :func:`write_raster` (``raster``): lunar
  Cloud-Optimized GeoTIFFs, and anything GDAL reads (PDS3 ``.LBL``, ISIS3, PDS4);
* :func:`hillshade` (``relief``, beside Horn's gradient); :func:`error_stats` (``stats``);
* :class:`AltimetryShots`, :func:`read_altimetry`, :func:`write_lola_csv` (``altimetry``),
  tracks and profiles (``tracks``);
* :func:`compare_altimetry`, :func:`compare_dems` (``compare``), robust alignment (``align``),
  plots (``plots``), point clouds and the signed distance metric (``pointcloud``).

Errors a user can cause raise :class:`DEMError` (a ``ValueError``). Public names are imported on
first use (:mod:`cameras.lazy`).
"""

from __future__ import annotations

from cameras.lazy import lazy_package

__all__ = lazy_package(__name__, """
    errors: DEMError
    grid: MapGrid resolve_crs same_crs crs_body iau_family_code equirectangular_crs polar_stereographic_crs
    raster: DEM write_dem write_heights read_dem write_raster read_raster raster_grid RasterWriter raster_info created_time
    relief: hillshade
    stats: error_stats STAT_KEYS                                     # statistics and alignment
    align: align_to_points Alignment
    altimetry: AltimetryShots read_altimetry write_lola_csv write_plain_csv    # altimetry and tracks
    tracks: assign_tracks track_profiles TrackProfile
    compare: compare_altimetry compare_dems altimetry_comparison dem_comparison AltimetryComparison
             DEMComparison write_report save_comparison
    pointcloud: write_ply read_ply signed_distance dem_mesh
    plots: error_map_png error_histogram_png track_profiles_png
""")
