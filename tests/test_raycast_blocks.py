"""The vectorised block loops of the Embree packet route (sim.raycast._packets.cast_packets): the
same bits as the per-ray kernels (sim.raycast._kernels.prepare_rays / refine_hits) around the
same Embree packets, whatever the thread count, piece size or batch length; non-finite and
zero-direction rays named as before; scalar and per-ray range limits alike; and the block loops
really compiled to packed (SIMD) float64 division and square root."""

from __future__ import annotations

import re

import numpy as np
import pytest
from numba import njit

from sim.raycast import EmbreeCaster, make_caster
from sim.raycast.base import RayCaster

from test_raycast_packets import FIELDS, _adversarial_rays, _dem_mesh, _terrain


class _PerRayKernels(EmbreeCaster):
    """The same Embree scene and packets (``_cast_f32``: rtcIntersect16/8/4 over the float32 rays
    of a piece), with the float64 work done by the per-ray kernels of the base class."""

    def _cast_piece(self, o, d, t_min, t_max, *, out):
        return RayCaster._cast_piece(self, o, d, t_min, t_max, out=out)

    def _load(self):
        super()._load()
        self._kernel_checks_rays = False


def _same(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


def _dem_rays(dem, n, seed):
    """Slant rays from 4-6 km onto random DEM points, some with zero or tiny direction
    components, some starting beyond the mesh box (inactive) and some pointing up (misses)."""
    rng = np.random.default_rng(seed)
    rows, cols = dem.shape
    r, c = rng.uniform(2, rows - 3, n), rng.uniform(2, cols - 3, n)
    z = dem.elevation_at_map(*dem.map_from_pixel(r, c))
    target = dem.body_from_pixel(r, c, np.where(np.isfinite(z), z, 0.0))
    up = target / np.linalg.norm(target, axis=1, keepdims=True)
    o = target + rng.uniform(4000, 6000, (n, 1)) * (up + rng.normal(0, 0.2, (n, 3)))
    d = target - o
    sel = rng.choice(n, n // 10, replace=False)
    d[sel, rng.integers(0, 3, sel.size)] = rng.choice([0.0, -0.0, 1e-19, -1e-19], sel.size)
    d[rng.choice(n, n // 50, replace=False)] *= -1.0  # away from the terrain
    d *= rng.choice([1e-3, 1.0, 7e4], (n, 1))  # any length
    return o, d


@pytest.mark.parametrize("refined", [True, False])
def test_block_loops_equal_per_ray_kernels_bit_for_bit(refined):
    dem, mesh = _dem_mesh()
    kw = dict(backface_miss=True, refine=mesh.refinement() if refined else None, n_threads=2)
    blocks = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw)
    per_ray = _PerRayKernels(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw)
    assert blocks.packets and blocks._kernel_checks_rays and not per_ray._kernel_checks_rays
    n = 30_011  # not a multiple of the block or packet width
    o, d = _dem_rays(dem, n, seed=3)
    rng = np.random.default_rng(4)
    limits = [dict(max_range_m=20_000.0),
              dict(max_range_m=rng.uniform(3_000, 9_000, n), min_range_m=rng.uniform(0, 5_000, n))]
    for lim in limits:
        ref = per_ray.cast(o, d, **lim)
        assert 0.5 < ref.hit.mean() < 0.99
        _same(blocks.cast(o, d, **lim), ref)
    # and Embree's own edge cases of the packet tests: tiny components, mixed octants in a packet
    v, f, origin, width = _terrain()
    a = make_caster(v, f, origin, backface_miss=True)
    b = _PerRayKernels(v, f, origin, backface_miss=True)
    o2, d2 = _adversarial_rays(width, origin, n=20_000)
    _same(a.cast(o2, d2, min_range_m=50.0), b.cast(o2, d2, min_range_m=50.0))


def test_streamed_outputs_of_large_pieces_give_the_same_bits():
    """Pieces of >= STREAM_MIN_RAYS rays write their outputs with non-temporal stores, two rays
    at a time (an odd last ray with plain stores): the same bits as the per-ray kernels."""
    from sim.raycast._packets import STREAM_MIN_RAYS

    dem, mesh = _dem_mesh()
    kw = dict(backface_miss=True, refine=mesh.refinement(), n_threads=1)
    n = STREAM_MIN_RAYS + 11
    o, d = _dem_rays(dem, n, seed=11)
    blocks = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, chunk_rays=n + 5, **kw)
    ref = _PerRayKernels(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw).cast(o, d, max_range_m=9e3)
    assert 0.5 < ref.hit.mean() < 0.99
    _same(blocks.cast(o, d, max_range_m=9e3), ref)


def test_block_loops_do_not_depend_on_threads_or_pieces():
    dem, mesh = _dem_mesh()
    o, d = _dem_rays(dem, 50_000, seed=9)
    ref = None
    for n_threads, chunk in ((1, 1 << 15), (2, 1 << 15), (2, 4099), (2, 64), (1, 17)):
        c = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backface_miss=True,
                        refine=mesh.refinement(), n_threads=n_threads, chunk_rays=chunk)
        h = c.cast(o, d, max_range_m=15_000.0)
        if ref is None:
            ref = h
        else:
            _same(h, ref)
    from sim.raycast.base import DEFAULT_CHUNK_RAYS, PACKET_CHUNK_RAYS

    default = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backface_miss=True,
                          refine=mesh.refinement(), n_threads=2)
    assert default.chunk_rays == PACKET_CHUNK_RAYS  # the packet route's own default piece size
    assert make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, packets=False).chunk_rays == \
        DEFAULT_CHUNK_RAYS
    _same(default.cast(o, d, max_range_m=15_000.0), ref)
    for m in (1, 15, 16, 17, 63, 64, 65):  # short batches: partial packets and blocks
        _same(c.cast(o[:m], d[:m], max_range_m=15_000.0),
              make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backface_miss=True,
                          refine=mesh.refinement(), packets=False).cast(o[:m], d[:m], max_range_m=15_000.0))


