"""The ``"embree"`` backend: Embree 4 through :mod:`embreex`, rays in SOA packets.

embreex builds the device and the scene; the terrain mesh is attached with two vectorised
buffer copies through Embree's C API (:func:`_fast_attach`), and the rays are traced as
ray packets (``rtcIntersect4/8/16``, the widest the CPU runs natively) by raw function pointer
from a compiled loop (:func:`sim.raycast._packets.cast_packets`). Both use the C API of the
very libembree4 that embreex loaded (found in ``/proc/self/maps``), through :mod:`ctypes`
for set-up and as plain addresses inside the loop; no compiled extension of our own.
embreex itself only exposes ``rtcIntersect1`` one ray at a time (``EmbreeScene.run``), which
stays the fallback.

References
----------
.. [1] Intel Embree 4 API: ``rtcIntersect16``, ``RTCRayHit16``, ``rtcGetDeviceProperty``
   (``RTC_DEVICE_PROPERTY_NATIVE_RAY{4,8,16}_SUPPORTED``),
   https://github.com/RenderKit/embree/tree/master/doc/src/api
.. [2] I. Wald et al., "Embree: a kernel framework for efficient CPU ray tracing," ACM
   Trans. Graph. 33(4), 143 (2014), doi:10.1145/2601097.2601199.
"""

from __future__ import annotations

import ctypes
import os
import threading

import numpy as np

from sim.raycast.base import FAR_F32, RayCaster, _BadRay

__all__ = ["EmbreeCaster"]

#: ``RTC_DEVICE_PROPERTY_NATIVE_RAY{4,8,16}_SUPPORTED``
_NATIVE_RAY_PROPERTY = {16: 34, 8: 33, 4: 32}
#: ``RTCBuildQuality`` values of the ``build_quality`` option.
BUILD_QUALITIES = {"low": 0, "medium": 1, "high": 2}
#: ``RTC_RAY_QUERY_FLAG_COHERENT`` (Embree 4), ``RTC_FEATURE_FLAG_ALL``
_QUERY_COHERENT, _FEATURE_ALL = 1 << 16, 0xFFFFFFFF

_EMBREE_C = None


def _embree_c():
    """ctypes handle on the libembree4 that embreex loaded (the same copy), or None."""
    global _EMBREE_C
    if _EMBREE_C is not None:
        return _EMBREE_C or None
    _EMBREE_C = False
    try:
        import embreex.rtcore_scene  # noqa: F401  (loads libembree4)

        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "libembree4" in ln and ln.split()[-1].startswith("/")})
        if len(paths) != 1:
            return None
        lib = ctypes.CDLL(paths[0])
        vp, sz = ctypes.c_void_p, ctypes.c_size_t
        sig = {"rtcNewGeometry": (vp, [vp, ctypes.c_int]),
               "rtcSetNewGeometryBuffer": (vp, [vp, ctypes.c_int, ctypes.c_uint, ctypes.c_int, sz, sz]),
               "rtcCommitGeometry": (None, [vp]), "rtcAttachGeometry": (ctypes.c_uint, [vp, vp]),
               "rtcReleaseGeometry": (None, [vp]), "rtcCommitScene": (None, [vp]), "rtcGetSceneDevice": (vp, [vp]),
               "rtcReleaseDevice": (None, [vp]), "rtcGetDeviceError": (ctypes.c_int, [vp]),
               "rtcGetDeviceProperty": (ctypes.c_ssize_t, [vp, ctypes.c_int]),
               "rtcSetSceneBuildQuality": (None, [vp, ctypes.c_int]),
               "rtcSetGeometryBuildQuality": (None, [vp, ctypes.c_int])}
        for name, (res, args) in sig.items():
            f = getattr(lib, name)
            f.restype, f.argtypes = res, args
        _EMBREE_C = lib
    except (OSError, AttributeError, ImportError):  # pragma: no cover - non-Linux or unusual build
        return None
    return _EMBREE_C


def _object_words(obj, n: int) -> list[int]:
    if type(obj).__basicsize__ < 8 * n:
        raise ValueError("object too small")
    return [ctypes.c_uint64.from_address(id(obj) + 8 * i).value for i in range(n)]


