"""One-command performance benchmark of the simulator (issues 7, 15): prints one table.

    python benchmarks/run_all.py                # full run (~15-25 min on 2 cores)
    python benchmarks/run_all.py --quick        # smaller sizes, no 200 km descent (~3 min)

In one run on the same machine it measures

1. ray casting on a 2048^2 DEM (8.4 M triangles) with 1 M lidar-ordered rays (pulses of 37
   rays moving along a track, time order): our stage (``EmbreeCaster.cast``: float64 rays
   in, float64-refined hits out, Embree ray packets), its backend call alone and its
   one-ray-at-a-time route, against a minimal native Embree program built here from Debian's
   libembree-dev (``benchmarks/native_embree.c``, compiled by this script; ``apt-get install
   -y libembree-dev`` when the header is missing: rtcIntersect1, 8 and 16), open3d's
   ``RaycastingScene`` and trimesh's ray module, as ratios to native ``rtcIntersect16`` over
   the same threads;
2. scene build (mesh + BVH) for 1024^2, 2048^2 and 4096^2 DEMs against the native commit;
3. pulses/s end to end at 1, 37 and 128 rays per beam and the real-time factor at 100 Hz,
   and the wall time of ``sim run scenes/quickstart.toml`` in a fresh process;
4. peak resident memory and wall time of the 200 km descent over the 30720^2 synthetic map
   (``scenes/descent_200km.toml``, tiled, ``--memory-limit``), in a child process;
5. how cost grows with DEM size, rays per beam and trajectory length
   (``benchmarks/cost_growth.py`` measures the per-ray, per-pulse and per-campaign-case rows).

The machine may be shared, so the casting figures cannot fool themselves: native and ours run
in interleaved rounds and each figure is the median over the rounds; every figure is given in
rays per wall second and in rays per CPU-second (other jobs on the machine cancel out of the
second); the load average is printed per round; a run whose native 2-thread case is not at
least 1.5x its 1-thread case is flagged (it did not get two cores); every repeat starts every
ray from its own ``tfar`` (embreex overwrites the array it is given). Each of our variants runs
twice before the rounds (kernels loaded, output memory blocks settled) and its result is
dropped before the next one runs, as in a caller's loop; the hits compared with native are
cast after the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
NATIVE_SRC = Path(__file__).resolve().parent / "native_embree.c"
EMBREE_HEADER = Path("/usr/include/embree3/rtcore.h")
R_MOON = 1737400.0


# ----------------------------------------------------------------------------- helpers
def _timed(fn):
    """Run ``fn()`` once: (wall s, CPU s of this whole process over the call, result)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def _median_rates(samples: dict, n_of: dict) -> dict:
    """name -> {"wall": rays/s from the median wall time, "cpu": rays per CPU-second from the
    median CPU time, "rounds": number of samples}."""
    out = {}
    for name, ts in samples.items():
        wall = float(np.median([t[0] for t in ts]))
        cpu = float(np.median([t[1] for t in ts]))
        out[name] = {"wall": n_of[name] / wall, "cpu": n_of[name] / cpu if cpu > 0 else float("nan"),
                     "rounds": len(ts)}
    return out


def build_native(workdir: Path) -> Path:
    """Compile the native Embree reference (installing libembree-dev first if needed)."""
    if not EMBREE_HEADER.exists():
        print("libembree-dev missing: apt-get install -y libembree-dev", flush=True)
        subprocess.run(["apt-get", "install", "-y", "libembree-dev"], check=True)
    exe = workdir / "native_embree"
    subprocess.run(["gcc", "-O3", "-o", str(exe), str(NATIVE_SRC), "-lembree3", "-lpthread"], check=True)
    return exe


def run_native(exe, files, n_rays, threads, runs, repeat, prim_out=None) -> dict:
    """Run the native program: build with ``threads``, then each ``runs`` entry "MODE:THREADS"."""
    cmd = [str(exe), str(files["v"]), str(files["f"]), str(files["r"]), str(n_rays), str(threads), str(runs),
           str(repeat)] + ([str(prim_out)] if prim_out else [])
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return {k: float(v) for k, v in (ln.split() for ln in out.strip().splitlines())}


