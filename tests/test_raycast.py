"""Tests for sim.raycast: closed-form ranges on analytic scenes placed ~1.7e6 m from the body
centre (flat and tilted planes, a sphere patch), misses and range limits, argument checks,
thread/chunk invariance, and cross-backend agreement (plus a brute-force reference) on a
synthetic rough terrain and on the real ULCN2005 south-pole DEM."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim.geometry import body_from_latlon, body_from_ned, normalize
from sim.raycast import BACKENDS, RayHits, make_caster

R_MOON = 1737400.0
MM = 1e-3

each_backend = pytest.mark.parametrize("backend", BACKENDS)


# ---------------------------------------------------------------------------------- scenes
def _site(lat_deg=-68.0, lon_deg=40.0):
    """A body-frame point on the sphere and its (north, east, up) unit vectors."""
    p = body_from_latlon(np.deg2rad(lat_deg), np.deg2rad(lon_deg), 0.0, R_MOON)
    ned = body_from_ned(p)
    return p, ned[:, 0], ned[:, 1], -ned[:, 2]


def _plane_scene(tilt_deg, *, half_m=1000.0):
    """Square (two triangles) of half-size half_m whose normal is tilted by tilt_deg from up.

    Returns (vertices_local, faces, origin_body_m, point_on_plane_body_m, normal, a, b) with
    a, b orthonormal in-plane axes and a x b = normal.
    """
    origin, north, east, up = _site()
    t = np.deg2rad(tilt_deg)
    n = np.cos(t) * up + np.sin(t) * east
    a = np.cos(t) * east - np.sin(t) * up
    b = np.cross(n, a)
    assert np.allclose(np.cross(a, b), n)
    q = origin + np.array([30.0, -20.0, 10.0])  # plane does not pass through the origin
    corners = np.array([q - half_m * a - half_m * b, q + half_m * a - half_m * b,
                        q + half_m * a + half_m * b, q - half_m * a + half_m * b])
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    return (corners - origin).astype(np.float32), faces, origin, q, n, a, b, up


def _rays_to_targets(targets, up, rng, *, max_off_nadir_deg, r_lo=2000.0, r_hi=25000.0,
                     plane_normal=None, max_incidence_deg=70.0):
    """Rays arriving at known target points from above: returns origins, dirs, true range."""
    n = targets.shape[0]
    helper = normalize(np.cross(up, [0.3, 0.5, 0.8]))
    other = np.cross(up, helper)
    dirs = np.empty((n, 3))
    k = 0
    while k < n:
        m = 4 * (n - k)
        off = np.deg2rad(max_off_nadir_deg) * np.sqrt(rng.random(m))
        az = 2 * np.pi * rng.random(m)
        d = -(np.cos(off)[:, None] * up
              + np.sin(off)[:, None] * (np.cos(az)[:, None] * helper + np.sin(az)[:, None] * other))
        if plane_normal is not None:
            d = d[-d @ plane_normal > np.cos(np.deg2rad(max_incidence_deg))]
        take = d[: n - k]
        dirs[k : k + take.shape[0]] = take
        k += take.shape[0]
    rng_m = r_lo + (r_hi - r_lo) * rng.random(n)
    return targets - rng_m[:, None] * dirs, dirs, rng_m


def grid_mesh(heights_m, spacing_m):
    """Two triangles per pixel quad between pixel centres; triangles touching NaN skipped.

    x = column * spacing, y = row * spacing, z = height; counter-clockwise seen from +z.
    Unused vertices are dropped. Returns (vertices (nv, 3) float32, faces (nf, 3) int32).
    """
    h = np.asarray(heights_m, dtype=np.float64)
    ny, nx = h.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    z = h.ravel()
    faces = faces[np.all(np.isfinite(z[faces]), axis=1)]
    used = np.unique(faces)
    remap = np.full(ny * nx, -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    row, col = np.divmod(used, nx)
    verts = np.stack([col * spacing_m, row * spacing_m, z[used]], axis=1)
    return verts.astype(np.float32), remap[faces].astype(np.int32)


def _lidar_rays(*, n, x0, x1, y_c, alt_m, swath_deg, slant_deg, period, origin):
    """A sweeping track in the local frame (z up): origins at altitude, time ordered."""
    k = np.arange(n)
    x = x0 + (x1 - x0) * k / n
    scan = np.deg2rad(swath_deg) * np.sin(2 * np.pi * k / period)
    slant = np.deg2rad(slant_deg)
    d = np.stack([np.sin(slant) * np.ones(n), np.sin(scan), -np.cos(slant) * np.cos(scan)], 1)
    o = np.stack([x, np.full(n, y_c), np.full(n, alt_m)], 1) + origin
    return o, normalize(d)


def _brute_force(o_l, d, tri):
    """Möller-Trumbore first hit of each ray against every triangle (float64 reference)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    best = np.full(o_l.shape[0], np.inf)
    for i in range(o_l.shape[0]):
        p = np.cross(d[i], e2)
        det = np.einsum("ij,ij->i", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = o_l[i] - v0
            u = np.einsum("ij,ij->i", s, p) / det
            q = np.cross(s, e1)
            v = q @ d[i] / det
            t = np.einsum("ij,ij->i", e2, q) / det
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if np.any(ok):
            best[i] = t[ok].min()
    return best


def _rough_terrain(seed=7, n=256, spacing_m=20.0, relief_m=1000.0):
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal((n, n)), 6.0)
    h = (h - h.min()) / np.ptp(h) * relief_m
    yy, xx = np.mgrid[0:n, 0:n]
    for cy, cx, r in [(60, 80, 9), (180, 150, 14), (128, 40, 6)]:  # holes (no data)
        h[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = np.nan
    return h, spacing_m


# ----------------------------------------------------------------------------- analytics
@each_backend
@pytest.mark.parametrize("tilt_deg", [0.0, 30.0, 60.0])
def test_plane_ranges_points_normals(backend, tilt_deg):
    v, f, origin, q, n, a, b, up = _plane_scene(tilt_deg)
    rng = np.random.default_rng(11)
    m = 3000
    st = rng.uniform(-900.0, 900.0, (m, 2))
    targets = q + st[:, :1] * a + st[:, 1:] * b
    o, d, r_true = _rays_to_targets(targets, up, rng, max_off_nadir_deg=40.0, plane_normal=n)
    caster = make_caster(v, f, origin, backend=backend)
    hits = caster.cast(o, d)
    assert isinstance(hits, RayHits) and len(hits) == m
    assert hits.hit.all()
    # closed form, written independently: t = n.(q - o) / n.d
    t_closed = ((q - o) @ n) / (d @ n)
    assert np.allclose(t_closed, r_true, atol=1e-6, rtol=0)
    assert np.max(np.abs(hits.range_m - t_closed)) < 1 * MM
    assert np.max(np.abs((hits.point_body_m - q) @ n)) < 1 * MM
    assert np.max(np.linalg.norm(hits.point_body_m - targets, axis=1)) < 3 * MM
    assert np.max(np.linalg.norm(hits.normal_body - n, axis=1)) < 1e-6
    assert np.all(np.sum(hits.normal_body * d, axis=1) < 0)
    assert set(np.unique(hits.prim_id)) <= {0, 1}
    # the prim id is the triangle containing the target: triangle 0 has s >= t (below diagonal)
    inside0 = st[:, 0] - st[:, 1] > 1.0
    inside1 = st[:, 1] - st[:, 0] > 1.0
    assert np.all(hits.prim_id[inside0] == 0) and np.all(hits.prim_id[inside1] == 1)


@each_backend
def test_plane_from_below_normal_faces_ray(backend):
    v, f, origin, q, n, a, b, up = _plane_scene(30.0)
    rng = np.random.default_rng(3)
    st = rng.uniform(-800.0, 800.0, (200, 2))
    targets = q + st[:, :1] * a + st[:, 1:] * b
    d = np.broadcast_to(n, targets.shape).copy()  # travelling along +n: hits the back side
    o = targets - 500.0 * d
    hits = make_caster(v, f, origin, backend=backend).cast(o, d)
    assert hits.hit.all()
    assert np.max(np.abs(hits.range_m - 500.0)) < 1 * MM
    assert np.max(np.linalg.norm(hits.normal_body + n, axis=1)) < 1e-6


@each_backend
def test_sphere_patch_against_exact_sphere(backend):
    lat0, lon0, half_m, step_m = np.deg2rad(-45.0), np.deg2rad(30.0), 2000.0, 25.0
    nlat = int(2 * half_m / step_m) + 1
    lat = lat0 + np.linspace(-half_m, half_m, nlat) / R_MOON
    dlon = step_m / (R_MOON * np.cos(lat0))
    lon = lon0 + (np.arange(nlat) - nlat // 2) * dlon
    lon_g, lat_g = np.meshgrid(lon, lat)
    pts = body_from_latlon(lat_g, lon_g, 0.0, R_MOON).reshape(-1, 3)
    assert np.allclose(np.linalg.norm(pts, axis=1), R_MOON, rtol=0, atol=1e-6)
    _, faces = grid_mesh(np.zeros(lat_g.shape), 1.0)  # same connectivity as the grid
    # grid_mesh is CCW seen from +z with x = lon, y = lat: east x north = up -> outward.
    origin = body_from_latlon(lat0, lon0, 0.0, R_MOON)
    tri = pts[faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    sagitta_m = edges.max() ** 2 / (8 * R_MOON)
    assert sagitta_m < 0.1 * MM  # facet-to-sphere chord error is negligible vs 1 mm
    v = (pts - origin).astype(np.float32)
    caster = make_caster(v, faces, origin, backend=backend)

    rng = np.random.default_rng(5)
    m = 3000
    tl = lat0 + rng.uniform(-0.75, 0.75, m) * half_m / R_MOON
    tn = lon0 + rng.uniform(-0.75, 0.75, m) * half_m / (R_MOON * np.cos(lat0))
    targets = body_from_latlon(tl, tn, 0.0, R_MOON)
    up_t = normalize(targets)
    o, d, r_true = np.empty((m, 3)), np.empty((m, 3)), np.empty(m)
    for i in range(0, m, 500):  # cone of directions about the local up of each group
        s = slice(i, i + 500)
        o[s], d[s], r_true[s] = _rays_to_targets(targets[s], up_t[i], rng,
                                                 max_off_nadir_deg=15.0, r_lo=14000.0,
                                                 r_hi=16000.0)
    # closed-form ray-sphere near root, stable form t = c / (-b + sqrt(b^2 - c))
    b_ = np.sum(o * d, axis=1)
    ro = np.linalg.norm(o, axis=1)
    c_ = (ro - R_MOON) * (ro + R_MOON)
    t_exact = c_ / (-b_ + np.sqrt(b_ * b_ - c_))
    assert np.allclose(t_exact, r_true, atol=1e-6, rtol=0)  # targets are on the sphere
    hits = caster.cast(o, d)
    assert hits.hit.all()
    err = hits.range_m - t_exact
    assert np.max(np.abs(err)) < 1 * MM
    radial = normalize(hits.point_body_m)
    assert np.max(np.linalg.norm(hits.normal_body - radial, axis=1)) < 3e-5
    assert np.max(np.abs(np.linalg.norm(hits.point_body_m, axis=1) - R_MOON)) < 1 * MM


# ---------------------------------------------------------------------------- misses/limits
def _assert_miss(hits, sel):
    assert not hits.hit[sel].any()
    assert np.all(np.isnan(hits.range_m[sel]))
    assert np.all(np.isnan(hits.point_body_m[sel])) and np.all(np.isnan(hits.normal_body[sel]))
    assert np.all(hits.prim_id[sel] == -1)


@each_backend
def test_misses_and_range_limits(backend):
    v, f, origin, q, n, a, b, up = _plane_scene(0.0)
    caster = make_caster(v, f, origin, backend=backend)
    down = -up
    on = q + 100.0 * a
    off = q + 1500.0 * a  # outside the 1000 m half-size square
    o = np.array([on + 5000 * up, on + 5000 * up, off + 5000 * up, on + 5000 * up,
                  on + 5000 * up, on + 5000 * up, on + 1e6 * a + 5000 * up])
    d = np.array([up, down, down, down, down, down, down])
    max_r = np.array([np.inf, np.inf, np.inf, 4999.0, 5001.0, np.inf, np.inf])
    min_r = np.array([0.0, 0.0, 0.0, 0.0, 4990.0, 5000.5, 0.0])
    hits = caster.cast(o, d, max_range_m=max_r, min_range_m=min_r)
    _assert_miss(hits, [0, 2, 3, 5, 6])  # away, off mesh, beyond max, behind min, off box
    assert hits.hit[[1, 4]].all()
    assert np.allclose(hits.range_m[[1, 4]], 5000.0, atol=1 * MM, rtol=0)
    # scalar limits
    assert not caster.cast(o[[1]], d[[1]], max_range_m=4999.9).hit[0]
    assert caster.cast(o[[1]], d[[1]], min_range_m=4999.9).hit[0]
    # empty batch
    empty = caster.cast(np.empty((0, 3)), np.empty((0, 3)))
    assert len(empty) == 0 and empty.point_body_m.shape == (0, 3)


@each_backend
def test_unnormalised_directions(backend):
    v, f, origin, q, n, a, b, up = _plane_scene(0.0)
    o = np.array([q + 7000 * up])
    hits = make_caster(v, f, origin, backend=backend).cast(o, np.array([-3.0 * up]))
    assert abs(hits.range_m[0] - 7000.0) < 1 * MM


@each_backend
def test_argument_errors(backend):
    v, f, origin, *_ = _plane_scene(0.0)
    with pytest.raises(ValueError, match="backend"):
        make_caster(v, f, origin, backend="optix")
    with pytest.raises(ValueError, match="faces"):
        make_caster(v, f + 10, origin, backend=backend)
    with pytest.raises(ValueError, match="vertices_local"):
        make_caster(v[:, :2], f, origin, backend=backend)
    with pytest.raises(ValueError, match="origin_body_m"):
        make_caster(v, f, origin[:2], backend=backend)
    with pytest.raises(ValueError, match="n_threads"):
        make_caster(v, f, origin, backend=backend, n_threads=0)
    c = make_caster(v, f, origin, backend=backend)
    o, d = np.zeros((2, 3)), np.ones((2, 3))
    with pytest.raises(ValueError, match="dirs_body"):
        c.cast(o, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="dirs_body"):
        c.cast(o, np.ones((3, 3)))
    with pytest.raises(ValueError, match="min_range_m"):
        c.cast(o, d, min_range_m=-1.0)
    with pytest.raises(ValueError, match="max_range_m"):
        c.cast(o, d, max_range_m=np.ones(3))
    with pytest.raises(ValueError, match="max_range_m"):
        c.cast(o, d, max_range_m=np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="min_range_m"):
        c.cast(o, d, min_range_m=np.nan)
    bad = o.copy()
    bad[1, 2] = np.inf
    with pytest.raises(ValueError, match="finite"):
        c.cast(bad, d)
    with pytest.raises(ValueError, match="finite"):
        c.cast(o, np.where(bad == np.inf, np.nan, d))


@each_backend
def test_broadcast_and_strided_inputs_equal_plain_arrays(backend):
    """Views (a broadcast origin, a column-sliced array) give the same hits as C arrays."""
    v, f, origin, q, n, a, b, up = _plane_scene(0.0)
    c = make_caster(v, f, origin, backend=backend)
    k = np.linspace(-500.0, 500.0, 7)
    d = -up + 0.3 * (k[:, None] / 500.0) * a
    pos = q + 3000.0 * up
    view = c.cast(np.broadcast_to(pos, d.shape), d)
    plain = c.cast(np.repeat(pos[None], len(d), axis=0), np.ascontiguousarray(d))
    strided = c.cast(np.repeat(pos[None], 2 * len(d), axis=0)[::2], np.repeat(d, 2, axis=0)[::2])
    for h in (view, strided):
        assert h.hit.all()
        np.testing.assert_array_equal(h.range_m, plain.range_m)
        np.testing.assert_array_equal(h.prim_id, plain.prim_id)
    # the closed form: a ray tilted by angle g from the normal meets the plane at 3000 / cos g
    cos_g = -(d @ up) / np.linalg.norm(d, axis=1)
    np.testing.assert_allclose(plain.range_m, 3000.0 / cos_g, atol=1 * MM, rtol=0)


@each_backend
def test_threads_and_chunks_do_not_change_results(backend):
    h, dx = _rough_terrain()
    v, f = grid_mesh(h, dx)
    origin = np.array([0.0, 0.0, R_MOON])
    o, d = _lidar_rays(n=40000, x0=-2000.0, x1=2000.0, y_c=2550.0, alt_m=15000.0,
                       swath_deg=8.0, slant_deg=10.0, period=500, origin=origin)
    ref = make_caster(v, f, origin, backend=backend, n_threads=1).cast(o, d)
    other = make_caster(v, f, origin, backend=backend, n_threads=2, chunk_rays=7000).cast(o, d)
    assert ref.hit.sum() > 30000
    for name in ("hit", "range_m", "point_body_m", "normal_body", "prim_id"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(other, name))


# ---------------------------------------------------------------------------- cross-backend
def _compare_backends(v, f, origin, o, d, *, label):
    """Cast with every backend; assert agreement with the first. Returns the hits."""
    res = {be: make_caster(v, f, origin, backend=be).cast(o, d) for be in BACKENDS}
    ref = res[BACKENDS[0]]
    for be in BACKENDS[1:]:
        h = res[be]
        differ = np.flatnonzero(h.hit != ref.hit)
        # A differing ray is acceptable only if it grazes an edge of the triangle it hit.
        for i in differ:
            hit_by = ref if ref.hit[i] else h
            tri = v[f[hit_by.prim_id[i]]].astype(np.float64) + origin
            bary = np.linalg.lstsq((tri[1:] - tri[0]).T, hit_by.point_body_m[i] - tri[0],
                                   rcond=None)[0]
            w = np.array([1 - bary.sum(), *bary])
            assert w.min() < 1e-6, f"{label}: ray {i} hit/miss differs away from an edge"
        if differ.size:
            print(f"{label}: {differ.size} edge-grazing rays differ in hit/miss")
        assert differ.size <= 1e-3 * len(o)
        both = ref.hit & h.hit
        dr = np.abs(ref.range_m[both] - h.range_m[both])
        assert dr.max() < 1e-2, f"{label}: max range difference {dr.max()} m"
        assert np.percentile(dr, 99) < 0.1 * MM
        same = ref.prim_id[both] == h.prim_id[both]
        assert same.mean() > 0.99
        if not same.all():  # neighbouring facets across an edge: planes meet there
            assert dr[~same].max() < 1 * MM
        print(f"{label}: {both.sum()} rays hit by both, {np.sum(~same)} on different facets, "
              f"max |dr| {dr.max():.2e} m")
    return ref


def test_cross_backend_rough_terrain():
    h, dx = _rough_terrain()
    v, f = grid_mesh(h, dx)
    origin = body_from_latlon(np.deg2rad(-87.0), np.deg2rad(20.0), 0.0, R_MOON)
    # Local axes are body axes; the test terrain's "up" is local +z regardless.
    o, d = _lidar_rays(n=20000, x0=-4500.0, x1=1500.0, y_c=2550.0, alt_m=15000.0,
                       swath_deg=12.0, slant_deg=15.0, period=400, origin=origin)
    hits = _compare_backends(v, f, origin, o, d, label="rough terrain")
    assert 0.3 < hits.hit.mean() < 0.95  # holes, edges and terrain all exercised
    # independent float64 brute-force reference on a subset (first hit incl. occlusion)
    sub = np.arange(0, len(o), 400)
    t_bf = _brute_force(o[sub] - origin, d[sub], v[f].astype(np.float64))
    assert np.array_equal(np.isfinite(t_bf), hits.hit[sub])
    ok = np.isfinite(t_bf)
    assert np.max(np.abs(t_bf[ok] - hits.range_m[sub][ok])) < 1 * MM


def test_cross_backend_ulcn2005(ulcn):
    import rasterio

    with rasterio.open(ulcn) as ds:
        dn = ds.read(1).astype(np.float64)
        nodata = ds.nodata
        scale, offset = ds.scales[0], ds.offsets[0]
        pixel_m = ds.res[0]
    h = dn * scale + offset - R_MOON
    h[dn == nodata] = np.nan
    assert 1000.0 < pixel_m < 3000.0 and 3000.0 < np.nanmax(h) - np.nanmin(h) < 20000.0
    v, f = grid_mesh(h, pixel_m)
    origin = np.array([0.0, 0.0, -R_MOON])
    width = pixel_m * (h.shape[1] - 1)
    o1, d1 = _lidar_rays(n=15000, x0=-0.05 * width, x1=1.05 * width, y_c=0.5 * width,
                         alt_m=20000.0, swath_deg=20.0, slant_deg=10.0, period=300,
                         origin=origin)
    o2, d2 = _lidar_rays(n=5000, x0=0.2 * width, x1=0.8 * width, y_c=0.3 * width,
                         alt_m=15000.0, swath_deg=5.0, slant_deg=70.0, period=100,
                         origin=origin)  # grazing, long slant ranges, occlusions
    hits = _compare_backends(v, f, origin, np.concatenate([o1, o2]), np.concatenate([d1, d2]),
                             label="ULCN2005")
    assert 0.5 < hits.hit.mean() < 1.0


OPEN3D_EXIT_SCRIPT = """
import gc, sys
import numpy as np
from sim.raycast import make_caster
v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
c = make_caster(v, np.array([[0, 1, 2]]), np.zeros(3), backend="open3d")
org, d = np.array([[0.2, 0.2, 1.0]] * 5, np.float32), np.array([[0, 0, -1.0]] * 5, np.float32)
t, prim = c._cast_f32(org, d, np.full(5, 10.0, np.float32))
assert t.flags.owndata and prim.flags.owndata and np.all(prim == 0)

class Holder:
    pass

h = Holder()
h.me, h.t, h.hits = h, t, c.cast(org.astype(float), d.astype(float))
del h, t, prim
gc.freeze()  # as sim's console_main does: the cycle is never collected
sys.exit(0)
"""


def test_open3d_outputs_own_their_memory_so_a_kept_result_does_not_fail_the_exit():
    """open3d ends a process with exit code 1 when a tensor it allocated is still alive at exit
    (its leak check); our open3d casts copy their outputs, so a result still referenced at exit
    (here from a frozen cycle, as sim's CLI leaves garbage) does not turn a successful run into
    exit 1 (seen once in CI from `sim compile`)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", OPEN3D_EXIT_SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Memory Statistics" not in r.stdout + r.stderr
