"""Property tests (hypothesis).

1. Ray casting (both backends) against closed forms: random planes in random poses, far from
   the body centre, hit by rays from random sensor poses (range = distance to the target
   point on the plane, < 1 mm) or missed (rays away from it or past its edge); random
   icospheres, whose ranges must lie between the closed-form ranges to the circumscribed and
   inscribed spheres.
2. Random valid scenes (small DEMs, 0.1-0.3 s, few rays) -> run_scene -> verify_dataset == [].
3. The scene loader raises nothing but SceneError on random bytes, random text, random TOML
   documents and random Python dictionaries.

Example counts are tallied in ``EXAMPLES`` and printed by the last test (run with ``-s``).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from sim.geometry import body_from_latlon, matrix_from_quat_wxyz, rotate_wxyz
from sim.raycast import make_caster
from sim.scene import Scene, SceneError, load_scene, parse_scene

R = 1737400.0
EXAMPLES: dict[str, int] = {}
FAST = settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def count(name: str) -> None:
    EXAMPLES[name] = EXAMPLES.get(name, 0) + 1


unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def quaternions(draw):
    q = np.array([draw(unit) for _ in range(4)])
    assume(np.linalg.norm(q) > 0.1)
    return q / np.linalg.norm(q)


@st.composite
def body_points(draw):
    lat = math.radians(draw(st.floats(-89.0, 89.0)))
    lon = math.radians(draw(st.floats(-180.0, 180.0)))
    return np.round(body_from_latlon(lat, lon, 0.0, R))


# ---------------------------------------------------------------------------------- planes

HALF = 1000.0


def plane_mesh(rot: np.ndarray, n_grid: int = 5):
    a = np.linspace(-HALF, HALF, n_grid)
    aa, bb = np.meshgrid(a, a, indexing="ij")
    v = aa.ravel()[:, None] * rot[:, 0] + bb.ravel()[:, None] * rot[:, 1]
    f = []
    for i in range(n_grid - 1):
        for j in range(n_grid - 1):
            k = i * n_grid + j
            f += [[k, k + n_grid, k + 1], [k + 1, k + n_grid, k + n_grid + 1]]
    return v.astype(np.float32), np.array(f, np.int32)


@FAST
@given(origin=body_points(), plane_q=quaternions(), sc_q=quaternions(),
       h=st.lists(st.floats(1.0, 20000.0), min_size=6, max_size=6),
       lateral=st.lists(st.floats(-800.0, 800.0), min_size=24, max_size=24),
       far=st.lists(st.floats(1100.0, 5000.0), min_size=6, max_size=6))
def test_planes_in_random_poses(origin, plane_q, sc_q, h, lateral, far):
    rot = matrix_from_quat_wxyz(plane_q)
    u, v, n = rot[:, 0], rot[:, 1], rot[:, 2]
    verts, faces = plane_mesh(rot)
    lat = np.array(lateral).reshape(6, 4)
    h = np.array(h)
    o = origin + h[:, None] * n + lat[:, :1] * u + lat[:, 1:2] * v  # sensor positions above the plane
    target = origin + lat[:, 2:3] * u + lat[:, 3:4] * v  # points on the plane
    d_body = target - o
    t_exact = np.linalg.norm(d_body, axis=1)
    d_body /= t_exact[:, None]
    # not grazing (> 84 deg incidence): there the float32 rounding of the vertices, ~3e-5 m
    # off the ideal plane, is magnified past 1 mm by 1 / cos(incidence)
    assume(np.all(-d_body @ n > 0.1))
    count("planes")
    # the pose: the same rays given as sc-frame boresights rotated by a random body_from_sc attitude
    q_inv = plane_q * 0 + np.array([sc_q[0], -sc_q[1], -sc_q[2], -sc_q[3]])
    boresight_sc = rotate_wxyz(np.broadcast_to(q_inv, (6, 4)), d_body)
    dirs = rotate_wxyz(np.broadcast_to(sc_q, (6, 4)), boresight_sc)
    # past the edge: aimed at the infinite plane beyond the mesh
    edge = origin + np.array(far)[:, None] * u + lat[:, 3:4] * v
    d_edge = edge - o
    for backend in ("embree", "open3d"):
        c = make_caster(verts, faces, origin, backend=backend, n_threads=1)
        hits = c.cast(o, dirs)
        assert hits.hit.all()
        assert np.max(np.abs(hits.range_m - t_exact)) < 1e-3
        assert np.max(np.linalg.norm(hits.point_body_m - target, axis=1)) < 1e-3
        nrm = hits.normal_body
        assert np.allclose(np.abs(np.einsum("ij,j->i", nrm, n)), 1.0, atol=1e-6)
        assert not c.cast(o, -dirs).hit.any()  # pointing away from the plane
        assert not c.cast(o, d_edge).hit.any()
        short = c.cast(o, dirs, max_range_m=t_exact - 0.01)
        assert not short.hit.any() and np.all(np.isnan(short.range_m))


# --------------------------------------------------------------------------------- spheres

@settings(max_examples=30, deadline=None, database=None)
@given(origin=body_points(), radius=st.floats(50.0, 3000.0), sub=st.sampled_from([2, 3]),
       dirs=st.lists(st.tuples(unit, unit, unit), min_size=8, max_size=8),
       dist=st.lists(st.floats(1.3, 20.0), min_size=8, max_size=8),
       aim=st.lists(st.floats(0.0, 0.9), min_size=8, max_size=8), spin=st.lists(st.floats(0, 2 * math.pi),
                                                                                  min_size=8, max_size=8))
def test_spheres_between_inscribed_and_circumscribed(origin, radius, sub, dirs, dist, aim, spin):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    verts = np.asarray(ico.vertices, np.float32)
    faces = np.asarray(ico.faces, np.int32)
    v64 = verts.astype(np.float64)
    fn = np.cross(v64[faces[:, 1]] - v64[faces[:, 0]], v64[faces[:, 2]] - v64[faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    r_in = float(np.min(np.abs(np.einsum("ij,ij->i", fn, v64[faces[:, 0]]))))
    r_out = float(np.max(np.linalg.norm(v64, axis=1)))
    s = np.array(dirs, float)
    assume(np.all(np.linalg.norm(s, axis=1) > 0.1))
    count("spheres")
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    D = np.array(dist) * radius
    o_local = s * D[:, None]
    # aim: impact parameter b = aim * r_in, in a random direction perpendicular to s
    p = np.cross(s, np.where(np.abs(s[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    q = np.cross(s, p)
    ang = np.array(spin)
    perp = np.cos(ang)[:, None] * p + np.sin(ang)[:, None] * q
    b = np.array(aim) * r_in
    d = -np.sqrt(D ** 2 - b ** 2)[:, None] * s + b[:, None] * perp
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def t_sphere(r):
        return np.sqrt(D ** 2 - b ** 2) - np.sqrt(r ** 2 - b ** 2)

    miss_dir = -np.sqrt(D ** 2 - (1.02 * r_out) ** 2)[:, None] * s + 1.02 * r_out * perp
    for backend in ("embree", "open3d"):
        c = make_caster(verts, faces, origin, backend=backend, n_threads=1)
        hits = c.cast(origin + o_local, d)
        assert hits.hit.all()
        assert np.all(hits.range_m >= t_sphere(r_out) - 1e-3)
        assert np.all(hits.range_m <= t_sphere(r_in) + 1e-3)
        assert not c.cast(origin + o_local, miss_dir).hit.any()  # passes outside the circumscribed sphere


# ------------------------------------------------------------------------- random valid scenes

_CRS_WKT: list[str] = []


def crs_wkt() -> str:
    if not _CRS_WKT:
        from sim.terrain.dem import polar_stereographic_crs

        _CRS_WKT.append(polar_stereographic_crs(center_lat_deg=-85.0, center_lon_deg=45.0, radius_m=R).to_wkt())
    return _CRS_WKT[0]


def write_dem(path: Path, n: int, px: float, seed: int, relief_m: float) -> None:
    import pyproj
    import rasterio
    from affine import Affine

    crs = pyproj.CRS.from_wkt(crs_wkt())
    cx, cy = pyproj.Transformer.from_crs(crs.geodetic_crs, crs, always_xy=True).transform(45.0, -85.0)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n] * px
    h = np.zeros((n, n))
    for _ in range(4):
        k = rng.uniform(0.002, 0.05, size=2)
        h += rng.uniform(0, relief_m / 4) * np.sin(k[0] * xx + k[1] * yy + rng.uniform(0, 6.3))
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32", crs=crs_wkt(),
                       nodata=np.nan, transform=Affine(px, 0, cx - n * px / 2, 0, -px, cy + n * px / 2)) as ds:
        ds.write(h.astype(np.float32), 1)


@st.composite
def valid_scenes(draw):
    n = draw(st.sampled_from([64, 96, 128]))
    px = draw(st.sampled_from([5.0, 10.0, 20.0]))
    side = n * px
    dur = draw(st.sampled_from([0.1, 0.2, 0.3]))
    speed = draw(st.floats(0.0, 200.0))
    alt = draw(st.floats(800.0, 3000.0))
    div = draw(st.sampled_from([0.0, 0.5, 2.0]))
    rays = draw(st.sampled_from([1, 3, 7]))
    beams = draw(st.sampled_from([[], [[2.0, 0.0]], [[1.5, 1.5], [-1.5, 1.5]]]))
    off_rad = (div / 2 + max([math.hypot(*b) for b in beams], default=0.0)) * 1e-3
    room = 0.3 * side - speed * dur - 10.0
    max_pitch = max(0.0, math.degrees(math.atan(room / alt) - off_rad) - 0.5)
    pitch = draw(st.floats(0.0, min(max_pitch, 40.0)))
    detector = draw(st.sampled_from(["apd", "photon_counting"]))
    quiet_nav = draw(st.booleans())
    nav = ({k: [0.0, 0.0, 0.0] for k in ("position_bias_m", "position_noise_m", "velocity_bias_mps",
                                         "attitude_bias_deg", "attitude_noise_deg")} if quiet_nav else {})
    d = {
        "name": "prop", "seed": draw(st.integers(0, 2**31)), "duration_s": dur,
        "trajectory": {"kind": "linear", "start_lat_deg": -85.0, "start_lon_deg": 45.0, "start_altitude_m": alt,
                       "heading_deg": draw(st.floats(0.0, 360.0)), "ground_speed_mps": speed, "pitch_deg": pitch},
        "navigation": nav,
        "surface": {"photometry": draw(st.sampled_from(["lambert", "lommel_seeliger", "lunar_lambert", "hapke"])),
                    "albedo": draw(st.floats(0.05, 0.6))},
        "lidar": {"prf_hz": draw(st.sampled_from([50.0, 100.0, 200.0])), "rays_per_beam": rays,
                  "divergence_mrad": div, "fov_mrad": max(div, 1.0) * draw(st.sampled_from([1.0, 2.0])),
                  "beams": beams, "detector": detector,
                  "threshold_pe": float(draw(st.integers(1, 30))) if detector == "photon_counting" else 20.0,
                  "range_noise_m": draw(st.sampled_from([0.0, 0.5])),
                  "range_bias_m": draw(st.sampled_from([0.0, 0.0, 1.0])),
                  "waveform_noise": draw(st.booleans())},
        "raycast": {"backend": draw(st.sampled_from(["embree", "open3d"]))},
        "onboard_map": {"distortion_px": draw(st.sampled_from([0.0, 1.0])), "distortion_length_m": 2000.0},
        "output": {"rerun": False, "exr": False, "per_ray": draw(st.booleans()), "waveforms": draw(st.booleans())},
    }
    if draw(st.booleans()):
        d["sun"] = {"elevation_deg": draw(st.floats(2.0, 60.0)), "azimuth_deg": draw(st.floats(0.0, 360.0))}
    synthetic = draw(st.integers(0, 3)) == 0
    terrain = {"n": n, "px": px, "seed": draw(st.integers(0, 1000)), "relief": draw(st.floats(0.0, 150.0))}
    if synthetic:
        d["dem"] = {"synthetic": {"size_px": [n, n], "pixel_size_m": px, "center_lat_deg": -85.0,
                                  "center_lon_deg": 45.0, "regional_relief_m": terrain["relief"],
                                  "max_crater_diameter_m": 500.0,
                                  "rms_slope_deg": draw(st.floats(2.0, 20.0))}}
    return d, (None if synthetic else terrain)


@settings(max_examples=16, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case=valid_scenes())
def test_random_valid_scenes_make_datasets_that_verify(case):
    from sim.output.verify import verify_dataset
    from sim.run import run_scene

    count("valid_scenes")
    d, terrain = case
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if terrain is not None:
            write_dem(tmp / "dem.tif", terrain["n"], terrain["px"], terrain["seed"], terrain["relief"])
            d = {**d, "dem": {"path": str(tmp / "dem.tif")}}
        d["output"] = {**d["output"], "dir": str(tmp / "out")}
        try:
            path = run_scene(parse_scene(d))
        except SceneError as err:
            # the strategy cannot know the synthetic terrain's height before it is made: a
            # drawn altitude below it is not a valid scene (the run says so and writes nothing)
            assert "below the terrain" in str(err), err
            assert not (tmp / "out").exists() or not any((tmp / "out").iterdir())
            assume(False)
        problems = verify_dataset(path)
        assert problems == [], (problems, json.dumps(d))
        assert sorted(p.name for p in tmp.iterdir() if p.name != "dem.tif") == ["out"]


# ------------------------------------------------------------------------ the loader's errors

KEYS = ["name", "seed", "duration_s", "schema_version", "dem", "path", "synthetic", "size_px", "pixel_size_m",
        "lidar", "prf_hz", "rays_per_beam", "boresight", "beams", "trajectory", "kind", "waypoints", "t_s",
        "navigation", "position_bias_m", "output", "dir", "per_ray", "sun", "elevation_deg", "surface",
        "albedo", "photometry", "raycast", "backend", "tiling", "mode", "body", "radius_m", "scene_path", "x"]

scalars = st.one_of(
    st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=12), st.sampled_from(["linear", "csv", "descent", "apd", "hapke", "embree", "."]),
    st.dates(), st.datetimes(), st.times())
toml_keys = st.one_of(st.sampled_from(KEYS), st.text(min_size=1, max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(toml_keys, inner, max_size=4)),
                      max_leaves=12)
documents = st.dictionaries(toml_keys, values, max_size=8)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_text(doc: dict) -> str:
    lines, tables = [], []
    for k, v in doc.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in lines]
    for k, v in tables:
        out.append(f"[{json.dumps(k)}]")
        out += [f"{json.dumps(a)} = {toml_value(b)}" for a, b in v.items()]
    return "\n".join(out) + "\n"


def load_text(data: bytes):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "s.toml"
        p.write_bytes(data)
        try:
            out = load_scene(p)
        except SceneError as err:
            assert str(p) in str(err)  # names the file
            count("loader: SceneError")
            return err
        count("loader: valid scene")
        return out


@settings(max_examples=150, deadline=None, database=None)
@given(data=st.binary(max_size=300))
def test_loader_random_bytes(data):
    count("toml_bytes")
    assert isinstance(load_text(data), (Scene, SceneError))


@settings(max_examples=150, deadline=None, database=None)
@given(text=st.text(max_size=300))
def test_loader_random_text(text):
    count("toml_text")
    assert isinstance(load_text(text.encode("utf-8", "surrogatepass")), (Scene, SceneError))


VALID = {"name": "v", "duration_s": 0.1, "dem": {"synthetic": {"size_px": [64, 64]}},
         "lidar": {"rays_per_beam": 1}, "output": {"rerun": False}}


@settings(max_examples=250, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=documents, mutate=st.booleans(), tables=st.lists(st.tuples(st.sampled_from(
    ["lidar", "dem", "trajectory", "output", "navigation", "surface", "sun", "raycast", "body", "tiling"]),
    st.sampled_from(KEYS), values), max_size=4))
def test_loader_random_toml_documents(doc, mutate, tables):
    """Random documents, and valid scenes with random keys set to random values."""
    count("toml_documents")
    if mutate:
        doc = json.loads(json.dumps(VALID))
        for section, key, value in tables:
            if not isinstance(doc.get(section), dict):
                doc[section] = {}
            doc[section][key] = value
    try:
        text = toml_text(doc)
    except (TypeError, ValueError):
        return
    res = load_text(text.encode("utf-8", "surrogatepass"))
    assert isinstance(res, (Scene, SceneError))


@settings(max_examples=250, deadline=None, database=None)
@given(doc=st.one_of(documents, st.dictionaries(toml_keys, st.one_of(values, st.none(), st.binary(max_size=4),
                                                                     st.tuples(st.integers(), st.floats()),
                                                                     st.frozensets(st.integers(), max_size=2)),
                                                max_size=6), values))
def test_parse_scene_random_python_data(doc):
    count("scene_dicts")
    try:
        parse_scene(doc, source="random")
    except SceneError as err:
        assert str(err).startswith("random")


def test_example_counts():
    runs = {k: v for k, v in EXAMPLES.items() if not k.startswith("loader:")}
    print("hypothesis examples: " + ", ".join(f"{k} {v}" for k, v in sorted(EXAMPLES.items()))
          + f"; total {sum(runs.values())}")
    if runs:  # (empty when this test is selected alone)
        assert sum(runs.values()) >= 500
