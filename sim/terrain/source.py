"""Where a run's truth terrain comes from, resolved once from ``[dem]`` and ``[tiling]``.

A :class:`TerrainSource` is either a DEM file (rasterio: GeoTIFF, PDS3, ISIS3) or a synthetic
map (:class:`sim.terrain.synthetic_map.SyntheticMapSpec`), optionally a window of it, plus the
decision whether it is meshed whole or tiled. :func:`load_dem` reads or generates the whole
(windowed) DEM, on every core for synthetic maps; :func:`tiled_terrain` gives the tiled
terrain. Both read heights through the same functions, so a setting cannot be honoured by one
path and dropped by another.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.raycast import make_caster
from sim.terrain.dem import Dem, TerrainError, read_dem
from sim.terrain.mesh import default_origin_body_m, mesh_dem
from sim.terrain.synthetic_map import SyntheticMapSpec, synthetic_heights, synthetic_map_dem, synthetic_map_spec
from sim.terrain.tiles import DEFAULT_HEIGHT_BOUNDS_M, TiledTerrain, tiling_needed

__all__ = ["DemFile", "TerrainSource", "TerrainModel", "terrain_source", "terrain_seed", "load_dem", "tiled_terrain",
           "bvh_quality_for", "AUTO_LOW_BVH_RAYS_PER_TRIANGLE",
           "dem_extent_px", "use_tiling", "scene_memory_limit_bytes",
           "prepare_terrain"]


@dataclass(frozen=True)
class DemFile:
    """A DEM file and how to read it (``[dem]`` with ``path``).

    Attributes
    ----------
    path : pathlib.Path
    band : int
        1-based band.
    scale, offset : float or None
        Override the file's scale / offset.
    vertical : {"auto", "height", "radius"}
        Whether values are heights above the sphere or radii.
    """

    path: Path
    band: int = 1
    scale: float | None = None
    offset: float | None = None
    vertical: str = "auto"


@dataclass(frozen=True)
class TerrainSource:
    """The truth terrain of a run.

    Attributes
    ----------
    file : DemFile or None
        Exactly one of ``file`` and ``synthetic``.
    synthetic : SyntheticMapSpec or None
    window_px : (row0, col0, rows, cols) or None
        Only this window of the map.
    max_pixels : int
        Largest DEM read whole (``dem.max_pixels``).
    radius_m : float
        Reference sphere radius [m].
    extent_px : (int, int)
        (rows, cols) of the (windowed) DEM.
    tiled : bool
        Meshed tile by tile (``[tiling]``) instead of whole.
    tile_px : int
        Pixel quads per tile side.
    memory_limit_bytes : int
        The run's memory budget (the tile cache gets half).
    height_bounds_m : (float, float) or None
        Shell of heights the tiled ray search assumes (None: from the terrain kind).
    backend : str
        Ray-casting backend (``raycast.backend``).
    n_threads : int or None
        Threads (None: every core).
    bvh_quality : {"low", "medium", "high"}
        Embree BVH build quality (``raycast.bvh_quality`` resolved by :func:`bvh_quality_for`).
    """

    file: DemFile | None
    synthetic: SyntheticMapSpec | None
    window_px: tuple[int, int, int, int] | None
    max_pixels: int
    radius_m: float
    extent_px: tuple[int, int]
    tiled: bool
    tile_px: int
    memory_limit_bytes: int
    height_bounds_m: tuple[float, float] | None
    backend: str
    n_threads: int | None
    bvh_quality: str = "medium"

    def caster_options(self) -> dict:
        """Backend options of :func:`sim.raycast.make_caster` for this source's casters."""
        return {"build_quality": self.bvh_quality} if self.backend == "embree" else {}

    @property
    def label(self) -> str:
        """``"synthetic"`` or the DEM file's path."""
        return "synthetic" if self.synthetic is not None else str(self.file.path)


def dem_extent_px(scene) -> tuple[int, int]:
    """(rows, cols) of a scene's DEM (its window when ``dem.window_px`` is set), without reading it."""
    d = scene.dem
    if d.window_px is not None:
        return int(d.window_px[2]), int(d.window_px[3])
    if d.synthetic is not None:
        return tuple(int(v) for v in d.synthetic.size_px)
    import rasterio

    allowed = "allowed: GeoTIFF, PDS3 .LBL/.IMG, ISIS3 .cub or another GDAL raster with a CRS"
    if not d.path.exists():
        raise TerrainError(f"dem.path: {d.path}: DEM file not found; allowed: an existing raster file ({allowed[9:]})")
    try:
        with rasterio.open(d.path) as ds:
            return int(ds.height), int(ds.width)
    except Exception as err:  # noqa: BLE001 - any open failure is a terrain error
        raise TerrainError(f"dem.path: {d.path}: cannot open as a raster ({err}); {allowed}") from None


def scene_memory_limit_bytes(scene) -> int:
    """``tiling.memory_limit_gb`` in bytes."""
    return int(float(scene.tiling.memory_limit_gb) * 1e9)


