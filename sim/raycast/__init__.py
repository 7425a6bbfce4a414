"""First-hit ray casting against a triangle mesh: one batch interface, two backends.

A mesh is given in float32 coordinates relative to a float64 local origin in the body frame
(physics.md section 2: at 1.7e6 m from the Moon's centre float32 resolves only 0.1-0.2 m).
Rays arrive in float64 body coordinates. For each batch the caster

1. subtracts the origin in float64 and clips every ray to the mesh's bounding box (also in
   float64), so that the float32 ray handed to the backend starts close to the terrain;
2. casts the float32 ray with the backend (embreex by default, or open3d's
   ``RaycastingScene``), which returns the hit triangle and a float32 distance;
3. refines the range in float64 by intersecting the exact float64 ray with the plane of the
   hit triangle, and computes the facet normal from the same vertices. By default the float32
   vertices are taken as exact. A DEM mesh passes a :class:`GridRefinement` (its float64
   vertices in a frame shared by every mesh of that DEM, and its grid topology): the triangle
   is then the one the float64 ray crosses (a walk of at most a few faces from the backend's
   triangle, decided by exact edge-sign tests), so that the result no longer depends on the
   float32 frame: a tiled DEM gives the whole mesh's ranges bit for bit.

Step 3 makes both backends return ranges accurate to well below a millimetre and agree to
the same level, whatever float32 rounding each backend does internally.

Backends
--------
``"embree"``
    Embree 4 through :mod:`embreex` (:mod:`sim.raycast.embree_caster`). embreex builds the
    scene; the rays go to Embree as SOA ray packets (``rtcIntersect8`` on AVX2, 16 with
    AVX-512, 4 with SSE) through raw function pointers of the libembree4 that embreex loaded,
    called from the compiled loop (:func:`sim.raycast._packets.cast_packets`), so the float64
    clipping, the packets and the float64 refinement of each block of rays happen in one pass
    without the GIL, in vectorised loops. Where that route is not available (unknown embreex object
    layout, or ``SIM_EMBREE_PACKETS=0``) the rays go through embreex's ``run``
    (``rtcIntersect1`` per ray, same hits).
``"open3d"``
    ``open3d.t.geometry.RaycastingScene`` (Embree inside); ``cast_rays(rays, nthreads)``.
    It has no per-ray ``tfar``: the maximum range is applied afterwards.

Threads: a batch is split into contiguous pieces of at most ``chunk_rays`` rays (multiples of
16, counted from the batch start, so every packet holds the same rays whatever the thread
count) and cast on a persistent thread pool of ``n_threads`` workers (one pool per thread
count and process, made on first use), so that a cast costs no thread start-up.

Notes on speed (2-core AVX-512 machine; ``benchmarks/run_all.py`` measures all of this against a
native Embree program): packets trace lidar-ordered rays ~3.5x faster than single rays; the
float64 work around them (vectorised block loops, :mod:`sim.raycast._packets`) costs ~30 ns per
ray against Embree's ~45 ns, so a cast runs at ~0.6-0.66 of the native packet rate per
CPU-second. Large casts (>= ``sim.raycast.base.POOLED_MIN_RAYS`` rays) take their output arrays from a few
reused memory blocks (a block is reused only when no array of its earlier result is held), so
that repeated large casts do not fault in fresh pages. Shuffled rays are 2-7x slower than
lidar-ordered (coherent) ones, so keep batches in acquisition order.
embreex's ``TriangleMesh`` copies vertices and indices element by element (~0.5 us per
vertex, ~0.8 us per triangle: 17 s for 8.4 M triangles); :class:`EmbreeCaster` instead fills
the same Embree buffers with one numpy copy through the C API (``_fast_attach``; ~0.1 s for
8.4 M triangles, identical hits; set the environment variable ``SIM_EMBREE_SLOW_LOAD=1`` to
force ``TriangleMesh``).
"""

from __future__ import annotations

import threading

import numpy as np

