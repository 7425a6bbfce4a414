"""Tiled terrain: DEMs too large to mesh whole, meshed tile by tile where rays can reach.

A real LOLA south-polar mosaic is ~30 000 x 30 000 pixels (physics.md section 8): 1.8e9
triangles if meshed whole. Here the DEM is cut into square tiles of ``tile_px`` pixel quads
(neighbouring tiles share their border row/column of pixel centres, so every quad belongs
to exactly one tile and the union is the untiled mesh). A tile's heights are read on demand
(a rasterio window, or :func:`sim.terrain.synthetic.generate_heights` with ``window=``, which gives
the same values as that window of the full map), meshed with :func:`sim.terrain.mesh.mesh_dem`
relative to *its own* local origin (float32 vertices stay at ~0.1-1 mm resolution,
physics.md section 2) and put into its own ray caster. A built tile also has a one-pixel
apron (tiles overlap by one quad), so that no ray slips between the float32 facets of two
tiles. Built tiles live in an LRU cache with a byte budget; a tile's heights (4 B/px, with the
apron) and bounding box are kept after its mesh is evicted.

Which tiles a ray can hit (no Python loop per ray): rays sharing an origin (a pulse's
beams and sub-rays) form a group; each group's central ray is clipped to the spherical shell
that holds the terrain (``height_bounds_m`` about the reference sphere) and to
``[min_range, max_range]``, sampled every ``0.4 * tile`` metres, and every sample is mapped
to DEM pixels through the DEM's own CRS. A tile is a candidate for the group when it lies
within ``1.25 x (half a sample step + group spread x range) + 2 px`` of a sample, and the
sample step minus half a step is a lower bound on the range of any hit in it. Tiles are
then visited front to back; a ray is cast against a tile only while its best hit so far is
farther than the tile's lower bound, so tiles beyond every ray's first hit are never built.

Results equal the untiled mesh's bit for bit: every tile computes its vertices from the full
grid's pixel indices and refines ranges in float64 in the whole DEM's refinement frame, on the
triangle the float64 ray crosses (:class:`sim.raycast.GridRefinement`; the apron lets that
triangle be a neighbour tile's). The exceptions are rays within float32 rounding (~1 mm) of the
DEM's outer border or a hole's rim, which one float32 mesh may hit and another miss, and rays
through a vertex to float64 rounding (ranges agree to 1e-9 m). Results do not depend on the
number of threads (each ray's hit is a pure function of the ray and the tiles, and tiles are
visited in a fixed order).
"""

from __future__ import annotations

import math
import os
import re
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from affine import Affine

from sim.geometry import latlon_from_body
from sim.raycast import RayHits, check_rays, make_caster, slab_interval
from sim.terrain.dem import Dem
from sim.terrain.mesh import default_origin_body_m, mesh_dem

__all__ = [
    "TileGrid",
    "TiledTerrain",
    "TiledCaster",
    "LazyDem",
    "parse_memory_size",
    "untiled_bytes_estimate",
    "tiling_needed",
]

#: Peak bytes per DEM pixel of the untiled path (heights, float64 positions, int64 faces,
#: float32 mesh, Embree buffers and BVH), measured on 1024^2 and 2048^2 maps.
UNTILED_BYTES_PER_PIXEL = 300
#: Bytes per triangle of a built tile besides its numpy mesh (Embree vertex/index buffers
#: and BVH), from the resident-memory growth of building 512^2-pixel tiles.
EMBREE_BYTES_PER_TRIANGLE = 80
#: Default shell about the reference sphere that holds the terrain [m] (LOLA: -9.1/+10.8 km).
DEFAULT_HEIGHT_BOUNDS_M = (-12000.0, 12000.0)
#: Largest angle between a ray and its group's central ray before the group is split [rad].
_MAX_GROUP_SPREAD_RAD = 0.02
#: Map-scale / radial-projection allowance in the candidate margin.
_SCALE_ALLOWANCE = 1.25