def use_tiling(scene, *, memory_limit_bytes: int | None = None, extent_px: tuple[int, int] | None = None) -> bool:
    """Whether a scene runs tiled (:func:`sim.terrain.tiles.tiling_needed` of its settings).

    ``extent_px``: the scene's :func:`dem_extent_px`, when the caller has it (a DEM file is
    not opened again).
    """
    limit = memory_limit_bytes if memory_limit_bytes is not None else scene_memory_limit_bytes(scene)
    extent = extent_px if extent_px is not None else dem_extent_px(scene)
    return tiling_needed(mode=scene.tiling.mode, extent_px=extent, memory_limit_bytes=limit,
                         max_pixels=int(scene.dem.max_pixels))


def terrain_seed(scene) -> int:
    """Seed of a scene's synthetic terrain: ``dem.synthetic.seed``, else the scene seed."""
    sp = scene.dem.synthetic
    return int(sp.seed) if sp is not None and sp.seed is not None else int(scene.seed)


#: ``raycast.bvh_quality = "auto"`` builds a low-quality BVH below this many rays per triangle:
#: on this project's 2048^2 benchmark mesh the low build saves ~190 ns per triangle and costs
#: ~20 ns per ray (wall, 2 threads), so it pays for itself up to ~10 rays per triangle.
AUTO_LOW_BVH_RAYS_PER_TRIANGLE = 10.0


def bvh_quality_for(scene, *, extent_px: tuple[int, int] | None = None) -> str:
    """``raycast.bvh_quality`` of a scene, with ``"auto"`` resolved by its ray count.

    Rays: shots x ``lidar.rays_per_beam``; triangles: 2 per pixel of the (windowed) DEM
    (``extent_px``: its :func:`dem_extent_px`, when the caller has it).
    """
    q = scene.raycast.bvh_quality
    if q != "auto":
        return q
    rows, cols = extent_px if extent_px is not None else dem_extent_px(scene)
    rays = float(scene.n_pulses) * (1 + len(scene.lidar.beams)) * scene.lidar.rays_per_beam
    return "low" if rays < AUTO_LOW_BVH_RAYS_PER_TRIANGLE * 2.0 * rows * cols else "medium"


def terrain_source(scene) -> TerrainSource:
    """The :class:`TerrainSource` of a scene's ``[dem]``, ``[tiling]`` and ``[raycast]``."""
    d = scene.dem
    til = scene.tiling
    spec = (synthetic_map_spec(d.synthetic, terrain_seed=terrain_seed(scene), radius_m=scene.body.radius_m)
            if d.synthetic is not None else None)
    file = (DemFile(path=Path(d.path), band=int(d.band), scale=d.scale, offset=d.offset, vertical=d.vertical)
            if d.synthetic is None else None)
    extent = dem_extent_px(scene)  # opens a DEM file once for the three uses below
    return TerrainSource(
        file=file, synthetic=spec, window_px=None if d.window_px is None else tuple(int(v) for v in d.window_px),
        max_pixels=int(d.max_pixels), radius_m=float(scene.body.radius_m), extent_px=extent,
        tiled=use_tiling(scene, extent_px=extent), tile_px=int(til.tile_px), memory_limit_bytes=scene_memory_limit_bytes(scene),
        height_bounds_m=None if til.height_bounds_m is None else tuple(float(v) for v in til.height_bounds_m),
        backend=scene.raycast.backend, n_threads=scene.raycast.threads or None,
        bvh_quality=bvh_quality_for(scene, extent_px=extent))


def _read_file(source: TerrainSource, window_px, *, max_pixels: int | None = None) -> Dem:
    f = source.file
    return read_dem(f.path, radius_m=source.radius_m, band=f.band, scale=f.scale, offset=f.offset,
                    vertical=f.vertical, window_px=window_px,
                    max_pixels=source.max_pixels if max_pixels is None else max_pixels)