@pytest.mark.parametrize("packets", [True, False])
def test_bad_rays_are_named(packets):
    v, f, origin, width = _terrain(64)
    c = make_caster(v, f, origin, packets=packets)
    o, d = _adversarial_rays(width, origin, n=70_000)
    zero = d.copy()
    zero[40_000] = 0.0
    with pytest.raises(ValueError, match="dirs_body must be non-zero vectors"):
        c.cast(o, zero)
    for bad in (np.nan, np.inf, -np.inf):
        for arr in ("o", "d"):
            oo, dd = o.copy(), zero.copy()  # a zero direction early, a non-finite value late
            (oo if arr == "o" else dd)[65_000, 1] = bad
            with pytest.raises(ValueError, match="must be finite"):
                c.cast(oo, dd)
    assert c.cast(o, d).hit.any()  # the caster still works


def test_scalar_and_per_ray_limits_agree():
    v, f, origin, width = _terrain(96)
    o, d = _adversarial_rays(width, origin, n=20_000)
    c = make_caster(v, f, origin, n_threads=2)
    n = o.shape[0]
    _same(c.cast(o, d, max_range_m=4200.0, min_range_m=100.0),
          c.cast(o, d, max_range_m=np.full(n, 4200.0), min_range_m=np.full(n, 100.0)))
    one = c.cast(o[:1], d[:1], max_range_m=np.array([4200.0]))
    _same(one, c.cast(o[:1], d[:1], max_range_m=4200.0))


def _asm(kernel, *args) -> str:
    """Machine code of an uncached copy of a block loop, compiled as cast_packets compiles it:
    the kernel's own function only (the module also holds the functions it calls)."""
    fn = njit(nogil=True, error_model="numpy")(kernel.py_func)
    fn(*args)
    asm = fn.inspect_asm(fn.signatures[0])
    name = fn.overloads[fn.signatures[0]].fndesc.mangled_name
    start = asm.index(f"\n{name}:")
    return asm[start:asm.index(".Lfunc_end", start)]


@pytest.mark.parametrize("width", [4, 8, 16])
def test_block_loops_are_vectorised(width):
    """The speed of the packet route rests on LLVM vectorising these loops (packed float64
    division and square root, ``divpd`` / ``sqrtpd`` in SSE2, AVX or AVX-512 form); a branch, an
    aliasing store or a run-time packet offset added to them would silently make them scalar
    again. The ray preparation is written out in the piece loop (``cast``), whose only divisions
    and square roots are its own."""
    from sim.raycast import _packets
    from sim.raycast._packets import block_scratch

    c = make_caster(*_terrain(16)[:3])
    L = np.zeros(_packets._ROWS * _packets._BLOCK)
    e3, e1 = np.zeros((0, 3)), np.zeros(0)
    box = c.origin_body_m, c._lo, c._hi
    cast = (0, 0, 0, e3, e3, e1, e1, *box, 1e37, c.faces, *c._refine, 1.0, False, *block_scratch(width), e1,
            np.zeros(0, np.int64), e3, e3, np.zeros(0, np.bool_))
    for name, asm, ops in [
            ("cast", _asm(_packets._cast_kernel(width), *cast), ("divpd", "sqrtpd")),
            ("_face_geometry", _asm(_packets._face_geometry, L, 0, 1.0), ("sqrtpd",)),
            ("_hit_outputs", _asm(_packets._hit_outputs, L, 0, 0.0, 0.0, 0.0, 1.0, False), ("divpd",))]:
        for op in ops:
            assert re.search(rf"\bv?{op}\b", asm), f"{name} has no packed {op}"
        if name == "cast":  # the outputs of large pieces: non-temporal stores, then a fence
            assert re.search(r"\bv?movnt", asm) and re.search(r"\b(sfence|mfence|lock)\b", asm)


