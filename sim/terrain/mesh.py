"""Meshing: a DEM becomes a triangle mesh in body-fixed geometry (physics.md section 2).

Each pixel centre becomes a vertex at its true body-frame position on the sphere (curvature
included: lat/lon from the DEM's CRS, radius R + height). Vertices are stored float32
relative to a local origin (a body-frame point near the tile centre) because Embree works
in float32: at 1.7e6 m from the Moon's centre float32 quantises to ~0.1 m, relative to a
local origin a 30 km tile quantises to ~1 mm. Two triangles per pixel quad between pixel
centres, counter-clockwise seen from above (normals point away from the Moon); a triangle
that touches a no-data pixel is left out, so no-data leaves holes. A raster whose columns span
exactly one turn of longitude (global) gets the seam between its last and first column closed.

The mesh also keeps its vertices in float64 relative to a *refinement* origin, with the grid
topology (:meth:`TerrainMesh.refinement`): the ray caster refines each range on the triangle
the float64 ray crosses, in that frame. The tiles of one DEM share the whole DEM's refinement
origin and compute vertex positions from the DEM's own pixel indices, so a tiled DEM gives the
whole mesh's ranges, points and normals bit for bit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from sim.geometry import body_from_latlon
from sim.raycast import GridRefinement, thread_pool
from sim.terrain.dem import Dem, TerrainError

__all__ = ["TerrainMesh", "mesh_dem", "default_origin_body_m"]


@dataclass(frozen=True, eq=False)
class TerrainMesh:
    """Triangle mesh of a terrain tile in a local body-fixed frame.

    Attributes
    ----------
    vertices_local : (nv, 3) float32
        Vertex positions minus ``origin_body_m`` [m].
    faces : (nf, 3) int32
        Vertex indices, counter-clockwise seen from outside the Moon.
    origin_body_m : (3,) float64
        The local origin in the body frame [m].
    face_pixel : (nf,) int64
        Flat index (row * cols + col) of the quad's upper-left pixel, for each face.
    grid_shape : (rows, cols)
        Shape of the DEM window that was meshed.
    vertices_m : (nv, 3) float64
        Vertex positions minus ``refine_origin_body_m`` [m] (float64, unrounded).
    refine_origin_body_m : (3,) float64
        Frame of ``vertices_m`` in the body frame [m].
    wraps : bool
        The seam between the last and the first column is closed (global raster).
    flipped : bool
        Vertex order of the faces was reversed to make the normals point outwards.
    face_slot : (nf,) int32
        Grid slot ``2 * quad + k`` of each face (quads row-major over the vertex grid).
    """

    vertices_local: np.ndarray
    faces: np.ndarray
    origin_body_m: np.ndarray
    face_pixel: np.ndarray
    grid_shape: tuple[int, int]
    vertices_m: np.ndarray
    refine_origin_body_m: np.ndarray
    wraps: bool = False
    flipped: bool = False
    face_slot: np.ndarray | None = None

    def refinement(self) -> GridRefinement:
        """The float64 geometry and grid topology for :func:`sim.raycast.make_caster` (``refine=``)."""
        rows, cols = self.grid_shape
        quads = (rows - 1, cols if self.wraps else cols - 1)
        face_slot = slot_face = np.zeros(0, np.int32)
        if self.face_slot is not None:
            face_slot = self.face_slot
            slot_face = np.full(2 * quads[0] * quads[1], -1, np.int32)
            slot_face[face_slot] = np.arange(face_slot.size, dtype=np.int32)
        return GridRefinement(vertices_m=self.vertices_m, origin_body_m=self.refine_origin_body_m, quad_shape=quads,
                              wraps=self.wraps, flipped=self.flipped, face_slot=face_slot, slot_face=slot_face)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def vertices_body_m(self) -> np.ndarray:
        """(nv, 3) float64 body-frame vertex positions [m]."""
        return self.vertices_local.astype(np.float64) + self.origin_body_m

    def to_trimesh(self, *, local: bool = True):
        """The mesh as a :class:`trimesh.Trimesh` (local frame unless ``local=False``)."""
        import trimesh

        v = self.vertices_local if local else self.vertices_body_m()
        return trimesh.Trimesh(vertices=v, faces=self.faces, process=False, validate=False)


def _grid_faces(rows: int, cols: int, dtype=np.int64) -> tuple[np.ndarray, np.ndarray]:
    """All faces of a rows x cols vertex grid and the upper-left pixel of each (int64).

    Quad ``(r, c)`` (upper-left vertex ``a = r cols + c``, then ``b = a + 1``, ``c' = a + cols``,
    ``d = c' + 1``) gives faces ``2 q`` = (a, c', b) and ``2 q + 1`` = (b, c', d), which are
    counter-clockwise in (east, north) for a north-up grid. The faces are one broadcast sum
    written in order (no strided passes over the hundreds of MB a 4096^2 grid takes).
    """
    row = (np.arange(rows - 1, dtype=dtype) * cols)[:, None, None]
    col = np.arange(cols - 1, dtype=dtype)[None, :, None]
    corner = np.array([0, cols, 1, 1, cols, cols + 1], dtype=dtype)[None, None, :]
    faces = (row + (col + corner)).reshape(-1, 3)
    pixel = (row[:, :, 0].astype(np.int64) + col[:, :, 0]).ravel()  # the quads' upper-left vertices
    return faces, np.repeat(pixel, 2)


def default_origin_body_m(dem: Dem, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Body position of a grid's centre on the sphere, rounded to whole metres [m], (3,).

    ``shape`` is the grid's (rows, cols) when ``dem`` holds only its georeferencing.
    """
    rows, cols = dem.shape if shape is None else shape
    lat0, lon0 = dem.latlon_from_map(*dem.map_from_pixel((rows - 1) / 2, (cols - 1) / 2))
    return np.round(body_from_latlon(lat0, lon0, 0.0, dem.radius_m))


#: Vertices per block of :func:`_grid_positions` (temporaries of a few MB stay in cache).
_POSITION_BLOCK = 1 << 17


def _grid_positions(geo: Dem, h: np.ndarray, *, rows: int, cols: int, r_off: int, c_off: int,
                    origin_body_m: np.ndarray, refine_origin_body_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid vertices with heights ``h`` (rows * cols,): float32 relative to ``origin_body_m`` and
    float64 relative to ``refine_origin_body_m`` [m], each (rows * cols, 3).

    Body positions are computed in blocks of whole rows and both outputs written per block
    (elementwise, so the same values as one pass over the whole grid, without its gigabytes
    of temporaries and with no full-size float64 position array), on the ``sim-mesh`` thread
    pool when there are enough blocks (the same values whatever the thread count).
    """
    local = np.empty((rows * cols, 3), dtype=np.float32)
    refined = np.empty((rows * cols, 3))
    step = max(1, _POSITION_BLOCK // max(cols, 1))
    col = np.arange(cols) + c_off

    def block(r0: int) -> None:
        r1 = min(rows, r0 + step)
        rr = np.repeat(np.arange(r0, r1) + r_off, cols)
        cc = np.tile(col, r1 - r0)
        x, y = geo.map_from_pixel(rr, cc)
        pos = geo.body_from_map(x, y, h[r0 * cols:r1 * cols])
        local[r0 * cols:r1 * cols] = pos - origin_body_m
        np.subtract(pos, refine_origin_body_m, out=refined[r0 * cols:r1 * cols])

    starts = range(0, rows, step)
    n_threads = min(os.cpu_count() or 1, len(starts) // 2)
    if n_threads > 1:  # pyproj (>= 3.1) and numpy release the GIL; blocks write disjoint rows
        list(thread_pool(n_threads, name="sim-mesh").map(block, starts))
    else:
        for r0 in starts:
            block(r0)
    return local, refined


def mesh_dem(dem: Dem, *, origin_body_m: np.ndarray | None = None, refine_origin_body_m: np.ndarray | None = None,
             georef: Dem | None = None, offset_px: tuple[int, int] = (0, 0)) -> TerrainMesh:
    """Mesh a DEM in body-fixed geometry relative to a local origin.

    Parameters
    ----------
    dem : Dem
        North-up grid; NaN heights are holes.
    origin_body_m : (3,) float, optional
        Local origin of the float32 vertices; default the body position of the grid centre on
        the sphere, rounded to whole metres.
    refine_origin_body_m : (3,) float, optional
        Origin of the float64 vertices (:attr:`TerrainMesh.vertices_m`); default
        ``origin_body_m``. Meshes of parts of one DEM that must give identical ranges share it.
    georef : Dem, optional
        The DEM ``dem`` is a window of: vertex positions are computed from ``georef``'s
        transform and pixel indices (``offset_px`` added), so they equal the full grid's bit
        for bit (default: ``dem`` itself).
    offset_px : (int, int)
        (row, col) of ``dem``'s first pixel in ``georef``.

    Returns
    -------
    TerrainMesh

    Raises
    ------
    sim.terrain.dem.TerrainError
        If no triangle can be built (every quad touches no-data).
    """

    rows, cols = dem.shape
    geo = dem if georef is None else georef
    r_off, c_off = (int(v) for v in offset_px)
    h = dem.elevation_m.astype(np.float64).ravel()
    valid = np.isfinite(h)
    if origin_body_m is None:
        origin_body_m = default_origin_body_m(dem)
    origin = np.asarray(origin_body_m, dtype=np.float64).reshape(3)
    ref = origin if refine_origin_body_m is None else np.asarray(refine_origin_body_m, dtype=np.float64).reshape(3)
    verts, verts_m = _grid_positions(geo, np.where(valid, h, 0.0), rows=rows, cols=cols, r_off=r_off, c_off=c_off,
                                     origin_body_m=origin, refine_origin_body_m=ref)
    cols_v = cols
    wraps = bool(dem.wraps_in_longitude)
    if wraps:
        # a global raster: a last column of vertices repeats the first (the same body points),
        # so a row of quads closes the seam between the last and the first column
        cols_v = cols + 1
        ring = (np.arange(rows)[:, None] * cols + np.r_[np.arange(cols), 0][None, :]).ravel()
        verts, verts_m, valid = verts[ring], verts_m[ring], valid[ring]
    face_slot = None
    if valid.all() and rows * cols_v < 2**31:
        # no holes: every grid vertex is used and keeps its index, every slot is a face
        faces, face_pixel = _grid_faces(rows, cols_v, dtype=np.int32)
    else:
        faces, face_pixel = _grid_faces(rows, cols_v)
        keep = valid[faces].all(axis=1)
        face_slot = np.flatnonzero(keep).astype(np.int32)
        faces, face_pixel = faces[keep], face_pixel[keep]
        if faces.shape[0] == 0:
            raise TerrainError(f"{dem.source}: no triangle can be built: every pixel quad touches no-data")
        used = np.zeros(valid.size, dtype=bool)
        used[faces.ravel()] = True
        remap = np.cumsum(used) - 1
        verts, verts_m = verts[used], verts_m[used]
        faces = remap[faces].astype(np.int32)
    if cols_v != cols:  # seam quads belong to the last column's pixels
        face_pixel = (face_pixel // cols_v) * cols + face_pixel % cols_v
    # Orientation check: normals must point away from the body centre (majority vote over at
    # most ~65k evenly spaced faces; a north-up grid has one orientation throughout).
    fs = faces[::max(1, faces.shape[0] // 65536)]
    v0 = verts[fs[:, 0]].astype(np.float64)
    n = np.cross(verts[fs[:, 1]] - v0, verts[fs[:, 2]] - v0)
    centre = v0 + origin
    flipped = bool(np.sum(np.einsum("ij,ij->i", n, centre) > 0) < fs.shape[0] / 2)
    if flipped:  # (a, b, c) -> (a, c, b), in place (a column, not a copy of the whole array)
        second = faces[:, 1].copy()
        faces[:, 1] = faces[:, 2]
        faces[:, 2] = second
    return TerrainMesh(vertices_local=np.ascontiguousarray(verts), faces=np.ascontiguousarray(faces),
                       origin_body_m=origin, face_pixel=face_pixel, grid_shape=(rows, cols),
                       vertices_m=verts_m, refine_origin_body_m=ref, wraps=wraps, flipped=flipped,
                       face_slot=face_slot)