_SIZE_RE = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*([kmgt]?i?b?)?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9, "t": 1e12, "tb": 1e12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "ki": 2**10, "mi": 2**20, "gi": 2**30, "ti": 2**40}


def parse_memory_size(text) -> int:
    """Bytes of a size such as ``"3GB"``, ``"512 MiB"``, ``"2.5g"`` or a plain number of bytes.

    Raises
    ------
    ValueError
        Naming the text and the accepted forms.
    """
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        m = _SIZE_RE.match(str(text))
        if not m or (m.group(2) or "").lower() not in _UNITS:
            raise ValueError(f"memory size {text!r} is not understood: use e.g. '3GB', '512MB', '2GiB' or bytes")
        value = float(m.group(1)) * _UNITS[(m.group(2) or "").lower()]
    if not math.isfinite(value) or value < 1e6:
        raise ValueError(f"memory size {text!r} must be at least 1 MB")
    return int(value)


@dataclass(frozen=True)
class TileGrid:
    """Square tiles of ``tile_px`` pixel quads over a ``rows x cols`` grid of pixel centres.

    Tile ``(i, j)`` covers pixel rows ``i*T .. min((i+1)*T, rows-1)`` (inclusive) and the
    same for columns, so neighbours share a border row/column and each quad is in one tile.
    """

    rows: int
    cols: int
    tile_px: int

    def __post_init__(self):
        if self.rows < 2 or self.cols < 2:
            raise ValueError(f"grid shape must be at least 2 x 2 pixels, got {self.rows} x {self.cols}")
        if self.tile_px < 1:
            raise ValueError(f"tile_px must be >= 1, got {self.tile_px}")

    @property
    def n_tile_rows(self) -> int:
        return -(-(self.rows - 1) // self.tile_px)

    @property
    def n_tile_cols(self) -> int:
        return -(-(self.cols - 1) // self.tile_px)

    @property
    def n_tiles(self) -> int:
        return self.n_tile_rows * self.n_tile_cols

    def window(self, tile: int) -> tuple[int, int, int, int]:
        """(row0, col0, rows, cols) of a tile's pixel centres (borders included)."""
        i, j = divmod(int(tile), self.n_tile_cols)
        r0, c0 = i * self.tile_px, j * self.tile_px
        return r0, c0, min(self.tile_px, self.rows - 1 - r0) + 1, min(self.tile_px, self.cols - 1 - c0) + 1

    def tile_of(self, row, col) -> np.ndarray:
        """Tile index of fractional pixel coordinates (clamped into the grid)."""
        i = np.clip(np.floor(np.asarray(row, np.float64) / self.tile_px), 0, self.n_tile_rows - 1).astype(np.int64)
        j = np.clip(np.floor(np.asarray(col, np.float64) / self.tile_px), 0, self.n_tile_cols - 1).astype(np.int64)
        return i * self.n_tile_cols + j


@dataclass(frozen=True, eq=False)
class LazyDem(Dem):
    """A :class:`Dem` whose heights are not in memory: geometry (CRS, transform, shape) only.

    ``elevation_m`` is a placeholder; :attr:`shape` is the full grid's and
    :meth:`elevation_at_map` samples the tiles through ``terrain``.
    """

    full_shape: tuple[int, int] = (0, 0)
    terrain: object = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.full_shape)

    def elevation_at_map(self, x_m, y_m) -> np.ndarray:
        return self.terrain.elevation_at_map(x_m, y_m)


@dataclass(eq=False)
class _Tile:
    index: int
    window: tuple[int, int, int, int]
    caster: object
    nbytes: int


@dataclass
class TileStats:
    """Counters of a :class:`TiledTerrain` (for benchmarks and the run log)."""

    tiles_built: int = 0
    tiles_evicted: int = 0
    heights_read: int = 0
    cache_bytes: int = 0
    peak_cache_bytes: int = 0
    heights_bytes: int = 0
    read_s: float = 0.0
    mesh_s: float = 0.0
    bvh_s: float = 0.0
    extra: dict = field(default_factory=dict)


class TiledTerrain:
    """A DEM read, meshed and built into ray casters tile by tile, with an LRU byte budget.

    Parameters
    ----------
    read_window : callable((row0, col0, rows, cols)) -> ndarray or Dem
        Heights [m] (NaN = no data) of a window of the full grid, as an array or a
        :class:`Dem` of that window.
    geo : Dem
        Any window of the map starting at pixel (0, 0) (only its transform, CRS and radius
        are used).
    full_shape : (rows, cols)
        Size of the full grid [px].
    tile_px : int
        Pixel quads per tile side.
    memory_limit_bytes : int
        Budget of the built-tile cache [B]; at least one tile is always kept.
    height_bounds_m : (lo, hi)
        Heights above the reference sphere that no terrain exceeds [m] (widened by every
        tile read).
    backend : str
        :func:`sim.raycast.make_caster` backend.
    n_threads : int, optional
        Threads per tile cast (default every core).
    caster_options : dict, optional
        More :func:`sim.raycast.make_caster` options of the tile casters (e.g. ``build_quality``).
    """

    def __init__(self, read_window: Callable, *, geo: Dem, full_shape, tile_px: int = 256,
                 memory_limit_bytes: int = 2 * 10**9, height_bounds_m=DEFAULT_HEIGHT_BOUNDS_M,
                 backend: str = "embree", n_threads: int | None = None, source: str = "tiled",
                 caster_options: dict | None = None):
        rows, cols = (int(v) for v in full_shape)
        if int(tile_px) != tile_px or tile_px < 2:
            raise ValueError(f"tile_px must be an integer >= 2, got {tile_px!r}")
        if memory_limit_bytes < 1e6:
            raise ValueError(f"memory_limit_bytes must be >= 1e6, got {memory_limit_bytes!r}")
        lo, hi = (float(v) for v in height_bounds_m)
        if not lo < hi:
            raise ValueError(f"height_bounds_m must be (lo, hi) with lo < hi, got {height_bounds_m!r}")
        self.grid = TileGrid(rows, cols, int(tile_px))
        self._read_window = read_window
        self.geo = geo
        self.radius_m = float(geo.radius_m)
        self.pixel_size_m = float(min(abs(geo.transform.a), abs(geo.transform.e)))
        self.memory_limit_bytes = int(memory_limit_bytes)
        self.height_lo_m, self.height_hi_m = lo, hi
        self.backend = backend
        self.n_threads = int(n_threads or os.cpu_count() or 1)
        self.caster_options = dict(caster_options or {})
        self.source = source
        self.refine_origin_body_m = default_origin_body_m(geo, (rows, cols))
        self._heights: dict[int, np.ndarray] = {}
        self._bbox: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._tiles: OrderedDict[int, _Tile] = OrderedDict()
        self.stats = TileStats()
        self.lazy_dem = LazyDem(elevation_m=np.zeros((0, 0), np.float32), transform=geo.transform,
                                crs_wkt=geo.crs_wkt, radius_m=geo.radius_m, source=source,
                                meta={"tiled": True, "tile_px": int(tile_px)}, full_shape=(rows, cols), terrain=self)

    # -- heights ---------------------------------------------------------------------------
    def apron_window(self, tile: int) -> tuple[int, int, int, int]:
        """(row0, col0, rows, cols) of a tile's window grown by one pixel on every side (inside the grid)."""
        r0, c0, nr, nc = self.grid.window(tile)
        ra, ca = max(r0 - 1, 0), max(c0 - 1, 0)
        return ra, ca, min(r0 + nr + 1, self.grid.rows) - ra, min(c0 + nc + 1, self.grid.cols) - ca

    def heights(self, tile: int) -> np.ndarray:
        """(rows, cols) float32 heights of a tile's window [m] (read once, then kept)."""
        r0, c0, nr, nc = self.grid.window(tile)
        ra, ca, _, _ = self.apron_window(tile)
        return self._apron_heights(tile)[r0 - ra:r0 - ra + nr, c0 - ca:c0 - ca + nc]

    def _apron_heights(self, tile: int) -> np.ndarray:
        """Heights of :meth:`apron_window` (read once, then kept)."""
        h = self._heights.get(tile)
        if h is None:
            t0 = time.perf_counter()
            d = self._read_window(self.apron_window(tile))
            h = np.ascontiguousarray(getattr(d, "elevation_m", d), dtype=np.float32)
            self.stats.read_s += time.perf_counter() - t0
            self.stats.heights_read += 1
            self.stats.heights_bytes += h.nbytes
            self._heights[tile] = h
            fin = h[np.isfinite(h)]
            if fin.size:
                self.height_lo_m = min(self.height_lo_m, float(fin.min()) - 1.0)
                self.height_hi_m = max(self.height_hi_m, float(fin.max()) + 1.0)
        return h

    def window_dem(self, tile: int) -> Dem:
        """A tile's window as a :class:`Dem` (transform of the window)."""
        r0, c0, _, _ = self.grid.window(tile)
        d = Dem(elevation_m=self.heights(tile), transform=self.geo.transform @ Affine.translation(c0, r0),
                crs_wkt=self.geo.crs_wkt, radius_m=self.geo.radius_m, source=self.source)
        _share_projection(self.geo, d)
        return d

    def elevation_at_map(self, x_m, y_m) -> np.ndarray:
        """Bilinear height [m] at map points (reads the tiles they fall in); NaN off the grid."""
        from scipy.ndimage import map_coordinates

        row, col = self.geo.pixel_from_map(x_m, y_m)
        shp = np.shape(row)
        row, col = np.ravel(row), np.ravel(col)
        out = np.full(row.shape, np.nan)
        inside = (row >= 0) & (col >= 0) & (row <= self.grid.rows - 1) & (col <= self.grid.cols - 1)
        tiles = self.grid.tile_of(row, col)
        for t in np.unique(tiles[inside]):
            sel = np.flatnonzero(inside & (tiles == t))
            r0, c0, _, _ = self.grid.window(int(t))
            h = self.heights(int(t)).astype(np.float64)
            out[sel] = map_coordinates(h, [row[sel] - r0, col[sel] - c0], order=1, mode="nearest", prefilter=False)
        return out.reshape(shp)

    # -- built tiles -----------------------------------------------------------------------
    def tile(self, index: int) -> _Tile:
        """The built ray caster of a tile (built on first use, then LRU-cached)."""
        t = self._tiles.get(index)
        if t is not None:
            self._tiles.move_to_end(index)
            return t
        # The tile and a one-pixel apron (tiles overlap by one quad, so no ray slips between
        # two tiles' float32 facets and the refinement can step onto a neighbour's triangle),
        # vertices from the full grid's pixel indices in the whole DEM's refinement frame:
        # the same float64 triangles, hence the same ranges, as the whole mesh.
        ra, ca, _, _ = self.apron_window(index)
        h = self._apron_heights(index)
        wdem = Dem(elevation_m=h, transform=self.geo.transform @ Affine.translation(ca, ra), crs_wkt=self.geo.crs_wkt,
                   radius_m=self.geo.radius_m, source=self.source)
        _share_projection(self.geo, wdem)
        t0 = time.perf_counter()
        mesh = mesh_dem(wdem, refine_origin_body_m=self.refine_origin_body_m, georef=self.geo, offset_px=(ra, ca))
        t1 = time.perf_counter()
        caster = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backend=self.backend,
                             n_threads=self.n_threads, backface_miss=True, refine=mesh.refinement(),
                             **self.caster_options)
        self.stats.mesh_s += t1 - t0
        self.stats.bvh_s += time.perf_counter() - t1
        nbytes = int(caster.vertices_local.nbytes + mesh.vertices_m.nbytes + caster.faces.nbytes
                     + EMBREE_BYTES_PER_TRIANGLE * caster.n_faces)
        self._bbox[index] = (caster.origin_body_m + caster._lo, caster.origin_body_m + caster._hi)
        t = _Tile(index=index, window=self.grid.window(index), caster=caster, nbytes=nbytes)
        self._evict(reserve=nbytes)
        self._tiles[index] = t
        self.stats.tiles_built += 1
        self.stats.cache_bytes += nbytes
        self.stats.peak_cache_bytes = max(self.stats.peak_cache_bytes, self.stats.cache_bytes)
        return t

    def _evict(self, reserve: int = 0) -> None:
        evicted = 0
        while self._tiles and self.stats.cache_bytes + reserve > self.memory_limit_bytes:
            _, old = self._tiles.popitem(last=False)
            self.stats.cache_bytes -= old.nbytes
            self.stats.tiles_evicted += 1
            evicted += 1
        if evicted and self.stats.tiles_evicted % 8 < evicted:
            _trim_heap()

    def release(self) -> None:
        """Drop every built tile (they are rebuilt on demand; heights and boxes are kept)."""
        self._tiles.clear()
        self.stats.cache_bytes = 0
        _trim_heap()

    def bbox(self, index: int):
        """Padded body-frame bounding box (lo, hi) of a tile that was built once, else None."""
        return self._bbox.get(index)

    def caster(self) -> "TiledCaster":
        """A :class:`TiledCaster` on this terrain."""
        return TiledCaster(self)

    # -- the part that was seen ------------------------------------------------------------
    def swath_dem(self, *, max_pixels: int = 64_000_000) -> Dem:
        """Heights of the bounding window of every tile read (NaN where no tile was read).

        Strided by the smallest integer that keeps it within ``max_pixels`` (the stride is
        in ``meta["stride_px"]``); the transform is that of the (strided) window.
        """
        if not self._heights:
            raise ValueError("no tile has been read yet")
        wins = np.array([self.grid.window(t) for t in self._heights])
        r0, c0 = int(wins[:, 0].min()), int(wins[:, 1].min())
        r1, c1 = int((wins[:, 0] + wins[:, 2]).max()), int((wins[:, 1] + wins[:, 3]).max())
        s = max(1, math.floor(math.sqrt((r1 - r0) * (c1 - c0) / max_pixels)))
        while -(-(r1 - r0) // s) * -(-(c1 - c0) // s) > max_pixels:
            s += 1
        nr, nc = -(-(r1 - r0) // s), -(-(c1 - c0) // s)
        out = np.full((nr, nc), np.nan, dtype=np.float32)
        for t in self._heights:
            h = self.heights(t)
            wr, wc, hr, hc = self.grid.window(t)
            # full-grid rows r0 + k*s that fall in this window
            k0r, k0c = -(-(wr - r0) // s), -(-(wc - c0) // s)
            rr = np.arange(r0 + k0r * s, wr + hr, s)
            cc = np.arange(c0 + k0c * s, wc + hc, s)
            if rr.size and cc.size:
                out[np.ix_((rr - r0) // s, (cc - c0) // s)] = h[np.ix_(rr - wr, cc - wc)]
        tr = self.geo.transform @ Affine.translation(c0 + 0.5 - 0.5 * s, r0 + 0.5 - 0.5 * s) @ Affine.scale(s)
        meta = {"tiled": True, "window_px": [r0, c0, r1 - r0, c1 - c0], "stride_px": s,
                "full_shape": [self.grid.rows, self.grid.cols], "tile_px": self.grid.tile_px}
        return Dem(elevation_m=out, transform=tr, crs_wkt=self.geo.crs_wkt, radius_m=self.geo.radius_m,
                   source=self.source, meta=meta)


def _trim_heap() -> None:
    """Give freed heap pages back to the OS (glibc ``malloc_trim``), so that evicted tiles do
    not leave the resident size creeping up through fragmentation; no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


def _share_projection(src: Dem, dst: Dem) -> None:
    """Give ``dst`` the CRS and pyproj transformers of ``src`` (same CRS; building them is slow)."""
    for name in ("crs", "_to_lonlat", "_from_lonlat"):
        dst.__dict__[name] = getattr(src, name)


def _shell_interval(o, d, r_lo, r_hi):
    """Ray parameters [t_a, t_b] inside the shell r_lo <= |o + t d| <= r_hi (t_a > t_b: none).

    Rays from above stop where they enter the inner sphere (nothing lies below it).
    """
    b = np.einsum("ij,ij->i", o, d)
    c2 = np.einsum("ij,ij->i", o, o)
    disc_hi = b * b - (c2 - r_hi * r_hi)
    sq = np.sqrt(np.maximum(disc_hi, 0.0))
    t_a = np.maximum(-b - sq, 0.0)
    t_b = np.where(disc_hi >= 0.0, -b + sq, -np.inf)
    disc_lo = b * b - (c2 - r_lo * r_lo)
    t_in_lo = -b - np.sqrt(np.maximum(disc_lo, 0.0))
    enters_lo = (disc_lo > 0.0) & (t_in_lo > 0.0) & (c2 > r_lo * r_lo)
    t_b = np.where(enters_lo, np.minimum(t_b, t_in_lo), t_b)
    return t_a, t_b


class TiledCaster:
    """First-hit ray casting against a :class:`TiledTerrain` (same API as ``RayCaster.cast``).

    Parameters
    ----------
    terrain : TiledTerrain

    Attributes
    ----------
    backend : str
    n_threads : int
    """

    def __init__(self, terrain: TiledTerrain):
        self.terrain = terrain
        self.backend = terrain.backend

    @property
    def n_threads(self) -> int:
        return self.terrain.n_threads

    @n_threads.setter
    def n_threads(self, k: int) -> None:
        if int(k) != k or k < 1:
            raise ValueError(f"n_threads must be a positive integer, got {k!r}")
        self.terrain.n_threads = int(k)
        for t in self.terrain._tiles.values():
            t.caster.n_threads = int(k)

    @property
    def copy_time_s(self) -> float:
        """Tile meshing time so far [s] (numpy meshing of every tile built)."""
        return self.terrain.stats.mesh_s

    @property
    def bvh_time_s(self) -> float:
        """Tile backend build time so far [s] (buffer copy + BVH of every tile built)."""
        return self.terrain.stats.bvh_s

    def _groups(self, o: np.ndarray, d: np.ndarray):
        """Group starts (runs of identical origins, split when their directions spread)."""
        n = o.shape[0]
        brk = np.ones(n, dtype=bool)
        brk[1:] = np.any(o[1:] != o[:-1], axis=1)

        def stats(brk):
            starts = np.flatnonzero(brk)
            cen = np.add.reduceat(d, starts, axis=0)
            cen /= np.linalg.norm(cen, axis=1, keepdims=True)
            size = np.diff(np.append(starts, n))
            gid = np.repeat(np.arange(starts.size), size)
            cosang = np.einsum("ij,ij->i", d, cen[gid])
            spread = np.arccos(np.clip(np.minimum.reduceat(cosang, starts), -1.0, 1.0))
            return starts, size, gid, cen, spread

        starts, size, gid, cen, spread = stats(brk)
        bad = spread > _MAX_GROUP_SPREAD_RAD
        if np.any(bad):  # split wide groups into single rays
            brk[np.repeat(bad, size)] = True
            starts, size, gid, cen, spread = stats(brk)
        return starts, size, gid, cen, spread

    def candidates(self, o, d, t_lo, t_hi):
        """(ray index, tile, lower bound of the hit range) of every ray/tile pair to test.

        Parameters
        ----------
        o, d : (n, 3) float64
            Origins [m] and unit directions, body frame.
        t_lo, t_hi : (n,) float64
            Range interval of interest [m].

        Returns
        -------
        ray : (k,) int64
        tile : (k,) int64
        entry_m : (k,) float64
        """
        ter = self.terrain
        g = ter.grid
        R = ter.radius_m
        starts, size, gid, cen, spread = self._groups(o, d)
        ta, tb = _shell_interval(o, d, R + ter.height_lo_m, R + ter.height_hi_m)
        ta = np.maximum(ta, t_lo)
        tb = np.minimum(tb, t_hi)
        empty = ~(ta <= tb)
        ta_g = np.minimum.reduceat(np.where(empty, np.inf, ta), starts)
        tb_g = np.maximum.reduceat(np.where(empty, -np.inf, tb), starts)
        ok = ta_g <= tb_g
        step = 0.4 * g.tile_px * ter.pixel_size_m
        length = np.where(ok, tb_g - ta_g, 0.0)
        k = np.where(ok, np.ceil(length / step).astype(np.int64) + 1, 0)
        sg = np.repeat(np.arange(starts.size), k)
        if sg.size == 0:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0)
        kk = np.arange(sg.size) - np.repeat(np.cumsum(k) - k, k)
        t = ta_g[sg] + np.minimum(kk * step, length[sg])
        p = o[starts[sg]] + t[:, None] * cen[sg]
        lat, lon, _ = latlon_from_body(p, R)
        x, y = ter.geo.map_from_latlon(lat, lon)
        row, col = ter.geo.pixel_from_map(x, y)
        m = (_SCALE_ALLOWANCE * (0.5 * step + spread[sg] * t)) / ter.pixel_size_m + 2.0
        T = g.tile_px
        i0 = np.floor((row - m) / T).astype(np.int64)
        i1 = np.floor((row + m) / T).astype(np.int64)
        j0 = np.floor((col - m) / T).astype(np.int64)
        j1 = np.floor((col + m) / T).astype(np.int64)
        i0c, i1c = np.maximum(i0, 0), np.minimum(i1, g.n_tile_rows - 1)
        j0c, j1c = np.maximum(j0, 0), np.minimum(j1, g.n_tile_cols - 1)
        entry = np.maximum(t - 0.5 * step, ta_g[sg])
        pg, pt, pe = [], [], []
        for di in range(int(np.max(i1c - i0c, initial=0)) + 1):
            for dj in range(int(np.max(j1c - j0c, initial=0)) + 1):
                ii, jj = i0c + di, j0c + dj
                sel = (ii <= i1c) & (jj <= j1c)
                pg.append(sg[sel])
                pt.append(ii[sel] * g.n_tile_cols + jj[sel])
                pe.append(entry[sel])
        pg, pt, pe = np.concatenate(pg), np.concatenate(pt), np.concatenate(pe)
        # unique (group, tile) pairs with the smallest entry bound
        key = pg * g.n_tiles + pt
        order = np.lexsort((pe, key))
        key, pe = key[order], pe[order]
        first = np.ones(key.size, dtype=bool)
        first[1:] = key[1:] != key[:-1]
        key, pe = key[first], pe[first]
        grp, tile = key // g.n_tiles, key % g.n_tiles
        # expand groups to rays
        cnt = size[grp]
        ray = np.repeat(starts[grp], cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        return ray, np.repeat(tile, cnt), np.repeat(pe, cnt)

    def cast(self, origins_body_m, dirs_body, *, max_range_m=np.inf, min_range_m=0.0) -> RayHits:
        """First hit of each ray with the tiled terrain; see :meth:`sim.raycast.RayCaster.cast`.

        ``prim_id`` is ``tile * 2 * (tile_px + 2)**2 + the triangle's index in its tile`` (with
        its apron). Ranges, points and normals equal the whole mesh's bit for bit
        (:class:`sim.raycast.GridRefinement`).
        """
        o, d, t_min, t_max = check_rays(origins_body_m, dirs_body, max_range_m=max_range_m,
                                        min_range_m=min_range_m)
        n = o.shape[0]
        norm = np.sqrt(np.einsum("ij,ij->i", d, d))
        if np.any(norm == 0.0):
            raise ValueError("dirs_body must be non-zero vectors")
        du = d / norm[:, None]
        best = np.full(n, np.inf)
        prim = np.full(n, -1, dtype=np.int64)
        normal = np.full((n, 3), np.nan)
        point = np.full((n, 3), np.nan)
        if n == 0:
            return RayHits(hit=prim >= 0, range_m=np.full(0, np.nan), point_body_m=np.zeros((0, 3)),
                           normal_body=normal, prim_id=prim)
        ray, tile, entry = self.candidates(o, du, t_min, t_max)
        if ray.size:
            # visit tiles front to back: by their smallest entry bound, then index
            tiles, inv = np.unique(tile, return_inverse=True)
            first_entry = np.full(tiles.size, np.inf)
            np.minimum.at(first_entry, inv, entry)
            order = np.lexsort((tiles, first_entry))
            by_tile = np.argsort(inv, kind="stable")
            bounds = np.searchsorted(inv[by_tile], np.arange(tiles.size + 1))
            per_face = 2 * (self.terrain.grid.tile_px + 2) ** 2
            for ti in order:
                sel = by_tile[bounds[ti]:bounds[ti + 1]]
                r, e = ray[sel], entry[sel]
                act = best[r] > e
                if not np.any(act):
                    continue
                r = r[act]
                tix = int(tiles[ti])
                box = self.terrain.bbox(tix)
                if box is not None:  # known box: skip the tile unless some ray reaches it
                    r = r[_reaches_box(o[r], du[r], np.minimum(best[r], t_max[r]), t_min[r], box)]
                    if r.size == 0:
                        continue
                tl = self.terrain.tile(tix)
                # the caller's directions: each tile normalises them as the whole mesh would
                hits = tl.caster.cast(o[r], d[r], max_range_m=np.minimum(best[r], t_max[r]), min_range_m=t_min[r])
                better = hits.hit & (hits.range_m < best[r])
                rb = r[better]
                best[rb] = hits.range_m[better]
                prim[rb] = tix * per_face + hits.prim_id[better]
                normal[rb] = hits.normal_body[better]
                point[rb] = hits.point_body_m[better]
        hit = prim >= 0
        range_m = np.where(hit, best, np.nan)
        return RayHits(hit=hit, range_m=range_m, point_body_m=point, normal_body=normal, prim_id=prim)


def _reaches_box(o, d, t_far, t_near, box) -> np.ndarray:
    """Whether each ray segment [t_near, t_far] meets an axis-aligned box (float64)."""
    t_in, t_out = slab_interval(o, d, box[0], box[1])
    return np.maximum(t_in, t_near) <= np.minimum(t_out, t_far)


# -- the tiling rule ------------------------------------------------------------------------
def untiled_bytes_estimate(rows: int, cols: int) -> int:
    """Peak memory of meshing a rows x cols DEM whole [B] (estimate)."""
    return int(rows) * int(cols) * UNTILED_BYTES_PER_PIXEL


def tiling_needed(*, mode: str, extent_px: tuple[int, int], memory_limit_bytes: int, max_pixels: int) -> bool:
    """Whether a DEM runs tiled: ``mode`` "on"/"off", or "auto": when meshing it whole would
    exceed half the memory limit or ``max_pixels``.

    Parameters
    ----------
    mode : {"auto", "on", "off"}
        ``tiling.mode``.
    extent_px : (rows, cols)
        DEM size [px].
    memory_limit_bytes : int
        Memory budget [B].
    max_pixels : int
        ``dem.max_pixels``: largest DEM meshed whole.
    """
    if mode == "on":
        return True
    if mode == "off":
        return False
    rows, cols = extent_px
    return untiled_bytes_estimate(rows, cols) > 0.5 * memory_limit_bytes or rows * cols > max_pixels
