"""The ray-casting interface shared by the backends: :class:`RayHits`, :class:`RayCaster` (float64
in and out, clipping, chunking over a persistent thread pool, float64 refinement), input checks and
the slab test. The backends (:mod:`sim.raycast.embree_caster`, :mod:`sim.raycast.open3d_caster`)
subclass :class:`RayCaster`; :func:`sim.raycast.make_caster` picks one.
"""

from __future__ import annotations

import abc
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np


BACKENDS = ("embree", "open3d")

#: Rays per backend call (and per thread task): small enough for the float64 temporaries
#: of a piece (~150 B per ray) to stay in the L2 cache, which makes the clipping and
#: refinement ~1.6x faster than 1 M-ray pieces; large enough to amortise the calls.
DEFAULT_CHUNK_RAYS = 1 << 15

#: Rays per piece of the Embree packet route (:mod:`sim.raycast._packets`), whose block loops
#: need no per-piece temporaries: fewer, larger pieces cost less CPU per ray with two threads
#: (~5 % from 32 768 to 131 072 rays, ~1-2 % more to 262 144), and the 4 pieces of a 1 M-ray
#: batch still balance two threads.
PACKET_CHUNK_RAYS = 1 << 18

#: Below this many rays per thread, threads cost more than they save.
MIN_RAYS_PER_THREAD = 8192

#: float32 "infinity" for embree's tfar.
FAR_F32 = 1e37

#: Pieces start at multiples of this many rays (the widest Embree packet), so that packets
#: hold the same rays whatever the thread count and piece size.
_PIECE_ALIGN = 16

#: "No barycentric coordinates from the backend" for :func:`sim.raycast._kernels.refine_hits`.
_NO_UV = np.zeros((0, 2), np.float32)

_POOLS: dict[tuple[str, int], ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def thread_pool(n_threads: int, *, name: str = "sim-raycast") -> ThreadPoolExecutor:
    """The process's persistent thread pool ``name`` with ``n_threads`` workers (made on first use;
    a forked child makes its own)."""
    with _POOLS_LOCK:
        pool = _POOLS.get((name, n_threads))
        if pool is None:
            pool = _POOLS[name, n_threads] = ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix=name)
        return pool


def _forget_pools() -> None:
    # a forked child has the parent's pool objects but not their threads
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def run_pieces(run, pieces: list, k: int, *, name: str = "sim-raycast") -> None:
    """Call ``run(piece)`` for every piece, on the calling thread and ``k - 1`` threads of the
    pool ``name`` (:func:`thread_pool`), each taking the next piece not yet taken until none is
    left.

    The calling thread works instead of waiting: k threads on k cores, and no thread woken per
    finished piece (with the caller waiting on one future per piece, its wake-ups cost ~0.2 ms
    of CPU per piece in cache refills and switches, 2 % of a 1 M-ray cast at 2 threads). Helpers
    that had not started when the caller ran out of pieces are cancelled, so a caller that is
    itself a thread of the same pool never waits on work queued behind it. After the first error
    no new piece is taken; the first error is raised once all threads stopped.
    """
    lock = threading.Lock()
    todo = iter(pieces)
    failed = []

    def work() -> None:
        while True:
            with lock:
                s = None if failed else next(todo, None)
            if s is None:
                return
            try:
                run(s)
            except BaseException as exc:
                with lock:
                    failed.append(exc)
                return

    pool = thread_pool(k, name=name)
    helpers = [pool.submit(work) for _ in range(min(k, len(pieces)) - 1)]
    work()
    for f in helpers:
        if not f.cancel():
            f.result()
    if failed:
        raise failed[0]


