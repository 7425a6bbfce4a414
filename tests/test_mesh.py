"""Meshing: body-fixed geometry, curvature, float32 local origin, holes, orientation."""

from __future__ import annotations

import numpy as np
import pytest
from affine import Affine

from sim.terrain.mesh import mesh_dem
from sim.terrain.dem import Dem, TerrainError, polar_stereographic_crs, read_dem

R = 1737400.0


def _flat_dem(rows=64, cols=80, p=100.0, h=0.0):
    crs = polar_stereographic_crs(center_lat_deg=-85.0, center_lon_deg=45.0, radius_m=R)
    y0 = 2 * R * np.tan(np.radians(2.5)) + rows * p / 2  # centred on lat -85 along +y
    elev = np.full((rows, cols), h, np.float32)
    return Dem(elevation_m=elev, transform=Affine(p, 0, -cols * p / 2, 0, -p, y0), crs_wkt=crs.to_wkt(), radius_m=R)


def test_flat_dem_vertices_lie_on_the_sphere_with_curvature():
    dem = _flat_dem(h=0.0)
    m = mesh_dem(dem)
    assert m.vertices_local.dtype == np.float32 and m.faces.dtype == np.int32
    v = m.vertices_body_m()
    # float32 local coordinates over a ~8 km tile quantise to < 1 mm
    assert np.abs(np.linalg.norm(v, axis=1) - R).max() < 2e-3
    assert np.abs(m.vertices_local).max() < 1e4
    # curvature: a zero-height map is not planar; sagitta over the 8 km diagonal ~ d^2 / (8 R)
    c = v.mean(axis=0)
    n = c / np.linalg.norm(c)
    dist = (v - c) @ n
    d = np.ptp(v @ np.cross(n, [0, 0, 1]) / np.linalg.norm(np.cross(n, [0, 0, 1])))
    assert np.ptp(dist) > 0.5 * d**2 / (8 * R)
    assert m.n_faces == 2 * 63 * 79