def load_dem(source: TerrainSource, *, n_threads: int | None = None) -> Dem:
    """The whole (windowed) truth DEM of a :class:`TerrainSource`.

    Synthetic maps are generated as row bands on ``n_threads`` threads (default: the
    source's; every band is a window of the same map, which the generator returns
    identically, so the heights do not depend on the thread count).
    """
    if source.synthetic is None:
        try:
            return _read_file(source, source.window_px)
        except TerrainError as err:
            raise TerrainError(f"dem.path: {err}") from None
    spec = source.synthetic
    rows, cols = spec.size_px
    r0, c0, nr, nc = source.window_px if source.window_px is not None else (0, 0, rows, cols)
    k = int(n_threads or source.n_threads or os.cpu_count() or 1)
    if k == 1 or nr < 64:
        return synthetic_map_dem(spec, window_px=source.window_px)
    step = -(-nr // (2 * k))
    bands = [(r0 + a, c0, min(step, nr - a), nc) for a in range(0, nr, step)]
    synthetic_heights(spec, window_px=bands[0][:2] + (1, 1))  # build the generator's cached plan once
    with ThreadPoolExecutor(k) as pool:
        parts = list(pool.map(lambda win: synthetic_heights(spec, window_px=win), bands))
    return synthetic_map_dem(spec, window_px=source.window_px, heights=np.concatenate(parts, axis=0))


def tiled_terrain(source: TerrainSource, *, memory_limit_bytes: int | None = None,
                  n_threads: int | None = None) -> TiledTerrain:
    """The :class:`sim.terrain.tiles.TiledTerrain` of a source.

    The tile cache gets half the memory limit (the rest is for the per-chunk arrays, the
    kept heights and the outputs).
    """
    limit = memory_limit_bytes if memory_limit_bytes is not None else source.memory_limit_bytes
    wr0, wc0 = (source.window_px[0], source.window_px[1]) if source.window_px is not None else (0, 0)
    if source.synthetic is not None:
        spec = source.synthetic

        def read(win):
            r0, c0, nr, nc = win
            return synthetic_heights(spec, window_px=(wr0 + r0, wc0 + c0, nr, nc))

        geo = synthetic_map_dem(spec, window_px=(wr0, wc0, 2, 2))
        relief = spec.regional_relief_m
        bounds = (min(DEFAULT_HEIGHT_BOUNDS_M[0], -6.0 * relief), max(DEFAULT_HEIGHT_BOUNDS_M[1], 6.0 * relief))
    else:
        def read(win):
            r0, c0, nr, nc = win
            return _read_file(source, (wr0 + r0, wc0 + c0, nr, nc), max_pixels=max(source.max_pixels, nr * nc)).elevation_m

        geo = _read_file(source, (wr0, wc0, 2, 2))
        bounds = DEFAULT_HEIGHT_BOUNDS_M
    if source.height_bounds_m is not None:
        bounds = source.height_bounds_m
    threads = n_threads if n_threads is not None else source.n_threads
    return TiledTerrain(read, geo=geo, full_shape=source.extent_px, tile_px=source.tile_px,
                        memory_limit_bytes=limit // 2, height_bounds_m=bounds, backend=source.backend,
                        n_threads=threads, source=source.label, caster_options=source.caster_options())


@dataclass(eq=False)
class TerrainModel:
    """The terrain a run's rays hit.

    Attributes
    ----------
    dem : sim.terrain.dem.Dem
        Truth DEM (for tiled terrain, the lazy DEM of the whole map until the swath is read).
    mesh : sim.terrain.mesh.TerrainMesh or None
        The whole mesh (None when tiled).
    caster : sim.raycast.RayCaster or sim.terrain.tiles.TiledCaster
    tiles : sim.terrain.tiles.TiledTerrain or None
    """

    dem: Dem
    mesh: object
    caster: object
    tiles: TiledTerrain | None = None


def prepare_terrain(source: TerrainSource, *, dem: Dem | None = None, tiled: bool | None = None,
                    stage=None, on_dem=None, georef: Dem | None = None,
                    offset_px: tuple[int, int] = (0, 0)) -> TerrainModel:
    """Load (or generate) the truth terrain and build its ray caster: the terrain -> mesh stage.

    Parameters
    ----------
    source : TerrainSource
    dem : sim.terrain.dem.Dem, optional
        Use this DEM instead of the source's (never tiled).
    tiled : bool, optional
        Force tiled (True) or whole-mesh (False); default ``source.tiled``.
    stage : callable(str), optional
        Told the name of each stage as it starts (progress display).
    on_dem : callable(Dem), optional
        Given the whole truth DEM as soon as it is loaded, before it is meshed (work that needs
        only the DEM can start then); not called for tiled terrain.
    georef : sim.terrain.dem.Dem, optional
        A larger DEM that ``dem`` is a window of, at ``offset_px`` (row, col): the mesh is then
        built in ``georef``'s frame (vertex positions from its georeferencing, its local and
        refinement origins), so that rays hit it exactly as they hit a mesh of ``georef``
        (:func:`sim.terrain.mesh.mesh_dem`; rays within ~1 mm of the window's border excepted).
    offset_px : (int, int)
        Where ``dem``'s first pixel lies in ``georef``.
    """
    note = stage or (lambda name: None)
    if dem is None and (tiled if tiled is not None else source.tiled):
        note("terrain (tiled)")
        tiles = tiled_terrain(source)
        return TerrainModel(dem=tiles.lazy_dem, mesh=None, caster=tiles.caster(), tiles=tiles)
    if dem is None:
        note("terrain")
        dem = load_dem(source)
    if on_dem is not None:
        on_dem(dem)
    note("mesh and BVH")
    if georef is None:
        mesh = mesh_dem(dem)
    else:
        origin = default_origin_body_m(georef)
        mesh = mesh_dem(dem, origin_body_m=origin, refine_origin_body_m=origin, georef=georef, offset_px=offset_px)
    caster = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backend=source.backend,
                         n_threads=source.n_threads, backface_miss=True, refine=mesh.refinement(),
                         **source.caster_options())
    return TerrainModel(dem=dem, mesh=mesh, caster=caster)
