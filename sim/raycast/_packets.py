"""Embree ray packets from compiled code: the packet layout, the call by address, and the whole
float64 cast of :class:`sim.raycast.EmbreeCaster` around them (:func:`cast_packets`).

:func:`cast_packets` takes the rays of a piece in blocks of ``_BLOCK`` rays held as
structure-of-arrays rows of scratch arrays whose row stride is a compile-time constant, and
the ``_BLOCK / width`` ray packets of a block side by side. The float64 loops over a block
(normalise, clip and round straight into the packets' fields, in the loop of
:func:`_make_cast_kernel`; the hit facet's normal and the "far inside its triangle" test,
:func:`_face_geometry`; the range on the facet's plane, normal and hit point,
:func:`_hit_outputs`) are then plain loops over contiguous rows that LLVM vectorises (AVX2 /
AVX-512 ``vdivpd``, ``vsqrtpd``). The loops that touch the packets are compiled once per packet
width (:func:`_make_cast_kernel`), so that every field offset is a constant. Per ray and scalar
stay only the gather of the hit triangle's float64 vertices, the rare walk to the triangle the
float64 ray crosses (:func:`sim.raycast._kernels._crossed_face`), and, per packet of ``width``
rays, the Embree call (``rtcIntersect{4,8,16}`` by raw function pointer of the libembree4 that
embreex loaded, :func:`_call_c4`; no compiled extension of our own). Pieces of at least
:data:`STREAM_MIN_RAYS` rays write their outputs with non-temporal stores (:func:`_stream2`),
which do not read each output cache line in from memory before writing it.

The arithmetic is the one of :func:`sim.raycast._kernels.prepare_rays` and
:func:`~sim.raycast._kernels.refine_hits`, operation for operation, in IEEE float64 without
fast-math (vector and scalar division and square root are both correctly rounded), so the
results are the same bits as the per-ray loops and do not depend on the thread count or the
chunking: packets are always the same groups of ``width`` rays counted from the start of a
piece, and pieces start at multiples of 16 rays.

References
----------
.. [1] Intel Embree 4 API, ``rtcIntersect4/8/16`` and ``RTCRayHit16`` (ray packet layout),
   https://github.com/RenderKit/embree/blob/master/doc/src/api/rtcIntersect16.md
"""

from __future__ import annotations

import math
import platform
import threading

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from sim.raycast._kernels import _crossed_face, facet

__all__ = ["BLOCK_PACKETS", "block_scratch", "cast_packets", "intersect_packets", "packet_layout"]

_INVALID_ID = 0xFFFFFFFF
#: Bytes from the coherent to the incoherent ``RTCIntersectArguments`` in the query buffer.
_QARGS_STRIDE = 64
#: Smallest direction component of a ray traced in a coherent packet.
_COHERENT_MIN_COMPONENT = 1e-6
#: Largest finite float64.
_FMAX = 1.7976931348623157e308

#: Rays per block of :func:`cast_packets` (a multiple of 16, the widest packet): the stride of
#: the scratch rows. 48 keeps the float64 rows (13 kB) in the L1 cache across Embree calls and
#: measured ~2 % faster than 64 (row stride 384 B: fewer 4 kB-aliased loads and stores).
_BLOCK = 48
# float64 rows of the block scratch: body-frame origin; unit direction; ray start (ts); range
# limits; bad-ray flag; facet vertices, normal and its length; the backend's distance and
# barycentrics; walk flag; the outputs and the keep flag.
(_BX, _BY, _BZ, _DX, _DY, _DZ, _TS, _TMIN, _TMAX, _BAD,
 _V0X, _V0Y, _V0Z, _V1X, _V1Y, _V1Z, _V2X, _V2Y, _V2Z, _NX, _NY, _NZ, _NLEN, _TBACK, _U, _V, _WALK,
 _RT, _RNX, _RNY, _RNZ, _RPX, _RPY, _RPZ, _KEEP) = range(35)
_ROWS = 35
# unsigned offsets of the output rows (indexing without wrap-around checks)
_U_KEEP, _U_RT, _U_RNX, _U_RNY, _U_RNZ, _U_RPX, _U_RPY, _U_RPZ = (
    np.uint64(r * _BLOCK) for r in (_KEEP, _RT, _RNX, _RNY, _RNZ, _RPX, _RPY, _RPZ))
