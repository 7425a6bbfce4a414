"""Scene files: TOML -> validated, frozen configuration objects (../spec/scene.md).

Every section of a scene is a frozen pydantic model; unknown keys, wrong types and values
outside their physical range raise :class:`SceneError`, whose message names the key path
(``lidar.prf_hz``), the bad value and what is allowed (:mod:`sim.config_errors`, which the
campaign file model :mod:`sim.campaign.spec` uses too). Relative paths resolve against the
scene file's folder. Angles are degrees here (the file's edge) and converted to radians by
the modules that use them.

Examples
--------
>>> from sim.scene import load_scene
>>> scene = load_scene("scenes/quickstart.toml")  # doctest: +SKIP
>>> scene.lidar.prf_hz  # doctest: +SKIP
100.0
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from pathlib import Path, PurePath
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from sim.config_errors import allowed_text, format_errors, short_repr, unknown_key_message
from sim.flight.trajectory import MIN_ALTITUDE_M, csv_duration_s
from sim.sensor.receiver import check_waveform_sizes
from sim.terrain.distortion import structure_components, structure_rms_gradient
from sim.tomlfile import MAX_TOML_BYTES, file_kind, read_toml_file

__all__ = ["SceneError", "Scene", "Section", "load_scene", "parse_scene", "scene_json_schema"]

#: Most shots (pulses x beams) one scene may ask for: beyond this the shots table alone
#: would need several GB of memory, which is a typo (prf, duration) more often than a plan.
MAX_SHOTS = 10_000_000

#: Most rays.parquet rows (shots x rays_per_beam) with ``output.per_ray``.
MAX_RAYS_OUT = 50_000_000

#: Smallest ``tiling.memory_limit_gb`` [GB]: half of it is the tile cache, which holds at
#: least one built tile (sim.terrain.tiles.TiledCaster needs >= 1e6 B).
MIN_MEMORY_LIMIT_GB = 0.002

#: Largest scene, DEM, albedo or csv trajectory file read as text [B] (a scene is a few kB).
MAX_SCENE_BYTES = MAX_TOML_BYTES


class SceneError(ValueError):
    """A scene file (or scene dictionary) that does not follow scene.md.

    The message names the file, the key path, the bad value and what is allowed.
    """


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, validate_default=True, allow_inf_nan=False)


Vec3 = Annotated[tuple[float, float, float], Field(description="three values, local-level x, y, z")]
NonNeg3 = Annotated[tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)]],
                    Field(description="three non-negative values (x, y, z)")]
Lat = Annotated[float, Field(ge=-90.0, le=90.0)]
Lon = Annotated[float, Field(ge=-360.0, le=360.0)]


class Body(Section):
    """``[body]``: the reference sphere."""

    radius_m: Annotated[float, Field(gt=1.0e5, lt=1.0e8, description="reference sphere radius [m]")] = 1737400.0


class SyntheticDem(Section):
    """``[dem.synthetic]``: lunar terrain made by :mod:`sim.terrain.synthetic` (physics.md section 7)."""

    pixel_size_m: Annotated[float, Field(ge=1.0, le=100.0, description="pixel size [m], 1-100")] = 20.0
    size_px: Annotated[tuple[Annotated[int, Field(ge=16, le=65536)], Annotated[int, Field(ge=16, le=65536)]],
                       Field(description="[rows, cols], each 16-65536")] = (1024, 1024)
    center_lat_deg: Lat = -85.0
    center_lon_deg: Lon = 45.0
    hurst: Annotated[float, Field(gt=0.0, lt=1.0, description="Hurst exponent of the fBm roughness, 0-1")] = 0.9
    rms_slope_deg: Annotated[float, Field(ge=0.0, le=45.0, description="rms slope at the pixel baseline [deg]")] = 10.0
    crater_saturation: Annotated[float, Field(ge=0.0, le=1.0, description="fraction of geometric saturation")] = 0.05
    max_crater_diameter_m: Annotated[float, Field(ge=0.0, le=1.0e6)] = 10000.0
    regional_relief_m: Annotated[float, Field(ge=0.0, le=20000.0, description="std of the regional relief [m]")] = 2000.0
    production_age_gyr: Annotated[float, Field(ge=0.0, le=4.5, description=(
        "model age of the Neukum production population [Gyr]; 0 (or crater_saturation 0) removes craters"))] = 4.0
    seed: Annotated[int, Field(ge=0, lt=2**63)] | None = Field(default=None, description=(
        "terrain seed (default: the scene seed), so that the terrain can stay fixed while the scene "
        "seed varies the noise; `sim campaign case` writes it"))


class Dem(Section):
    """``[dem]``: exactly one of ``path`` (a raster with a CRS) or ``[dem.synthetic]``."""

    path: Path | None = None
    band: Annotated[int, Field(ge=1)] = 1
    scale: float | None = Field(default=None, description="overrides the file's scale")
    offset: float | None = Field(default=None, description="overrides the file's offset")
    vertical: Literal["auto", "height", "radius"] = Field(
        default="auto",
        description="what the scaled values are: height above the sphere, or radius from the centre; "
        "auto = radius when the median exceeds half the body radius")
    window_px: tuple[int, int, int, int] | None = Field(
        default=None, description="[row0, col0, rows, cols] sub-window of the raster to use")
    max_pixels: Annotated[int, Field(ge=1)] = Field(
        default=64_000_000, description="refuse to load a window larger than this many pixels")
    synthetic: SyntheticDem | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.path is None) == (self.synthetic is None):
            raise ValueError("give exactly one of dem.path or [dem.synthetic]")
        if self.window_px is not None and (min(self.window_px[2:]) < 2 or min(self.window_px[:2]) < 0):
            raise ValueError("dem.window_px must be [row0 >= 0, col0 >= 0, rows >= 2, cols >= 2]")
        if self.synthetic is not None and self.window_px is not None:
            rows, cols = self.synthetic.size_px
            r0, c0, nr, nc = self.window_px
            if r0 + nr > rows or c0 + nc > cols:
                raise ValueError(f"dem.window_px = {list(self.window_px)} reaches outside dem.synthetic.size_px = "
                                 f"{[rows, cols]}; allowed: row0 + rows <= {rows} and col0 + cols <= {cols}")
        return self


class Hapke(Section):
    """``[surface.hapke]``: Hapke parameters besides w (solved from ``albedo``); see sim.sensor.photometry.HapkeParams."""

    b: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.21
    c: Annotated[float, Field(ge=-1.0, le=1.0)] = 0.62
    b_s0: Annotated[float, Field(ge=0.0)] = 1.0
    h_s: Annotated[float, Field(gt=0.0)] = 0.07
    b_c0: Annotated[float, Field(ge=0.0)] = 0.08
    h_c: Annotated[float, Field(gt=0.0)] = 0.025
    theta_bar_deg: Annotated[float, Field(ge=0.0, lt=90.0)] = 23.657
    porosity_k: Annotated[float, Field(ge=1.0)] = 1.0


class Surface(Section):
    """``[surface]``: reflectance at the lidar wavelength."""

    albedo: Annotated[float, Field(gt=0.0, le=1.0, description="normal albedo, 0-1")] = 0.3
    albedo_path: Path | None = Field(default=None, description="raster of normal albedo aligned to the DEM")
    photometry: Literal["lambert", "lommel_seeliger", "lunar_lambert", "hapke"] = "lunar_lambert"
    hapke: Hapke = Hapke()


class DistortionStructure(Section):
    """``[onboard_map.structure]``: the structure function of the map distortion (rms difference
    of the displacements of two features) at a short and a long separation, in onboard pixels
    (:mod:`sim.terrain.distortion`)."""

    short_px: Annotated[float, Field(ge=0.0, le=50.0, description="rms displacement difference at "
                                     "short_separation_px [onboard px]")] = 1.0
    short_separation_px: Annotated[float, Field(gt=0.0, le=1e5)] = 20.0
    long_px: Annotated[float, Field(ge=0.0, le=50.0, description="rms displacement difference at "
                                    "long_separation_px and beyond [onboard px]")] = 2.0
    long_separation_px: Annotated[float, Field(gt=0.0, le=1e6)] = 150.0

    @model_validator(mode="after")
    def _solvable(self):

        try:
            comps = structure_components(short_px=self.short_px, short_separation_px=self.short_separation_px,
                                         long_px=self.long_px, long_separation_px=self.long_separation_px)
        except ValueError as err:
            raise ValueError(f"onboard_map.structure: {err}") from None
        if structure_rms_gradient(comps) >= 0.25:
            raise ValueError("onboard_map.structure: the displacement field would fold the map (rms gradient "
                             f"{structure_rms_gradient(comps):.3g}, allowed < 0.25): use larger separations")
        return self


class OnboardMap(Section):
    """``[onboard_map]``: the distorted copy of the truth the lander carries."""

    pixel_size_m: Annotated[float, Field(gt=0.0, le=10000.0)] | None = Field(
        default=None, description="default: the truth DEM's pixel size")
    distortion_model: Literal["single", "structure"] = Field(
        default="single", description="single: one field of rms distortion_px and correlation length "
        "distortion_length_m; structure: relative displacements specified by [onboard_map.structure]")
    distortion_px: Annotated[float, Field(ge=0.0, le=50.0)] = 1.0
    distortion_length_m: Annotated[float, Field(gt=0.0, le=1.0e7, description=(
        "1/e correlation length of the displacement field [m], at most 10 000 km (longer is a uniform shift)"))] = 2000.0
    structure: DistortionStructure = DistortionStructure()
    elevation_noise_m: Annotated[float, Field(ge=0.0, le=1000.0, description="1-sigma white elevation noise [m]")] = 0.0



class LinearTrajectory(Section):
    """``kind = "linear"``: a great-circle pass at constant ground speed (scene.md).

    Ground speed is the speed of the sub-spacecraft point over the sphere; vertical speed is
    positive upwards; pitch rotates sc about its +y axis, so positive pitch tilts the
    boresight [0, 0, 1] forwards (towards +x, the direction of motion).
    """

    kind: Literal["linear"] = "linear"
    start_lat_deg: Lat = -84.9
    start_lon_deg: Lon = 45.0
    start_altitude_m: Annotated[float, Field(gt=MIN_ALTITUDE_M, le=1.0e6)] = 15000.0
    heading_deg: Annotated[float, Field(ge=-360.0, le=360.0)] = 180.0
    ground_speed_mps: Annotated[float, Field(ge=0.0, le=1.0e4)] = 1700.0
    vertical_speed_mps: Annotated[float, Field(ge=-1.0e4, le=1.0e4)] = 0.0
    pitch_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 30.0


class CsvTrajectory(Section):
    """``kind = "csv"``: t_s, pos_x, pos_y, pos_z (body, m), qw, qx, qy, qz (body_from_sc)."""

    kind: Literal["csv"] = "csv"
    path: Path


class DescentWaypoint(Section):
    t_s: Annotated[float, Field(ge=0.0)]
    altitude_m: Annotated[float, Field(gt=MIN_ALTITUDE_M, le=1.0e6)]
    ground_speed_mps: Annotated[float, Field(ge=0.0, le=1.0e4)]
    pitch_deg: Annotated[float, Field(ge=-90.0, le=90.0)]


class DescentTrajectory(Section):
    """``kind = "descent"``: altitude, ground speed and pitch varying smoothly between waypoints."""

    kind: Literal["descent"] = "descent"
    start_lat_deg: Lat = -84.0
    start_lon_deg: Lon = 45.0
    heading_deg: Annotated[float, Field(ge=-360.0, le=360.0)] = 180.0
    waypoints: Annotated[list[DescentWaypoint], Field(min_length=2)]

    @field_validator("waypoints")
    @classmethod
    def _increasing(cls, v):
        t = [w.t_s for w in v]
        if t[0] != 0.0 or any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError("waypoint times must start at 0 and increase strictly")
        return v


Trajectory = Annotated[Union[LinearTrajectory, CsvTrajectory, DescentTrajectory], Field(discriminator="kind")]


class Navigation(Section):
    """``[navigation]``: navigated = truth + errors; all 3-sigma, local-level axes."""

    position_bias_m: NonNeg3 = (300.0, 300.0, 30.0)
    position_noise_m: NonNeg3 = (1.0, 1.0, 1.0)
    velocity_bias_mps: NonNeg3 = (0.1, 0.1, 0.1)
    attitude_bias_deg: NonNeg3 = (0.1, 0.1, 0.1)
    attitude_noise_deg: NonNeg3 = (0.003, 0.003, 0.003)


class Lidar(Section):
    """``[lidar]``: the laser altimeter (scene.md; defaults are the seed's Table 4-1 sensor)."""

    prf_hz: Annotated[float, Field(gt=0.0, le=1.0e6)] = 100.0
    wavelength_nm: Annotated[float, Field(ge=200.0, le=20000.0)] = 1064.0
    pulse_energy_j: Annotated[float, Field(gt=0.0, le=10.0)] = 2.7e-3
    pulse_width_ns: Annotated[float, Field(gt=0.0, le=1000.0)] = 6.0
    divergence_mrad: Annotated[float, Field(ge=0.0, le=100.0)] = 0.5
    beam_profile: Literal["gaussian", "tophat"] = "gaussian"
    rays_per_beam: Annotated[int, Field(ge=1, le=4096)] = 37
    receiver_diameter_m: Annotated[float, Field(gt=0.0, le=10.0)] = 0.14
    fov_mrad: Annotated[float, Field(gt=0.0, le=1000.0)] = 1.0
    optics_efficiency: Annotated[float, Field(gt=0.0, le=1.0)] = 0.7
    quantum_efficiency: Annotated[float, Field(gt=0.0, le=1.0)] = 0.4
    filter_bandwidth_nm: Annotated[float, Field(gt=0.0, le=1000.0)] = 1.0
    detector: Literal["apd", "photon_counting"] = "apd"
    threshold_pe: Annotated[float, Field(gt=0.0, description=(
        "first-return threshold on the filtered analogue signal above the baseline, in photoelectron-equivalent "
        "units (an N-pe echo of the unspread pulse through the matched filter peaks at N; a fixed photocurrent "
        "that no digitiser or bandwidth setting changes); photon counting: the number k of registered "
        "photo-events that must fall within one coincidence window (lidar.coincidence_window_ns)"))] = 20.0
    false_alarm_rate_hz: Annotated[float, Field(gt=0.0)] | None = Field(
        default=None, description="if given, the first-return threshold is set to meet this analogue noise "
        "false-alarm rate (Rice) [1/s]; photon counting: the smallest k whose background coincidence rate "
        "(Naus' scan statistic, per second, no bin) is at most this")
    min_range_m: Annotated[float, Field(ge=0.0)] = 100.0
    max_range_m: Annotated[float, Field(gt=0.0, le=1.0e7)] = 30000.0
    range_noise_m: Annotated[float, Field(ge=0.0, le=1000.0, description=(
        "3-sigma EXTRA timing jitter (clock, electronics) added on top of the jitter the waveform noise "
        "produces [m]"))] = 0.5
    range_bias_m: Annotated[float, Field(ge=-1000.0, le=1000.0)] = 0.0
    boresight: Vec3 = (0.0, 0.0, 1.0)
    beams: list[tuple[float, float]] = Field(default_factory=list,
                                             description="extra beams [[dx_mrad, dy_mrad], ...] about the boresight")
    sample_period_ns: Annotated[float, Field(gt=0.0, le=100.0, description=(
        "digitiser sample period [ns]; changes results only by sampling loss (the chain is subdivided "
        "internally for pulses shorter than the sampling)"))] = 0.5
    # Extensions (detector electronics; see sim.sensor.detection.DetectorParams).
    apd_gain: Annotated[float, Field(ge=1.0, le=1.0e4, description="APD multiplication gain M")] = 100.0
    apd_k_eff: Annotated[float, Field(ge=0.0, le=1.0, description="APD ionisation-ratio k (excess noise)")] = 0.02
    dark_current_a: Annotated[float, Field(ge=0.0, le=1.0e-6, description=(
        "APD bulk (multiplied) dark current referred to the primary, before the gain [A]"))] = 1.602176634e-13
    dark_count_rate_hz: Annotated[float, Field(ge=0.0, le=1.0e10, description=(
        "photon-counting dark count rate [1/s]"))] = 1.0e6
    amplifier_noise_a_per_rthz: Annotated[float, Field(ge=0.0, le=1.0e-6, description=(
        "input-referred current noise density of the amplifier after the APD gain [A/sqrt(Hz)]"))] = 0.5e-12
    saturation_pe: Annotated[float, Field(gt=0.0)] | None = Field(default=None, description=(
        "APD: level of the filtered analogue signal above the baseline at which the receiver clips "
        "[photoelectron-equivalent]; default linear"))
    tof_resolution_ns: Annotated[float, Field(ge=0.0, le=1000.0, description=(
        "time-of-flight counter resolution; first returns are quantised to it [ns] (0 = continuous)"))] = 0.0
    pulse_energy_jitter: Annotated[float, Field(ge=0.0, le=1.0, description=(
        "rms fractional shot-to-shot fluctuation of the pulse energy"))] = 0.0
    speckle: bool = Field(default=False, description=(
        "speckle: each shot's echo energy is Gamma(M, 1/M) with M = 1 + receiver area x beam solid angle / "
        "wavelength^2 modes"))
    light_time: bool = Field(default=False, description=(
        "measured ranges include the sensor's motion during the round trip (light time, ~5 cm at 17 km)"))
    receive_efficiency: Annotated[float, Field(gt=0.0, le=1.0)] | None = Field(default=None, description=(
        "receive-path optics efficiency the solar background sees; default optics_efficiency (transmit "
        "efficiency 1); must be >= optics_efficiency = transmit x receive"))
    bandwidth_hz: Annotated[float, Field(gt=0.0, le=1.0e11)] | None = Field(
        default=None, description="receiver noise bandwidth; default matched to the pulse, 0.312 / FWHM")
    dead_time_ns: Annotated[float, Field(ge=0.0, le=1.0e3, description=(
        "photon-counting dead time [ns], non-paralysable: after each registered photo-event the channel is blind "
        "for this time (lost events do not extend it)"))] = 0.0
    coincidence_window_ns: Annotated[float, Field(gt=0.0, le=1.0e4)] | None = Field(default=None, description=(
        "photon counting: the first return fires at the k-th registered photo-event (k = threshold_pe) when the "
        "k most recent ones lie within this window [ns]; default the pulse FWHM (pulse_width_ns); irrelevant "
        "for k = 1; a physical coincidence circuit, independent of sample_period_ns"))
    avg_min_snr: Annotated[float, Field(ge=0.0, le=100.0, description=(
        "minimum echo SNR for the average-return detector to report"))] = 3.0
    waveform_noise: bool = Field(default=True, description="detector/background noise on the waveform (off: exact echoes)")
    max_window_samples: Annotated[int, Field(ge=16, le=65536, description=(
        "cap on each shot's waveform window [digitiser samples]"))] = 2048

    amplifier_noise_pe: float | None = Field(default=None, description=(
        "removed (it was per digitiser sample): give amplifier_noise_a_per_rthz"))
    dark_current_pe_per_s: float | None = Field(default=None, description=(
        "removed: give dark_current_a (photon counting: dark_count_rate_hz)"))

    @field_validator("boresight")
    @classmethod
    def _unit_boresight(cls, v):
        n = math.sqrt(sum(c * c for c in v))
        if not math.isfinite(n) or n < 1e-9:
            raise ValueError("boresight must be a non-zero vector (it is normalised); allowed: three finite numbers, "
                             "not all zero")
        return tuple(c / n for c in v)

    @model_validator(mode="after")
    def _ranges(self):
        if self.detector == "photon_counting" and "threshold_pe" in self.model_fields_set \
                and self.threshold_pe != int(self.threshold_pe):
            raise ValueError(f"lidar.threshold_pe = {self.threshold_pe}: a photon-counting threshold is a whole "
                             "number of photo-events within the coincidence window (>= 1)")
        if self.false_alarm_rate_hz is not None and "threshold_pe" in self.model_fields_set:
            raise ValueError("give lidar.threshold_pe or lidar.false_alarm_rate_hz, not both; allowed: one of the two")
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"lidar.min_range_m ({self.min_range_m}) must be below lidar.max_range_m "
                             f"({self.max_range_m})")
        if self.fov_mrad < self.divergence_mrad:
            raise ValueError(f"lidar.fov_mrad = {self.fov_mrad} is narrower than lidar.divergence_mrad = "
                             f"{self.divergence_mrad}; allowed: fov_mrad >= divergence_mrad (the receiver must see "
                             "the beam's 1/e^2 footprint)")
        for k, new in (("amplifier_noise_pe", "amplifier_noise_a_per_rthz [A/sqrt(Hz)]"),
                       ("dark_current_pe_per_s", "dark_current_a [A] (photon counting: dark_count_rate_hz [1/s])")):
            if getattr(self, k) is not None:
                raise ValueError(f"lidar.{k} = {getattr(self, k)} was replaced by a physical unit; allowed: lidar.{new}")
        if self.receive_efficiency is not None and self.receive_efficiency < self.optics_efficiency:
            raise ValueError(f"lidar.receive_efficiency = {self.receive_efficiency} is below lidar.optics_efficiency = "
                             f"{self.optics_efficiency} (transmit x receive); allowed: >= optics_efficiency")

        check_waveform_sizes(pulse_width_ns=self.pulse_width_ns, sample_period_ns=self.sample_period_ns,
                             bandwidth_hz=self.bandwidth_hz, max_window_samples=self.max_window_samples,
                             photon_counting=self.detector == "photon_counting")
        for k, (dx, dy) in enumerate(self.beams):
            if math.hypot(dx, dy) > 1000.0:
                raise ValueError(f"lidar.beams[{k}] = [{dx}, {dy}] mrad is {math.hypot(dx, dy):.4g} mrad off the "
                                 "boresight; allowed: at most 1000 mrad")
        return self


