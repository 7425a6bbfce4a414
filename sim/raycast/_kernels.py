"""Compiled per-ray loops of :class:`sim.raycast.RayCaster`: the float64 work around a backend call.

The float64 work before and after a backend call (normalise, clip to the mesh box, round to
float32; then refine the range on the hit facet's plane, orient its normal, place the hit) is
one pass over the rays each (:func:`prepare_rays`, :func:`refine_hits`), compiled with
:mod:`numba` (``nogil``, so the caster's worker threads run them in parallel; ``cache``, so
only the first run on a machine compiles). They run around a backend call that takes a whole
chunk of float32 rays (open3d, embreex's ``run``). Embree ray packets run the same arithmetic
in blocks, vectorised, around each packet (:mod:`sim.raycast._packets`); both use the walk to
the triangle the float64 ray crosses, :func:`_crossed_face`.

The arithmetic is the one :mod:`sim.raycast` documents, in IEEE float64 without fast-math, so
the results do not depend on the thread count or the chunking.

Doing the same with numpy takes ~25 array passes over each chunk and cost as much as the
ray tracing itself; these per-ray loops cost ~15 ns per ray each (the vectorised block loops of
the packet route about half of that).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["prepare_rays", "refine_hits"]


@njit(nogil=True, cache=True)
def prepare_rays(o, d, t_min, t_max, origin, lo, hi, far_f32, o_l, dn, ts, org32, dir32, tfar):  # pragma: no cover
    """Normalise, clip to the mesh box and round the rays of one chunk to float32.

    Parameters
    ----------
    o, d : (n, 3) float64
        Ray origins in the body frame [m] and directions (any non-zero length).
    t_min, t_max : (n,) float64
        Range limits [m].
    origin : (3,) float64
        Mesh local origin in the body frame [m].
    lo, hi : (3,) float64
        Corners of the (padded) mesh box in the local frame [m].
    far_f32 : float
        Largest float32 ``tfar`` handed to the backend [m].
    o_l, dn : (n, 3) float64, out
        Origins in the local frame [m]; unit directions.
    ts : (n,) float64, out
        Distance from the origin to where the float32 ray starts [m].
    org32, dir32 : (n, 3) float32, out
        Backend ray origins (local frame, at ``ts``) and directions.
    tfar : (n,) float32, out
        Backend ray length [m]; -1 (an inactive ray: a miss) where the ray never meets the
        box within its limits.

    Returns
    -------
    int
        Index of the first zero direction, or -1 when every direction is non-zero.
    """
    n = o.shape[0]
    for i in range(n):
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if norm == 0.0:
            return i
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        dn[i, 0], dn[i, 1], dn[i, 2] = dx, dy, dz
        ox, oy, oz = o[i, 0] - origin[0], o[i, 1] - origin[1], o[i, 2] - origin[2]
        o_l[i, 0], o_l[i, 1], o_l[i, 2] = ox, oy, oz
        # Slab test. A zero direction component becomes a tiny one: the slab distances are
        # then huge with opposite signs (origin inside the slab: unconstrained) or the same
        # sign (outside: empty), the right answer without special cases.
        t_in, t_out = -math.inf, math.inf
        for k in range(3):
            dk = dx if k == 0 else (dy if k == 1 else dz)
            ok = ox if k == 0 else (oy if k == 1 else oz)
            if dk == 0.0:
                dk = 1e-300
            inv = 1.0 / dk
            t1 = (lo[k] - ok) * inv
            t2 = (hi[k] - ok) * inv
            t_in = max(t_in, min(t1, t2))
            t_out = min(t_out, max(t1, t2))
        start = max(t_min[i], t_in)
        stop = min(t_max[i], t_out)
        ts[i] = start
        dir32[i, 0], dir32[i, 1], dir32[i, 2] = dx, dy, dz
        if start <= stop:
            org32[i, 0], org32[i, 1], org32[i, 2] = ox + start * dx, oy + start * dy, oz + start * dz
            # slack for float32 rounding; the exact limits are applied in float64 afterwards
            tfar[i] = min((stop - start) * (1.0 + 1e-5) + 1e-2, far_f32)
        else:
            org32[i, 0], org32[i, 1], org32[i, 2] = ox, oy, oz
            tfar[i] = -1.0
    return -1


#: Neighbour across edge ``j`` of triangle ``k`` of a pixel quad, as (d_row, d_col, k'), for
#: the two vertex orders :func:`sim.terrain.mesh.mesh_dem` makes: ``[flipped, k, j]``. Edge
#: ``j`` is the one from vertex ``j + 1`` to vertex ``j + 2`` (mod 3) of the face.
_NEIGHBOUR = np.array([
    [[[0, 0, 1], [-1, 0, 1], [0, -1, 1]], [[1, 0, 0], [0, 1, 0], [0, 0, 0]]],   # (a, c, b), (b, c, d)
    [[[0, 0, 1], [0, -1, 1], [-1, 0, 1]], [[1, 0, 0], [0, 0, 0], [0, 1, 0]]],   # (a, b, c), (b, d, c)
], dtype=np.int64)
#: Most steps of the walk from the backend's triangle to the one the float64 ray crosses.
_MAX_WALK = 8


@njit(nogil=True, cache=True)
def _neighbour(p, j, grid, face_slot, slot_face):  # pragma: no cover - compiled
    """Face across edge ``j`` of face ``p`` of a DEM grid mesh, -1 off the grid or in a hole."""
    nqr, nqc, wraps, flipped = grid[0], grid[1], grid[2], grid[3]
    slot = p if face_slot.shape[0] == 0 else face_slot[p]
    q, k = slot >> 1, slot & 1
    r, c = q // nqc, q % nqc
    r2 = r + _NEIGHBOUR[flipped, k, j, 0]
    c2 = c + _NEIGHBOUR[flipped, k, j, 1]
    if r2 < 0 or r2 >= nqr:
        return -1
    if c2 < 0 or c2 >= nqc:
        if not wraps:
            return -1
        c2 = c2 % nqc
    slot2 = 2 * (r2 * nqc + c2) + _NEIGHBOUR[flipped, k, j, 2]
    return slot2 if slot_face.shape[0] == 0 else slot_face[slot2]


@njit(nogil=True, cache=True)
def _crossed_face(p, ox, oy, oz, dx, dy, dz, faces, verts, grid, face_slot, slot_face):  # pragma: no cover
    """The face of a DEM grid mesh that the float64 ray crosses, walking from face ``p``.

    Each edge is tested by the sign of the permuted inner product of the ray and the edge
    (Pluecker coordinates [1]_): ``dot((v_i - o) x (v_j - o), d)``. The two faces sharing an
    edge traverse it in opposite directions, so their values are exact negatives in IEEE
    arithmetic, and a zero (the ray through the edge) belongs to the face that traverses it
    from the lower vertex index to the higher: every ray line is claimed by exactly one face
    of the grid, whichever face the walk starts from. Steps cross the first failing edge; the
    walk stops at the grid border or a hole (the face it is on is kept) and after
    ``_MAX_WALK`` steps (the start face is kept).

    References
    ----------
    .. [1] M. Pharr, W. Jakob and G. Humphreys, "Physically Based Rendering", 3rd ed.,
       section 3.6.2 (watertight ray-triangle intersection by edge functions).
    """
    p0 = p
    for _ in range(_MAX_WALK):
        ia, ib, ic = faces[p, 0], faces[p, 1], faces[p, 2]
        ax, ay, az = verts[ia, 0] - ox, verts[ia, 1] - oy, verts[ia, 2] - oz
        bx, by, bz = verts[ib, 0] - ox, verts[ib, 1] - oy, verts[ib, 2] - oz
        cx, cy, cz = verts[ic, 0] - ox, verts[ic, 1] - oy, verts[ic, 2] - oz
        e0 = (by * cz - bz * cy) * dx + (bz * cx - bx * cz) * dy + (bx * cy - by * cx) * dz   # b -> c
        e1 = (cy * az - cz * ay) * dx + (cz * ax - cx * az) * dy + (cx * ay - cy * ax) * dz   # c -> a
        e2 = (ay * bz - az * by) * dx + (az * bx - ax * bz) * dy + (ax * by - ay * bx) * dz   # a -> b
        s = e0 + e1 + e2
        if s == 0.0:
            return p0
        if s < 0.0:
            e0, e1, e2 = -e0, -e1, -e2
        if e0 < 0.0 or (e0 == 0.0 and ib > ic):
            j = 0
        elif e1 < 0.0 or (e1 == 0.0 and ic > ia):
            j = 1
        elif e2 < 0.0 or (e2 == 0.0 and ia > ib):
            j = 2
        else:
            return p
        q = _neighbour(p, j, grid, face_slot, slot_face)
        if q < 0:
            return p
        p = q
    return p0


@njit(nogil=True, cache=True)
def facet(p, faces, verts):  # pragma: no cover - compiled
    """First vertex, the two edges from it and the (unnormalised) normal of face ``p``.

    Returns
    -------
    tuple of 12 float64
        ``v0 (3), e1 = v1 - v0 (3), e2 = v2 - v0 (3), n = e1 x e2 (3)`` in the frame of ``verts``.
    """
    a, b, c = faces[p, 0], faces[p, 1], faces[p, 2]
    v0x, v0y, v0z = verts[a, 0], verts[a, 1], verts[a, 2]
    e1x, e1y, e1z = verts[b, 0] - v0x, verts[b, 1] - v0y, verts[b, 2] - v0z
    e2x, e2y, e2z = verts[c, 0] - v0x, verts[c, 1] - v0y, verts[c, 2] - v0z
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    return v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z, nx, ny, nz


@njit(nogil=True, cache=True)
def refine_hits(o, dn, ts, t32, prim32, uv32, faces, verts, ref_origin, grid, face_slot, slot_face, t_min, t_max,
                extent_m, backface_miss, range_out, prim_out, normal_out, point_out):  # pragma: no cover
    """Refine backend hits in float64 on the hit facet's plane and fill the outputs.

    Parameters
    ----------
    o, dn : (n, 3) float64
        Origins in the body frame [m]; unit directions.
    ts : (n,) float64
        Where each float32 ray started [m].
    t32 : (n,) float32
        Backend distance from ``ts`` [m].
    prim32 : (n,) int32
        Hit triangle, negative on a miss.
    uv32 : (n, 2) float32 or (0, 2)
        The backend's barycentric coordinates of the hit (weights of the face's vertices 1
        and 2), when it reports them. A hit farther inside its triangle than the float32
        error (``margin``, below) is on the triangle the float64 ray crosses, so the walk is
        skipped: the same result, for the ~98 % of rays not near an edge.
    faces : (nf, 3) int32
    verts : (nv, 3) float64
        The mesh's float64 vertices relative to ``ref_origin`` [m].
    ref_origin : (3,) float64
        Origin of ``verts`` in the body frame [m].
    grid : (5,) int64
        DEM grid topology: quad rows, quad columns, wraps in longitude, flipped vertex order,
        walk (1: move to the face the float64 ray crosses, :func:`_crossed_face`; 0: keep
        the backend's face, for meshes that are not a DEM grid).
    face_slot, slot_face : (nf,) and (2 x quads,) int32
        Face -> grid slot ``2 * quad + k`` and back (-1: a hole); empty when every slot is a
        face and the face index is the slot.
    t_min, t_max : (n,) float64
        Range limits [m].
    extent_m : float
        Diagonal of the mesh box [m], scale of the float32 error.
    backface_miss : bool
        Treat a first hit on a facet's back side as a miss.
    range_out : (n,) float64, out
        Range [m], NaN on a miss.
    prim_out : (n,) int64, out
        Hit triangle, -1 on a miss.
    normal_out, point_out : (n, 3) float64, out
        Unit facet normal facing the ray; hit point in the body frame [m]. NaN on a miss.
    """
    n = o.shape[0]
    nan = math.nan
    walk = grid[4] != 0
    have_uv = uv32.shape[0] == n
    for i in range(n):
        p = np.int64(prim32[i])
        keep = p >= 0
        nx = ny = nz = denom = 0.0
        nlen = t_fin = 1.0
        if keep:
            t_back = np.float64(t32[i])
            ox, oy, oz = o[i, 0] - ref_origin[0], o[i, 1] - ref_origin[1], o[i, 2] - ref_origin[2]
            for attempt in range(2):
                v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z, nx, ny, nz = facet(p, faces, verts)
                nlen = math.sqrt(nx * nx + ny * ny + nz * nz)
                if not walk or attempt == 1:
                    break
                if have_uv:
                    # distance of the hit to edge j = weight_j x 2 area / |edge_j| >= margin
                    u, v = np.float64(uv32[i, 0]), np.float64(uv32[i, 1])
                    w = min(1.0 - u - v, u, v)
                    fx, fy, fz = e2x - e1x, e2y - e1y, e2z - e1z
                    longest2 = max(e1x * e1x + e1y * e1y + e1z * e1z, e2x * e2x + e2y * e2y + e2z * e2z,
                                   fx * fx + fy * fy + fz * fz)
                    margin = 1e-6 * (extent_m + t_back) + 1e-4
                    if w > 0.0 and w * nlen > margin * math.sqrt(longest2):
                        break
                q = _crossed_face(p, ox, oy, oz, dn[i, 0], dn[i, 1], dn[i, 2], faces, verts, grid, face_slot,
                                  slot_face)
                if q == p:
                    break
                p = q
            denom = dn[i, 0] * nx + dn[i, 1] * ny + dn[i, 2] * nz
            t_coarse = ts[i] + t_back
            t_fin = t_coarse
            # The float64 ray-plane intersection, unless the ray is (nearly) parallel to the
            # facet, where it is ill-conditioned.
            if abs(denom) > 1e-9 * nlen:
                t_ref = ((v0x - ox) * nx + (v0y - oy) * ny + (v0z - oz) * nz) / denom
                if abs(t_ref - t_coarse) <= 1e-5 * (t_back + extent_m) + 1e-2:
                    t_fin = t_ref
            keep = t_min[i] <= t_fin <= t_max[i]
            if backface_miss and not denom < 0.0:
                keep = False
        if keep:
            s = (-1.0 if denom > 0.0 else 1.0) / nlen
            range_out[i] = t_fin
            prim_out[i] = p
            normal_out[i, 0], normal_out[i, 1], normal_out[i, 2] = nx * s, ny * s, nz * s
            for k in range(3):
                point_out[i, k] = o[i, k] + t_fin * dn[i, k]
        else:
            range_out[i] = nan
            prim_out[i] = -1
            for k in range(3):
                normal_out[i, k] = nan
                point_out[i, k] = nan
