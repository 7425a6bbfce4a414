"""What a run says about itself: height above the terrain, and why a run saw no terrain.

Pure functions of a :class:`sim.simulate.SimulationResult` (or of its DEM and states), used by
:mod:`sim.run` for the manifest summary and the one-line run summary, and to warn when a run
produced no hit at all instead of exiting 0 silently.
"""

from __future__ import annotations

import numpy as np

from sim.geometry import latlon_from_body

__all__ = ["height_above_terrain_m", "no_hit_reason", "MAX_RECAST_SHOTS", "FALSE_ALARM_WARN_FRACTION"]

#: At most this many shots (evenly spaced) are re-cast without a range limit to diagnose a run
#: with no hit.
MAX_RECAST_SHOTS = 2000


def height_above_terrain_m(dem, pos_body_m) -> np.ndarray:
    """Height [m] of body-frame points above the DEM surface straight below them.

    Parameters
    ----------
    dem : sim.terrain.dem.Dem
    pos_body_m : (..., 3) float
        Body-frame positions [m].

    Returns
    -------
    (...) float64
        Height above the sphere minus the DEM's (bilinear) height at the sub-point [m]; NaN
        where the sub-point is off the DEM or on no-data.
    """
    x, y, h = dem.map_from_body(np.asarray(pos_body_m, dtype=np.float64))
    return np.asarray(h - dem.elevation_at_map(x, y), dtype=np.float64)


def no_hit_reason(res) -> str | None:
    """Why no beam of a run hit the terrain (None when some did).

    The checks, in order: no pulses; the trajectory never passes over the DEM and no beam
    reaches it at any range (trajectory outside the DEM); beams that do reach the terrain,
    but beyond ``lidar.max_range_m`` (range gate); beams that point away from the body
    (pointing); beams that reach the body outside the DEM (pointing off the map).

    Parameters
    ----------
    res : sim.simulate.SimulationResult

    Returns
    -------
    str or None
        A sentence naming the reason and the scene keys to change.
    """
    sh = res.shots
    n = int(np.asarray(sh["shot_id"]).size)
    if n == 0:
        return "the scene has no pulses (duration_s * lidar.prf_hz < 1)"
    if np.any(sh["hit"]):
        return None
    lid = res.scene.lidar
    dem = res.dem
    idx = np.unique(np.linspace(0, n - 1, min(n, MAX_RECAST_SHOTS)).astype(np.int64))
    org = np.column_stack([np.asarray(sh[f"pos_true_{a}"])[idx] for a in "xyz"])
    dirs = np.column_stack([np.asarray(sh[f"dir_{a}"])[idx] for a in "xyz"])
    over = np.isfinite(height_above_terrain_m(dem, org))
    far = None
    if res.caster is not None:
        far = res.caster.cast(org, dirs, max_range_m=np.inf)
    if far is not None and np.any(far.hit):
        r = far.range_m[far.hit]
        return (f"range gate: the beams reach the terrain at {np.min(r):.0f}-{np.max(r):.0f} m slant range, beyond "
                f"lidar.max_range_m = {lid.max_range_m:g} m (lower the altitude or the pitch, or raise "
                "lidar.max_range_m)")
    # the beam centre's angle from local nadir, and whether it meets the sphere at all
    up = org / np.linalg.norm(org, axis=1, keepdims=True)
    off_nadir_deg = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", -up, dirs), -1.0, 1.0)))
    r_low = dem.radius_m + float(np.nanmin(dem.elevation_m)) if np.any(np.isfinite(dem.elevation_m)) else dem.radius_m
    b = np.einsum("ij,ij->i", org, dirs)
    disc = b * b - (np.einsum("ij,ij->i", org, org) - r_low * r_low)
    meets_body = (disc >= 0.0) & (b < 0.0)
    if not np.any(over) and not np.any(meets_body & over):
        lat, lon = np.degrees(dem.center_latlon())

        slat, slon, _ = latlon_from_body(org[0], dem.radius_m)
        where = (f"the sensor starts over lat {float(np.degrees(slat)):.3f}, lon {float(np.degrees(slon)):.3f} deg; "
                 f"the DEM is centred at lat {float(lat):.3f}, lon {float(lon):.3f} deg")
        if not np.any(meets_body):
            return (f"pointing and trajectory: the beams never point at the ground (off nadir "
                    f"{np.min(off_nadir_deg):.1f}-{np.max(off_nadir_deg):.1f} deg) and the trajectory is outside the "
                    f"DEM ({where})")
        return (f"trajectory outside the DEM: no pulse passes over the map and no beam reaches it ({where}); move "
                "trajectory.start_lat_deg / start_lon_deg onto the map")
    if not np.any(meets_body):
        return (f"pointing: the beams never point at the ground (their centres are {np.min(off_nadir_deg):.1f}-"
                f"{np.max(off_nadir_deg):.1f} deg from nadir, above the horizon); check trajectory.pitch_deg and "
                "lidar.boresight")
    return (f"pointing: the beams reach the body outside the DEM ({np.min(off_nadir_deg):.1f}-"
            f"{np.max(off_nadir_deg):.1f} deg from nadir); check trajectory.pitch_deg, lidar.boresight and "
            "lidar.beams")