class Sun(Section):
    """``[sun]``: optional; omit for a dark scene (no background light)."""

    elevation_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 3.0
    azimuth_deg: Annotated[float, Field(ge=-360.0, le=360.0)] = 90.0


class Output(Section):
    """``[output]``: where and what a run writes (dataset.md)."""

    dir: Path | None = Field(default=None, description=(
        "default: ../renders/<name> beside the scene file; ~ and $VARIABLES are expanded (an unset variable is "
        "an error)"))
    per_ray: bool = False
    waveforms: bool = False
    rerun: bool = True
    exr: bool = True

    @field_validator("dir", mode="before")
    @classmethod
    def _not_empty(cls, v):
        if isinstance(v, str) and not v.strip():  # Path("") would silently be "." (the scene's folder)
            raise ValueError("output.dir: empty path; allowed: a directory path (or leave the key out for the default)")
        return v


class Raycast(Section):
    """``[raycast]`` (extension): which ray caster and how many threads."""

    backend: Literal["embree", "open3d"] = "embree"
    threads: Annotated[int, Field(ge=0, le=256, description="0 = every core")] = 0
    chunk_pulses: Annotated[int, Field(ge=1, le=1_000_000)] = 2000
    bvh_quality: Literal["auto", "low", "medium", "high"] = Field(default="auto", description=(
        "Embree BVH build quality, a speed setting (the same hits bit for bit, but for a ray through a mesh vertex, "
        "which may get another triangle of that vertex). low builds ~3x faster and traces ~1.3x slower; auto = low "
        "when the run casts fewer than 10 rays per triangle, else medium"))