def test_normals_point_outwards_and_heights_are_kept():
    dem = _flat_dem()
    rng = np.random.default_rng(1)
    dem = Dem(elevation_m=rng.normal(0, 20, dem.shape).astype(np.float32), transform=dem.transform,
              crs_wkt=dem.crs_wkt, radius_m=R)
    m = mesh_dem(dem)
    v = m.vertices_body_m()
    tri = v[m.faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", nrm, tri.mean(axis=1)) > 0)
    h = np.linalg.norm(v, axis=1) - R
    assert np.allclose(np.sort(h), np.sort(dem.elevation_m.ravel().astype(float)), atol=2e-3)


def test_nodata_leaves_holes():
    dem = _flat_dem(rows=10, cols=10)
    e = dem.elevation_m.copy()
    e[4, 4] = np.nan
    m = mesh_dem(Dem(elevation_m=e, transform=dem.transform, crs_wkt=dem.crs_wkt, radius_m=R))
    # an interior no-data vertex removes the 6 triangles that share it
    assert m.n_faces == 2 * 9 * 9 - 6
    assert m.vertices_local.shape[0] == 99
    allnan = Dem(elevation_m=np.full((5, 5), np.nan, np.float32), transform=dem.transform, crs_wkt=dem.crs_wkt,
                 radius_m=R)
    with pytest.raises(TerrainError, match="no triangle"):
        mesh_dem(allnan)


def test_real_ulcn_cube_meshes_with_nodata_holes(ulcn):
    dem = read_dem(ulcn, radius_m=R)
    m = mesh_dem(dem)
    v = m.vertices_body_m()
    h = np.linalg.norm(v, axis=1) - R
    assert np.nanmin(dem.elevation_m) - 0.05 <= h.min() and h.max() <= np.nanmax(dem.elevation_m) + 0.05
    lat = np.degrees(np.arcsin(v[:, 2] / np.linalg.norm(v, axis=1)))
    assert lat.max() < -74.0 and lat.min() < -89.9
    tm = m.to_trimesh()
    assert len(tm.faces) == m.n_faces


# ------------------------------------------------------- refinement independent of float32
def _edge_rays(m, dem, n, rng, *, jitter_m):
    """Rays from ~5 km up aimed at points on (or within ``jitter_m`` of) interior edges.

    Returns origins, directions and a mask of the rays aimed exactly at a vertex.
    """
    rows, cols = dem.shape
    ok = np.isfinite(dem.elevation_m)
    # quads whose 3 x 3 neighbourhood of pixels is valid and inside the grid: their edges are
    # shared by two faces (the DEM's outer border and hole rims are not)
    good = np.zeros((rows, cols), bool)
    good[1:-2, 1:-2] = True
    for dr in (-1, 0, 1, 2):
        for dc in (-1, 0, 1, 2):
            good[1:-2, 1:-2] &= ok[1 + dr:rows - 2 + dr, 1 + dc:cols - 2 + dc]
    r, c = np.divmod(m.face_pixel, cols)
    faces = np.flatnonzero(good[r, c])
    v = m.vertices_m + m.refine_origin_body_m
    f = m.faces[rng.choice(faces, n)]
    k = rng.integers(0, 3, n)
    a, b = v[f[np.arange(n), k]], v[f[np.arange(n), (k + 1) % 3]]
    u = rng.uniform(0.0, 1.0, n)
    at_vertex = np.arange(n) < n // 8
    u[at_vertex] = 0.0
    exact = np.arange(n) < n // 4  # exactly on edges (and vertices), the rest jittered
    # jittered by log-uniform distances jitter_m[0] .. jitter_m[1], across the float32 error scale
    scale = np.exp(rng.uniform(np.log(jitter_m[0]), np.log(jitter_m[1]), n))[:, None]
    target = a + u[:, None] * (b - a) + np.where(exact[:, None], 0.0, rng.normal(0.0, 1.0, (n, 3)) * scale)
    up = target / np.linalg.norm(target, axis=1, keepdims=True)
    o = target + 5000.0 * up + rng.normal(0.0, 800.0, (n, 3))
    return o, target - o, at_vertex


@pytest.mark.parametrize("backend", ["embree", "open3d"])
@pytest.mark.parametrize("holes", [False, True])
def test_refined_hits_do_not_depend_on_the_float32_frame(backend, holes):
    """Two meshes of one DEM whose float32 vertices are rounded about different origins (as
    tiles are) give the same float64 ranges, points and normals bit for bit, even for rays
    aimed exactly at (or 1e-6 - 0.3 m from) shared edges, where the float32 facets of the two
    meshes disagree on which triangle is hit (and the walk's float32 shortcut must not skip it). Rays through a vertex (to float64 rounding)
    agree to 1e-9 m (the edge-sign tests are not exact there)."""
    from sim.raycast import make_caster
    from sim.terrain.synthetic_map import synthetic_dem
    from sim.scene import SyntheticDem

    dem = synthetic_dem(SyntheticDem(pixel_size_m=20.0, size_px=(90, 80), center_lat_deg=-85.0,
                                     center_lon_deg=45.0), seed=4)
    if holes:
        e = dem.elevation_m.copy()
        e[30:40, 20:50] = np.nan
        dem = Dem(elevation_m=e, transform=dem.transform, crs_wkt=dem.crs_wkt, radius_m=dem.radius_m)
    ma = mesh_dem(dem)
    mb = mesh_dem(dem, origin_body_m=ma.origin_body_m + [3517.0, -2291.0, 1235.0],
                  refine_origin_body_m=ma.origin_body_m)
    assert np.array_equal(ma.vertices_m, mb.vertices_m) and not np.array_equal(
        ma.vertices_local.astype(float) + ma.origin_body_m, mb.vertices_local.astype(float) + mb.origin_body_m)
    rng = np.random.default_rng(7)
    o, d, at_vertex = _edge_rays(ma, dem, 20000, rng, jitter_m=(1e-6, 0.3))
    cast = {}
    for name, m in (("a", ma), ("b", mb)):
        c = make_caster(m.vertices_local, m.faces, m.origin_body_m, backend=backend, refine=m.refinement())
        cast[name] = c.cast(o, d)
    a, b = cast["a"], cast["b"]
    assert a.hit.all() and b.hit.all()
    # the float32 facets alone pick different triangles for some of these rays
    assert np.count_nonzero(a.prim_id != b.prim_id) == np.count_nonzero((a.prim_id != b.prim_id) & at_vertex)
    e = ~at_vertex
    assert np.array_equal(a.range_m[e], b.range_m[e])
    assert np.array_equal(a.point_body_m[e], b.point_body_m[e])
    assert np.array_equal(a.normal_body[e], b.normal_body[e])
    assert np.abs(a.range_m - b.range_m).max() < 1e-9
    # the refined hit lies on the float64 surface: on the plane of the reported triangle and
    # inside it (barycentric coordinates >= -1e-9)
    v = ma.vertices_m + ma.refine_origin_body_m
    tri = v[ma.faces[a.prim_id]]
    w = a.point_body_m - tri[:, 0]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    w1, w2 = (w * e1).sum(1), (w * e2).sum(1)
    det = d11 * d22 - d12 ** 2
    s, t = (d22 * w1 - d12 * w2) / det, (d11 * w2 - d12 * w1) / det
    assert min(s.min(), t.min(), (1 - s - t).min()) > -1e-9


@pytest.mark.parametrize("holes", [False, True])
def test_blocked_threaded_mesh_equals_the_one_pass_grid(holes):
    """A grid of many position blocks (computed on the mesh thread pool) has, bit for bit, the
    vertices of one pass over every pixel (dem.body_from_pixel), relative to the float32 and
    the float64 origins, and the faces of the quad rule (a, c', b), (b, c', d) in order."""
    from sim.terrain import mesh as mesh_mod

    rows, cols = 700, 800  # 560 k vertices: 5 blocks
    assert rows * cols > 4 * mesh_mod._POSITION_BLOCK
    dem = _flat_dem(rows=rows, cols=cols, p=20.0)
    rng = np.random.default_rng(4)
    elev = (rng.standard_normal((rows, cols)) * 30.0).astype(np.float32)
    if holes:
        elev[100:130, 200:260] = np.nan
    dem = Dem(elevation_m=elev, transform=dem.transform, crs_wkt=dem.crs_wkt, radius_m=R)
    origin = np.array([1000.0, -2000.0, 1.7e6])
    ref = origin + [0.5, 0.25, -3.0]
    m = mesh_dem(dem, origin_body_m=origin, refine_origin_body_m=ref)
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    h = np.where(np.isfinite(elev), elev, 0.0).astype(np.float64).ravel()
    pos = dem.body_from_map(*dem.map_from_pixel(r.ravel(), c.ravel()), h)
    a = (np.arange(rows - 1)[:, None] * cols + np.arange(cols - 1)[None, :]).ravel()
    faces = np.stack([a, a + cols, a + 1, a + 1, a + cols, a + cols + 1], axis=1).reshape(-1, 3)
    pixel = np.repeat(a, 2)
    if holes:
        ok = np.isfinite(elev).ravel()
        keep = ok[faces].all(axis=1)
        used = np.zeros(ok.size, bool)
        used[faces[keep].ravel()] = True
        faces, pixel, pos = (np.cumsum(used) - 1)[faces[keep]], pixel[keep], pos[used]
        assert np.array_equal(m.face_slot, np.flatnonzero(keep))
    assert not m.flipped
    assert np.array_equal(m.vertices_m, pos - ref)
    assert np.array_equal(m.vertices_local, (pos - origin).astype(np.float32))
    assert np.array_equal(m.faces, faces) and m.faces.dtype == np.int32
    assert np.array_equal(m.face_pixel, pixel) and m.face_pixel.dtype == np.int64
