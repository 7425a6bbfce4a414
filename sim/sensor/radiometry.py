"""Ray radiometry and solar background: what each sub-ray and each footprint send back.

Per sub-ray: the facet's photometric reflectance at the (monostatic) incidence, the range
gate and field of view, and the received energy and signal photoelectrons of the range
equation (physics.md section 3, per ray i with energy weight w_i). Per beam: the solar
background rate at the centre-ray footprint, zero in cast shadow or where the Sun is below
the facet.
"""

from __future__ import annotations

import numpy as np

from sim.geometry import angle_between_unit
from sim.records import BeamGeometry, Hits, RayBundle, RayRadiometry
from sim.sensor import linkbudget, photometry

__all__ = ["ray_radiometry", "solar_background_pe_per_s"]


def ray_radiometry(hits: Hits, rays: RayBundle, geom: BeamGeometry, *, sensor, surface, albedo) -> RayRadiometry:
    """Received energy and signal photoelectrons of every sub-ray of a chunk.

    Parameters
    ----------
    hits : sim.records.Hits
    rays : sim.records.RayBundle
    geom : sim.records.BeamGeometry
    sensor : sim.setup.SensorSetup
    surface : sim.setup.SurfaceSetup
    albedo : sim.setup.AlbedoSampler
        Normal albedo at the hit points.

    Returns
    -------
    sim.records.RayRadiometry
    """
    nb, nr = geom.n_beams, geom.rays_per_beam
    rh = hits.rays
    mnb = rh.range_m.size // nr
    m = mnb // nb
    r_rng = rh.range_m.reshape(mnb, nr)
    r_nrm = rh.normal_body.reshape(mnb, nr, 3)
    r_pt = rh.point_body_m.reshape(mnb, nr, 3)
    inc = angle_between_unit(-rays.ray_dir_body, r_nrm)  # NaN on misses
    alb = albedo.at_body(r_pt)
    inc0 = np.nan_to_num(inc)
    f_r = photometry.brdf(surface.photometry, incidence_rad=inc0, emission_rad=inc0, phase_rad=np.zeros_like(r_rng),
                          albedo=alb, hapke_params=surface.hapke)
    w = np.broadcast_to(geom.ray_weight.reshape(nb, nr), (m, nb, nr)).reshape(mnb, nr)
    fov = np.broadcast_to(geom.ray_in_fov.reshape(nb, nr), (m, nb, nr)).reshape(mnb, nr)
    hit = rh.hit.reshape(mnb, nr)
    ok = hit & (r_rng >= sensor.min_range_m) & fov
    energy = np.where(ok, linkbudget.received_energy_j(
        pulse_energy_j=sensor.pulse_energy_j / nb, weight=w, brdf_sr=f_r, cos_emission=np.cos(inc0),
        range_m=np.where(ok, r_rng, 1.0), receiver_area_m2=sensor.receiver_area_m2,
        optics_efficiency=sensor.optics_efficiency), 0.0)
    sig_pe = linkbudget.signal_photoelectrons(energy_j=energy, quantum_efficiency=sensor.quantum_efficiency,
                                              wavelength_m=sensor.wavelength_m)
    refl = photometry.reflectance_from_brdf(f_r, emission_rad=inc0)  # = reflectance_factor(same arguments)
    whit = np.where(hit, w, 0.0)
    hit_frac = whit.sum(axis=1)
    reflect = np.where(hit_frac > 0, np.sum(whit * np.nan_to_num(refl), axis=1) / np.maximum(hit_frac, 1e-300), np.nan)
    return RayRadiometry(incidence_rad=inc, weight=w, range_in_gate_m=np.where(ok, r_rng, np.nan), energy_j=energy,
                         signal_pe=sig_pe, hit_fraction=hit_frac, reflectance=reflect)


def solar_background_pe_per_s(caster, hits: Hits, rays: RayBundle, *, sun_dir_body, sensor, surface,
                              albedo) -> np.ndarray:
    """Solar background [pe/s] seen by each beam's receiver at its centre-ray footprint.

    I/F of the footprint from the photometric model at the solar incidence, the emission
    towards the lidar and the Sun-target-lidar phase; zero where the Sun is below the local
    facet or the footprint is in a cast shadow (a ray towards the Sun hits terrain), and
    everywhere in a dark scene (``sun_dir_body`` None).

    Returns
    -------
    (m * n_beams,) float64
    """
    ch = hits.centre
    c_hit, c_pt, c_nrm = ch.hit, ch.point_body_m, ch.normal_body
    n = c_hit.shape[0]
    if sun_dir_body is None or not np.any(c_hit):
        return np.zeros(n)
    to_sun = np.broadcast_to(sun_dir_body, (n, 3))
    lit = c_hit & (np.einsum("ij,ij->i", np.nan_to_num(c_nrm), to_sun) > 0)
    if np.any(lit):
        idx = np.flatnonzero(lit)
        start = c_pt[idx] + 0.05 * c_nrm[idx]
        sh = caster.cast(start, to_sun[idx], max_range_m=np.inf)
        lit[idx[sh.hit]] = False
    # misses have no normal: any non-zero stand-in (their I/F is zeroed by `lit` below)
    nrm = np.where(c_hit[:, None], np.nan_to_num(c_nrm), np.array([0.0, 0.0, 1.0]))
    i_sun, e, g = photometry.bistatic_angles(to_source=to_sun, to_observer=-rays.centre_dir_body, normal=nrm)
    alb = albedo.at_body(c_pt)
    i_over_f = photometry.radiance_factor_i_over_f(surface.photometry, incidence_rad=i_sun, emission_rad=e,
                                                   phase_rad=g, albedo=alb, hapke_params=surface.hapke)
    i_over_f = np.where(lit, np.nan_to_num(i_over_f), 0.0)
    return linkbudget.background_rate_pe_per_s(
        radiance_factor=i_over_f, wavelength_nm=sensor.wavelength_nm, filter_bandwidth_nm=sensor.filter_bandwidth_nm,
        receiver_area_m2=sensor.receiver_area_m2, fov_rad=sensor.beam.fov_rad,
        optics_efficiency=sensor.receive_efficiency, quantum_efficiency=sensor.quantum_efficiency)
