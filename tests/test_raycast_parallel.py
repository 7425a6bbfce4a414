"""Parallel ray casting is deterministic: 1 vs 2 threads give bit-identical hits (whole mesh,
tiled terrain, and a whole simulation); the vectorised Embree buffer fill gives the same hits
as embreex's TriangleMesh; results do not depend on how a batch is split into pieces."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim.raycast import EmbreeCaster, RayHits, make_caster
from sim.scene import parse_scene

REPO = Path(__file__).resolve().parents[1]
R_MOON = 1737400.0
FIELDS = ("hit", "range_m", "point_body_m", "normal_body", "prim_id")


def _grid(n, *, seed=1, spacing=20.0):
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal((n, n)), 4.0)
    h = (h - h.min()) / np.ptp(h) * 800.0
    yy, xx = np.mgrid[0:n, 0:n]
    v = np.stack([xx.ravel() * spacing, yy.ravel() * spacing, h.ravel()], 1).astype(np.float32)
    idx = np.arange(n * n, dtype=np.int32).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v, f, np.array([0.0, 0.0, -R_MOON])


def _rays(n, width, origin, *, seed=0):
    """Lidar-like (time-ordered sweep) rays from 3 km above the grid."""
    k = np.arange(n)
    rng = np.random.default_rng(seed)
    x = 0.1 * width + 0.8 * width * k / n
    scan = np.deg2rad(8.0) * np.sin(2 * np.pi * k / 500.0)
    d = np.stack([np.full(n, 0.2), np.sin(scan), -np.cos(scan)], 1) + rng.normal(0, 1e-3, (n, 3))
    o = np.stack([x, 0.5 * width + 0.3 * width * np.sin(k / 7e3), np.full(n, 3000.0)], 1) + origin
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _same(a: RayHits, b: RayHits):
    for k in FIELDS:
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k


@pytest.mark.parametrize("backend", ["embree", "open3d"])
def test_one_vs_two_threads_bit_identical(backend):
    v, f, origin = _grid(256)
    c = make_caster(v, f, origin, backend=backend, n_threads=1)
    o, d = _rays(120_000, 20.0 * 255, origin)
    t_max = np.where(np.arange(o.shape[0]) % 5 == 0, 2500.0, 40000.0)  # some rays stop short
    a = c.cast(o, d, max_range_m=t_max, min_range_m=100.0)
    c.n_threads = 2
    b = c.cast(o, d, max_range_m=t_max, min_range_m=100.0)
    assert 0.5 < a.hit.mean() < 1.0
    _same(a, b)


def test_piece_size_does_not_change_hits():
    v, f, origin = _grid(128)
    o, d = _rays(50_000, 20.0 * 127, origin, seed=3)
    a = make_caster(v, f, origin, n_threads=2).cast(o, d)
    b = make_caster(v, f, origin, n_threads=2, chunk_rays=7777).cast(o, d)
    c = make_caster(v, f, origin, n_threads=1, chunk_rays=1000).cast(o, d)
    _same(a, b)
    _same(a, c)


def test_fast_buffer_fill_equals_trianglemesh():
    v, f, origin = _grid(96, seed=4)
    fast = EmbreeCaster(v, f, origin)
    slow = EmbreeCaster(v, f, origin, fast_load=False)
    assert fast.fast_load and not slow.fast_load
    o, d = _rays(40_000, 20.0 * 95, origin, seed=5)
    _same(fast.cast(o, d), slow.cast(o, d))


def test_tiled_one_vs_two_threads_bit_identical():
    from sim.terrain.synthetic_map import synthetic_dem
    from sim.scene import SyntheticDem
    from sim.terrain.tiles import TiledTerrain
    from sim.geometry import body_from_latlon, normalize

    dem = synthetic_dem(SyntheticDem(pixel_size_m=20.0, size_px=(180, 180)), seed=9)

    def terrain(k):
        return TiledTerrain(lambda w: dem.elevation_m[w[0]:w[0] + w[2], w[1]:w[1] + w[3]], geo=dem,
                            full_shape=dem.shape, tile_px=40, n_threads=k)

    rng = np.random.default_rng(1)
    x, y = dem.map_from_pixel(rng.uniform(0, 179, 2000), rng.uniform(0, 179, 2000))
    o = np.repeat(body_from_latlon(*dem.latlon_from_map(x, y), 9000.0, dem.radius_m), 20, axis=0)
    d = normalize(-normalize(o) + rng.normal(0.0, 0.15, o.shape))
    _same(terrain(1).caster().cast(o, d, max_range_m=30000.0), terrain(2).caster().cast(o, d, max_range_m=30000.0))


@pytest.mark.parametrize("tiled", [False, True])
def test_simulation_independent_of_threads(tiled):
    from sim.simulate import simulate

    d = tomllib.loads((REPO / "scenes" / "quickstart.toml").read_text())
    d["dem"]["synthetic"]["size_px"] = [160, 160]
    d["trajectory"].update(start_lat_deg=-84.985, pitch_deg=5.0)
    d["duration_s"] = 1.0
    d["lidar"]["rays_per_beam"] = 37
    d["output"]["rerun"] = d["output"]["exr"] = False
    d["tiling"] = {"tile_px": 48}
    runs = []
    for threads in (1, 2):  # (detection noise is drawn per chunk: chunk_pulses is part of the scene)
        d["raycast"] = {"threads": threads, "chunk_pulses": 60}
        runs.append(simulate(parse_scene(d, base_dir=REPO / "scenes"), tiled=tiled).shots)
    assert runs[0]["hit"].mean() > 0.5
    for other in runs[1:]:
        for k, col in runs[0].items():
            assert np.array_equal(col, other[k], equal_nan=True), k


def test_pieces_run_once_each_on_the_caller_and_the_pool():
    import threading
    import time

    from sim.raycast.base import run_pieces

    seen, lock = [], threading.Lock()

    def run(s):
        with lock:
            seen.append((s, threading.current_thread().name))
        time.sleep(0.001)  # as a compiled piece does, let the other threads run

    pieces = list(range(40))
    run_pieces(run, pieces, 2)
    assert sorted(s for s, _ in seen) == pieces
    assert threading.current_thread().name in {t for _, t in seen}  # the caller works too


def test_a_failing_piece_stops_the_others_and_is_raised():
    import threading
    import time

    from sim.raycast.base import run_pieces

    started, lock = [], threading.Lock()

    def run(s):
        with lock:
            started.append(s)
        if s == 3:
            raise RuntimeError("piece 3 failed")
        time.sleep(0.002)

    with pytest.raises(RuntimeError, match="piece 3 failed"):
        run_pieces(run, list(range(200)), 2)
    assert 3 in started and len(started) < 20  # no new piece after the failure


def test_pieces_run_from_threads_of_the_same_pool_do_not_wait_on_each_other():
    """Both threads of a pool call run_pieces on that pool: the helpers they queue cannot start
    (every thread is a caller) and are cancelled once the callers have done every piece, instead
    of being waited for forever."""
    import threading

    from sim.raycast.base import run_pieces, thread_pool

    both = threading.Barrier(2, timeout=30)
    done = [[], []]

    def caller(j):
        both.wait()  # both pool threads busy before either queues a helper
        run_pieces(done[j].append, list(range(10)), 2, name="sim-test-nested")

    pool = thread_pool(2, name="sim-test-nested")
    futures = [pool.submit(caller, j) for j in range(2)]
    for f in futures:
        f.result(timeout=30)
    assert sorted(done[0]) == sorted(done[1]) == list(range(10))
