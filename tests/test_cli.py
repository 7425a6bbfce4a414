"""The command line as a user runs it: console script and python -m sim, exit codes 0/2/1."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SIM = [sys.executable, "-m", "sim"]


def run(*args, cwd=REPO):
    return subprocess.run([*SIM, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def small_scene(tmp_path: Path, **extra) -> Path:
    text = f'''
name = "cli"
seed = 4
duration_s = 0.3
[dem.synthetic]
size_px = [192, 192]
center_lat_deg = -85.0
[trajectory]
kind = "linear"
start_lat_deg = -84.98
start_altitude_m = 6000.0
pitch_deg = 10.0
ground_speed_mps = 500.0
[lidar]
rays_per_beam = 3
[output]
dir = "out"
rerun = false
exr = false
'''
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return p


def test_run_and_inspect(tmp_path):
    p = small_scene(tmp_path)
    r = run("run", str(p))
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    assert f"dataset: {out}" in r.stdout and "30 pulses" in r.stdout
    r2 = run("inspect", str(out), "--verify")
    assert r2.returncode == 0, r2.stderr
    assert "shots: 30" in r2.stdout and "verify: ok" in r2.stdout and "polar stereographic" in r2.stdout


def test_console_script_and_schema():
    exe = Path(sys.executable).parent / "sim"
    assert exe.exists(), "console script `sim` is installed by pyproject.toml"
    r = subprocess.run([str(exe), "schema"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    schema = json.loads(r.stdout)
    assert "lidar" in schema["properties"]


def test_bad_input_exit_2_and_nothing_written(tmp_path):
    p = small_scene(tmp_path)
    p.write_text(p.read_text().replace("rays_per_beam = 3", "rays_per_beam = 0"))
    r = run("run", str(p))
    assert r.returncode == 2
    assert "lidar.rays_per_beam" in r.stderr and "greater than or equal to 1" in r.stderr
    assert not (tmp_path / "out").exists()
    assert [x.name for x in tmp_path.iterdir()] == ["scene.toml"]
    r = run("inspect", str(tmp_path))
    assert r.returncode == 2 and "no manifest.json" in r.stderr
    r = run("run", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "not found" in r.stderr


def test_internal_failure_exit_1(tmp_path, monkeypatch):
    from sim import cli

    def boom(args):
        raise RuntimeError("boom")

    parser = cli.build_parser()
    args = parser.parse_args(["schema"])
    # main() maps an unexpected exception to exit 1 with a traceback on stderr
    monkeypatch.setattr(cli, "build_parser", lambda *commands: _Parser(args, boom))
    assert cli.main(["schema"]) == 1


class _Parser:
    def __init__(self, args, fn):
        args.func = fn
        self.args = args

    def parse_args(self, argv):
        return self.args


def _every_command_bad_input(tmp_path: Path) -> dict[str, list[str]]:
    """One bad input per command (a missing or damaged file, an empty results folder, a bad option)."""
    missing = str(tmp_path / "missing.toml")
    (tmp_path / "empty").mkdir()
    garbage = tmp_path / "garbage" / "results.parquet"
    garbage.parent.mkdir()
    garbage.write_bytes(b"not parquet" * 10)
    return {
        "run": ["run", missing], "inspect": ["inspect", str(tmp_path / "nope")],
        "inspect --verify": ["inspect", "--verify", str(tmp_path / "nope")], "view": ["view", str(tmp_path / "nope")],
        "render": ["render", missing, "--pose", "-85,45,15000,180,30"],
        "render --pose": ["render", str(REPO / "scenes" / "quickstart.toml"), "--pose", "x"],
        "gallery": ["gallery", "--out", str(tmp_path / "g"), missing], "linkbudget": ["linkbudget", missing],
        "campaign run": ["campaign", "run", missing], "campaign expand": ["campaign", "expand", missing],
        "campaign case": ["campaign", "case", missing, "0"],
        "campaign report (empty dir)": ["campaign", "report", str(tmp_path / "empty")],
        "campaign report (not parquet)": ["campaign", "report", str(garbage.parent)],
        "bench pulses": ["bench", "pulses", missing], "schema": ["schema", "--bogus"], "compile": ["compile", "--bogus"],
        "trn": ["trn", str(tmp_path / "empty")],
    }


def test_every_command_exits_2_on_bad_input(tmp_path, capsys):
    from sim.cli import build_parser, main

    cases = _every_command_bad_input(tmp_path)
    # every registered command is tried
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    assert set(sub.choices) == {c.split()[0] for c in cases}
    for what, argv in cases.items():
        try:
            rc = main(argv)
        except SystemExit as err:  # argparse usage errors
            rc = err.code
        err = capsys.readouterr().err
        assert rc == 2, f"{what}: exit {rc}\n{err}"
        assert ("error" in err or "problem" in err) and "Traceback" not in err, f"{what}: {err}"
    assert not (tmp_path / "g").exists()


def test_campaign_expand_says_how_to_see_every_case(capsys):
    from sim.cli import main

    f = REPO / "scenes" / "campaigns" / "table6_1_small.toml"
    assert main(["campaign", "expand", str(f), "--show", "3"]) == 0
    out = capsys.readouterr().out
    n = int(out.split(" cases,")[0].rsplit(" ", 1)[1])
    assert n > 3 and f"{n - 3} more not shown" in out and "--all" in out
    assert main(["campaign", "expand", str(f), "--all"]) == 0
    out = capsys.readouterr().out
    assert "more not shown" not in out and len([ln for ln in out.splitlines() if ln.startswith("  ")]) == n
