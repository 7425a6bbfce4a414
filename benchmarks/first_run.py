"""The quickstart's first run on a machine, with and without ``sim compile`` (issue 15, point 3).

    python benchmarks/first_run.py [--rounds 3]

Each round gives every case its own empty numba cache (``NUMBA_CACHE_DIR`` in a temporary
folder), so "first run" means what it does on a new machine; the cases run interleaved and
the medians are printed, in wall seconds and in CPU seconds of the child process (user +
system), beside the load average:

* ``sim run`` on an empty cache (the run compiles every kernel it needs itself);
* ``sim compile`` on an empty cache (the install step of the README's commands), then the
  first ``sim run`` after it;
* the next ``sim run`` (warm cache).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SIM = [sys.executable, "-m", "sim"]


def _timed(args: list[str], env: dict) -> tuple[float, float]:
    """(wall s, child CPU s) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True, text=True, cwd=REPO, env=env)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scene", default=str(REPO / "scenes" / "quickstart.toml"))
    args = ap.parse_args(argv)
    cases = ("run, empty cache", "sim compile, empty cache", "first run after sim compile", "next run")
    res: dict[str, list[tuple[float, float]]] = {c: [] for c in cases}
    loads = []
    with tempfile.TemporaryDirectory(prefix="sim-first-run-") as tmp:
        for r in range(args.rounds):
            loads.append(os.getloadavg()[0])
            out = str(Path(tmp) / "out")
            run = [*SIM, "run", args.scene, "-q", "-o", out]
            env_a = {**os.environ, "NUMBA_CACHE_DIR": str(Path(tmp) / f"a{r}")}
            env_b = {**os.environ, "NUMBA_CACHE_DIR": str(Path(tmp) / f"b{r}")}
            res[cases[0]].append(_timed(run, env_a))
            res[cases[1]].append(_timed([*SIM, "compile", "-q"], env_b))
            res[cases[2]].append(_timed(run, env_b))
            res[cases[3]].append(_timed(run, env_b))
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{c} {res[c][-1][0]:.2f} s" for c in cases),
                  file=sys.stderr, flush=True)
    print(f"machine: {os.cpu_count()} cores; load average (1 min) before each round: "
          + ", ".join(f"{x:.2f}" for x in loads))
    print(f"scene: {args.scene}; medians over {args.rounds} interleaved rounds, each case on its own numba cache")
    print(f"   {'case':34s} {'wall s':>8s} {'CPU s':>8s}   (all rounds, wall)")
    for c in cases:
        w = statistics.median(x[0] for x in res[c])
        cpu = statistics.median(x[1] for x in res[c])
        print(f"   {c:34s} {w:8.2f} {cpu:8.2f}   " + " / ".join(f"{x[0]:.2f}" for x in res[c]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
