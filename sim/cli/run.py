"""``sim run SCENE``: simulate a scene and write its dataset (plus recording and renders)."""

from __future__ import annotations

import errno
import sys
from pathlib import Path

from sim.output.dataset import DatasetError
from sim.precompile import compiled_in_this_process
from sim.run import run_scene, summary_line
from sim.scene import MIN_MEMORY_LIMIT_GB, SceneError, expand_user_path, load_scene, parse_scene
from sim.terrain.tiles import parse_memory_size


def terminate_on_sigterm() -> None:
    """SIGTERM (batch schedulers, ``kill``) unwinds like Ctrl-C, so a run removes its staging directory."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def _run_writing(run_scene, scene, **kwargs):
    """``run_scene`` with a full disk or a read-only/forbidden output.dir reported as bad input (exit 2)."""
    terminate_on_sigterm()
    try:
        return run_scene(scene, **kwargs)
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.EFBIG,
                         errno.EBUSY, errno.ELOOP):
            raise DatasetError(f"output.dir: {scene.output.dir}: cannot write the dataset ({err}); nothing was "
                               "written") from None
        raise


def _revalidated(scene, *, source: str):
    """The scene after command-line overrides, checked like a scene file (a bad override is exit 2)."""
    data = scene.model_dump(mode="json", exclude={"scene_path"}, exclude_unset=True)
    checked = parse_scene(data, base_dir=scene.scene_path.parent if scene.scene_path else None,
                          source=f"{source} (with command-line overrides)")
    return checked.model_copy(update={"scene_path": scene.scene_path})


def cmd_run(args) -> int:
    scene = load_scene(args.scene)
    if args.output is not None:  # "-o ''" is an error, not "use the scene's output.dir"
        out_dir = expand_user_path(args.output, key="-o/--output", source="command line").absolute()
        scene = scene.model_copy(update={"output": scene.output.model_copy(update={"dir": out_dir})})
    if args.duration_s is not None:
        scene = scene.model_copy(update={"duration_s": float(args.duration_s)})
    if args.backend:
        scene = scene.model_copy(update={"raycast": scene.raycast.model_copy(update={"backend": args.backend})})
    if getattr(args, "memory_limit", None):
        try:
            limit_gb = parse_memory_size(args.memory_limit) / 1e9
        except ValueError as err:
            raise SceneError(f"--memory-limit: {err}") from None
        if limit_gb < MIN_MEMORY_LIMIT_GB:
            raise SceneError(f"--memory-limit: {args.memory_limit} is {limit_gb * 1e3:g} MB; allowed: at least "
                             f"{MIN_MEMORY_LIMIT_GB * 1e3:g} MB (half of it caches built terrain tiles)")
        scene = scene.model_copy(update={"tiling": scene.tiling.model_copy(update={"memory_limit_gb": limit_gb})})
    scene = _revalidated(scene, source=str(args.scene))
    path = _run_writing(run_scene, scene, progress=not args.quiet or args.progress)
    print(f"dataset: {path}")
    for f in ("recording.rrd",):
        if (path / f).exists():
            print(f"rerun recording: {path / f}  (open with: sim view {path})")
    exrs = sorted(path.glob("*.exr"))
    if exrs:
        print("renders: " + ", ".join(str(p) for p in exrs))
    print(summary_line(path))
    compiled = compiled_in_this_process() if "numba" in sys.modules else []
    if compiled:
        print(f"note: this run compiled {len(compiled)} numba kernels (a machine's first run, or changed kernel "
              "sources); later runs load them from the cache, and `sim compile` does it ahead of time",
              file=sys.stderr)
    return 0




def add_parser(sub) -> None:
    """Add ``run SCENE [-o DIR] [--backend B] [--memory-limit SIZE] [--duration-s S]``."""
    r = sub.add_parser("run", help="simulate a scene and write its dataset")
    r.add_argument("scene", type=Path)
    r.add_argument("-o", "--output", help="dataset directory (default: the scene's output.dir)")
    r.add_argument("--backend", choices=["embree", "open3d"], help="override raycast.backend")
    r.add_argument("--memory-limit", metavar="SIZE",
                   help="memory budget, e.g. 3GB (overrides tiling.memory_limit_gb; large DEMs are tiled to fit it)")
    r.add_argument("--duration-s", type=float, help="override duration_s (e.g. a quick look at a long scene)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress (stage names and pulse bar)")
    r.add_argument("--progress", action="store_true", help="progress even with --quiet")
    r.set_defaults(func=cmd_run)