def _scene_handles(scene, device) -> tuple[int, int] | None:
    """``(RTCScene, RTCDevice)`` addresses behind an uncommitted embreex scene, or None.

    The embreex objects' layout (``EmbreeScene``: scene handle, ``is_committed``, device
    object; ``EmbreeDevice``: device handle) is checked against known values, and the device
    against ``rtcGetSceneDevice``; any mismatch gives None.
    """
    lib = _embree_c()
    if lib is None:
        return None
    try:
        sw = _object_words(scene, 5)
        dw = _object_words(device, 3)
    except ValueError:
        return None
    scene_ptr, dev_ptr = sw[2], dw[2]
    if not (scene_ptr and dev_ptr and sw[4] == id(device) and (sw[3] & 0xFFFFFFFF) == int(scene.is_committed) == 0):
        return None
    d = lib.rtcGetSceneDevice(scene_ptr)
    if d:
        lib.rtcReleaseDevice(d)
    if d != dev_ptr:
        return None
    return scene_ptr, dev_ptr


def _fast_attach(scene, device, vertices_local: np.ndarray, faces: np.ndarray, *, build_quality: int = 1) -> bool:
    """Attach a triangle mesh to an embreex scene with two vectorised buffer copies.

    embreex's ``TriangleMesh`` copies through Python-level indexing (~0.5 us per vertex,
    ~0.8 us per triangle); this creates the same Embree geometry (float3 vertices with a
    16-byte stride, uint3 indices) through the C API of the libembree4 that embreex loaded,
    and fills its buffers from numpy (handles checked by :func:`_scene_handles`).

    Returns
    -------
    bool
        True when the geometry was attached.
    """
    lib = _embree_c()
    if lib is None or os.environ.get("SIM_EMBREE_SLOW_LOAD"):
        return False
    handles = _scene_handles(scene, device)
    if handles is None:
        return False
    scene_ptr, dev_ptr = handles
    nv, nf = int(vertices_local.shape[0]), int(faces.shape[0])
    geom = lib.rtcNewGeometry(dev_ptr, 0)  # RTC_GEOMETRY_TYPE_TRIANGLE
    if not geom:
        return False
    pv = lib.rtcSetNewGeometryBuffer(geom, 1, 0, 0x9003, 16, nv)  # VERTEX, FLOAT3, stride 16
    pi = lib.rtcSetNewGeometryBuffer(geom, 0, 0, 0x5003, 12, nf)  # INDEX, UINT3
    if not (pv and pi) or lib.rtcGetDeviceError(dev_ptr) != 0:
        lib.rtcReleaseGeometry(geom)
        return False
    vbuf = np.ctypeslib.as_array((ctypes.c_float * (4 * nv)).from_address(pv)).reshape(nv, 4)
    vbuf[:, :3] = vertices_local
    vbuf[:, 3] = 0.0
    np.ctypeslib.as_array((ctypes.c_int32 * (3 * nf)).from_address(pi)).reshape(nf, 3)[:] = faces
    lib.rtcSetGeometryBuildQuality(geom, build_quality)
    lib.rtcCommitGeometry(geom)
    lib.rtcAttachGeometry(scene_ptr, geom)
    lib.rtcReleaseGeometry(geom)  # the scene holds it now
    err = lib.rtcGetDeviceError(dev_ptr)
    if err != 0:  # pragma: no cover - would mean a broken Embree
        raise RuntimeError(f"Embree error {err} while attaching the terrain mesh")
    return True


def packets_enabled() -> bool:
    """Whether :class:`EmbreeCaster` may trace ray packets: Embree's C API is reachable and
    ``SIM_EMBREE_PACKETS`` is not ``0`` (a device must still run some packet width natively)."""
    return _embree_c() is not None and _packet_width_cap() > 0


def _packet_width_cap() -> int:
    """Widest packet ``SIM_EMBREE_PACKETS`` allows: ``0`` (one ray at a time), ``4``, ``8`` or
    ``16`` (also when unset or ``1``: whatever the device runs natively)."""
    value = os.environ.get("SIM_EMBREE_PACKETS", "1").strip()
    caps = {"0": 0, "1": 16, "4": 4, "8": 8, "16": 16}
    if value not in caps:
        raise ValueError(f"SIM_EMBREE_PACKETS must be one of {', '.join(caps)} "
                         f"(0: one ray at a time; 4, 8, 16: widest packet), got {value!r}")
    return caps[value]


def _packet_route(dev_ptr: int) -> tuple[int, int] | None:
    """``(width, address of rtcIntersect{width})`` for the widest packet the device runs
    natively (at most ``SIM_EMBREE_PACKETS`` wide), or None (no native packets, or
    ``SIM_EMBREE_PACKETS=0``)."""
    if not packets_enabled():
        return None
    lib = _embree_c()
    cap = _packet_width_cap()
    for width, prop in _NATIVE_RAY_PROPERTY.items():
        if width <= cap and lib.rtcGetDeviceProperty(dev_ptr, prop) == 1:
            return width, int(ctypes.cast(getattr(lib, f"rtcIntersect{width}"), ctypes.c_void_p).value)
    return None