def make_dem(n: int, *, seed: int = 1, pixel_m: float = 20.0):
    """An n x n rough terrain (filtered noise, ~1 km relief) on a south polar stereographic map."""
    from affine import Affine
    from scipy.ndimage import gaussian_filter

    from sim.terrain.dem import Dem, polar_stereographic_crs

    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal((n, n)).astype(np.float32), 8.0)
    h = (h - h.min()) / np.ptp(h) * 1000.0
    crs = polar_stereographic_crs(center_lat_deg=-85.0, center_lon_deg=45.0, radius_m=R_MOON)
    import pyproj

    cx, cy = pyproj.Transformer.from_crs(crs.geodetic_crs, crs, always_xy=True).transform(45.0, -85.0)
    tr = Affine(pixel_m, 0.0, cx - n * pixel_m / 2, 0.0, -pixel_m, cy + n * pixel_m / 2)
    return Dem(elevation_m=h.astype(np.float32), transform=tr, crs_wkt=crs.to_wkt(), radius_m=R_MOON)


def lidar_rays(dem, n_rays: int, *, rays_per_pulse: int = 37, alt_m: float = 15000.0, pitch_deg: float = 30.0,
               seed: int = 0):
    """Lidar-ordered rays: pulses along the map's y axis at 15 km, boresight pitched forward,
    swept +-4 deg across track, each pulse a 0.25 mrad cone of rays (time order kept)."""
    from sim.geometry import normalize

    rng = np.random.default_rng(seed)
    n_p = -(-n_rays // rays_per_pulse)
    rows, cols = dem.shape
    s = np.linspace(0.05, 0.75, n_p)
    pos = dem.body_from_pixel(s * (rows - 1), np.full(n_p, 0.5 * (cols - 1)), np.full(n_p, alt_m))
    ahead = dem.body_from_pixel(s * (rows - 1) + 1.0, np.full(n_p, 0.5 * (cols - 1)), np.full(n_p, alt_m))
    up = normalize(pos)
    fwd = normalize(ahead - pos)
    fwd = normalize(fwd - np.einsum("ij,ij->i", fwd, up)[:, None] * up)
    side = np.cross(up, fwd)
    p, scan = np.radians(pitch_deg), np.radians(4.0) * np.sin(np.arange(n_p) * 2 * np.pi / 400.0)
    bore = normalize(np.sin(p) * fwd - np.cos(p) * up + np.tan(scan)[:, None] * side)
    o = np.repeat(pos, rays_per_pulse, axis=0)[:n_rays]
    d = normalize(np.repeat(bore, rays_per_pulse, axis=0) + rng.normal(0.0, 2.5e-4, (n_p * rays_per_pulse, 3)))
    return o, d[:n_rays]


def backend_rays(caster, o, d, max_range_m):
    """The float32 local rays :class:`sim.raycast.RayCaster` hands its backend (clipped to the box)."""
    from sim.raycast import slab_interval

    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    o_l = o - caster.origin_body_m
    t_in, t_out = slab_interval(o_l, d, caster._lo, caster._hi)
    ts = np.maximum(0.0, t_in)
    stop = np.minimum(max_range_m, t_out)
    ok = ts <= stop
    org32 = (o_l + ts[:, None] * d)[ok].astype(np.float32)
    dir32 = d[ok].astype(np.float32)
    tfar = np.minimum((stop - ts) * (1 + 1e-5) + 1e-2, 1e37)[ok].astype(np.float32)
    return np.ascontiguousarray(org32), np.ascontiguousarray(dir32), tfar


def _threads_f32(caster, org, dirs, tfar, k):
    """The backend call alone over k contiguous pieces on the caster's thread pool, each with a
    fresh copy of its ``tfar`` (embreex overwrites it with hit distances)."""
    from sim.raycast import thread_pool

    bounds = np.linspace(0, org.shape[0], k + 1).astype(int)
    parts = [(org[a:b], dirs[a:b], tfar[a:b].copy()) for a, b in zip(bounds[:-1], bounds[1:])]
    if k == 1:
        return caster._cast_f32(*parts[0])
    return list(thread_pool(k).map(lambda p: caster._cast_f32(*p), parts))


# -------------------------------------------------------------------- 1. ray casting
#: native runs: (label, MODE, threads key) with threads key "1" or "k"
_NATIVE_RUNS = (("native rtcIntersect1, 1 thread", 1, "1"), ("native rtcIntersect1, {k} threads", 1, "k"),
                ("native rtcIntersect8 packets, {k} threads", 8, "k"),
                ("native rtcIntersect16 packets, 1 thread", 16, "1"),
                ("native rtcIntersect16 packets, {k} threads", 16, "k"))
REFERENCE = "native rtcIntersect16 packets, {k} threads"


def bench_casting(exe, size, n_rays, threads, rounds, work: Path, *, others: bool = True) -> dict:
    """Ray casting, ours against the native program, in interleaved rounds.

    Every round runs the native program once (each of its modes once, a fresh BVH build, rays
    read from the file so every ray starts with its own ``tfar``), then each of our variants
    once; each figure is the median over the rounds, in rays per wall second and rays per
    CPU-second (CPU time of the process doing the work, all its threads), so that other jobs
    on a shared machine cancel out of the second.
    """
    from sim.raycast import EmbreeCaster
    from sim.terrain.mesh import mesh_dem

    k = threads
    res = {"size": size, "rays": n_rays, "threads": k, "rounds": rounds}
    dem = make_dem(size)
    mesh = mesh_dem(dem)
    res["triangles"] = mesh.n_faces
    # as the simulator builds its terrain caster: back faces are misses, float64 refinement on
    # the DEM grid (GridRefinement)
    terrain = dict(backface_miss=True, refine=mesh.refinement())
    c = EmbreeCaster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, n_threads=k, **terrain)
    single = EmbreeCaster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, n_threads=k, packets=False, **terrain)
    res["packet_width"] = c.packet_width
    o, d = lidar_rays(dem, n_rays)
    max_r = 30000.0
    org, dirs, tfar = backend_rays(c, o, d, max_r)
    files = {"v": work / "v.bin", "f": work / "f.bin", "r": work / "r.bin"}
    mesh.vertices_local.astype(np.float32).tofile(files["v"])
    mesh.faces.astype(np.uint32).tofile(files["f"])
    np.concatenate([org, dirs, tfar[:, None]], axis=1).astype(np.float32).tofile(files["r"])
    m = org.shape[0]
    runs = ",".join(f"{mode}:{1 if t == '1' else k}" for _, mode, t in _NATIVE_RUNS)
    w = c.packet_width
    ours = {
        f"ours: backend call (Embree packets of {w}), 1 thread": (lambda: _threads_f32(c, org, dirs, tfar, 1), m),
        f"ours: backend call (Embree packets of {w}), {k} threads": (lambda: _threads_f32(c, org, dirs, tfar, k), m),
        "ours: RayCaster.cast (float64 + refine), 1 thread": (lambda: _cast_k(c, o, d, max_r, 1), n_rays),
        f"ours: RayCaster.cast (float64 + refine), {k} threads": (lambda: _cast_k(c, o, d, max_r, k), n_rays),
        f"ours: RayCaster.cast, embreex one-ray route, {k} threads": (lambda: _cast_k(single, o, d, max_r, k), n_rays),
    }
    for _ in range(2):  # compile / load kernels, settle the output blocks; build nothing in the rounds
        for fn, _ in ours.values():
            fn()
    samples, n_of, loads = {}, {}, []
    for rnd in range(rounds):
        loads.append(os.getloadavg()[0])
        nat = run_native(exe, files, m, k, runs, 1, prim_out=work / "prim.bin" if rnd == 0 else None)
        if rnd == 0:
            res["native_commit_s"] = nat["commit_s"]
        for label, mode, t in _NATIVE_RUNS:
            key = f"{mode}_{1 if t == '1' else k}"
            name = label.format(k=k)
            samples.setdefault(name, []).append((nat[f"wall_s_{key}"], nat[f"cpu_s_{key}"]))
            n_of[name] = m
        for name, (fn, n) in ours.items():
            wall, cpu, out = _timed(fn)
            samples.setdefault(name, []).append((wall, cpu))
            n_of[name] = n
            del out  # as a caller that uses each result before the next cast
    res["load_per_round"] = loads
    res["rates"] = _median_rates(samples, n_of)
    # the result checked below is made after the rounds, so that holding it does not change
    # the memory the rounds' casts get
    hits = _cast_k(c, o, d, max_r, k)
    _, prim = c._cast_f32(org, dirs, tfar.copy())
    native_prim = np.fromfile(work / "prim.bin", dtype=np.uint32).astype(np.int64)
    native_prim[native_prim == 0xFFFFFFFF] = -1
    res["same_triangle_as_native"] = float(np.mean(native_prim == prim))
    ref1 = single.cast(o, d, max_range_m=max_r)
    both = hits.hit & ref1.hit
    res["same_triangle_as_one_ray_route"] = float(np.mean(hits.prim_id == ref1.prim_id))
    res["max_range_diff_vs_one_ray_route_m"] = float(np.max(np.abs(hits.range_m[both] - ref1.range_m[both]),
                                                            initial=0.0))
    res["hit_fraction"] = float(hits.hit.mean())
    res["ours_copy_s"], res["ours_commit_s"] = c.copy_time_s, c.bvh_time_s
    del c, single
    if others:
        res["others"] = bench_other_casters(mesh, org, dirs, o, d, max_r, k, rounds)
    return res


