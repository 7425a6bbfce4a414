"""What a run tells its user: the start's height above the terrain, why a run saw no terrain,
and plain numbers (no numpy reprs) in messages and file headers."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from sim.output.diagnostics import height_above_terrain_m
from sim.run import run_scene, summary_line
from sim.scene import SceneError, parse_scene
from sim.simulate import simulate

R = 1737400.0


def scene(tmp_path, **over):
    d = {"name": "diag", "seed": 5, "duration_s": 0.5,
         "dem": {"synthetic": {"size_px": [256, 256], "pixel_size_m": 20.0, "center_lat_deg": -85.0}},
         "trajectory": {"kind": "linear", "start_lat_deg": -85.0, "start_altitude_m": 8000.0, "pitch_deg": 0.0,
                        "ground_speed_mps": 500.0},
         "lidar": {"rays_per_beam": 1}, "output": {"dir": str(tmp_path / "out"), "rerun": False, "exr": False}}
    for k, v in over.items():
        d[k] = {**d.get(k, {}), **v} if isinstance(v, dict) else v
    return parse_scene(d)


def test_summary_prints_height_above_the_terrain_under_the_start(tmp_path):
    sc = scene(tmp_path)
    out = run_scene(sc)
    m = json.loads((out / "manifest.json").read_text())["summary"]
    res = simulate(sc)
    ground = res.dem.elevation_at_map(*res.dem.map_from_body(res.states.pos_body_m[:1])[:2])[0]
    assert np.isfinite(ground)
    # closed form: the start is 8000 m above the sphere, the terrain under it at `ground`
    assert m["start_height_above_sphere_m"] == pytest.approx(8000.0, abs=1e-3)
    assert m["start_height_above_terrain_m"] == pytest.approx(8000.0 - ground, abs=1e-3)
    assert m["no_hit_reason"] is None
    assert f"start {8000.0 - ground:.0f} m above the terrain under it (8000 m above the sphere)" in summary_line(out)
    # nadir: the first hit is straight below, at the same terrain height (to the mesh's interpolation)
    assert m["first_hit_elev_m"] == pytest.approx(ground, abs=2.0)


def test_height_above_terrain_is_nan_off_the_dem(tmp_path):
    res = simulate(scene(tmp_path))
    from sim.geometry import body_from_latlon

    p = body_from_latlon(np.radians(-60.0), 0.0, 1000.0, R)
    assert np.isnan(height_above_terrain_m(res.dem, p[None])[0])


@pytest.mark.parametrize("case, over, reason", [
    ("range gate", {"lidar": {"max_range_m": 3000.0}}, r"range gate: the beams reach the terrain at \d+-\d+ m "
                                                        r"slant range, beyond lidar\.max_range_m = 3000 m"),
    ("pointing", {"lidar": {"boresight": [0.0, 0.0, -1.0]}}, r"pointing: the beams never point at the ground"),
    ("pointing off the map", {"trajectory": {"pitch_deg": 80.0}}, r"pointing: the beams reach the body outside the DEM"),
    ("outside", {"trajectory": {"start_lat_deg": -84.8}}, r"trajectory outside the DEM"),
])
def test_a_run_with_no_hit_warns_with_its_reason(tmp_path, case, over, reason):
    sc = scene(tmp_path, **over)
    with pytest.warns(RuntimeWarning, match=reason):
        out = run_scene(sc)
    m = json.loads((out / "manifest.json").read_text())["summary"]
    assert m["hits"] == 0 and re.search(reason, m["no_hit_reason"])
    assert "warning: no beam hit the terrain: " in summary_line(out)


def test_far_outside_error_prints_plain_numbers(tmp_path):
    sc = scene(tmp_path, trajectory={"start_lat_deg": -60.0})
    with pytest.raises(SceneError, match=r"far outside the DEM") as err:
        simulate(sc)
    msg = str(err.value)
    assert "np." not in msg and "[" not in msg
    assert re.search(r"DEM centre lat -85\.0+, lon 45\.0+ deg", msg)


def test_frame_exr_header_has_no_numpy_reprs(tmp_path):
    import OpenEXR

    out = run_scene(scene(tmp_path, output={"exr": True}))
    with OpenEXR.File(str(out / "frame.exr")) as f:
        texts = {k: v for k, v in f.header().items() if isinstance(v, str)}
    assert texts and not [k for k, v in texts.items() if "np." in v or "array(" in v]
    assert re.search(r"t = \d+(\.\d+)? s", texts["sim.pose_source"])


def test_a_sunlit_run_at_the_default_threshold_warns_about_its_false_alarms(tmp_path):
    """Sun at 20 deg, the default 20 pe threshold, 15 km up: the solar background crosses it before many
    echoes, and the summary says so and what to set; the dark run and the run with the threshold
    placed by a false-alarm rate (lidar.false_alarm_rate_hz) do not warn."""
    lit = scene(tmp_path / "lit", sun={"elevation_deg": 20.0, "azimuth_deg": 90.0}, lidar={"rays_per_beam": 7},
                trajectory={"start_altitude_m": 15000.0})
    out = run_scene(lit)
    line = summary_line(out)
    s = json.loads((out / "manifest.json").read_text())["summary"]
    assert s["false_alarms_first"] > 0.1 * s["shots"]
    assert "warning: " in line and "false alarm as their first return" in line and "lidar.false_alarm_rate_hz" in line
    for sc in (scene(tmp_path / "dark", lidar={"rays_per_beam": 7}),
               scene(tmp_path / "far", sun={"elevation_deg": 20.0, "azimuth_deg": 90.0},
                     lidar={"rays_per_beam": 7, "false_alarm_rate_hz": 10.0}, trajectory={"start_altitude_m": 15000.0})):
        out = run_scene(sc)
        s = json.loads((out / "manifest.json").read_text())["summary"]
        assert s["false_alarms_first"] <= 0.1 * s["shots"]
        assert "false alarm as their first return" not in summary_line(out)