def _aligned(nbytes: int, align: int = 64) -> np.ndarray:
    """Zeroed uint8 array of ``nbytes`` whose data starts at a multiple of ``align`` bytes."""
    raw = np.zeros(nbytes + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + nbytes]


def _packet_scratch(width: int):
    """Per-call buffers of :func:`sim.raycast._packets.intersect_packets`: the ray packet
    (float32 and uint32 views) and the lane mask."""
    from sim.raycast._packets import packet_layout

    buf = _aligned(4 * packet_layout(width)["words"])
    return buf.view(np.float32), buf.view(np.uint32), _aligned(4 * width).view(np.int32)


_THREAD_SCRATCH = threading.local()


def _block_scratch(width: int) -> tuple:
    """This thread's scratch of :func:`sim.raycast._packets.cast_packets` (made once per thread
    and packet width; a thread casts one piece at a time)."""
    from sim.raycast._packets import block_scratch

    cache = _THREAD_SCRATCH.__dict__.setdefault("by_width", {})
    if width not in cache:
        cache[width] = block_scratch(width)
    return cache[width]


def warm_up_packets() -> None:
    """Compile (first run on a machine) or load :func:`~sim.raycast._packets.cast_packets` for
    the packet width this machine's Embree device runs, with the argument types
    :class:`EmbreeCaster` uses, on an empty batch (Embree is not called)."""
    from sim.raycast._packets import cast_packets

    device, scene, handles = EmbreeCaster._new_device()  # held while the device is queried
    route = _packet_route(handles[1]) if handles else None
    if route is None:
        return
    width = route[0]
    e3, e1 = np.empty((0, 3)), np.empty(0)
    box = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    cast_packets(0, 0, 0, width, e3, e3, e1, e1, np.zeros(3), *box, FAR_F32, np.zeros((1, 3), np.int32),
                 np.zeros((3, 3)), np.zeros(3), np.zeros(5, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int32),
                 1.0, False, _block_scratch(width), e1, np.empty(0, np.int64), e3,
                 np.empty((0, 3)), np.empty(0, np.bool_))


