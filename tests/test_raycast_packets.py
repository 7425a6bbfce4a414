"""Embree ray packets (sim.raycast.embree_caster, sim.raycast._packets.cast_packets): the
same first-hit triangles and ranges as one-ray-at-a-time casting, including the rays that
Embree's coherent packet traversal gets wrong (near-zero direction components, several
direction octants in one packet); the packet route is really taken and can be switched off;
the persistent thread pool survives a fork and concurrent callers."""

from __future__ import annotations

import multiprocessing as mp
import threading

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim.raycast import make_caster

R_MOON = 1737400.0
MM = 1e-3
FIELDS = ("hit", "range_m", "point_body_m", "normal_body", "prim_id")


def _terrain(n=192, *, seed=11, spacing=20.0):
    """Rough grid mesh (two triangles per quad, z up) with a no-data hole."""
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal((n, n)), 3.0)
    h = (h - h.min()) / np.ptp(h) * 600.0
    yy, xx = np.mgrid[0:n, 0:n]
    v = np.stack([xx.ravel() * spacing, yy.ravel() * spacing, h.ravel()], 1).astype(np.float32)
    idx = np.arange(n * n, dtype=np.int32).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    hole = ((yy[:-1, :-1] - 60) ** 2 + (xx[:-1, :-1] - 120) ** 2 < 100).ravel()
    f = f[~np.concatenate([hole, hole])]
    return v, f, np.array([0.0, 0.0, -R_MOON]), spacing * (n - 1)