from sim.raycast.base import (BACKENDS, DEFAULT_CHUNK_RAYS, FAR_F32, MIN_RAYS_PER_THREAD,  # noqa: F401
                              GridRefinement, RayCaster, RayHits, check_rays, run_pieces, slab_interval,
                              thread_pool)
from sim.raycast.embree_caster import EmbreeCaster, packets_enabled, warm_up_packets
from sim.raycast.open3d_caster import Open3dCaster

__all__ = [
    "BACKENDS",
    "RayHits",
    "GridRefinement",
    "slab_interval",
    "RayCaster",
    "EmbreeCaster",
    "Open3dCaster",
    "make_caster",
    "warm_up",
    "check_rays",
]

_CASTERS = {"embree": EmbreeCaster, "open3d": Open3dCaster}


_WARM_UP: dict[str, threading.Thread] = {}


def warm_up(backend: str = "embree") -> threading.Thread:
    """Load the compiled ray kernels a backend's casts use, in a background thread.

    Embree with ray packets casts through :func:`sim.raycast._packets.cast_packets` alone (its
    block loops are compiled into it); the other routes call
    :func:`~sim.raycast._kernels.prepare_rays` and :func:`~sim.raycast._kernels.refine_hits`.
    Only those kernels are loaded, with the argument types of the real calls, so nothing is
    compiled twice on a machine's first run. Importing numba and loading the cached machine
    code takes ~1-1.5 s, the first compile a few seconds more. Callers that have other work
    before their first cast (terrain generation, meshing, BVH build) start this first so that
    the two overlap; :meth:`RayCaster.cast` works with or without it. Idempotent per backend.

    Parameters
    ----------
    backend : {"embree", "open3d"}

    Returns
    -------
    threading.Thread
    """
    if backend not in _WARM_UP:
        _WARM_UP[backend] = threading.Thread(target=_load_kernels, args=(backend,), name="sim-raykernels-warm-up",
                                             daemon=True)
        _WARM_UP[backend].start()
    return _WARM_UP[backend]


def _load_kernels(backend: str) -> None:
    """Compile or load the kernels of :func:`warm_up` (on empty or one-ray batches)."""
    if backend == "embree" and packets_enabled():
        warm_up_packets()
        return
    from sim.raycast import _kernels as k

    o = np.zeros((1, 3))
    d = np.array([[0.0, 0.0, -1.0]])
    one, tf = np.ones(1), np.empty(1, np.float32)
    v32, i32, f32 = np.zeros((1, 3), np.float32), np.full(1, -1, np.int32), np.zeros(1, np.float32)
    box = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    k.prepare_rays(o, d, one * 0, one, o[0], *box, FAR_F32, np.empty((1, 3)), np.empty((1, 3)),
                   np.empty(1), v32.copy(), v32.copy(), tf)
    k.refine_hits(o, d, one, f32, i32, np.zeros((0, 2), np.float32), np.zeros((1, 3), np.int32), np.zeros((1, 3)),
                  np.zeros(3), np.zeros(5, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int32), one * 0, one, 1.0,
                  False, np.empty(1), np.empty(1, np.int64), np.empty((1, 3)), np.empty((1, 3)))


def make_caster(vertices_local, faces, origin_body_m, *, backend: str = "embree",
                **options) -> RayCaster:
    """Build a ray caster for a mesh with the named backend.

    Parameters
    ----------
    vertices_local : (nv, 3) float32
        Vertex positions relative to ``origin_body_m`` [m].
    faces : (nf, 3) int
        Triangle vertex indices, counter-clockwise seen from outside/above.
    origin_body_m : (3,) float64
        Local origin in the body frame [m].
    backend : {"embree", "open3d"}
        Ray-tracing backend.
    **options
        ``n_threads``, ``chunk_rays``, ``backface_miss``, ``refine`` (a
        :class:`GridRefinement`: DEM meshes) for both backends, ``robust`` and ``build_quality`` (embree).

    Returns
    -------
    RayCaster
    """
    if backend not in _CASTERS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return _CASTERS[backend](vertices_local, faces, origin_body_m, **options)