#: Ray packets per block, by packet width.
BLOCK_PACKETS = {w: _BLOCK // w for w in (4, 8, 16)}
#: 4-byte words per lane of Embree's ``RTCRayHit{4,8,16}`` as :func:`packet_layout` allocates it
#: (21 fields, and room for ``instPrimID`` of Embree builds with instance arrays).
_PACKET_WORDS = 24


def packet_layout(width: int) -> dict[str, int]:
    """Offsets (in 4-byte words) of the fields of Embree's ``RTCRayHit{4,8,16}``.

    Parameters
    ----------
    width : {4, 8, 16}
        Packet width.

    Returns
    -------
    dict
        Field name -> word offset, plus ``"words"``: words to allocate (the hit part has room
        for ``instPrimID`` of Embree builds with instance arrays).
    """
    names = ("org_x", "org_y", "org_z", "tnear", "dir_x", "dir_y", "dir_z", "time", "tfar", "mask", "id", "flags",
             "Ng_x", "Ng_y", "Ng_z", "u", "v", "primID", "geomID", "instID", "instPrimID")
    out = {n: k * width for k, n in enumerate(names)}
    out["words"] = _PACKET_WORDS * width
    return out


@intrinsic
def _call_c4(typingctx, fn, a, b, c, d):  # pragma: no cover - compiled
    """Call the C function at address ``fn`` as ``void fn(void*, void*, void*, void*)``.

    All five arguments are integers (addresses). The address is a run-time value, so the
    calling loop stays cacheable (a ctypes function object would be baked in as a constant).
    """
    for t in (fn, a, b, c, d):
        if not isinstance(t, types.Integer):
            return None
    sig = types.void(fn, a, b, c, d)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p] * 4)
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(x, i8p) for x in args[1:]])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _stream2(typingctx, addr, a, b):  # pragma: no cover - compiled
    """Store the float64 or int64 pair ``(a, b)`` at address ``addr`` (a multiple of 16) with a
    non-temporal store: written to memory without first reading the cache line in."""
    if not isinstance(addr, types.Integer) or a != b or a not in (types.float64, types.int64):
        return None
    sig = types.void(addr, a, b)

    def codegen(context, builder, signature, args):
        vty = ir.VectorType(context.get_value_type(signature.args[1]), 2)
        v = ir.Constant(vty, ir.Undefined)
        v = builder.insert_element(v, args[1], ir.Constant(ir.IntType(32), 0))
        v = builder.insert_element(v, args[2], ir.Constant(ir.IntType(32), 1))
        st = builder.store(v, builder.inttoptr(args[0], vty.as_pointer()), align=16)
        st.set_metadata("nontemporal", builder.module.add_metadata([ir.Constant(ir.IntType(32), 1)]))
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _store_fence(typingctx):  # pragma: no cover - compiled
    """The non-temporal stores before it are visible before any store after it: ``sfence`` on
    x86-64 (where LLVM's ``fence`` may become a locked instruction), else a full fence."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        if platform.machine().lower() in ("x86_64", "amd64"):
            fnty = ir.FunctionType(ir.VoidType(), [])
            builder.call(cgutils.get_or_insert_function(builder.module, fnty, "llvm.x86.sse.sfence"), [])
        else:
            builder.fence("seq_cst")
        return context.get_dummy_value()

    return sig, codegen


#: Pieces of at least this many rays stream their outputs to memory (their 65 bytes per ray
#: would not stay in the caches anyway; smaller casts, as the pulse loop's, are read back at
#: once and keep the plain stores).
STREAM_MIN_RAYS = 1 << 16


@njit(nogil=True, cache=True, error_model="numpy")
def _fill_packet_common(rh_u, width, lay_mask, lay_id, lay_flags, lay_prim, lay_geom, lay_inst):  # pragma: no cover
    for k in range(width):
        rh_u[lay_mask + k] = _INVALID_ID
        rh_u[lay_id + k] = 0
        rh_u[lay_flags + k] = 0
        rh_u[lay_prim + k] = _INVALID_ID
        rh_u[lay_geom + k] = _INVALID_ID
        rh_u[lay_inst + k] = _INVALID_ID


@njit(nogil=True, cache=True, error_model="numpy")
def _fill_packet(rh_f, rh_u, valid, width, m, org32, dir32, tfar):  # pragma: no cover - compiled
    """Copy ``m <= width`` float32 rays into the SOA packet and set the lane mask.

    Returns
    -------
    int
        The number of active lanes (``tfar >= 0``), negated when the packet must be traced
        as incoherent: its active rays span more than one direction octant or have a direction
        component below ``_COHERENT_MIN_COMPONENT`` in magnitude. (Embree 4.4's coherent
        packet traversal misses such rays: a ray with a 4e-19 direction component among rays
        of the other sign went through a triangle's interior.)
    """
    w = width
    active = 0
    octant = -1
    coherent = True
    for k in range(w):
        valid[k] = 0
        if k >= m:
            continue
        for c in range(3):
            rh_f[c * w + k] = org32[k, c]
            rh_f[(4 + c) * w + k] = dir32[k, c]
        rh_f[3 * w + k] = 0.0
        rh_f[7 * w + k] = 0.0
        rh_f[8 * w + k] = tfar[k]
        rh_u[17 * w + k] = _INVALID_ID
        rh_u[18 * w + k] = _INVALID_ID
        if tfar[k] >= 0.0:
            valid[k] = -1
            active += 1
            dx, dy, dz = dir32[k, 0], dir32[k, 1], dir32[k, 2]
            oc = (dx < 0.0) + 2 * (dy < 0.0) + 4 * (dz < 0.0)
            if octant < 0:
                octant = oc
            elif oc != octant:
                coherent = False
            if min(abs(dx), abs(dy), abs(dz)) < _COHERENT_MIN_COMPONENT:
                coherent = False
    return active if coherent else -active


@njit(nogil=True, cache=True, error_model="numpy")
def intersect_packets(fn, scene, qargs, width, org32, dir32, tfar32, rh_f, rh_u, valid, t_out, prim_out):  # pragma: no cover
    """Embree packets over float32 rays alone (the backend call, no float64 work).

    Parameters
    ----------
    fn, scene, qargs, width, rh_f, rh_u, valid
        As :func:`cast_packets`.
    org32, dir32 : (n, 3) float32
        Local-frame ray origins [m] and unit directions.
    tfar32 : (n,) float32
        Ray lengths [m]; negative: inactive (a miss).
    t_out : (n,) float32, out
        Hit distance [m] (``tfar32`` on a miss).
    prim_out : (n,) int32, out
        Hit triangle, -1 on a miss.
    """
    n = org32.shape[0]
    w = width
    tfar, prim_off, geom_off = 8 * w, 17 * w, 18 * w
    rh_addr, v_addr = rh_f.ctypes.data, valid.ctypes.data
    _fill_packet_common(rh_u, w, 9 * w, 10 * w, 11 * w, prim_off, geom_off, 19 * w)
    for i0 in range(0, n, w):
        i1 = min(n, i0 + w)
        active = _fill_packet(rh_f, rh_u, valid, w, i1 - i0, org32[i0:i1], dir32[i0:i1], tfar32[i0:i1])
        if active:
            _call_c4(fn, v_addr, scene, rh_addr, qargs if active > 0 else qargs + _QARGS_STRIDE)
        for k in range(w):
            i = i0 + k
            if i >= n:
                break
            t_out[i] = rh_f[tfar + k]
            prim_out[i] = np.int32(rh_u[prim_off + k]) if valid[k] != 0 and rh_u[geom_off + k] != _INVALID_ID else -1


# ---------------------------------------------------------------------------- the fused cast
# Block scratch: L (_ROWS * _BLOCK,) float64, row r of ray k at r * _BLOCK + k; C (_BLOCK,)
# float32, the packet class of each ray; P (_BLOCK,) int64, the hit triangle; and the block's
# _BLOCK // w ray packets, one after the other (packet p holds rays p w .. p w + w - 1).


def _cast_kernel(width: int):
    """The compiled piece loop of :func:`cast_packets` for packets of ``width`` rays (made once
    per process and width, under a lock: threads casting at once must share one dispatcher; with
    two made and loaded from the disk cache at once, a two-thread test segfaulted)."""
    with _KERNELS_LOCK:
        kernel = _KERNELS.get(width)
        if kernel is None:
            kernel = _KERNELS[width] = _make_cast_kernel(int(width))
    return kernel


_KERNELS: dict = {}
_KERNELS_LOCK = threading.Lock()


def _make_cast_kernel(width: int):
    """The piece loop of :func:`cast_packets` for packets of ``width`` rays, compiled on first
    use (cached on disk per width).

    Every packet field offset is a compile-time constant here (a closure variable), so LLVM can
    prove that the stores of a loop over the lanes of a packet do not overlap and vectorises it
    (with run-time offsets it keeps it scalar). The lane count ``lanes`` (= ``width``) is a
    run-time value: LLVM leaves loops with a constant trip count below 16 scalar. The closure
    holds numbers only: numba's disk-cache key of a closure includes its variables, and a
    dispatcher among them differs from process to process (every run would compile again).
    """
    w = int(width)
    n_pk, pw = _BLOCK // w, _PACKET_WORDS * w
    # word offsets of the packet fields the loops write or read (see packet_layout)
    f_ox, f_oy, f_oz, f_dx, f_dy, f_dz, f_tfar = 0, w, 2 * w, 4 * w, 5 * w, 6 * w, 8 * w
    f_u, f_v, f_prim, f_geom = 15 * w, 16 * w, 17 * w, 18 * w

    @njit(nogil=True, cache=True, error_model="numpy")
    def cast(fn, scene, qargs, o, d, t_min, t_max, origin, lo, hi, far_f32, faces, verts, ref_origin, grid,
             face_slot, slot_face, extent_m, backface_miss, L, C, P, rh_f, rh_u, valid, range_out, prim_out,
             normal_out, point_out, hit_out):  # pragma: no cover - compiled
        """:func:`cast_packets` for packets of ``width`` rays."""
        n = o.shape[0]
        B = _BLOCK
        walk = grid[4] != 0
        lanes = rh_u.shape[0] // (n_pk * _PACKET_WORDS)  # = w, as a run-time value
        rx, ry, rz = ref_origin[0], ref_origin[1], ref_origin[2]
        one_min, one_max = t_min.shape[0] == 1, t_max.shape[0] == 1
        ox0, oy0, oz0 = origin[0], origin[1], origin[2]
        lox, loy, loz, hix, hiy, hiz = lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
        rh_addr, v_addr = rh_f.ctypes.data, valid.ctypes.data
        for p in range(n_pk):  # the fields no loop below writes
            _fill_packet_common(rh_u[p * pw:(p + 1) * pw], w, 9 * w, 10 * w, 11 * w, 17 * w, 18 * w, 19 * w)
            for j in range(w):
                rh_f[p * pw + 3 * w + j] = 0.0  # tnear
                rh_f[p * pw + 7 * w + j] = 0.0  # time
        # flat views, indexed with unsigned integers (no wrap-around of negative indices)
        o_flat, d_flat, faces_flat, verts_flat = o.reshape(-1), d.reshape(-1), faces.reshape(-1), verts.reshape(-1)
        normal_flat, point_flat = normal_out.reshape(-1), point_out.reshape(-1)
        range_addr, prim_addr = range_out.ctypes.data, prim_out.ctypes.data
        normal_addr, point_addr = normal_out.ctypes.data, point_out.ctypes.data
        stream = n >= STREAM_MIN_RAYS and (range_addr | prim_addr | normal_addr | point_addr) % 16 == 0
        for b0 in range(0, n, B):
            m = min(n - b0, B)
            # Normalise, clip and round the block's rays into its packets (as prepare_rays; written
            # out here: as a function, called or inlined by numba, it cost ~1-2 ns per ray in
            # argument passing or reference counting). Lanes m .. of a last block get inactive
            # rays. C[k] is the packet class of ray k: -1 inactive (tfar < 0), else its direction
            # octant, plus 8 if a direction component is below _COHERENT_MIN_COMPONENT in
            # magnitude (see _fill_packet).
            for k in range(m):  # in: a transpose to rows (few base pointers for the loop below)
                i = np.uint64(b0 + k)
                j = np.uint64(3) * i
                j1, j2 = j + np.uint64(1), j + np.uint64(2)
                L[_BX * B + k], L[_BY * B + k], L[_BZ * B + k] = o_flat[j], o_flat[j1], o_flat[j2]
                L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k] = d_flat[j], d_flat[j1], d_flat[j2]
                L[_TMIN * B + k] = t_min[0] if one_min else t_min[i]
                L[_TMAX * B + k] = t_max[0] if one_max else t_max[i]
            for k in range(m, B):  # beyond the last ray: a ray at the mesh origin, empty limits
                L[_BX * B + k], L[_BY * B + k], L[_BZ * B + k] = origin[0], origin[1], origin[2]
                L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k] = 0.0, 0.0, 1.0
                L[_TMIN * B + k], L[_TMAX * B + k] = 0.0, -1.0
            bad = 0
            for p in range(n_pk):
                for lane in range(lanes):
                    k = p * w + lane
                    q = p * pw + lane
                    bx, by, bz = L[_BX * B + k], L[_BY * B + k], L[_BZ * B + k]
                    dx, dy, dz = L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k]
                    finite = ((abs(bx) <= _FMAX) & (abs(by) <= _FMAX) & (abs(bz) <= _FMAX)
                              & (abs(dx) <= _FMAX) & (abs(dy) <= _FMAX) & (abs(dz) <= _FMAX))
                    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
                    is_bad = (norm == 0.0) | (not finite)
                    bad += np.int64(is_bad)
                    dx, dy, dz = dx / norm, dy / norm, dz / norm
                    ox, oy, oz = bx - ox0, by - oy0, bz - oz0
                    # the slab test of prepare_rays, axis by axis
                    t_in, t_out = -math.inf, math.inf
                    inv = 1.0 / (dx if dx != 0.0 else 1e-300)
                    t1, t2 = (lox - ox) * inv, (hix - ox) * inv
                    t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
                    inv = 1.0 / (dy if dy != 0.0 else 1e-300)
                    t1, t2 = (loy - oy) * inv, (hiy - oy) * inv
                    t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
                    inv = 1.0 / (dz if dz != 0.0 else 1e-300)
                    t1, t2 = (loz - oz) * inv, (hiz - oz) * inv
                    t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
                    start = max(L[_TMIN * B + k], t_in)
                    stop = min(L[_TMAX * B + k], t_out)
                    ok = start <= stop
                    L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k] = dx, dy, dz
                    L[_TS * B + k] = start
                    L[_BAD * B + k] = 1.0 if is_bad else 0.0
                    tfar = min((stop - start) * (1.0 + 1e-5) + 1e-2, far_f32) if ok else -1.0
                    rh_f[q + f_ox] = np.float32(ox + start * dx if ok else ox)
                    rh_f[q + f_oy] = np.float32(oy + start * dy if ok else oy)
                    rh_f[q + f_oz] = np.float32(oz + start * dz if ok else oz)
                    fx, fy, fz, ft = np.float32(dx), np.float32(dy), np.float32(dz), np.float32(tfar)
                    rh_f[q + f_dx], rh_f[q + f_dy], rh_f[q + f_dz], rh_f[q + f_tfar] = fx, fy, fz, ft
                    code = np.float32((fx < 0.0) + 2 * (fy < 0.0) + 4 * (fz < 0.0)
                                      + 8 * (min(abs(fx), abs(fy), abs(fz)) < _COHERENT_MIN_COMPONENT))
                    C[k] = code if ft >= 0.0 else np.float32(-1.0)
            if bad:  # a non-finite origin or direction or a zero direction: stop, nothing of the block cast
                for k in range(m):
                    if L[_BAD * B + k] != 0.0:
                        if stream:
                            _store_fence()
                        return b0 + k
            for p in range(n_pk):  # packets: groups of w rays counted from the piece start
                if p * w >= m:
                    break
                # the lane mask, the hit fields reset (Embree leaves them on a miss); trace the
                # packet incoherently unless its active rays share a class below 8
                n_act = 0
                lo_code, hi_code = np.float32(99.0), np.float32(-1.0)
                for lane in range(w):
                    code = C[p * w + lane]
                    act = code >= 0.0
                    valid[p * w + lane] = -1 if act else 0
                    rh_u[p * pw + f_prim + lane], rh_u[p * pw + f_geom + lane] = _INVALID_ID, _INVALID_ID
                    n_act += np.int64(act)
                    lo_code = min(lo_code, code if act else np.float32(99.0))
                    hi_code = max(hi_code, code)
                if n_act:
                    coherent = lo_code == hi_code and hi_code < 8.0
                    _call_c4(fn, v_addr + 4 * p * w, scene, rh_addr + 4 * p * pw,
                             qargs if coherent else qargs + _QARGS_STRIDE)
            # hit triangle (-1: none), keep flag, backend distance and barycentrics
            for p in range(n_pk):
                for lane in range(lanes):
                    k = p * w + lane
                    q = p * pw + lane
                    hit = (k < m) & (valid[k] != 0) & (rh_u[q + f_geom] != _INVALID_ID)
                    P[k] = np.int64(np.int32(rh_u[q + f_prim])) if hit else -1
                    L[_KEEP * B + k] = 1.0 if hit else 0.0
                    L[_TBACK * B + k] = np.float64(rh_f[q + f_tfar])
                    L[_U * B + k], L[_V * B + k] = np.float64(rh_f[q + f_u]), np.float64(rh_f[q + f_v])
            _gather_faces(L, P, m, faces_flat, verts_flat)
            _face_geometry(L, m, extent_m)
            if walk:  # to the triangle the float64 ray crosses, for hits near an edge (~2 %)
                for k in range(m):
                    p = P[k]
                    if p < 0 or L[_WALK * B + k] == 0.0:
                        continue
                    q = _crossed_face(p, L[_BX * B + k] - rx, L[_BY * B + k] - ry, L[_BZ * B + k] - rz,
                                      L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k], faces, verts, grid, face_slot,
                                      slot_face)
                    if q == p:
                        continue
                    P[k] = q
                    v0x, v0y, v0z, _, _, _, _, _, _, nx, ny, nz = facet(q, faces, verts)
                    L[_V0X * B + k], L[_V0Y * B + k], L[_V0Z * B + k] = v0x, v0y, v0z
                    L[_NX * B + k], L[_NY * B + k], L[_NZ * B + k] = nx, ny, nz
                    L[_NLEN * B + k] = math.sqrt(nx * nx + ny * ny + nz * nz)
            _hit_outputs(L, m, rx, ry, rz, extent_m, backface_miss)
            k_plain = 0
            if stream:  # two rays at a time, 16-byte non-temporal stores (b0 + k even)
                for kk in range(0, m - 1, 2):
                    k, k1 = np.uint64(kk), np.uint64(kk + 1)  # unsigned: no wrap-around checks
                    i = np.uint64(b0 + kk)
                    pa = P[k] if L[_U_KEEP + k] != 0.0 else -1
                    pb = P[k1] if L[_U_KEEP + k1] != 0.0 else -1
                    hit_out[i], hit_out[i + np.uint64(1)] = pa >= 0, pb >= 0
                    _stream2(range_addr + 8 * i, L[_U_RT + k], L[_U_RT + k1])
                    _stream2(prim_addr + 8 * i, pa, pb)
                    a = normal_addr + 24 * i
                    _stream2(a, L[_U_RNX + k], L[_U_RNY + k])
                    _stream2(a + 16, L[_U_RNZ + k], L[_U_RNX + k1])
                    _stream2(a + 32, L[_U_RNY + k1], L[_U_RNZ + k1])
                    a = point_addr + 24 * i
                    _stream2(a, L[_U_RPX + k], L[_U_RPY + k])
                    _stream2(a + 16, L[_U_RPZ + k], L[_U_RPX + k1])
                    _stream2(a + 32, L[_U_RPY + k1], L[_U_RPZ + k1])
                k_plain = m - m % 2
            for k in range(k_plain, m):
                i = np.uint64(b0 + k)
                j = np.uint64(3) * i
                j1, j2 = j + np.uint64(1), j + np.uint64(2)
                keep = L[_KEEP * B + k] != 0.0
                range_out[i] = L[_RT * B + k]
                prim_out[i] = P[k] if keep else -1
                hit_out[i] = keep
                normal_flat[j], normal_flat[j1], normal_flat[j2] = L[_RNX * B + k], L[_RNY * B + k], L[_RNZ * B + k]
                point_flat[j], point_flat[j1], point_flat[j2] = L[_RPX * B + k], L[_RPY * B + k], L[_RPZ * B + k]
        if stream:
            _store_fence()
        return -1

    return cast


@njit(nogil=True, cache=True, error_model="numpy")
def _face_geometry(L, m, extent_m):  # pragma: no cover - compiled
    """Normal of each ray's gathered facet and whether the hit is clearly inside it (``refine_hits``)."""
    B = _BLOCK
    for k in range(m):
        v0x, v0y, v0z = L[_V0X * B + k], L[_V0Y * B + k], L[_V0Z * B + k]
        e1x, e1y, e1z = L[_V1X * B + k] - v0x, L[_V1Y * B + k] - v0y, L[_V1Z * B + k] - v0z
        e2x, e2y, e2z = L[_V2X * B + k] - v0x, L[_V2Y * B + k] - v0y, L[_V2Z * B + k] - v0z
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        nlen = math.sqrt(nx * nx + ny * ny + nz * nz)
        # distance of the hit to edge j = weight_j x 2 area / |edge_j| >= margin
        u, v = L[_U * B + k], L[_V * B + k]
        w = min(1.0 - u - v, u, v)
        fx, fy, fz = e2x - e1x, e2y - e1y, e2z - e1z
        longest2 = max(e1x * e1x + e1y * e1y + e1z * e1z, e2x * e2x + e2y * e2y + e2z * e2z,
                       fx * fx + fy * fy + fz * fz)
        margin = 1e-6 * (extent_m + L[_TBACK * B + k]) + 1e-4
        inside = (w > 0.0) & (w * nlen > margin * math.sqrt(longest2))
        L[_WALK * B + k] = 0.0 if inside else 1.0
        L[_NX * B + k], L[_NY * B + k], L[_NZ * B + k], L[_NLEN * B + k] = nx, ny, nz, nlen


@njit(nogil=True, cache=True, error_model="numpy")
def _hit_outputs(L, m, rx, ry, rz, extent_m, backface_miss):  # pragma: no cover - compiled
    """Range on the facet's plane, facet normal facing the ray and hit point (``refine_hits``)."""
    B = _BLOCK
    nan = math.nan
    for k in range(m):
        bx, by, bz = L[_BX * B + k], L[_BY * B + k], L[_BZ * B + k]
        ox, oy, oz = bx - rx, by - ry, bz - rz
        dx, dy, dz = L[_DX * B + k], L[_DY * B + k], L[_DZ * B + k]
        nx, ny, nz, nlen = L[_NX * B + k], L[_NY * B + k], L[_NZ * B + k], L[_NLEN * B + k]
        t_back = L[_TBACK * B + k]
        denom = dx * nx + dy * ny + dz * nz
        t_coarse = L[_TS * B + k] + t_back
        # the float64 ray-plane intersection, unless the ray is (nearly) parallel to the facet
        t_ref = ((L[_V0X * B + k] - ox) * nx + (L[_V0Y * B + k] - oy) * ny + (L[_V0Z * B + k] - oz) * nz) / denom
        use = (abs(denom) > 1e-9 * nlen) & (abs(t_ref - t_coarse) <= 1e-5 * (t_back + extent_m) + 1e-2)
        t_fin = t_ref if use else t_coarse
        keep = ((L[_KEEP * B + k] != 0.0) & (L[_TMIN * B + k] <= t_fin) & (t_fin <= L[_TMAX * B + k])
                & ((not backface_miss) | (denom < 0.0)))
        s = (-1.0 if denom > 0.0 else 1.0) / nlen
        L[_KEEP * B + k] = 1.0 if keep else 0.0
        L[_RT * B + k] = t_fin if keep else nan
        L[_RNX * B + k] = nx * s if keep else nan
        L[_RNY * B + k] = ny * s if keep else nan
        L[_RNZ * B + k] = nz * s if keep else nan
        L[_RPX * B + k] = bx + t_fin * dx if keep else nan
        L[_RPY * B + k] = by + t_fin * dy if keep else nan
        L[_RPZ * B + k] = bz + t_fin * dz if keep else nan


@njit(nogil=True, cache=True, error_model="numpy")
def _gather_faces(L, P, m, faces, verts):  # pragma: no cover - compiled
    """The float64 vertices of each ray's hit triangle (triangle 0 for a miss) into the rows
    (``faces``, ``verts``: flat (3 nf,) and (3 nv,) views)."""
    B = _BLOCK
    u1, u2, u3 = np.uint64(1), np.uint64(2), np.uint64(3)
    for k in range(m):
        p = P[k]
        q = u3 * np.uint64(p if p >= 0 else 0)
        a, b, c = u3 * np.uint64(faces[q]), u3 * np.uint64(faces[q + u1]), u3 * np.uint64(faces[q + u2])
        L[_V0X * B + k], L[_V0Y * B + k], L[_V0Z * B + k] = verts[a], verts[a + u1], verts[a + u2]
        L[_V1X * B + k], L[_V1Y * B + k], L[_V1Z * B + k] = verts[b], verts[b + u1], verts[b + u2]
        L[_V2X * B + k], L[_V2Y * B + k], L[_V2Z * B + k] = verts[c], verts[c + u1], verts[c + u2]


#: Byte offset of the ray packets in the block scratch, from the start of its float64 rows: past
#: the rows, classes, masks and hit triangles (14 208 bytes). A fixed offset, so that the speed
#: does not depend on where the allocator puts the buffers; offsets 0-3584 mod 4096 measured
#: alike within noise, 1536 a little best in one sweep.
_PACKETS_AT = 16384 + 1536


def block_scratch(width: int) -> tuple:
    """The scratch of :func:`cast_packets` for one thread: the float64 rows ``L``, the packet
    classes ``C``, the hit triangles ``P``, the ray packets of a block (float32 and uint32 views)
    and their lane masks, all in one buffer at fixed offsets from a 4096-byte boundary (so
    that the speed does not depend on where the allocator puts them).

    Returns
    -------
    tuple
        ``(L, C, P, rh_f, rh_u, valid)``: (_ROWS * _BLOCK,) float64, (_BLOCK,) float32,
        (_BLOCK,) int64, (BLOCK_PACKETS[width] * packet_layout(width)["words"],) float32 and
        uint32, (_BLOCK,) int32; the packets and masks aligned to 64 bytes.
    """
    n_l, n_pk = 8 * _ROWS * _BLOCK, 4 * _PACKET_WORDS * width * BLOCK_PACKETS[width]
    at_p = _PACKETS_AT
    at_c, at_v, at_hit = n_l, n_l + 4 * _BLOCK, n_l + 8 * _BLOCK
    assert at_hit + 8 * _BLOCK <= at_p  # P after the masks, before the packets
    raw = np.zeros(at_p + n_pk + 2 * 4096, np.uint8)
    buf = raw[(-raw.ctypes.data) % 4096:]
    L = buf[:n_l].view(np.float64)
    C = buf[at_c:at_c + 4 * _BLOCK].view(np.float32)
    valid = buf[at_v:at_v + 4 * _BLOCK].view(np.int32)
    P = buf[at_hit:at_hit + 8 * _BLOCK].view(np.int64)
    pk = buf[at_p:at_p + n_pk]
    return L, C, P, pk.view(np.float32), pk.view(np.uint32), valid


def cast_packets(fn, scene, qargs, width, o, d, t_min, t_max, origin, lo, hi, far_f32, faces, verts, ref_origin,
                 grid, face_slot, slot_face, extent_m, backface_miss, scratch, range_out, prim_out, normal_out,
                 point_out, hit_out):
    """The whole float64 cast of one piece of rays, ``width`` rays per Embree packet call.

    Parameters
    ----------
    fn : int
        Address of ``rtcIntersect{width}`` (``void(const int*, RTCScene, RTCRayHit{width}*,
        RTCIntersectArguments*)``).
    scene, qargs : int
        Addresses of the committed ``RTCScene`` and of two ``RTCIntersectArguments``
        ``_QARGS_STRIDE`` bytes apart (coherent, incoherent).
    width : {4, 8, 16}
        Packet width.
    o, d : (n, 3) float64
        Ray origins in the body frame [m] and directions (any non-zero length); checked
        here for finite values and non-zero directions.
    t_min, t_max : (n,) or (1,) float64
        Range limits [m], per ray or one for all.
    origin, lo, hi, far_f32
        As :func:`sim.raycast._kernels.prepare_rays`.
    faces, verts, ref_origin, grid, face_slot, slot_face, extent_m, backface_miss
        As :func:`sim.raycast._kernels.refine_hits`.
    scratch : tuple
        The block scratch of :func:`block_scratch` (one per thread).
    range_out, prim_out, normal_out, point_out
        As :func:`sim.raycast._kernels.refine_hits`, (n,) and (n, 3).
    hit_out : (n,) bool, out
        Whether the ray hit (``prim_out >= 0``).

    Returns
    -------
    int
        Index of the first ray with a non-finite origin or direction or a zero direction
        (nothing cast from its block on), or -1.
    """
    return _cast_kernel(width)(fn, scene, qargs, o, d, t_min, t_max, origin, lo, hi, far_f32, faces, verts, ref_origin,
                               grid, face_slot, slot_face, extent_m, backface_miss, *scratch, range_out, prim_out,
                               normal_out, point_out, hit_out)