def _adversarial_rays(width, origin, *, n=60_000, seed=2):
    """Lidar-like rays, then packets salted with exact-zero, 1e-19 and 1e-7 direction
    components of both signs and with mixed octants (neighbouring rays of opposite signs)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    x = 0.05 * width + 0.9 * width * k / n
    scan = np.deg2rad(10.0) * np.sin(2 * np.pi * k / 300.0)
    d = np.stack([np.full(n, 0.15), np.sin(scan), -np.cos(scan)], 1) + rng.normal(0, 2e-4, (n, 3))
    o = np.stack([x, 0.5 * width + 0.3 * width * np.sin(k / 5e3), np.full(n, 4000.0)], 1)
    tiny = np.array([0.0, -0.0, 1e-19, -1e-19, 1e-7, -1e-7, 4.3e-19, -4.3e-19])
    sel = rng.choice(n, n // 5, replace=False)
    d[sel, rng.integers(0, 2, sel.size)] = rng.choice(tiny, sel.size)
    flip = rng.choice(n, n // 10, replace=False)
    d[flip, 1] *= -1.0  # neighbours of opposite sign in the same packet
    nadir = rng.choice(n, 500, replace=False)
    d[nadir] = [0.0, 0.0, -1.0]  # exactly along an axis
    return o + origin, d / np.linalg.norm(d, axis=1, keepdims=True)


def _on_edge(v, f, origin, prim, point):
    tri = v[f[prim]].astype(np.float64) + origin
    bary = np.linalg.lstsq((tri[1:] - tri[0]).T, point - tri[0], rcond=None)[0]
    return min(1 - bary.sum(), *bary) < 1e-6


def test_packets_route_is_taken():
    v, f, origin, _ = _terrain(32)
    c = make_caster(v, f, origin)
    assert c.packets and c.packet_width in (4, 8, 16)


def test_packets_equal_single_rays_on_adversarial_directions():
    v, f, origin, width = _terrain()
    o, d = _adversarial_rays(width, origin)
    t_max = np.where(np.arange(o.shape[0]) % 7 == 0, 3000.0, 1e5)  # some rays stop short
    kw = dict(max_range_m=t_max, min_range_m=50.0)
    packed = make_caster(v, f, origin, backface_miss=True)
    single = make_caster(v, f, origin, backface_miss=True, packets=False)
    assert packed.packets and not single.packets and single.packet_width == 1
    a, b = packed.cast(o, d, **kw), single.cast(o, d, **kw)
    assert 0.5 < b.hit.mean() < 0.99
    differ = np.flatnonzero((a.hit != b.hit) | (a.hit & b.hit & (a.prim_id != b.prim_id)))
    for i in differ:  # only a ray through a shared edge may report the other facet (or slip)
        h = a if a.hit[i] else b
        assert _on_edge(v, f, origin, h.prim_id[i], h.point_body_m[i]), f"ray {i} differs away from an edge"
    assert differ.size <= 1e-4 * o.shape[0]
    both = a.hit & b.hit
    assert np.max(np.abs(a.range_m[both] - b.range_m[both])) < 1 * MM


def test_packets_closed_form_plane_with_axis_aligned_and_tiny_components():
    """A horizontal plane 3 km below the rays: range = 3000 / cos(off-nadir) for every ray,
    whatever its direction's zero / tiny components and its packet neighbours' octants."""
    n = 4096
    v = np.array([[-1e4, -1e4, 0.0], [1e4, -1e4, 0.0], [1e4, 1e4, 0.0], [-1e4, 1e4, 0.0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    origin = np.array([1000.0, -2000.0, -R_MOON])
    rng = np.random.default_rng(5)
    comp = rng.choice(np.array([0.0, -0.0, 1e-19, -1e-19, 1e-8, -1e-8, 0.2, -0.2, 0.05, -0.05]), (n, 2))
    d = np.column_stack([comp, -np.ones(n)])
    o = origin + np.column_stack([rng.uniform(-3e3, 3e3, (n, 2)), np.full(n, 3000.0)])
    hits = make_caster(v, f, origin).cast(o, d)
    assert hits.hit.all()
    cos_g = 1.0 / np.linalg.norm(d, axis=1)
    np.testing.assert_allclose(hits.range_m, 3000.0 / cos_g, atol=1 * MM, rtol=0)
    np.testing.assert_allclose(hits.normal_body, np.tile([0.0, 0.0, 1.0], (n, 1)), atol=1e-12)


def test_packets_can_be_switched_off(monkeypatch):
    v, f, origin, width = _terrain(64)
    o, d = _adversarial_rays(width * 1.0, origin, n=5000)
    on = make_caster(v, f, origin)
    monkeypatch.setenv("SIM_EMBREE_PACKETS", "0")
    off = make_caster(v, f, origin)
    assert on.packets and not off.packets
    a, b = on.cast(o, d), off.cast(o, d)
    assert np.array_equal(a.hit, b.hit) and np.mean(a.prim_id == b.prim_id) > 0.999


def _cast_in_child(queue, v, f, origin, o, d):
    c = make_caster(v, f, origin, n_threads=2)
    queue.put(c.cast(o, d).range_m)


@pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="no fork start method")
def test_thread_pool_survives_fork():
    v, f, origin, width = _terrain(96)
    o, d = _adversarial_rays(width, origin, n=40_000)
    parent = make_caster(v, f, origin, n_threads=2).cast(o, d).range_m  # the parent's pool exists now
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_cast_in_child, args=(q, v, f, origin, o, d))
    p.start()
    child = q.get(timeout=120)  # a child reusing the parent's dead pool threads would hang here
    p.join(30)
    assert p.exitcode == 0
    np.testing.assert_array_equal(child, parent)


def test_concurrent_callers_share_the_pool():
    v, f, origin, width = _terrain(96)
    o, d = _adversarial_rays(width, origin, n=40_000)
    c = make_caster(v, f, origin, n_threads=2)
    ref = c.cast(o, d)
    out = [None] * 4

    def work(j):
        out[j] = c.cast(o, d)

    ts = [threading.Thread(target=work, args=(j,)) for j in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(120)
    for h in out:
        for name in FIELDS:
            assert np.array_equal(getattr(h, name), getattr(ref, name), equal_nan=True), name


def _dem_mesh(n=256, seed=5):
    """A rough DEM (south polar stereographic, 20 m) meshed as the simulator meshes terrain."""
    from affine import Affine

    from sim.terrain.dem import Dem, polar_stereographic_crs
    from sim.terrain.mesh import mesh_dem

    crs = polar_stereographic_crs(center_lat_deg=-85.0, center_lon_deg=45.0, radius_m=R_MOON)
    y0 = 2 * R_MOON * np.tan(np.radians(2.5)) + n * 10.0
    h = gaussian_filter(np.random.default_rng(seed).standard_normal((n, n)), 2.0)
    elev = ((h - h.min()) / np.ptp(h) * 800.0).astype(np.float32)
    elev[40:60, 100:130] = np.nan  # a no-data hole
    dem = Dem(elevation_m=elev, transform=Affine(20.0, 0, -n * 10.0, 0, -20.0, y0), crs_wkt=crs.to_wkt(),
              radius_m=R_MOON)
    return dem, mesh_dem(dem)


def test_bvh_build_quality_changes_no_hit_on_a_dem_mesh():
    """raycast.bvh_quality / build_quality is a speed setting: low, medium and high BVHs of a DEM
    mesh give the same hits bit for bit (the float64 walk picks the triangle the float64 ray
    crosses whichever triangle Embree reports), rays aimed at shared edges included. The one
    exception: a ray aimed exactly at a vertex may get another triangle of that vertex, with the
    same hit point and a range within 1e-11 m (rounding decides which facet claims it)."""
    dem, mesh = _dem_mesh()
    rows, cols = dem.shape
    rng = np.random.default_rng(8)
    n = 40_000
    # random points, points on grid edges (half-integer column) and grid vertices (integer pixel)
    r = np.concatenate([rng.uniform(5, rows - 6, n // 2), rng.integers(5, rows - 6, n // 2).astype(float)])
    on_vertex = np.r_[np.zeros(n // 2, bool), rng.random(n // 2) < 0.5]
    c = np.concatenate([rng.uniform(5, cols - 6, n // 2), rng.integers(5, cols - 6, n // 2) + np.where(on_vertex[n // 2:], 0.0, 0.5)])
    target = dem.body_from_pixel(r, c, dem.elevation_at_map(*dem.map_from_pixel(r, c)))
    up = target / np.linalg.norm(target, axis=1, keepdims=True)
    o = target + 5000.0 * (up + rng.normal(0, 0.05, (n, 3)))
    ok = np.all(np.isfinite(o), axis=1)
    o, d, on_vertex = o[ok], (target - o)[ok], on_vertex[ok]
    hits = {}
    for q in ("low", "medium", "high"):
        caster = make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backend="embree", n_threads=2,
                             backface_miss=True, refine=mesh.refinement(), build_quality=q)
        assert caster.packets and caster.build_quality == q
        hits[q] = caster.cast(o, d, max_range_m=20000.0)
    ref = hits["medium"]
    assert ref.hit.mean() > 0.9
    for q in ("low", "high"):
        h = hits[q]
        for f in FIELDS:  # every ray not aimed at a vertex: bit for bit
            assert np.array_equal(getattr(h, f)[~on_vertex], getattr(ref, f)[~on_vertex],
                                  equal_nan=f not in ("hit", "prim_id")), (q, f)
        assert np.array_equal(h.hit, ref.hit) and np.array_equal(h.point_body_m, ref.point_body_m, equal_nan=True)
        assert np.nanmax(np.abs(h.range_m - ref.range_m)) < 1e-11
        other = np.flatnonzero(h.prim_id != ref.prim_id)
        assert other.size < 0.01 * on_vertex.sum()
        assert all(set(mesh.faces[h.prim_id[i]]) & set(mesh.faces[ref.prim_id[i]]) for i in other)
    with pytest.raises(ValueError, match="build_quality must be one of"):
        make_caster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, backend="embree", build_quality="best")