class EmbreeCaster(RayCaster):
    """Ray caster on Embree 4 (:mod:`embreex`), ray packets, multi-threaded over ray pieces.

    Parameters
    ----------
    vertices_local, faces, origin_body_m, n_threads, chunk_rays
        See :class:`RayCaster`.
    robust : bool, optional
        Embree robust traversal (``RTC_SCENE_FLAG_ROBUST``): no rays leaking through shared
        edges, at a small speed cost (default True).
    fast_load : bool, optional
        Fill the Embree vertex and index buffers with one vectorised copy through Embree's C
        API (:func:`_fast_attach`) instead of embreex's element-by-element ``TriangleMesh``
        (default True; falls back to ``TriangleMesh`` when the embreex build does not allow
        it). Same float32 vertices and indices, so the same hits, bit for bit.
    packets : bool, optional
        Trace SOA ray packets of the widest native width by function pointer from the compiled
        loop (default True; falls back to embreex's one-ray ``run`` where unavailable or with
        the environment variable ``SIM_EMBREE_PACKETS=0``). Same triangles and ranges.
    build_quality : {"medium", "low", "high"}, optional
        Embree's BVH build quality (``rtcSetSceneBuildQuality`` and
        ``rtcSetGeometryBuildQuality``; default "medium", Embree's own default). "low" builds
        a 2048^2 DEM mesh ~3x faster and traces it ~1.3x slower. A speed setting only: with a
        DEM grid's ``refine``, the walk to the triangle the float64 ray crosses makes the hits
        the same bit for bit, except that a ray through a mesh vertex (to rounding) may get
        another triangle of that vertex (same point, range within 1e-11 m). Applied with
        packets and the fast load (Embree's C API); embreex's one-ray route keeps Embree's
        default.

    Attributes
    ----------
    packets : bool
        Whether packets are used.
    packet_width : int
        Rays per Embree call (1: embreex's ``run``).
    """

    backend = "embree"
    _python_threads = True

    def __init__(self, vertices_local, faces, origin_body_m, *, robust: bool = True, fast_load: bool = True,
                 packets: bool = True, build_quality: str = "medium", **kwargs):
        if build_quality not in BUILD_QUALITIES:
            raise ValueError(f"build_quality must be one of {tuple(BUILD_QUALITIES)}, got {build_quality!r}")
        self.robust = bool(robust)
        self.fast_load = bool(fast_load)
        self.packets = bool(packets)
        self.build_quality = build_quality
        super().__init__(vertices_local, faces, origin_body_m, **kwargs)

    @staticmethod
    def _new_device(*, robust: bool = True):
        """A new embreex device and empty scene, and their C handles (None if unreachable)."""
        try:
            from embreex import rtcore as rtc
            from embreex import rtcore_scene
        except ImportError as exc:  # pragma: no cover - dependency is installed
            raise ImportError("backend 'embree' needs the embreex package") from exc
        device = rtc.EmbreeDevice()
        scene = rtcore_scene.EmbreeScene(device=device, robust=robust)
        return device, scene, _scene_handles(scene, device)

    def _load(self) -> None:
        from embreex.mesh_construction import TriangleMesh

        self._device, self._scene, handles = self._new_device(robust=self.robust)
        self._route = _packet_route(handles[1]) if (self.packets and handles) else None
        self.packets = self._route is not None
        self._kernel_checks_rays = self.packets
        self.packet_width = self._route[0] if self._route else 1
        if self._route:
            self._scene_ptr, self._dev_ptr = handles
            # two RTCIntersectArguments (zeroed: no context, filter or callbacks), 64 bytes
            # apart: coherent, then incoherent (see sim.raycast._packets._fill_packet)
            self._qargs = _aligned(128).view(np.uint32)
            self._qargs[0], self._qargs[1] = _QUERY_COHERENT, _FEATURE_ALL
            self._qargs[16], self._qargs[17] = 0, _FEATURE_ALL
        self.fast_load = bool(self.fast_load) and _fast_attach(self._scene, self._device, self.vertices_local,
                                                                self.faces,
                                                                build_quality=BUILD_QUALITIES[self.build_quality])
        if not self.fast_load:
            self._mesh = TriangleMesh(self._scene, self.vertices_local, self.faces)

    def _commit(self) -> None:
        # Commit here, single-threaded, so that concurrent casts later never race on the commit.
        if self.packets:
            # Packets never go through embreex's run(): commit through the C API, which ctypes
            # calls without the GIL, so Python threads (kernel loading, the onboard map, imports)
            # keep running while Embree builds the BVH. The same call run() makes, the same BVH.
            lib = _embree_c()
            lib.rtcSetSceneBuildQuality(self._scene_ptr, BUILD_QUALITIES[self.build_quality])
            lib.rtcCommitScene(self._scene_ptr)
            err = lib.rtcGetDeviceError(self._dev_ptr)
            if err != 0:  # pragma: no cover - out of memory
                raise RuntimeError(f"Embree error {err} while building the BVH")
            return
        # otherwise the first run() commits the scene
        c = self.vertices_local.astype(np.float64).mean(axis=0)
        org = np.array([c + [0.0, 0.0, 1.0]], dtype=np.float32)
        self._scene.run(org, np.array([[0.0, 0.0, -1.0]], dtype=np.float32), output=1)

    def _cast_piece(self, o, d, t_min, t_max, *, out) -> None:
        if not self.packets:
            return super()._cast_piece(o, d, t_min, t_max, out=out)
        from sim.raycast._packets import cast_packets

        width, fn = self._route
        bad = cast_packets(fn, self._scene_ptr, self._qargs.ctypes.data, width, o, d, t_min, t_max,
                           self.origin_body_m, self._lo, self._hi, FAR_F32, self.faces, *self._refine,
                           self._extent_m, self.backface_miss, _block_scratch(width), *out)
        if bad >= 0:
            raise _BadRay(f"ray {bad} of the piece is not finite or has a zero direction")
        return None

    def _cast_f32(self, org, dirs, tfar):
        if self.packets:
            from sim.raycast._packets import intersect_packets

            width, fn = self._route
            m = org.shape[0]
            t, prim = np.empty(m, np.float32), np.empty(m, np.int32)
            intersect_packets(fn, self._scene_ptr, self._qargs.ctypes.data, width, org, dirs, tfar,
                              *_packet_scratch(width), t, prim)
            return t, prim
        # embreex overwrites `dists` with the hit distances (and keeps them where it misses).
        res = self._scene.run(org, dirs, dists=tfar, output=1)
        return res["tfar"], res["primID"]
