"""The whole pipeline through the real ray caster, against closed forms and invariants."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from affine import Affine
from scipy import stats

from sim.scene import parse_scene
from sim.setup import detector_params
from sim.simulate import simulate
from sim.terrain.dem import polar_stereographic_crs
from sim.sensor.waveform import FWHM_PER_SIGMA, gardner_rms_spread_m

R = 1737400.0
C = 299_792_458.0
NAV_OFF = {"position_bias_m": [0, 0, 0], "position_noise_m": [0, 0, 0], "velocity_bias_mps": [0, 0, 0],
           "attitude_bias_deg": [0, 0, 0], "attitude_noise_deg": [0, 0, 0]}


def tiny(tmp_path, **over):
    d = {"name": "tiny", "seed": 5, "duration_s": 0.5,
         "dem": {"synthetic": {"size_px": [256, 256], "pixel_size_m": 20.0, "center_lat_deg": -85.0}},
         "trajectory": {"kind": "linear", "start_lat_deg": -84.97, "start_altitude_m": 8000.0, "pitch_deg": 10.0,
                        "ground_speed_mps": 1000.0},
         "lidar": {"rays_per_beam": 7}, "output": {"dir": str(tmp_path / "out"), "rerun": False, "exr": False}}
    for k, v in over.items():
        d[k] = {**d.get(k, {}), **v} if isinstance(v, dict) else v
    return parse_scene(d)


def test_noise_free_single_ray_detectors_equal_truth(tmp_path):
    sc = tiny(tmp_path, navigation=NAV_OFF, lidar={"rays_per_beam": 1, "range_noise_m": 0.0, "waveform_noise": False})
    res = simulate(sc)
    s = res.shots
    hit = s["hit"]
    assert hit.sum() == hit.size
    for det in ("range_first_m", "range_avg_m", "range_peak_m", "range_last_m"):
        assert np.max(np.abs(s[det][hit] - s["range_true_m"][hit])) < 1e-3, det
    pn = np.stack([s[f"point_nav_{a}"] for a in "xyz"], 1)
    hp = np.stack([s[f"hit_{a}"] for a in "xyz"], 1)
    assert np.max(np.linalg.norm(pn - hp, axis=1)) < 1e-3
    assert np.allclose(s["point_nav_elev_m"], s["hit_elev_m"], atol=1e-3)
    assert np.allclose(s["point_nav_map_x_m"], s["map_x_m"], atol=1e-3)
    # hit lies on the DEM surface: bilinear DEM height at the hit's map point (within mesh interpolation)
    z = res.dem.elevation_at_map(s["map_x_m"], s["map_y_m"])
    assert np.max(np.abs(z - s["hit_elev_m"])) < 5.0


def _tilted_plane_tif(path, *, slope_deg, pixel_m=5.0, n=400, center_lat_deg=-85.0, base_m=0.0):
    crs = polar_stereographic_crs(center_lat_deg=center_lat_deg, center_lon_deg=0.0, radius_m=R)
    yc = 2 * R * np.tan(np.radians(90 + center_lat_deg) / 2)
    xs = (np.arange(n) + 0.5 - n / 2) * pixel_m
    h = (base_m + np.tile(np.tan(np.radians(slope_deg)) * xs, (n, 1))).astype(np.float32)
    prof = dict(driver="GTiff", width=n, height=n, count=1, dtype="float32", crs=crs.to_wkt(),
                transform=Affine(pixel_m, 0, -n * pixel_m / 2, 0, -pixel_m, yc + n * pixel_m / 2), nodata=np.nan)
    with rasterio.open(path, "w", **prof) as ds:
        ds.write(h, 1)


@pytest.mark.parametrize("slope_deg", [30.0, 45.0])
def test_tilted_plane_first_vs_average_return(tmp_path, slope_deg):
    """Average return = centre range (few cm); first return early by (sigma_p - sigma_sys) sqrt(2 ln A/V)."""
    tif = tmp_path / "plane.tif"
    _tilted_plane_tif(tif, slope_deg=slope_deg)
    sc = parse_scene({
        "name": "plane", "seed": 1, "duration_s": 0.2, "dem": {"path": str(tif)}, "navigation": NAV_OFF,
        "onboard_map": {"distortion_px": 0.0},
        "trajectory": {"kind": "linear", "start_lat_deg": -85.0, "start_lon_deg": 0.0, "heading_deg": 90.0,
                       "start_altitude_m": 5000.0, "pitch_deg": 0.0, "ground_speed_mps": 50.0},
        "lidar": {"rays_per_beam": 256, "divergence_mrad": 2.0, "range_noise_m": 0.0, "waveform_noise": False,
                  "fov_mrad": 10.0},
        "output": {"dir": str(tmp_path / "o"), "rerun": False, "exr": False}})
    s = simulate(sc).shots
    assert s["hit"].all() and s["ray_hit_fraction"].min() == 1.0
    inc = np.radians(s["incidence_deg"])
    assert np.allclose(np.degrees(inc), slope_deg, atol=0.3)
    r0 = s["range_true_m"]
    assert np.max(np.abs(s["range_avg_m"] - r0)) < 0.05
    det = detector_params(sc)
    sig_sys = C / 2 * np.hypot(6e-9 / FWHM_PER_SIGMA, det.receiver_rms_s(6.0))
    sig_geom = gardner_rms_spread_m(range_m=r0, rms_half_angle_rad=2e-3 / 4, slope_rad=inc)
    sig_p = np.hypot(sig_geom, sig_sys)
    assert np.allclose(s["echo_width_m"], sig_p, rtol=0.10)
    lead = r0 - s["range_first_m"]
    pred = (sig_p - sig_sys) * np.sqrt(2 * np.log(s["peak_amplitude_pe"] / sc.lidar.threshold_pe))
    assert np.all(lead > 0)
    assert np.mean(lead) == pytest.approx(np.mean(pred), rel=0.20)


def test_sensor_below_the_sphere_above_deep_terrain(tmp_path):
    """Polar terrain km below the sphere: a negative start altitude is a valid pass, below the ground is not."""
    from sim.scene import SceneError

    tif = tmp_path / "deep.tif"
    _tilted_plane_tif(tif, slope_deg=0.0, base_m=-4000.0)

    def scene(alt_m):
        return parse_scene({
            "name": "deep", "seed": 1, "duration_s": 0.1, "dem": {"path": str(tif)}, "navigation": NAV_OFF,
            "onboard_map": {"distortion_px": 0.0},
            "trajectory": {"kind": "linear", "start_lat_deg": -85.0, "start_lon_deg": 0.0, "start_altitude_m": alt_m,
                           "pitch_deg": 0.0, "ground_speed_mps": 50.0},
            "lidar": {"rays_per_beam": 1, "range_noise_m": 0.0, "waveform_noise": False},
            "output": {"dir": str(tmp_path / "o"), "rerun": False, "exr": False}})

    s = simulate(scene(-1000.0)).shots
    assert s["hit"].all()
    # nadir from 1000 m below the sphere to the sphere of radius R - 4000 m: 3000 m
    np.testing.assert_allclose(s["range_true_m"], 3000.0, atol=1e-3, rtol=0)
    np.testing.assert_allclose(s["hit_elev_m"], -4000.0, atol=1e-3, rtol=0)
    with pytest.raises(SceneError, match="below the terrain"):
        simulate(scene(-4500.0))


def test_range_noise_statistics_through_the_pipeline(tmp_path):
    sc = tiny(tmp_path, duration_s=100.0, navigation=NAV_OFF,
              trajectory={"kind": "linear", "start_lat_deg": -85.0, "ground_speed_mps": 10.0, "pitch_deg": 0.0},
              lidar={"rays_per_beam": 1, "range_noise_m": 0.9, "range_bias_m": 0.25, "waveform_noise": False})
    s = simulate(sc).shots
    assert s["shot_id"].size == 10_000
    for det in ("first", "avg"):
        noise = s[f"range_noise_{det}_m"]
        # measured range - truth - bias is exactly the labelled noise
        assert np.allclose(s[f"range_{det}_m"] - s["range_true_m"] - 0.25, noise, atol=1e-3)
        n = noise.size
        var = np.var(noise, ddof=1)
        lo, hi = stats.chi2.ppf([0.005, 0.995], n - 1) / (n - 1) * (0.9 / 3) ** 2
        assert lo < var < hi
    assert np.all(s["range_bias_m"] == 0.25)
    assert abs(np.corrcoef(s["range_noise_first_m"], s["range_noise_avg_m"])[0, 1]) < 0.05


def test_cross_backend_on_synthetic_and_real_terrain(tmp_path, ldem4):
    base = tiny(tmp_path, lidar={"rays_per_beam": 7}).model_dump()
    out = {}
    for backend in ("embree", "open3d"):
        sc = tiny(tmp_path, raycast={"backend": backend}, lidar={"rays_per_beam": 7})
        out[backend] = simulate(sc).shots
    a, b = out["embree"], out["open3d"]
    assert np.array_equal(a["hit"], b["hit"])
    assert np.nanmax(np.abs(a["range_true_m"] - b["range_true_m"])) < 0.01
    assert np.array_equal(a["detected_avg"], b["detected_avg"])
    assert np.nanmax(np.abs(a["range_avg_m"] - b["range_avg_m"])) < 0.01
    # real LOLA GDR (PDS3), a window near the south pole, viewed from 30 km
    real = {}
    for backend in ("embree", "open3d"):
        sc = parse_scene({
            "name": "ldem", "seed": 2, "duration_s": 2.0,
            "dem": {"path": str(ldem4), "window_px": [660, 100, 60, 80]},
            "onboard_map": {"distortion_px": 0.0},
            "trajectory": {"kind": "linear", "start_lat_deg": -79.0, "start_lon_deg": 35.0, "heading_deg": 180.0,
                           "start_altitude_m": 25000.0, "pitch_deg": 10.0},
            "lidar": {"rays_per_beam": 7, "max_range_m": 60000.0},
            "raycast": {"backend": backend},
            "output": {"dir": str(tmp_path / "l"), "rerun": False, "exr": False}})
        real[backend] = simulate(sc).shots
    a, b = real["embree"], real["open3d"]
    assert a["hit"].sum() > 150
    assert np.array_equal(a["hit"], b["hit"])
    assert np.nanmax(np.abs(a["range_true_m"] - b["range_true_m"])) < 0.01
    assert base["name"] == "tiny"


def test_multibeam_rows_and_min_range(tmp_path):
    sc = tiny(tmp_path, lidar={"rays_per_beam": 4, "beams": [[1.0, 0.0], [-1.0, 0.0]]})
    s = simulate(sc).shots
    n_p = sc.n_pulses
    assert s["shot_id"].size == 3 * n_p
    assert np.array_equal(s["beam_id"], np.tile(np.arange(3, dtype=np.int16), n_p))
    assert np.array_equal(s["shot_id"], np.repeat(np.arange(n_p), 3))
    # the extra beams are 1 mrad either side of the boresight
    d = np.stack([s[f"dir_{a}"] for a in "xyz"], 1).reshape(n_p, 3, 3)
    ang = np.arccos(np.clip(np.einsum("ni,ni->n", d[:, 0], d[:, 1]), -1, 1))
    assert np.allclose(ang, 1e-3, rtol=1e-6)
    sc2 = tiny(tmp_path, lidar={"min_range_m": 20000.0, "max_range_m": 30000.0})
    s2 = simulate(sc2).shots
    assert s2["hit"].all() and not s2["detected_avg"].any()


def test_albedo_raster_scales_the_signal(tmp_path):
    """An albedo raster aligned to the DEM: signal_pe scales with the albedo under the footprint."""
    from sim.terrain.source import load_dem, terrain_source

    base = tiny(tmp_path, navigation=NAV_OFF, lidar={"rays_per_beam": 1, "waveform_noise": False,
                                                     "range_noise_m": 0.0})
    dem = load_dem(terrain_source(base))
    rows = np.arange(dem.shape[0])
    bright = (rows // 8) % 2 == 1  # bands of 8 rows across the track: 0.1 / 0.4
    alb = np.where(bright[:, None], 0.4, 0.1).astype(np.float32) * np.ones(dem.shape, np.float32)
    tif = tmp_path / "albedo.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=dem.shape[1], height=dem.shape[0], count=1,
                       dtype="float32", crs=dem.crs_wkt, transform=dem.transform) as ds:
        ds.write(alb, 1)
    const = simulate(base).shots
    sc = parse_scene({**base.model_dump(mode="json", exclude={"scene_path"}),
                      "surface": {"albedo": 0.3, "albedo_path": str(tif)}})
    s = simulate(sc).shots
    row = dem.pixel_from_map(s["map_x_m"], s["map_y_m"])[0]
    expect = np.where(bright[np.clip(np.round(row).astype(int), 0, dem.shape[0] - 1)], 0.4, 0.1) / 0.3
    frac = (row + 0.5) % 8  # position inside its band; bilinear mixing within 1 px of a band edge
    inner = (frac > 1.5) & (frac < 6.5)
    assert inner.sum() > 10 and len(set(expect[inner])) == 2
    ratio = s["signal_pe"][inner] / const["signal_pe"][inner]
    assert np.allclose(ratio, expect[inner], rtol=1e-7)  # float32 raster values, np.max(np.abs(ratio / expect[inner] - 1))
    assert np.allclose(s["reflectance"][inner] / const["reflectance"][inner], expect[inner], rtol=1e-6)


def test_albedo_raster_out_of_range_names_the_key(tmp_path):
    from sim.terrain.dem import TerrainError
    from sim.terrain.source import load_dem, terrain_source

    base = tiny(tmp_path, lidar={"rays_per_beam": 1})
    dem = load_dem(terrain_source(base))
    tif = tmp_path / "albedo.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=dem.shape[1], height=dem.shape[0], count=1,
                       dtype="float32", crs=dem.crs_wkt, transform=dem.transform) as ds:
        ds.write(np.full(dem.shape, 1.5, np.float32), 1)
    sc = parse_scene({**base.model_dump(mode="json", exclude={"scene_path"}), "surface": {"albedo_path": str(tif)}})
    with pytest.raises(TerrainError, match=r"surface\.albedo_path: .*values must lie in 0-1 \(found 1\.5"):
        simulate(sc)


def test_background_zero_in_the_dark_positive_in_sunlight_zero_in_shadow(tmp_path):
    dark = simulate(tiny(tmp_path)).shots
    assert np.all(dark["background_pe"] == 0)
    lit = simulate(tiny(tmp_path, sun={"elevation_deg": 60.0, "azimuth_deg": 0.0})).shots
    assert np.all(lit["background_pe"][lit["hit"]] > 0)
    low = simulate(tiny(tmp_path, sun={"elevation_deg": 0.5, "azimuth_deg": 90.0})).shots
    # a Sun 0.5 deg above the horizon leaves much of the rough terrain in cast shadow
    frac_dark = np.mean(low["background_pe"][low["hit"]] == 0)
    assert 0.05 < frac_dark <= 1.0
    # the lit footprints at high Sun get the closed-form rate for their I/F (order of magnitude: 1e7-1e9 pe/s
    # x the gate) - see tests/test_linkbudget.py for the exact formula
    assert np.all(lit["background_pe"][lit["hit"]] > low["background_pe"][lit["hit"]])


def test_csv_trajectory_written_by_the_simulator_round_trips(tmp_path):
    from sim.flight.trajectory import write_csv

    sc = tiny(tmp_path, navigation=NAV_OFF, lidar={"rays_per_beam": 1})
    res = simulate(sc)
    csv = tmp_path / "traj.csv"
    write_csv(csv, res.states)
    d = sc.model_dump(mode="json", exclude={"scene_path"})
    d["trajectory"] = {"kind": "csv", "path": str(csv)}
    d["duration_s"] = sc.resolved_duration_s
    res2 = simulate(parse_scene(d))
    a, b = res.shots, res2.shots
    for k in ("pos_true_x", "pos_true_y", "pos_true_z", "q_true_w", "q_true_x", "dir_x", "dir_z"):
        assert np.allclose(a[k], b[k], rtol=0, atol=1e-9), k
    assert np.nanmax(np.abs(a["range_true_m"] - b["range_true_m"])) < 1e-6


def test_point_nav_carries_the_navigation_error(tmp_path):
    """Position bias only: measured points move by exactly the nav position error; attitude bias only:
    by range x angle, perpendicular to the beam."""
    exact = {"rays_per_beam": 1, "range_noise_m": 0.0, "waveform_noise": False}
    nav_pos = {**NAV_OFF, "position_bias_m": [300.0, 300.0, 30.0]}
    res = simulate(tiny(tmp_path, navigation=nav_pos, lidar=exact))
    s = res.shots
    pn = np.stack([s[f"point_nav_{a}"] for a in "xyz"], 1)
    hp = np.stack([s[f"hit_{a}"] for a in "xyz"], 1)
    dp = np.stack([s[f"pos_nav_{a}"] - s[f"pos_true_{a}"] for a in "xyz"], 1)
    assert np.abs(dp).max() > 1.0
    assert np.allclose(pn - hp, dp, atol=2e-3)
    nav_att = {**NAV_OFF, "attitude_bias_deg": [0.1, 0.1, 0.1]}
    s = simulate(tiny(tmp_path, navigation=nav_att, lidar=exact)).shots
    pn = np.stack([s[f"point_nav_{a}"] for a in "xyz"], 1)
    hp = np.stack([s[f"hit_{a}"] for a in "xyz"], 1)
    d = np.stack([s[f"dir_{a}"] for a in "xyz"], 1)
    dn = np.stack([s[f"dir_nav_{a}"] for a in "xyz"], 1)
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", d, dn), -1, 1))
    assert np.all(ang > 0) and np.all(ang < np.radians(0.3))
    assert np.allclose(np.linalg.norm(pn - hp, axis=1), 2 * s["range_true_m"] * np.sin(ang / 2), rtol=1e-6)


def test_bvh_quality_is_a_speed_setting_of_the_run(tmp_path):
    """raycast.bvh_quality: "auto" picks low for a run of few rays per triangle and medium for
    many; low, medium and high give the same shots and rays, column for column, bit for bit."""
    from sim.terrain.source import AUTO_LOW_BVH_RAYS_PER_TRIANGLE, bvh_quality_for, terrain_source

    base = tiny(tmp_path, output={"per_ray": True})
    assert base.raycast.bvh_quality == "auto"
    rays = base.n_pulses * base.lidar.rays_per_beam
    assert rays < AUTO_LOW_BVH_RAYS_PER_TRIANGLE * 2 * 256 * 256 and bvh_quality_for(base) == "low"
    dense = tiny(tmp_path, dem={"synthetic": {"size_px": [32, 32]}}, duration_s=20.0, lidar={"rays_per_beam": 37})
    assert dense.n_pulses * 37 >= AUTO_LOW_BVH_RAYS_PER_TRIANGLE * 2 * 32 * 32
    assert terrain_source(dense).bvh_quality == "medium"
    runs = {}
    for q in ("low", "medium", "high"):
        sc = tiny(tmp_path, output={"per_ray": True}, raycast={"bvh_quality": q})
        assert terrain_source(sc).bvh_quality == q
        runs[q] = simulate(sc)
    for q in ("low", "high"):
        for table in ("shots", "rays"):
            a, b = getattr(runs[q], table), getattr(runs["medium"], table)
            assert set(a) == set(b)
            for col in a:
                assert np.array_equal(np.asarray(a[col]), np.asarray(b[col]),
                                      equal_nan=np.asarray(a[col]).dtype.kind == "f"), (q, table, col)
