"""``sim compile`` compiles every kernel a run needs: after it, a run in a new process compiles nothing.

Each process gets its own empty numba cache (``NUMBA_CACHE_DIR``), so the check does not depend
on what earlier tests left in the package's ``__pycache__`` folders. numba's cache debug output
(``NUMBA_DEBUG_CACHE``) names every function it compiles and saves ("data saved") and every one
it loads ("data loaded").
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import tiny_campaign_scene

REPO = Path(__file__).resolve().parents[1]
SIM = [sys.executable, "-m", "sim"]

#: A photon-counting run with per-ray output on the suite's small synthetic pass.
PC_SCENE = tiny_campaign_scene("pc", extra="""
[lidar]
detector = "photon_counting"
threshold_pe = 2.0
rays_per_beam = 19
[output]
per_ray = true
""")


def _run(args, cache: Path, *, debug: bool = False) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    if debug:
        env["NUMBA_DEBUG_CACHE"] = "1"
    r = subprocess.run([*SIM, *args], capture_output=True, text=True, cwd=REPO, env=env, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _saved(out: str) -> list[str]:
    return re.findall(r"\[cache\] data saved to '([^']+)'", out)


@pytest.mark.slow
def test_compile_then_runs_compile_nothing(tmp_path):
    cache = tmp_path / "numba_cache"
    # without sim compile, a run on an empty cache compiles (the check below can fail)
    cold = _run(["run", "scenes/quickstart.toml", "-q", "--duration-s", "0.1", "-o", str(tmp_path / "cold")],
                tmp_path / "other_cache", debug=True)
    assert len(_saved(cold.stdout + cold.stderr)) >= 5
    assert "note: this run compiled" in cold.stderr and "sim compile" in cold.stderr

    r = _run(["compile"], cache)
    assert "compiled kernels" in r.stdout and str(cache) in r.stdout
    assert any(cache.iterdir())

    scene = tmp_path / "pc.toml"
    scene.write_text(PC_SCENE)
    for args in (["run", "scenes/quickstart.toml", "-q", "--duration-s", "0.1", "-o", str(tmp_path / "qs")],
                 ["run", str(scene), "-q", "-o", str(tmp_path / "pc")]):
        out = _run(args, cache, debug=True)
        text = out.stdout + out.stderr
        assert "data loaded" in text
        assert _saved(text) == [], f"{args}: compiled after sim compile: {_saved(text)}"
        assert "note: this run compiled" not in out.stderr
        assert (tmp_path / args[-1]).exists()

    # a second sim compile loads everything and compiles nothing
    again = _run(["compile", "-q"], cache, debug=True)
    assert _saved(again.stdout + again.stderr) == []
