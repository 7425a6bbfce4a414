"""Compile every numba kernel of the pipeline ahead of the first run (``sim compile``).

The ray, waveform, terrain and onboard-map loops are compiled by :mod:`numba` on a machine's
first use and cached beside their modules (``__pycache__``, or ``NUMBA_CACHE_DIR``); later
processes load the machine code. Compiling takes ~6 CPU-s, serially (numba's compiler lock),
so a first ``sim run`` would take twice as long as every later one. :func:`compile_kernels`
does that compiling once, at install time, the way a package with a C extension compiles it
when it is installed: it runs the real pipeline (:func:`sim.run.run_scene`) on small built-in
scenes that reach every kernel with the argument types a run passes (APD and photon-counting
detectors, both ray backends, per-ray output), writing into a temporary folder that is
removed afterwards.

A kernel already in the cache is loaded, not compiled again, so running it twice is cheap.
"""

from __future__ import annotations

import copy
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PRECOMPILE_SCENES", "CompileReport", "compile_kernels", "compiled_in_this_process"]

_BASE = {
    "schema_version": 1, "seed": 1, "duration_s": 0.05,
    "dem": {"synthetic": {"pixel_size_m": 20.0, "size_px": [96, 96], "center_lat_deg": -85.0,
                          "center_lon_deg": 45.0, "max_crater_diameter_m": 400.0, "regional_relief_m": 100.0}},
    "onboard_map": {"pixel_size_m": 20.0, "distortion_px": 1.0, "distortion_length_m": 400.0},
    "trajectory": {"kind": "linear", "start_lat_deg": -85.0, "start_lon_deg": 45.0, "start_altitude_m": 3000.0,
                   "heading_deg": 180.0, "ground_speed_mps": 100.0, "vertical_speed_mps": 0.0, "pitch_deg": 0.0},
    "lidar": {"prf_hz": 100.0, "rays_per_beam": 7, "detector": "apd", "min_range_m": 100.0, "max_range_m": 30000.0},
    "output": {"dir": "out", "per_ray": False, "waveforms": False, "rerun": False, "exr": False},
}

#: ``(name, overrides of the base scene)``: together they reach every compiled kernel.
PRECOMPILE_SCENES: tuple[tuple[str, dict], ...] = (
    ("apd", {}),
    ("photon_counting", {"lidar": {"detector": "photon_counting", "threshold_pe": 2.0}}),
    ("open3d_per_ray", {"raycast": {"backend": "open3d"}, "output": {"per_ray": True, "waveforms": True}}),
)


@dataclass(frozen=True)
class CompileReport:
    """What :func:`compile_kernels` did.

    Attributes
    ----------
    scenes : tuple of str
        Names of the built-in scenes run (:data:`PRECOMPILE_SCENES`).
    wall_s : float
        Wall time of the whole call [s].
    cache_dirs : tuple of str
        The folders numba keeps the machine code in (each kernel module's ``__pycache__``
        folder, or under ``NUMBA_CACHE_DIR`` or numba's user-wide cache when that is not
        writable), as the kernels' dispatchers report them.
    """

    scenes: tuple[str, ...]
    wall_s: float
    cache_dirs: tuple[str, ...]


def _merged(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def compile_kernels(*, progress=None) -> CompileReport:
    """Run the built-in scenes so that numba compiles (or loads) every kernel of the pipeline.

    Parameters
    ----------
    progress : callable(str), optional
        Called with each scene's name before it runs.

    Returns
    -------
    CompileReport
    """
    from sim.run import run_scene
    from sim.scene import parse_scene

    t0 = time.perf_counter()
    names = []
    with tempfile.TemporaryDirectory(prefix="sim-compile-") as tmp:
        for name, extra in PRECOMPILE_SCENES:
            if progress is not None:
                progress(name)
            data = _merged(_BASE, {"name": f"precompile_{name}", **extra})
            scene = parse_scene(data, base_dir=Path(tmp), source=f"<built-in scene {name}>")
            run_scene(scene, dest=Path(tmp) / name)
            names.append(name)
    dirs = sorted({d.stats.cache_path for d in _sim_dispatchers() if d.stats.cache_path})
    return CompileReport(scenes=tuple(names), wall_s=time.perf_counter() - t0, cache_dirs=tuple(dirs))


def _sim_dispatchers() -> list:
    """The numba dispatchers defined in the simulator's imported modules."""
    from numba.core.dispatcher import Dispatcher

    out = []
    for mod_name, mod in list(sys.modules.items()):
        if mod_name.startswith("sim.") and mod is not None:
            out += [obj for obj in list(vars(mod).values()) if isinstance(obj, Dispatcher)]
    return out


def compiled_in_this_process() -> list[str]:
    """Names of the simulator's numba kernels this process compiled instead of loading from the cache.

    Read from each already imported kernel's dispatcher statistics (``stats.cache_misses``);
    empty when every kernel came from the cache (or none ran).

    Returns
    -------
    list of str
        ``module.function`` names, sorted.
    """
    return sorted({f"{d.__module__}.{d.__name__}" for d in _sim_dispatchers() if sum(d.stats.cache_misses.values())})
