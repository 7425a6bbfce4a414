"""The ``sim linkbudget`` tables: maximum range, footprint vs DEM pixel, the seed's Table 4-1 rows.

``sim linkbudget SCENE`` (and the library calls below) answer, for a scene's ``[lidar]``
and ``[surface]`` photometric model, the questions of the people who size the sensor, from
the detection model and link budget of :mod:`sim.sensor.sizing`:

- :func:`max_range_table`: the range at which the first-return detection probability of a
  flat target falls to ``p_detect``, over albedo x incidence
  (:func:`sim.sensor.sizing.max_range_for`);
- :func:`footprint_table`: the range at which the footprint ``R divergence / cos(i)``
  equals each DEM pixel size (5/10/20/30/60 m, the seed's LOLA map resolutions) and the
  footprint at the seed's operating points (Table 6-1 altitudes at 30 deg pitch);
- :func:`requirements_check`: the four rows of the seed's Table 4-1, MET / NOT MET;
- :func:`format_report`: the plain-text report ``sim linkbudget`` prints;
  :func:`plot_max_range`, :func:`plot_footprint`: its PNG figures.

References
----------
Gardner, C. S. (1992). Ranging performance of satellite laser altimeters. IEEE TGRS 30(5),
1061-1072. doi:10.1109/36.175341
Johnson, A. E. et al. Active terrain relative navigation white paper (the seed,
../shared/seed/000_2615c5a059933a5d.txt), section 3.0 and Table 4-1.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.sensor import beam as beam_mod
from sim.sensor import linkbudget as lb
from sim.sensor.sizing import (
    _C,
    _background_pe_per_s,
    _link,
    _reflectance,
    _setup,
    crossover_range_m,
    echo_rms_m,
    first_return_jitter_m,
    fov_energy_fraction,
    max_range_for,
    receiver_model,
)
from sim.setup import RunSetup

__all__ = [
    "SEED_PIXEL_SIZES_M",
    "SEED_OPERATING_POINTS",
    "SEED_PITCH_DEG",
    "DESIGN_ALBEDO",
    "DESIGN_INCIDENCE_DEG",
    "MaxRangeTable",
    "max_range_table",
    "FootprintTable",
    "footprint_table",
    "RequirementRow",
    "requirements_check",
    "format_report",
    "plot_max_range",
    "plot_footprint",
]

#: LOLA south-polar DEM pixel sizes the seed's Table 6-1 runs on [m].
SEED_PIXEL_SIZES_M = (5.0, 10.0, 20.0, 30.0, 60.0)
#: Seed Table 6-1 operating points: (map pixel [m], altitude [m]).
SEED_OPERATING_POINTS = ((60.0, 15000.0), (30.0, 15000.0), (20.0, 15000.0), (10.0, 7500.0), (5.0, 3750.0))
#: Lander pitch during Active TRN (seed section 3.0) [deg].
SEED_PITCH_DEG = 30.0
#: Table 4-1 maximum range [m], points per second [1/s], divergence [rad], range noise 3-sigma [m].
REQ_MAX_RANGE_M = 30000.0
REQ_POINTS_PER_S = 100.0
REQ_DIVERGENCE_RAD = 0.5e-3
REQ_RANGE_NOISE_M = 0.5
#: Design case for the max-range row: the seed's lowest lunar albedo (0.2-0.4) and a steep
#: south-polar slope facing away from the lander: 30 deg pitch + a 30 deg wall (regolith
#: repose angle) = 60 deg incidence.
DESIGN_ALBEDO = 0.2
DESIGN_INCIDENCE_DEG = 60.0
DEFAULT_ALBEDOS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
DEFAULT_INCIDENCES_DEG = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0)
_FOOTPRINT_INCIDENCES_DEG = (0.0, 30.0, 45.0, 60.0)


# ----------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class MaxRangeTable:
    """Link-budget maximum range over albedo x incidence.

    Attributes
    ----------
    albedo : (n_a,) float64
    incidence_deg : (n_i,) float64
    max_range_m : (n_a, n_i) float64
        NaN where the target P_d is not reached even at ``min_range_m``.
    p_detect : float
    gate_max_range_m : float
        The scene's range gate ``lidar.max_range_m`` (not applied to ``max_range_m``).
    photometry : str
    background_pe_per_s : (n_a,) float64
        Solar background used for each albedo.
    """

    albedo: np.ndarray
    incidence_deg: np.ndarray
    max_range_m: np.ndarray
    p_detect: float
    gate_max_range_m: float
    photometry: str
    background_pe_per_s: np.ndarray


def max_range_table(setup, *, albedos=DEFAULT_ALBEDOS, incidences_deg=DEFAULT_INCIDENCES_DEG,
                    p_detect: float = 0.99) -> MaxRangeTable:
    """:func:`max_range_for` over every albedo x incidence.

    Parameters
    ----------
    setup : sim.setup.RunSetup or sim.scene.Scene
    albedos : (n_a,) float
        Normal albedos [-].
    incidences_deg : (n_i,) float
        Incidences [deg], in [0, 90).
    p_detect : float
        Target first-return P_d.

    Returns
    -------
    MaxRangeTable
    """
    a = np.asarray(albedos, dtype=np.float64).ravel()
    inc = np.asarray(incidences_deg, dtype=np.float64).ravel()
    if np.any((inc < 0) | (inc >= 90)):
        raise ValueError(f"incidences_deg={incidences_deg!r}; allowed [0, 90)")
    s = _setup(setup)
    out = np.array([[max_range_for(s, albedo=float(ai), incidence_rad=float(np.radians(ii)), p_detect=p_detect)
                     for ii in inc] for ai in a])
    bg = np.array([_background_pe_per_s(s, float(ai)) for ai in a])
    return MaxRangeTable(albedo=a, incidence_deg=inc, max_range_m=out, p_detect=float(p_detect),
                         gate_max_range_m=float(s.sensor.max_range_m), photometry=s.surface.photometry,
                         background_pe_per_s=bg)


@dataclass(frozen=True)
class FootprintTable:
    """Footprint vs DEM pixel.

    Attributes
    ----------
    divergence_rad : float
    pixel_size_m : (n_p,) float64
    incidence_deg : (n_i,) float64
    crossover_range_m : (n_i, n_p) float64
        Range at which the footprint equals the pixel.
    operating_pixel_m, operating_altitude_m, operating_range_m : (n_o,) float64
        Seed operating points (Table 6-1 rows, then the 30 km maximum range over 20 m maps);
        slant range = altitude / cos(pitch) over level ground.
    operating_footprint_normal_m, operating_footprint_level_m : (n_o,) float64
        Footprint at normal incidence and on level ground (incidence = pitch).
    pitch_deg : float
    """

    divergence_rad: float
    pixel_size_m: np.ndarray
    incidence_deg: np.ndarray
    crossover_range_m: np.ndarray
    operating_pixel_m: np.ndarray
    operating_altitude_m: np.ndarray
    operating_range_m: np.ndarray
    operating_footprint_normal_m: np.ndarray
    operating_footprint_level_m: np.ndarray
    pitch_deg: float

    @property
    def operating_met(self) -> np.ndarray:
        """Footprint on level ground <= one map pixel at each operating point."""
        return self.operating_footprint_level_m <= self.operating_pixel_m


def footprint_table(scene=None, *, divergence_rad: float | None = None, pixel_sizes_m=SEED_PIXEL_SIZES_M,
                    incidences_deg=_FOOTPRINT_INCIDENCES_DEG, pitch_deg: float = SEED_PITCH_DEG) -> FootprintTable:
    """Footprint/pixel crossover ranges and footprints at the seed's operating points.

    Parameters
    ----------
    scene : sim.scene.Scene, optional
        Takes ``lidar.divergence_mrad`` (else give ``divergence_rad``).
    divergence_rad : float, optional
        Full divergence [rad].
    pixel_sizes_m : (n_p,) float
    incidences_deg : (n_i,) float
    pitch_deg : float
        Pitch of the lander at the operating points [deg].

    Returns
    -------
    FootprintTable

    References
    ----------
    Seed section 3.0 ("the beam is no wider than one DEM pixel") and Table 6-1.
    """
    if divergence_rad is None:
        if scene is None:
            raise ValueError("footprint_table needs scene or divergence_rad")
        divergence_rad = _setup(scene).sensor.beam.divergence_rad
    div = float(divergence_rad)
    px = np.asarray(pixel_sizes_m, dtype=np.float64).ravel()
    inc = np.asarray(incidences_deg, dtype=np.float64).ravel()
    cross = crossover_range_m(pixel_size_m=px[None, :], divergence_rad=div, incidence_rad=np.radians(inc)[:, None])
    pts = np.array(list(SEED_OPERATING_POINTS) + [(20.0, REQ_MAX_RANGE_M * np.cos(np.radians(pitch_deg)))])
    pitch = np.radians(pitch_deg)
    rng = pts[:, 1] / np.cos(pitch)
    fp_n = beam_mod.footprint_diameter_m(range_m=rng, divergence_rad=div)
    fp_l = beam_mod.footprint_diameter_m(range_m=rng, divergence_rad=div, incidence_rad=pitch)
    return FootprintTable(divergence_rad=div, pixel_size_m=px, incidence_deg=inc, crossover_range_m=cross,
                          operating_pixel_m=pts[:, 0], operating_altitude_m=pts[:, 1], operating_range_m=rng,
                          operating_footprint_normal_m=np.asarray(fp_n), operating_footprint_level_m=np.asarray(fp_l),
                          pitch_deg=float(pitch_deg))


@dataclass(frozen=True)
class RequirementRow:
    """One row of the seed's Table 4-1 against the scene's sensor."""

    parameter: str
    requirement: str
    value: float
    unit: str
    met: bool
    figure: str
    note: str = ""


def _operating_jitter(s: RunSetup, *, albedo: float) -> tuple[float, float]:
    """Slant range [m] of the seed's 15 km / 30 deg operating point and the first return's
    waveform jitter there [m] (:func:`first_return_jitter_m`; NaN if not detected; 0 without noise)."""
    bs = s.sensor.beam
    inc = float(np.radians(SEED_PITCH_DEG))
    r = 15000.0 / np.cos(inc)
    refl = _reflectance(s, albedo=albedo, incidence_rad=inc) * fov_energy_fraction(
        divergence_rad=bs.divergence_rad, fov_rad=bs.fov_rad, profile=bs.profile)
    n = float(lb.target_signal_pe(range_m=r, reflectance=refl, **_link(s.sensor)))
    model = receiver_model(s, background_pe_per_s=_background_pe_per_s(s, albedo))
    if model.detector != "apd" or not model.noise:
        return float(r), 0.0
    rms = float(echo_rms_m(range_m=r, system_rms_m=model.system_rms_m, divergence_rad=bs.divergence_rad,
                           incidence_rad=inc, profile=bs.profile))
    return float(r), first_return_jitter_m(model, signal_pe=n, echo_rms_m=rms)


def requirements_check(setup, *, p_detect: float = 0.99, design_albedo: float = DESIGN_ALBEDO,
                       design_incidence_deg: float = DESIGN_INCIDENCE_DEG) -> tuple[RequirementRow, ...]:
    """The seed's Table 4-1 rows, each MET / NOT MET with the scene's figure.

    Bounds are inclusive (the seed's own sensor has exactly 0.5 mrad and 0.5 m and "meets"
    them). Maximum range: min(link-budget R_max at the design case, ``lidar.max_range_m``
    gate) >= 30 km. Points per second: ``prf_hz x n_beams`` >= 100 (the seed counts LOLA's
    5 spots towards it).

    Parameters
    ----------
    setup : sim.setup.RunSetup or sim.scene.Scene
    p_detect : float
        First-return P_d defining the maximum range.
    design_albedo, design_incidence_deg : float
        Lowest albedo and steepest incidence the maximum range must hold for.

    Returns
    -------
    tuple of RequirementRow
        Maximum range, points per second, beam divergence, range noise.

    References
    ----------
    Seed, Table 4-1 (../shared/seed/000_2615c5a059933a5d.txt section 3.0).
    """
    s = _setup(setup)
    sensor, bs = s.sensor, s.sensor.beam
    n_beams = bs.n_beams
    r_link = max_range_for(s, albedo=design_albedo, incidence_rad=float(np.radians(design_incidence_deg)),
                           p_detect=p_detect)
    r_eff = min(r_link, sensor.max_range_m) if np.isfinite(r_link) else float("nan")
    pts = sensor.prf_hz * n_beams
    div = bs.divergence_rad
    r_op, jit = _operating_jitter(s, albedo=design_albedo)
    q = _C * sensor.detector.tof_resolution_ns * 1e-9 / 2.0
    noise3 = 3.0 * float(np.sqrt(jit**2 + (sensor.range_noise_m / 3.0) ** 2 + q**2 / 12.0))
    return (
        RequirementRow("Maximum range", f">= 30 km (albedo {design_albedo:g}, incidence {design_incidence_deg:g} deg, "
                       f"P_d {p_detect:g})", r_eff, "m", bool(np.isfinite(r_eff) and r_eff >= REQ_MAX_RANGE_M),
                       (f"{r_link / 1e3:.1f} km" if np.isfinite(r_link) else "never reached")
                       + f" link budget, gate {sensor.max_range_m / 1e3:.1f} km",
                       "first return, one beam, flat target"),
        RequirementRow("Points per second", ">= 100 /s", pts, "1/s", bool(pts >= REQ_POINTS_PER_S),
                       f"{sensor.prf_hz:g} Hz x {n_beams} beam(s) = {pts:g} /s"),
        RequirementRow("Beam divergence", "<= 0.5 mrad full width", div, "rad", bool(div <= REQ_DIVERGENCE_RAD + 1e-15),
                       f"{div * 1e3:g} mrad ({bs.profile}, 1/e^2 full angle)"),
        RequirementRow("Range noise", "<= 0.5 m 3-sigma", noise3, "m", bool(noise3 <= REQ_RANGE_NOISE_M + 1e-12),
                       f"{noise3:.3g} m 3-sigma = 3 x sqrt(waveform {jit:.3g}^2 + extra {sensor.range_noise_m / 3:.3g}^2"
                       f" + TOF {q / np.sqrt(12.0):.3g}^2) m",
                       f"first return at {r_op / 1e3:.1f} km slant, albedo {design_albedo:g}, level ground at "
                       f"{SEED_PITCH_DEG:g} deg; slope walk adds on top"),
    )


# ----------------------------------------------------------------------------- text and plots


def _km(x: float) -> str:
    return "   -  " if not np.isfinite(x) else f"{x / 1e3:6.1f}"


def format_report(setup, mr: MaxRangeTable, fp: FootprintTable, rows) -> str:
    """Plain-text report of the three tables (what ``sim linkbudget`` prints)."""
    s = _setup(setup)
    sensor = s.sensor
    det = sensor.detector.detector
    lines = [f"link budget of scene '{s.scene.name}': {sensor.pulse_energy_j * 1e3:g} mJ / {sensor.beam.n_beams} "
             f"beam(s), {sensor.receiver_diameter_m * 100:g} cm, eta {sensor.optics_efficiency:g} x QE "
             f"{sensor.quantum_efficiency:g}, {det} threshold {receiver_model(s).threshold_pe:.3g} "
             f"{'pe-eq' if det == 'apd' else 'counts'}, photometry {mr.photometry}, "
             f"{'sunlit background' if s.sun is not None else 'dark (no [sun])'}",
             "", f"Maximum range [km] at first-return P_d = {mr.p_detect:g} (link budget; range gate "
             f"{mr.gate_max_range_m / 1e3:g} km not applied; - = never)",
             "albedo \\ incidence " + "".join(f"{i:6.0f}" for i in mr.incidence_deg)]
    for a, row in zip(mr.albedo, mr.max_range_m):
        lines.append(f"{a:18.2f} " + "".join(_km(r) for r in row))
    lines += ["", f"Range [km] at which the footprint (R x {fp.divergence_rad * 1e3:g} mrad / cos i) equals a DEM pixel",
              "incidence \\ pixel [m]" + "".join(f"{p:7.0f}" for p in fp.pixel_size_m)]
    for i, row in zip(fp.incidence_deg, fp.crossover_range_m):
        lines.append(f"{i:17.0f} deg " + "".join(f"{r / 1e3:7.1f}" for r in row))
    lines += ["", f"Footprint at the seed's operating points (slant range = altitude / cos {fp.pitch_deg:g} deg, "
              "level ground at incidence = pitch)",
              "  pixel [m]  altitude [km]  range [km]  footprint normal [m]  on level ground [m]  <= 1 pixel"]
    for k in range(fp.operating_range_m.size):
        lines.append(f"  {fp.operating_pixel_m[k]:9.0f}  {fp.operating_altitude_m[k] / 1e3:13.2f}  "
                     f"{fp.operating_range_m[k] / 1e3:10.2f}  {fp.operating_footprint_normal_m[k]:20.2f}  "
                     f"{fp.operating_footprint_level_m[k]:19.2f}  {'MET' if fp.operating_met[k] else 'NOT MET'}")
    lines += ["", "Seed Table 4-1 requirements"]
    for r in rows:
        lines.append(f"  {r.parameter:18s} {r.requirement:58s} {'MET' if r.met else 'NOT MET':8s} {r.figure}"
                     + (f"  ({r.note})" if r.note else ""))
    return "\n".join(lines)


def plot_max_range(mr: MaxRangeTable, path: Path, *, albedos=None) -> Path:
    """PNG: max range vs incidence for several albedos, with the 30 km requirement and the gate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.6, 4.5), dpi=110)  # room for the legend beside the axes
    for a, row in zip(mr.albedo, mr.max_range_m):
        if albedos is None or np.any(np.isclose(a, albedos)):
            ax.plot(mr.incidence_deg, row / 1e3, marker="o", label=f"albedo {a:g}")
    ax.axhline(REQ_MAX_RANGE_M / 1e3, color="k", ls="--", label="30 km (Table 4-1)")
    # the gate often equals the 30 km requirement: a wide translucent band stays visible under that line
    ax.axhline(mr.gate_max_range_m / 1e3, color="tab:grey", lw=6, alpha=0.35, zorder=1,
               label=f"range gate {mr.gate_max_range_m / 1e3:g} km (lidar.max_range_m)")
    ax.set_xlabel("incidence [deg]")
    ax.set_ylabel(f"max range at P_d {mr.p_detect:g} [km]")
    ax.set_title(f"first-return maximum range ({mr.photometry})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # off the curves and lines
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_footprint(fp: FootprintTable, path: Path, *, max_range_m: float = 40000.0) -> Path:
    """PNG: footprint vs range at several incidences, horizontal lines at the DEM pixel sizes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = np.linspace(0.0, max_range_m, 200)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    for i in fp.incidence_deg:
        ax.plot(r / 1e3, beam_mod.footprint_diameter_m(range_m=r, divergence_rad=fp.divergence_rad,
                                                       incidence_rad=np.radians(i)), label=f"incidence {i:g} deg")
    for p in fp.pixel_size_m:
        ax.axhline(p, color="grey", lw=0.8, ls="--")
        ax.text(max_range_m / 1e3, p, f" {p:g} m", va="center", fontsize=8)
    ax.plot(fp.operating_range_m / 1e3, fp.operating_footprint_level_m, "k^", label="seed operating points")
    ax.set_xlabel("range [km]")
    ax.set_ylabel("footprint diameter [m]")
    ax.set_title(f"footprint vs DEM pixel ({fp.divergence_rad * 1e3:g} mrad full width)")
    ax.set_ylim(0, max(fp.pixel_size_m.max() * 1.1, 1.0))
    ax.set_xlim(0, 1.1 * max_range_m / 1e3)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