class Tiling(Section):
    """``[tiling]`` (extension): tiled terrain for DEMs too large to mesh whole (sim.terrain.tiles)."""

    mode: Literal["auto", "on", "off"] = Field(
        default="auto", description="auto = tiled when meshing the DEM whole would exceed half of memory_limit_gb "
        "or dem.max_pixels")
    tile_px: Annotated[int, Field(ge=16, le=8192, description="pixel quads per tile side")] = 256
    memory_limit_gb: Annotated[float, Field(ge=MIN_MEMORY_LIMIT_GB, le=4096.0, description=(
        "memory budget [GB, 1e9 B]; half of it is the built-tile cache, which needs at least 1 MB"))] = 4.0
    height_bounds_m: tuple[float, float] | None = Field(
        default=None, description="[lo, hi] heights above the sphere no terrain exceeds; default -12/+12 km "
        "(6 x regional_relief_m if larger, synthetic)")

    @model_validator(mode="after")
    def _bounds(self):
        if self.height_bounds_m is not None and not self.height_bounds_m[0] < self.height_bounds_m[1]:
            raise ValueError(f"tiling.height_bounds_m = {list(self.height_bounds_m)}: need lo < hi")
        return self


class Scene(Section):
    """A whole scene file (schema_version 1)."""

    schema_version: Literal[1] = 1
    name: Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_.\-]+$")]
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    duration_s: Annotated[float, Field(gt=0.0, le=1.0e5)] | None = Field(
        default=None, description="default: the trajectory's length, or 10 s for a linear pass")
    body: Body = Body()
    dem: Dem
    surface: Surface = Surface()
    onboard_map: OnboardMap = OnboardMap()
    trajectory: Trajectory = LinearTrajectory()
    navigation: Navigation = Navigation()
    lidar: Lidar = Lidar()
    sun: Sun | None = None
    output: Output = Output()
    raycast: Raycast = Raycast()
    tiling: Tiling = Tiling()
    scene_path: Path | None = Field(default=None, exclude=True, description="where the scene was read from")

    @model_validator(mode="after")
    def _sizes(self):
        syn = self.dem.synthetic
        if syn is not None:
            side_m = max(syn.size_px) * syn.pixel_size_m
            if side_m > self.body.radius_m:
                raise ValueError(f"dem.synthetic.size_px = {list(syn.size_px)} at pixel_size_m = {syn.pixel_size_m} "
                                 f"makes a map {side_m / 1e3:.6g} km wide; allowed: each side at most body.radius_m "
                                 f"= {self.body.radius_m / 1e3:.6g} km")
            rows, cols = syn.size_px if self.dem.window_px is None else self.dem.window_px[2:]
            tiling = getattr(getattr(self, "tiling", None), "mode", "off")
            if tiling == "off" and rows * cols > self.dem.max_pixels:
                raise ValueError(f"dem.synthetic.size_px = {list(syn.size_px)} makes {rows * cols} pixels; allowed "
                                 f"with tiling.mode = \"off\": at most dem.max_pixels = {self.dem.max_pixels} (use "
                                 "tiling, dem.window_px or raise dem.max_pixels)")
        traj = self.trajectory
        if isinstance(traj, DescentTrajectory) and self.duration_s is not None \
                and self.duration_s > traj.waypoints[-1].t_s:
            raise ValueError(f"duration_s = {self.duration_s} runs past the last waypoint (trajectory.waypoints end "
                             f"at t_s = {traj.waypoints[-1].t_s}); allowed: duration_s <= {traj.waypoints[-1].t_s}")
        if isinstance(traj, CsvTrajectory) and self.duration_s is None:
            return self  # the length is only known once the csv is read
        if self.n_pulses < 1:
            raise ValueError(f"duration_s = {self.resolved_duration_s:g} s at lidar.prf_hz = {self.lidar.prf_hz:g} "
                             f"makes 0 pulses; allowed: duration_s >= {0.5 / self.lidar.prf_hz:.6g} s "
                             "(at least one pulse)")
        n_shots = int(round(self.resolved_duration_s * self.lidar.prf_hz)) * (1 + len(self.lidar.beams))
        if n_shots > MAX_SHOTS:
            raise ValueError(f"duration_s * lidar.prf_hz * beams = {n_shots} shots; allowed: at most {MAX_SHOTS} per "
                             "scene (split a long pass into several scenes or a campaign)")
        if self.output.per_ray and n_shots * self.lidar.rays_per_beam > MAX_RAYS_OUT:
            raise ValueError(f"output.per_ray with {n_shots} shots x lidar.rays_per_beam = "
                             f"{self.lidar.rays_per_beam} rays makes {n_shots * self.lidar.rays_per_beam} rows; "
                             f"allowed: at most {MAX_RAYS_OUT}")
        return self

    @property
    def n_pulses(self) -> int:
        """Number of pulses: ``round(duration_s * prf_hz)``."""
        return int(round(self.resolved_duration_s * self.lidar.prf_hz))

    @property
    def resolved_duration_s(self) -> float:
        if self.duration_s is not None:
            return float(self.duration_s)
        if isinstance(self.trajectory, DescentTrajectory):
            return float(self.trajectory.waypoints[-1].t_s)
        if isinstance(self.trajectory, CsvTrajectory):
            return csv_duration_s(self.trajectory.path)
        return 10.0

    def resolved_dict(self) -> dict[str, Any]:
        """The fully resolved scene (every default filled in) as JSON-ready data."""
        d = self.model_dump(mode="json", exclude={"scene_path"})
        d["duration_s"] = self.resolved_duration_s
        return d