def summary_extras(res) -> dict:
    """Manifest ``summary`` keys of a run.

    ``start_height_above_sphere_m`` and ``start_height_above_terrain_m`` (the DEM straight
    below the first pulse; None off the DEM) [m], ``first_hit_elev_m`` (height above the
    sphere of the first centre-ray hit; None without hits) [m] and ``no_hit_reason``
    (:func:`no_hit_reason`; None when some beam hit).
    """
    pos0 = np.asarray(res.states.pos_body_m[:1], dtype=np.float64)
    if pos0.shape[0] == 0:
        above_sphere = above_terrain = None
    else:
        above_sphere = float(np.linalg.norm(pos0[0]) - res.dem.radius_m)
        h = float(height_above_terrain_m(res.dem, pos0)[0])
        above_terrain = h if np.isfinite(h) else None
    hit = np.asarray(res.shots["hit"], dtype=bool)
    first_elev = float(np.asarray(res.shots["hit_elev_m"])[np.argmax(hit)]) if hit.any() else None
    return {"start_height_above_sphere_m": above_sphere, "start_height_above_terrain_m": above_terrain,
            "first_hit_elev_m": first_elev, "no_hit_reason": no_hit_reason(res)}


#: Fraction of shots with a first-return false alarm above which the run summary warns.
FALSE_ALARM_WARN_FRACTION = 0.1


def summary_suffix(summary: dict) -> str:
    """The run-summary text of :func:`summary_extras`'s keys (empty for manifests without them)."""
    above = summary.get("start_height_above_terrain_m")
    sphere = summary.get("start_height_above_sphere_m")
    first = summary.get("first_hit_elev_m")
    out = ""
    if above is not None:
        out += f"; start {above:.0f} m above the terrain under it"
        if sphere is not None:
            out += f" ({sphere:.0f} m above the sphere)"
    elif sphere is not None:
        out += f"; start {sphere:.0f} m above the sphere, not over the DEM"
        if first is not None:
            out += f"; {sphere - first:.0f} m above the terrain the first beam hits ({first:+.0f} m)"
    if summary.get("no_hit_reason"):
        out += f"\nwarning: no beam hit the terrain: {summary['no_hit_reason']}"
    shots, fa = summary.get("shots") or 0, summary.get("false_alarms_first") or 0
    if shots and fa > FALSE_ALARM_WARN_FRACTION * shots:
        out += (f"\nwarning: {fa} of {shots} shots ({100.0 * fa / shots:.0f} %) report a false alarm as their first "
                "return (background or dark noise crossed the threshold before the echo); set "
                "lidar.false_alarm_rate_hz to place the threshold by the noise (a lower rate sets it higher), or raise "
                "lidar.threshold_pe")
    return out


def warn_if_no_hits(dataset_dir) -> str | None:
    """RuntimeWarning with the reason when a written dataset has no hit; returns the reason."""
    import json
    import warnings
    from pathlib import Path

    s = json.loads((Path(dataset_dir) / "manifest.json").read_text()).get("summary", {})
    reason = s.get("no_hit_reason")
    if reason:
        warnings.warn(f"{dataset_dir}: no beam hit the terrain: {reason}", RuntimeWarning, stacklevel=2)
    return reason