@pytest.mark.parametrize("width", [4, 8])
def test_narrower_packets_give_the_same_bits(monkeypatch, width):
    """``SIM_EMBREE_PACKETS=4`` / ``8`` caps the packet width (devices without 16-wide packets
    run these): the same bits as the per-ray kernels, and as the widest packets."""
    dem, mesh = _dem_mesh()
    kw = dict(backface_miss=True, refine=mesh.refinement(), n_threads=2)
    wide = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw)
    monkeypatch.setenv("SIM_EMBREE_PACKETS", str(width))
    narrow = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw)
    per_ray = _PerRayKernels(mesh.vertices_local, mesh.faces, mesh.origin_body_m, **kw)
    assert narrow.packets and narrow.packet_width == width and per_ray.packet_width == width
    n = 20_003
    o, d = _dem_rays(dem, n, seed=5)
    lim = dict(max_range_m=np.random.default_rng(6).uniform(3_000, 9_000, n), min_range_m=100.0)
    ref = narrow.cast(o, d, **lim)
    assert 0.5 < ref.hit.mean() < 0.99
    _same(ref, per_ray.cast(o, d, **lim))
    _same(ref, wide.cast(o, d, **lim))
    v, f, origin, size = _terrain()
    o2, d2 = _adversarial_rays(size, origin, n=20_000)
    _same(make_caster(v, f, origin, backface_miss=True).cast(o2, d2),
          _PerRayKernels(v, f, origin, backface_miss=True).cast(o2, d2))


def test_packet_width_setting_is_checked(monkeypatch):
    v, f, origin, _ = _terrain(16)
    monkeypatch.setenv("SIM_EMBREE_PACKETS", "12")
    with pytest.raises(ValueError, match=r"SIM_EMBREE_PACKETS must be one of 0, 1, 4, 8, 16.*'12'"):
        make_caster(v, f, origin)


def test_large_results_are_never_overwritten_and_their_memory_is_reused():
    """Casts of >= POOLED_MIN_RAYS rays take their outputs from a few reused blocks: a block is
    reused only when no array of its earlier result (or a view of one) is still held."""
    from sim.raycast.base import POOLED_MIN_RAYS

    v, f, origin, width = _terrain(96)
    n = POOLED_MIN_RAYS + 5
    o, d = _adversarial_rays(width, origin, n=n)
    o2 = o + np.array([0.0, 0.0, 500.0])  # other rays: other ranges
    c = make_caster(v, f, origin, n_threads=2)
    a = c.cast(o, d)
    want = {name: getattr(a, name).copy() for name in FIELDS}
    b = c.cast(o2, d)  # a is held: b must get other memory
    assert not np.shares_memory(a.range_m, b.range_m)
    _same(a, type(a)(**want))
    kept = a.normal_body[::7]  # only a view of one array of a is held
    mem = memoryview(a.prim_id)
    addr_b = b.range_m.__array_interface__["data"][0]
    del a, b
    e = c.cast(o2, d)
    assert e.range_m.__array_interface__["data"][0] == addr_b  # b's block, now free, is reused
    np.testing.assert_array_equal(kept, want["normal_body"][::7])
    np.testing.assert_array_equal(np.asarray(mem), want["prim_id"])
    assert not np.shares_memory(kept, e.normal_body)
    for _ in range(3):  # the block behind `kept` and `mem` stays out of use
        h = c.cast(o2, d)
        assert not np.shares_memory(kept, h.normal_body) and not np.shares_memory(np.asarray(mem), h.prim_id)
    np.testing.assert_array_equal(kept, want["normal_body"][::7])
    np.testing.assert_array_equal(np.asarray(mem), want["prim_id"])
    small = c.cast(o[:100], d[:100])  # small casts: plain new arrays
    assert small.range_m.base is None


def test_concurrent_large_casts_get_their_own_outputs():
    import threading

    from sim.raycast.base import POOLED_MIN_RAYS

    v, f, origin, width = _terrain(96)
    n = POOLED_MIN_RAYS + 100
    o, d = _adversarial_rays(width, origin, n=n)
    c = make_caster(v, f, origin, n_threads=2)
    shifts = [np.array([0.0, 0.0, 100.0 * j]) for j in range(5)]
    ref = [c.cast(o + s, d) for s in shifts]
    out = [None] * len(shifts)

    def work(j):
        for _ in range(3):
            out[j] = c.cast(o + shifts[j], d)

    ts = [threading.Thread(target=work, args=(j,)) for j in range(len(shifts))]
    for t in ts:
        t.start()
    for t in ts:
        t.join(120)
    for h, r in zip(out, ref):
        _same(h, r)