def _cast_k(caster, o, d, max_r, k):
    caster.n_threads = k
    return caster.cast(o, d, max_range_m=max_r)


def bench_other_casters(mesh, org, dirs, o, d, max_r, k, rounds) -> dict:
    """open3d's RaycastingScene (directly and through our caster) and trimesh, medians too."""
    import open3d as o3d
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from sim.raycast import Open3dCaster

    out, m, n = {}, org.shape[0], o.shape[0]
    t = time.perf_counter()
    sc = o3d.t.geometry.RaycastingScene(nthreads=k)
    sc.add_triangles(o3d.core.Tensor.from_numpy(mesh.vertices_local),
                     o3d.core.Tensor.from_numpy(mesh.faces.astype(np.uint32)))
    rays6 = o3d.core.Tensor.from_numpy(np.ascontiguousarray(np.concatenate([org, dirs], axis=1)))
    sc.cast_rays(rays6[:1], nthreads=k)
    out["open3d_build_s"] = time.perf_counter() - t
    oc = Open3dCaster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, n_threads=k, backface_miss=True,
                      refine=mesh.refinement())
    tm = trimesh.Trimesh(vertices=mesh.vertices_local, faces=mesh.faces, process=False, validate=False)
    t = time.perf_counter()
    rmi = RayMeshIntersector(tm)
    rmi.intersects_first(org[:1].astype(np.float64), dirs[:1].astype(np.float64))
    out["trimesh_build_s"] = time.perf_counter() - t
    o64, d64 = org.astype(np.float64), dirs.astype(np.float64)
    runs = {f"open3d RaycastingScene.cast_rays, {k} threads": (lambda: sc.cast_rays(rays6, nthreads=k), m),
            f"ours with the open3d backend, {k} threads": (lambda: oc.cast(o, d, max_range_m=max_r), n),
            "trimesh RayMeshIntersector.intersects_first": (lambda: rmi.intersects_first(o64, d64), m)}
    samples, n_of = {}, {}
    for rnd in range(max(1, rounds // 2)):
        for name, (fn, cnt) in runs.items():
            wall, cpu, _ = _timed(fn)
            samples.setdefault(name, []).append((wall, cpu))
            n_of[name] = cnt
    out["rates"] = _median_rates(samples, n_of)
    return out


# ---------------------------------------------------------------------- 2. builds
def bench_builds(exe, sizes, threads, work: Path) -> list[dict]:
    from sim.terrain.mesh import mesh_dem
    from sim.raycast import EmbreeCaster

    out = []
    for n in sizes:
        dem = make_dem(n, seed=n)
        t = time.perf_counter()
        mesh = mesh_dem(dem)
        t_mesh = time.perf_counter() - t
        c = EmbreeCaster(mesh.vertices_local, mesh.faces, mesh.origin_body_m, n_threads=threads)
        row = {"size": n, "triangles": mesh.n_faces, "mesh_s": t_mesh, "copy_s": c.copy_time_s, "commit_s": c.bvh_time_s}
        del c
        files = {"v": work / "bv.bin", "f": work / "bf.bin", "r": work / "none"}
        mesh.vertices_local.tofile(files["v"])
        mesh.faces.astype(np.uint32).tofile(files["f"])
        del mesh, dem
        nat = run_native(exe, files, 0, threads, "0", 1)
        row["native_fill_s"], row["native_commit_s"] = nat["fill_s"], nat["commit_s"]
        out.append(row)
        print(f"  build {n}^2: ours mesh {t_mesh:.2f} s + copy {row['copy_s']:.2f} s + commit {row['commit_s']:.2f} s; "
              f"native commit {row['native_commit_s']:.2f} s", flush=True)
    return out


# ----------------------------------------------------------- 3. pulses/s, quickstart
_PULSE_CHILD = r"""
import json, sys, time, tomllib
from pathlib import Path
from sim.scene import parse_scene
from sim.simulate import simulate
d = tomllib.loads(Path(sys.argv[1]).read_text())
d["lidar"]["rays_per_beam"] = int(sys.argv[2])
d["duration_s"] = float(sys.argv[3])
d["output"]["rerun"] = d["output"]["exr"] = False
sc = parse_scene(d, base_dir=Path(sys.argv[1]).parent)
t = time.perf_counter(); r = simulate(sc); wall = time.perf_counter() - t
print(json.dumps({"pulses": sc.n_pulses, "wall_s": wall, **r.timings_s}))
"""


def bench_pulses(rays_per_beam, duration_s) -> list[dict]:
    out = []
    for nr in rays_per_beam:
        p = subprocess.run([sys.executable, "-c", _PULSE_CHILD, str(REPO / "scenes" / "quickstart.toml"), str(nr),
                            str(duration_s)], check=True, capture_output=True, text=True)
        r = json.loads(p.stdout.strip().splitlines()[-1])
        loop = r["raycast_s"] + r["physics_s"]
        r.update(rays_per_beam=nr, loop_pulses_per_s=r["pulses"] / loop, e2e_pulses_per_s=r["pulses"] / r["wall_s"],
                 realtime_factor_100hz=r["pulses"] / loop / 100.0)
        out.append(r)
        print(f"  {nr:4d} rays/beam: {r['loop_pulses_per_s']:.0f} pulses/s in the pulse loop "
              f"({r['e2e_pulses_per_s']:.0f} end to end incl. terrain, mesh, onboard map)", flush=True)
    return out


def bench_quickstart(work: Path) -> dict:
    dest = work / "qs_out"
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sim", "run", str(REPO / "scenes" / "quickstart.toml"), "-o", str(dest), "-q"],
                   check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t
    shutil.rmtree(dest, ignore_errors=True)
    return {"sim_run_wall_s": wall}


# ------------------------------------------------------------------ 4. long descent
_DESCENT_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import numpy as np
from sim.scene import load_scene
from sim.simulate import simulate
from sim.run import write_result
from sim.terrain.tiles import parse_memory_size
sc = load_scene(sys.argv[1])
limit = parse_memory_size(sys.argv[3])
sc = sc.model_copy(update={"tiling": sc.tiling.model_copy(update={"memory_limit_gb": limit / 1e9})})
if float(sys.argv[4]) > 0:
    sc = sc.model_copy(update={"duration_s": float(sys.argv[4])})
t0 = time.perf_counter(); marks = []
r = simulate(sc, progress=lambda done, n: marks.append((done, time.perf_counter() - t0)))
t_sim = time.perf_counter() - t0
write_result(r, Path(sys.argv[2]))
wall = time.perf_counter() - t0
# peak resident size of this process image (VmHWM; ru_maxrss would include the parent's
# peak inherited through fork + exec)
vm_hwm_mb = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM")) / 1024
pos = r.states.pos_body_m
dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]) / 1e3
marks = [(int(k), float(dist[k - 1]), s) for k, s in marks]
print(json.dumps({"pulses": len(r.states), "distance_km": float(dist[-1]), "sim_s": t_sim, "wall_s": wall,
                  "tiling": r.tiling, "timings": r.timings_s, "marks": marks, "hit_fraction": float(r.shots["hit"].mean()),
                  "swath_dem_shape": list(r.dem.shape),
                  "self_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "vm_hwm_mb": vm_hwm_mb}))
"""


def bench_descent(work: Path, memory_limit: str, duration_s: float = 0.0) -> dict:
    dest = work / "descent_out"
    proc = subprocess.Popen([sys.executable, "-c", _DESCENT_CHILD, str(REPO / "scenes" / "descent_200km.toml"),
                             str(dest), memory_limit, str(duration_s)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"descent child failed:\n{err[-3000:]}")
    r = json.loads(out.strip().splitlines()[-1])
    r["memory_limit"] = memory_limit
    shutil.rmtree(dest, ignore_errors=True)
    return r


# ------------------------------------------------------------------------- report
def _fmt(x, unit=""):
    if x >= 1e6:
        return f"{x / 1e6:.2f} M{unit}"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k{unit}"
    return f"{x:.2f} {unit}".strip()


def casting_lines(c: dict) -> list[str]:
    """The ray-casting table: medians over interleaved rounds, wall and per-CPU-second ratios to
    native rtcIntersect16 with the same threads, and the flags that say when not to trust it."""
    k = c["threads"]
    rates = dict(c["rates"])
    rates.update(c.get("others", {}).get("rates", {}))
    ref = rates[REFERENCE.format(k=k)]
    L = ["", f"1. Ray casting: {c['size']}^2 DEM ({c['triangles'] / 1e6:.1f} M triangles), {c['rays'] / 1e6:.1f} M "
         f"lidar-ordered rays, {k} threads; medians over {c['rounds']} interleaved rounds (load average per round "
         f"{', '.join(f'{x:.1f}' for x in c['load_per_round'])})",
         f"   ratios to {REFERENCE.format(k=k)}; per CPU-s = rays per CPU-second of the process doing the work",
         f"   {'':56s}{'rays/s':>10s}{'ratio':>7s}{'per CPU-s':>11s}{'ratio':>7s}"]
    for name, r in rates.items():
        L.append(f"   {name:56s}{_fmt(r['wall']):>10s}{r['wall'] / ref['wall']:7.2f}{_fmt(r['cpu']):>11s}"
                 f"{r['cpu'] / ref['cpu']:7.2f}")
    ours = rates[f"ours: RayCaster.cast (float64 + refine), {k} threads"]
    L.append(f"   same first-hit triangle as native: {100 * c['same_triangle_as_native']:.3f} %; as our one-ray route: "
             f"{100 * c['same_triangle_as_one_ray_route']:.3f} % (max range difference "
             f"{1e3 * c['max_range_diff_vs_one_ray_route_m']:.3f} mm); hit fraction {c['hit_fraction']:.3f}")
    L.append(f"   build: ours copy {c['ours_copy_s']:.2f} s + commit {c['ours_commit_s']:.2f} s; native commit "
             f"{c['native_commit_s']:.2f} s")
    r_cpu, r_wall = ours["cpu"] / ref["cpu"], ours["wall"] / ref["wall"]
    L.append(f"   target: ours cast >= 0.70 x native rtcIntersect16 ({k} threads) per CPU-second -> {r_cpu:.2f} "
             f"({'met' if r_cpu >= 0.7 else 'missed'}); wall ratio {r_wall:.2f}")
    n1 = rates["native rtcIntersect16 packets, 1 thread"]["wall"]
    if k > 1 and ref["wall"] < 1.5 * n1:
        L.append(f"   FLAG: native {k}-thread packets only {ref['wall'] / n1:.2f}x its 1-thread wall rate (< 1.5x): "
                 f"the machine did not give it {k} cores; wall ratios are not trustworthy, use the per-CPU-s column")
    if max(c["load_per_round"]) > (os.cpu_count() or 1) - 0.5:
        L.append(f"   FLAG: load average up to {max(c['load_per_round']):.1f} on {os.cpu_count()} cores during the rounds")
    return L


def report(res: dict) -> str:
    L = []
    c = res.get("casting")
    L.append(f"machine: {os.cpu_count()} cores, load average at start {res['load'][0]:.2f}, "
             f"at end {res['load'][1]:.2f} (shared machine: other jobs compete for the cores)")
    if c:
        L.extend(casting_lines(c))
    b = res.get("builds")
    if b:
        L.append("")
        L.append("2. Scene build (mesh + BVH) vs the native commit (target <= 2x)")
        L.append(f"   {'DEM':>7s}{'triangles':>11s}{'mesh s':>8s}{'copy s':>8s}{'BVH s':>8s}{'ours s':>8s}"
                 f"{'native s':>10s}{'ratio':>7s}")
        for r in b:
            ours = r["mesh_s"] + r["copy_s"] + r["commit_s"]
            L.append(f"   {r['size']:>5d}^2{r['triangles'] / 1e6:>9.1f} M{r['mesh_s']:8.2f}{r['copy_s']:8.2f}"
                     f"{r['commit_s']:8.2f}{ours:8.2f}{r['native_commit_s']:10.2f}{ours / r['native_commit_s']:7.2f}")
    p = res.get("pulses")
    if p:
        L.append("")
        L.append(f"3. Pulses/s (quickstart scene, {p[0]['pulses']} pulses, 1024^2 DEM), real-time factor at 100 Hz")
        L.append(f"   {'rays/beam':>9s}{'loop pulses/s':>15s}{'RT factor':>11s}{'raycast s':>11s}{'physics s':>11s}"
                 f"{'terrain+mesh s':>16s}{'e2e pulses/s':>14s}")
        for r in p:
            L.append(f"   {r['rays_per_beam']:>9d}{r['loop_pulses_per_s']:>15.0f}{r['realtime_factor_100hz']:>11.1f}"
                     f"{r['raycast_s']:>11.2f}{r['physics_s']:>11.2f}{r['terrain_s'] + r['mesh_and_bvh_s']:>16.2f}"
                     f"{r['e2e_pulses_per_s']:>14.0f}")
    q = res.get("quickstart")
    if q:
        L.append(f"   `sim run scenes/quickstart.toml` (10 s, 37 rays/beam, incl. import, recording, renders): "
                 f"{q['sim_run_wall_s']:.1f} s wall (target < 10 s: {'met' if q['sim_run_wall_s'] < 10 else 'missed'})")
    dsc = res.get("descent")
    if dsc:
        t = dsc["tiling"]
        L.append("")
        L.append(f"4. Long descent: {dsc['distance_km']:.0f} km, {dsc['pulses']} pulses, 30720^2 synthetic map (10 m), "
                 f"memory limit {dsc['memory_limit']}")
        L.append(f"   peak RSS {dsc['peak_rss_mb']:.0f} MB (limit {dsc['limit_mb']:.0f} MB: "
                 f"{'under' if dsc['peak_rss_mb'] < dsc['limit_mb'] else 'OVER'}); wall {dsc['wall_s']:.0f} s "
                 f"(simulate {dsc['sim_s']:.0f} s); tiles built {t['tiles_built']} of {t['n_tiles']}, evicted "
                 f"{t['tiles_evicted']}, peak tile cache {t['peak_cache_bytes'] / 1e6:.0f} MB of "
                 f"{t['cache_limit_bytes'] / 1e6:.0f} MB; swath DEM {dsc['swath_dem_shape']}")
    s = res.get("scaling")
    if s:
        L.append("")
        L.append("5. How cost grows")
        for line in s:
            L.append("   " + line)
    return "\n".join(L)


def scaling_lines(res) -> list[str]:
    out = []
    if res.get("builds"):
        b = res["builds"]
        out.append("DEM size:        " + "  ".join(f"{r['size']}^2: build {r['mesh_s'] + r['copy_s'] + r['commit_s']:.1f} s "
                                                   f"({1e9 * (r['mesh_s'] + r['copy_s'] + r['commit_s']) / r['triangles']:.0f} ns/tri)"
                                                   for r in b))
    if res.get("pulses"):
        p = res["pulses"]
        out.append("rays per beam:   " + "  ".join(f"{r['rays_per_beam']}: {1e3 / r['loop_pulses_per_s']:.2f} ms/pulse "
                                                   f"(cast {1e3 * r['raycast_s'] / r['pulses']:.2f}, physics "
                                                   f"{1e3 * r['physics_s'] / r['pulses']:.2f})" for r in p))
    if res.get("descent"):
        mk = res["descent"]["marks"]
        picks = [m for m in mk if m[1] > 0][:: max(1, len(mk) // 5)] + [mk[-1]]
        out.append("trajectory:      " + "  ".join(f"{km:.0f} km: {s:.0f} s" for _, km, s in picks)
                   + "  (wall time of the tiled descent vs distance flown)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1024^2 casting, builds up to 2048^2, no descent")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (medians are reported)")
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--memory-limit", default="3GB", help="limit for the 200 km descent")
    ap.add_argument("--descent-duration", type=float, default=0.0, help="shorten the descent (s; 0 = whole)")
    ap.add_argument("--skip", default="",
                    help="comma list of sections to skip: casting,others,builds,pulses,descent,growth")
    ap.add_argument("--json", type=Path, help="also write the raw numbers here")
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    if args.quick:
        skip.add("descent")
    res = {"load": [os.getloadavg()[0], 0.0], "argv": sys.argv[1:]}
    with tempfile.TemporaryDirectory(prefix="sim_bench_") as tmp:
        work = Path(tmp)
        exe = build_native(work)
        if "descent" not in skip:  # first, while this process is still small
            print("4. 200 km descent (tiled; a few minutes) ...", flush=True)
            from sim.terrain.tiles import parse_memory_size

            t0 = time.perf_counter()
            d = bench_descent(work, args.memory_limit, args.descent_duration)
            d["limit_mb"] = parse_memory_size(args.memory_limit) / 2**20
            d["peak_rss_mb"] = d["vm_hwm_mb"]  # the child's own peak resident size (MiB)
            d["bench_wall_s"] = time.perf_counter() - t0
            res["descent"] = d
        if "casting" not in skip:
            print("1. ray casting ...", flush=True)
            res["casting"] = bench_casting(exe, 1024 if args.quick else 2048, args.rays, args.threads,
                                           3 if args.quick and args.rounds == 5 else args.rounds, work,
                                           others="others" not in skip)
        if "builds" not in skip:
            print("2. scene builds ...", flush=True)
            res["builds"] = bench_builds(exe, (1024, 2048) if args.quick else (1024, 2048, 4096), args.threads, work)
        if "pulses" not in skip:
            print("3. pulses/s ...", flush=True)
            res["pulses"] = bench_pulses((1, 37, 128), 10.0)
            res["quickstart"] = bench_quickstart(work)
    res["load"][1] = os.getloadavg()[0]
    res["scaling"] = scaling_lines(res)
    print()
    print(report(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