def _fmt_loc(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("linear", "csv", "descent") and out.endswith("trajectory"):
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "<scene>"


_MAX_DEPTH = 16


def _plain(obj, loc: tuple, source: str, depth: int = 0):
    """The TOML document as plain JSON data; no scene key takes a date/time or nests deeply."""
    import datetime as _dt

    key = _fmt_loc(loc)
    if depth > _MAX_DEPTH:
        raise SceneError(f"{source}: {key}: nested more than {_MAX_DEPTH} levels deep; scene files are flat tables")
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise SceneError(f"{source}: {key}: keys must be strings (got {short_repr(k)})")
            out[k] = _plain(v, loc + (k,), source, depth + 1)
        return out
    if isinstance(obj, (list, tuple)):
        return [_plain(v, loc + (i,), source, depth + 1) for i, v in enumerate(obj)]
    if isinstance(obj, (_dt.date, _dt.time)):  # datetime is a date
        raise SceneError(f"{source}: {key}: a TOML date/time is not allowed here (got {obj.isoformat()}); "
                         f"allowed: {allowed_text(loc, Scene) or 'see `sim schema`'}")
    if obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    if isinstance(obj, PurePath):
        return str(obj)
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a dependency
        np = None
    if np is not None and isinstance(obj, np.generic):
        return obj.item()
    if np is not None and isinstance(obj, np.ndarray):
        return _plain(obj.tolist(), loc, source, depth)
    raise SceneError(f"{source}: {key}: unsupported value type {type(obj).__name__} (got {short_repr(obj)})")


def parse_scene(data: dict[str, Any], *, base_dir: Path | None = None, source: str = "<scene>") -> Scene:
    """Validate a scene dictionary (as read from TOML) into a frozen :class:`Scene`.

    Values are checked as TOML/JSON types, strictly: a quoted number, a number for a
    boolean or a float for an integer is an error, as are NaN and infinities. A
    ``[trajectory]`` table without ``kind`` is ``kind = "linear"`` (scene.md default).

    Parameters
    ----------
    data : dict
        The TOML document.
    base_dir : pathlib.Path, optional
        Folder relative paths resolve against (the scene file's folder).
    source : str
        Name used in error messages.

    Raises
    ------
    SceneError
        Naming every offending key path, its value and what is allowed.
    """
    if not isinstance(data, dict):
        raise SceneError(f"{source}: a scene must be a TOML table")
    plain = _plain(data, (), source)
    if "scene_path" in plain:
        raise SceneError(f"{source}: scene_path: {unknown_key_message(('scene_path',), root=Scene, fmt_loc=_fmt_loc)}")
    if isinstance(plain.get("trajectory"), dict) and "kind" not in plain["trajectory"]:
        plain["trajectory"] = {"kind": "linear", **plain["trajectory"]}
    try:
        scene = Scene.model_validate_json(json.dumps(plain), strict=True)
    except ValidationError as err:
        raise SceneError(format_errors(err, source, root=Scene, fmt_loc=_fmt_loc)) from None
    except (TypeError, ValueError, OverflowError, RecursionError) as err:  # pragma: no cover - defensive
        raise SceneError(f"{source}: {err}") from None
    base = Path(base_dir) if base_dir is not None else Path.cwd()

    def res(p: Path | None, key: str, *, file: bool = True) -> Path | None:
        if p is None:
            return None
        p = expand_user_path(p, key=key, source=source)
        try:
            out = (p if p.is_absolute() else base / p).resolve()
            st = os.stat(out) if os.path.lexists(out) else None
        except (OSError, ValueError, RuntimeError) as err:  # RuntimeError: symlink loop (Python < 3.13)
            raise SceneError(f"{source}: {key}: not a usable path ({err}) (got {str(p)!r}); allowed: an existing "
                             "path without symbolic-link loops") from None
        if st is None:
            return out  # missing: the reader says "not found" with what it accepts
        if file and stat.S_ISDIR(st.st_mode):
            raise SceneError(f"{source}: {key}: {out} is a directory; allowed: a file path")
        if file and not stat.S_ISREG(st.st_mode):
            raise SceneError(f"{source}: {key}: {out} is not a regular file ({file_kind(st.st_mode)}); allowed: a "
                             "regular file (a FIFO or device would be read without end)")
        if not file and not stat.S_ISDIR(st.st_mode):
            raise SceneError(f"{source}: {key}: {out} exists and is not a directory; allowed: a directory path")
        return out

    updates: dict[str, Any] = {}
    if scene.dem.path is not None:
        updates["dem"] = scene.dem.model_copy(update={"path": res(scene.dem.path, "dem.path")})
    if scene.surface.albedo_path is not None:
        updates["surface"] = scene.surface.model_copy(
            update={"albedo_path": res(scene.surface.albedo_path, "surface.albedo_path")})
    if isinstance(scene.trajectory, CsvTrajectory):
        updates["trajectory"] = scene.trajectory.model_copy(
            update={"path": res(scene.trajectory.path, "trajectory.path")})
    out_dir = scene.output.dir if scene.output.dir is not None else Path("..") / "renders" / scene.name
    updates["output"] = scene.output.model_copy(update={"dir": res(out_dir, "output.dir", file=False)})
    return scene.model_copy(update=updates)


def expand_user_path(p: Path | str, *, key: str, source: str = "<scene>") -> Path:
    """A path from a scene with ``~`` / ``~user`` and ``$VAR`` / ``${VAR}`` expanded.

    An empty path, or a variable that is not set, is a :class:`SceneError` naming ``key``
    (a literal ``$HOME`` folder is never created).
    """
    text = str(p)
    if not text.strip():
        raise SceneError(f"{source}: {key}: empty path; allowed: a file or directory path")
    out = os.path.expanduser(os.path.expandvars(text))
    left = re.search(r"\$(\w+|\{[^}]*\})", out)
    if left:
        raise SceneError(f"{source}: {key}: environment variable {left.group(0)} is not set (got {text!r}); allowed: "
                         "a path, with ~ and set $VARIABLES expanded")
    if out.startswith("~"):
        raise SceneError(f"{source}: {key}: unknown user in {text!r}; allowed: ~ or ~user of an existing user")
    return Path(out)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file.

    Parameters
    ----------
    path : str or pathlib.Path

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        The file is missing, is not valid TOML, or breaks scene.md.
    """
    path = Path(path)
    data = read_toml_file(path, noun="scene", error=SceneError, max_bytes=MAX_SCENE_BYTES)
    scene = parse_scene(data, base_dir=path.resolve().parent, source=str(path))
    return scene.model_copy(update={"scene_path": path.resolve()})


def scene_json_schema() -> str:
    """JSON Schema (draft 2020-12) of the scene format, as a string."""
    schema = Scene.model_json_schema()
    schema.get("properties", {}).pop("scene_path", None)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "lunar-lidar-sim scene (schema_version 1)"
    return json.dumps(schema, indent=2, sort_keys=True)
