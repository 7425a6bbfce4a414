"""``sim compile``: compile the pipeline's kernels once, so that the first ``sim run`` is as fast as later ones."""

from __future__ import annotations

import sys

from sim.precompile import compile_kernels


def cmd_compile(args) -> int:
    def show(name: str) -> None:
        if not args.quiet:
            print(f"compiling: built-in scene {name!r}", file=sys.stderr, flush=True)

    report = compile_kernels(progress=show)
    print(f"compiled kernels ({', '.join(report.scenes)}) in {report.wall_s:.1f} s; machine code cached in "
          + ", ".join(report.cache_dirs))
    return 0


def add_parser(sub) -> None:
    """Add ``compile``."""
    s = sub.add_parser("compile", help="compile (or load) every compiled kernel once, e.g. right after install",
                       description="Run small built-in scenes so that numba compiles every kernel of the pipeline "
                                   "and caches the machine code; later runs load it. Nothing is written outside the "
                                   "cache.")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_compile)