@dataclass(frozen=True)
class RayHits:
    """First hits of a batch of rays.

    Attributes
    ----------
    hit : (n,) bool
        True where the ray hit the mesh within ``[min_range_m, max_range_m]``.
    range_m : (n,) float64
        Distance from the ray origin to the hit along the unit direction [m]; NaN on a miss.
    point_body_m : (n, 3) float64
        Hit point in the body frame [m]; NaN on a miss.
    normal_body : (n, 3) float64
        Unit geometric normal of the hit facet in the body frame, oriented against the ray
        (``dot(normal, dir) < 0``); NaN on a miss.
    prim_id : (n,) int64
        Index of the hit triangle in ``faces``; -1 on a miss.
    """

    hit: np.ndarray
    range_m: np.ndarray
    point_body_m: np.ndarray
    normal_body: np.ndarray
    prim_id: np.ndarray

    def __len__(self) -> int:
        return int(self.hit.shape[0])


@dataclass(frozen=True, eq=False)
class GridRefinement:
    """Float64 geometry and grid topology of a DEM mesh, for the range refinement.

    With it, a caster refines every hit on the triangle that the float64 ray crosses (a short
    walk from the backend's float32 triangle, :func:`sim.raycast._kernels._crossed_face`) in
    the float64 frame ``origin_body_m``, so the result is a function of the ray and these
    float64 vertices alone: meshes of the same DEM with different float32 local origins (the
    tiles of :mod:`sim.terrain.tiles`, or the whole mesh) give the same bits.

    Attributes
    ----------
    vertices_m : (nv, 3) float64
        The mesh's vertices relative to ``origin_body_m`` [m] (same order as the float32 ones).
    origin_body_m : (3,) float64
        Frame of ``vertices_m`` in the body frame [m].
    quad_shape : (int, int)
        Pixel quads of the vertex grid (rows - 1, columns - 1).
    wraps : bool
        The last quad column is followed by the first (a global raster's seam).
    flipped : bool
        Faces are ``(a, b, c), (b, d, c)`` instead of ``(a, c, b), (b, c, d)`` (a, b: upper pixel
        row, c, d: lower; :func:`sim.terrain.mesh.mesh_dem`).
    face_slot, slot_face : (nf,) and (2 x quads,) int32
        Face -> grid slot ``2 * quad + k`` and slot -> face (-1: a hole); empty arrays when the
        face index is the slot.
    """

    vertices_m: np.ndarray
    origin_body_m: np.ndarray
    quad_shape: tuple[int, int]
    wraps: bool = False
    flipped: bool = False
    face_slot: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    slot_face: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))

    def kernel_args(self) -> tuple:
        """(vertices, origin, grid, face_slot, slot_face) as :func:`sim.raycast._kernels.refine_hits` takes them."""
        grid = np.array([self.quad_shape[0], self.quad_shape[1], int(self.wraps), int(self.flipped), 1],
                        dtype=np.int64)
        return (np.ascontiguousarray(self.vertices_m, dtype=np.float64),
                np.ascontiguousarray(self.origin_body_m, dtype=np.float64).reshape(3), grid,
                np.ascontiguousarray(self.face_slot, dtype=np.int32), np.ascontiguousarray(self.slot_face, dtype=np.int32))


def _check_mesh(vertices_local, faces, origin_body_m):
    """Validate and convert a mesh to (float32 C-contiguous, int32 C-contiguous, float64)."""
    v = np.asarray(vertices_local)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError(f"vertices_local must have shape (nv, 3) with nv >= 3, got {v.shape}")
    v32 = np.ascontiguousarray(v, dtype=np.float32)
    if not np.all(np.isfinite(v32)):
        raise ValueError("vertices_local must be finite (and fit in float32)")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"faces must have shape (nf, 3) with nf >= 1, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v32.shape[0]:
        raise ValueError(
            f"faces must index vertices in [0, {v32.shape[0] - 1}], got range "
            f"[{f.min()}, {f.max()}]"
        )
    f32 = np.ascontiguousarray(f, dtype=np.int32)
    o = np.asarray(origin_body_m, dtype=np.float64)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise ValueError(f"origin_body_m must be a finite (3,) vector, got {origin_body_m!r}")
    return v32, f32, o.copy()


def check_rays(origins_body_m, dirs_body, *, max_range_m, min_range_m, finite: bool = True,
               compact_limits: bool = False):
    """Validate a ray batch: (n, 3) finite origins and directions, per-ray range limits.

    Parameters
    ----------
    origins_body_m, dirs_body : (n, 3) array_like
    max_range_m, min_range_m : float or (n,) array_like
    finite : bool, optional
        Check that origins and directions are finite here (default True; False for a caster
        whose compiled loop checks them as it reads them).
    compact_limits : bool, optional
        Return a scalar limit as a (1,) array instead of broadcasting it to (n,).

    Returns
    -------
    o, d : (n, 3) float64
    t_min, t_max : (n,) float64, or (1,) with ``compact_limits`` for a scalar limit
    """
    o = np.asarray(origins_body_m, dtype=np.float64)
    d = np.asarray(dirs_body, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins_body_m must have shape (n, 3), got {o.shape}")
    if d.shape != o.shape:
        raise ValueError(f"dirs_body must have shape {o.shape}, got {d.shape}")
    # a finite sum proves every element finite (NaN and inf propagate), in one cheap pass
    if finite and (not (np.isfinite(o.sum()) or np.all(np.isfinite(o)))
                   or not (np.isfinite(d.sum()) or np.all(np.isfinite(d)))):
        raise ValueError("origins_body_m and dirs_body must be finite")
    n = o.shape[0]
    # C order for the compiled chunk loops (a broadcast origin becomes a real array here)
    o, d = np.ascontiguousarray(o), np.ascontiguousarray(d)
    return (o, d, _per_ray(min_range_m, n, "min_range_m", compact_limits),
            _per_ray(max_range_m, n, "max_range_m", compact_limits))


def _per_ray(value, n: int, name: str, compact: bool = False) -> np.ndarray:
    """Broadcast a scalar or (n,) range limit to a float64 (n,) array ((1,) for a scalar if ``compact``)."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 0 and a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    if not a.min(initial=0.0) >= 0.0:  # np.min propagates NaN
        raise ValueError(f"{name} must be >= 0 and not NaN")
    if a.ndim == 0:
        return np.full(1 if compact else n, float(a))
    return np.ascontiguousarray(a)


#: Batches of at least this many rays, and at most :data:`POOLED_MAX_RAYS`, take their outputs
#: from :data:`_OUTPUTS`.
POOLED_MIN_RAYS = 1 << 16
#: Larger batches get plain new arrays: the blocks the pool keeps stay small (<= 2 x 136 MB).
POOLED_MAX_RAYS = 1 << 21
#: Bytes of output per ray: range, triangle, normal, point, hit flag.
_OUTPUT_BYTES_PER_RAY = 8 + 8 + 24 + 24 + 1


class _OutputBlocks:
    """A few memory blocks for the outputs of large casts, reused once every array of an earlier
    result has been dropped.

    A 1 M-ray cast returns 65 MB of arrays. The C allocator hands memory of that size back to
    the operating system when it is freed (it trims the top of the heap), so the next large
    cast gets fresh pages, and touching them costs page faults and the kernel's zeroing: in
    ``benchmarks/run_all.py`` 5-10 ns per ray, a tenth of the cast. A block here is handed out
    again only when nothing but the pool refers to it: every array of a result is a view of its
    block and keeps it alive, so a reference count above the pool's own means that some array
    of the result is still in use. At most ``max_blocks`` blocks are kept (two: a result being
    used while the next cast runs); when all are in use, a cast gets ordinary new arrays.
    """

    def __init__(self, max_blocks: int = 2):
        self.max_blocks = int(max_blocks)
        self._blocks: list[np.ndarray] = []
        self._lock = threading.Lock()

    def _free(self) -> list[np.ndarray]:
        # references to a free block: the pool's list, the loop variable, getrefcount's argument
        return [b for b in self._blocks if sys.getrefcount(b) == 3]

    def take(self, n: int) -> tuple[np.ndarray, ...]:
        """Uninitialised ``(range_m (n,) float64, prim_id (n,) int64, normal (n, 3) float64,
        point (n, 3) float64, hit (n,) bool)`` arrays, views of one block."""
        need = n * _OUTPUT_BYTES_PER_RAY
        with self._lock:
            free = self._free()
            fit = [b for b in free if b.nbytes >= need]
            if fit:
                block = min(fit, key=lambda b: b.nbytes)
            else:
                block = np.empty(need, np.uint8)
                if len(self._blocks) >= self.max_blocks and free:
                    drop = min(free, key=lambda b: b.nbytes)  # by identity (== compares arrays)
                    self._blocks = [b for b in self._blocks if b is not drop]
                    del drop
                if len(self._blocks) < self.max_blocks:
                    self._blocks.append(block)
            del free, fit
            # the views are made under the lock: from here on they hold the block
            a, b, c, e = 8 * n, 16 * n, 40 * n, 64 * n
            return (block[:a].view(np.float64), block[a:b].view(np.int64), block[b:c].view(np.float64).reshape(n, 3),
                    block[c:e].view(np.float64).reshape(n, 3), block[e:need].view(np.bool_))


#: The process's output blocks (a forked child starts with the parent's, which is harmless:
#: a child's copies of the parent's arrays are its own memory).
_OUTPUTS = _OutputBlocks()


class _BadRay(ValueError):
    """A compiled loop met a non-finite or zero-direction ray (:meth:`RayCaster.cast` re-checks
    the batch to name the problem)."""


def slab_interval(o_l: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Entry and exit distances of rays through an axis-aligned box (float64).

    Rays that miss the box get ``t_enter > t_exit``. Computed axis by axis on 1-D arrays
    (same values as the (n, 3) form, ~2x faster).
    """
    # A zero direction component becomes a tiny one: the slab distances are then huge
    # with opposite signs (origin inside the slab: unconstrained) or the same sign
    # (outside: empty), which is the right answer without special cases.
    t_in = t_out = None
    with np.errstate(over="ignore"):
        for k in range(3):
            dk = d[:, k]
            zero = dk == 0.0
            inv = 1.0 / (np.where(zero, 1e-300, dk) if zero.any() else dk)
            ok = o_l[:, k]
            t1 = (lo[k] - ok) * inv
            t2 = (hi[k] - ok) * inv
            if t_in is None:
                t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
            else:
                np.maximum(t_in, np.minimum(t1, t2), out=t_in)
                np.minimum(t_out, np.maximum(t1, t2), out=t_out)
    return t_in, t_out


class RayCaster(abc.ABC):
    """First-hit ray caster for one triangle mesh given relative to a local origin.

    Parameters
    ----------
    vertices_local : (nv, 3) float32
        Vertex positions relative to ``origin_body_m``, body-frame axes [m]. Other float
        dtypes are rounded to float32 once; the float32 values are the mesh geometry.
    faces : (nf, 3) int
        Vertex indices of each triangle, counter-clockwise seen from outside/above.
    origin_body_m : (3,) float64
        Local origin in the body frame [m].
    n_threads : int, optional
        Threads used for casting (default ``os.cpu_count()``).
    chunk_rays : int, optional
        Most rays per piece of a batch (per backend call and thread task), bounding the
        temporary memory of large batches (default :data:`DEFAULT_CHUNK_RAYS`; Embree packets,
        which need no per-piece temporaries, :data:`PACKET_CHUNK_RAYS`). A speed setting only:
        the results do not depend on it.
    backface_miss : bool, optional
        A first hit on a triangle's back side is a miss (default False).
    refine : GridRefinement, optional
        Float64 vertices and grid topology of a DEM mesh: ranges are refined on the triangle
        the float64 ray crosses, in that float64 frame (default: the float32 vertices taken
        as exact, on the backend's triangle).

    Attributes
    ----------
    copy_time_s : float
        Wall time to copy the mesh into the backend [s].
    bvh_time_s : float
        Wall time to build the acceleration structure (scene commit) [s].
    """

    backend: str = ""
    #: Whether cast() should split batches over Python threads (backend releases the GIL
    #: and is single-threaded per call) rather than leave threading to the backend.
    _python_threads: bool = False
    #: Whether :meth:`_cast_piece` checks for finite origins and directions itself (and takes
    #: a scalar range limit as a (1,) array), raising :class:`_BadRay`.
    _kernel_checks_rays: bool = False

    def __init__(
        self,
        vertices_local,
        faces,
        origin_body_m,
        *,
        n_threads: int | None = None,
        chunk_rays: int | None = None,
        backface_miss: bool = False,
        refine: GridRefinement | None = None,
    ):
        self.vertices_local, self.faces, self.origin_body_m = _check_mesh(
            vertices_local, faces, origin_body_m
        )
        if refine is None:
            self._refine = (self.vertices_local.astype(np.float64), self.origin_body_m.copy(),
                            np.zeros(5, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int32))
        else:
            self._refine = refine.kernel_args()
            if self._refine[0].shape != self.vertices_local.shape:
                raise ValueError(f"refine.vertices_m must have the shape of vertices_local "
                                 f"{self.vertices_local.shape}, got {self._refine[0].shape}")
        # Terrain meshes face outwards: a first hit on a triangle's back side means the ray went
        # through a no-data hole (or off the edge) and met the underside: a miss, not a range.
        self.backface_miss = bool(backface_miss)
        if n_threads is None:
            n_threads = os.cpu_count() or 1
        if int(n_threads) != n_threads or n_threads < 1:
            raise ValueError(f"n_threads must be a positive integer, got {n_threads!r}")
        if chunk_rays is not None and (int(chunk_rays) != chunk_rays or chunk_rays < 1):
            raise ValueError(f"chunk_rays must be a positive integer, got {chunk_rays!r}")
        self.n_threads = int(n_threads)
        v64 = self.vertices_local.astype(np.float64)
        lo, hi = v64.min(axis=0), v64.max(axis=0)
        # Pad so that a ray started on the box surface is clearly in front of every facet.
        pad = 1.0 + 1e-5 * float(np.max(np.abs(np.concatenate([lo, hi]))))
        self._lo, self._hi = lo - pad, hi + pad
        self._extent_m = float(np.linalg.norm(self._hi - self._lo))
        t0 = time.perf_counter()
        self._load()
        self.chunk_rays = int(chunk_rays) if chunk_rays is not None else (
            PACKET_CHUNK_RAYS if self._kernel_checks_rays else DEFAULT_CHUNK_RAYS)
        t1 = time.perf_counter()
        self._commit()
        self.copy_time_s = t1 - t0
        self.bvh_time_s = time.perf_counter() - t1

    @property
    def n_faces(self) -> int:
        """Number of triangles."""
        return int(self.faces.shape[0])

    # -- backend hooks -------------------------------------------------------------------
    @abc.abstractmethod
    def _load(self) -> None:
        """Copy the float32 mesh into the backend."""

    @abc.abstractmethod
    def _commit(self) -> None:
        """Build the acceleration structure (e.g. by casting one ray)."""

    @abc.abstractmethod
    def _cast_f32(self, org: np.ndarray, dirs: np.ndarray, tfar: np.ndarray):
        """Cast float32 rays in the local frame.

        Parameters
        ----------
        org, dirs : (m, 3) float32, C-contiguous
        tfar : (m,) float32
            Largest distance of interest; hits beyond it may be reported as misses.

        Returns
        -------
        t : (m,) float32
            Backend distance in units of ``|dirs|`` (any value on a miss).
        prim : (m,) int32
            Hit triangle, -1 on a miss (and on rays with ``tfar < 0``).
        """

    # -- public API ----------------------------------------------------------------------
    def cast(self, origins_body_m, dirs_body, *, max_range_m=np.inf, min_range_m=0.0) -> RayHits:
        """First hit of each ray with the mesh.

        Parameters
        ----------
        origins_body_m : (n, 3) float64
            Ray origins in the body frame [m].
        dirs_body : (n, 3) float
            Ray directions in the body frame (normalised here in float64) [-].
        max_range_m : float or (n,) float, optional
            Hits farther than this are misses [m] (default inf).
        min_range_m : float or (n,) float, optional
            Hits nearer than this are ignored and the ray continues [m] (default 0).

        Returns
        -------
        RayHits
            Per-ray hit flag, range [m], hit point [m], facet normal and triangle index.

        Notes
        -----
        The returned range solves ``n . (o + t d - v0) = 0`` in float64 for the hit
        triangle's plane (normal ``n``, vertex ``v0``), i.e. the standard ray-plane
        intersection [1]_; the backend's float32 distance is kept only where the refined
        value is not usable (ray parallel to the facet).

        References
        ----------
        .. [1] T. Moeller and B. Trumbore, "Fast, minimum storage ray-triangle
           intersection," J. Graphics Tools 2(1), 21-28 (1997),
           doi:10.1080/10867651.1997.10487468.
        """
        own_checks = self._kernel_checks_rays
        o, d, t_min, t_max = check_rays(origins_body_m, dirs_body, max_range_m=max_range_m,
                                        min_range_m=min_range_m, finite=not own_checks, compact_limits=own_checks)
        n = o.shape[0]
        # every element is written by the chunk kernels (NaN / -1 on a miss)
        if POOLED_MIN_RAYS <= n <= POOLED_MAX_RAYS:
            range_m, prim_id, normal, point, hit = _OUTPUTS.take(n)
        else:
            range_m, prim_id = np.empty(n), np.empty(n, dtype=np.int64)
            normal, point, hit = np.empty((n, 3)), np.empty((n, 3)), np.empty(n, dtype=bool)

        def run(s: slice) -> None:
            self._cast_piece(o[s], d[s], t_min if t_min.shape[0] != n else t_min[s],
                             t_max if t_max.shape[0] != n else t_max[s],
                             out=(range_m[s], prim_id[s], normal[s], point[s], hit[s]))

        k = self.n_threads if self._python_threads else 1
        k = int(min(k, max(1, n // MIN_RAYS_PER_THREAD)))
        # Pieces of at most chunk_rays rays (a multiple of the packet alignment, counted from
        # the batch start, so that the grouping of rays does not depend on k); k in flight.
        piece = max(1, min(self.chunk_rays, -(-n // k)))
        piece = -(-piece // _PIECE_ALIGN) * _PIECE_ALIGN
        pieces = [slice(a, min(n, a + piece)) for a in range(0, n, piece)]
        try:
            if k == 1 or len(pieces) == 1:
                for s in pieces:
                    run(s)
            else:
                run_pieces(run, pieces, k)
        except _BadRay:
            check_rays(o, d, max_range_m=max_range_m, min_range_m=min_range_m)  # names a non-finite value
            raise ValueError("dirs_body must be non-zero vectors") from None
        return RayHits(hit=hit, range_m=range_m, point_body_m=point, normal_body=normal, prim_id=prim_id)

    def _cast_piece(self, o, d, t_min, t_max, *, out) -> None:
        """Cast one piece of rays and write (range, prim, normal, point, hit) into ``out``.

        The default: the float64 preparation, one :meth:`_cast_f32` call, the float64
        refinement. Backends with a fused route override this.
        """
        from sim.raycast._kernels import prepare_rays, refine_hits

        range_out, prim_out, normal_out, point_out, hit_out = out
        m = o.shape[0]
        o_l, dn = np.empty((m, 3)), np.empty((m, 3))
        ts = np.empty(m)
        org32, dir32 = np.empty((m, 3), np.float32), np.empty((m, 3), np.float32)
        tfar = np.empty(m, np.float32)
        if prepare_rays(o, d, t_min, t_max, self.origin_body_m, self._lo, self._hi, FAR_F32,
                        o_l, dn, ts, org32, dir32, tfar) >= 0:
            raise ValueError("dirs_body must be non-zero vectors")
        t32, prim = self._cast_f32(org32, dir32, tfar)
        refine_hits(o, dn, ts, t32, prim, _NO_UV, self.faces, *self._refine, t_min, t_max,
                    self._extent_m, self.backface_miss, range_out, prim_out, normal_out, point_out)
        np.greater_equal(prim_out, 0, out=hit_out)
