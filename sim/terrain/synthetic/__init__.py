"""Synthetic lunar terrain: fBm roughness + regional relief + craters (physics.md section 7).

``heights = fbm + regional + craters`` on a regular grid of pixel size p [m]; pixel (row,
col) is centred at x = (col + 0.5) p, y = (row + 0.5) p from the grid's origin corner (row 0
is the map's top edge). Every component is a pure function of the seed and of position in
metres, so ``window=(row0, col0, rows, cols)`` returns the same values as that sub-array of
the full map without building it (a 30720^2 map can be made window by window).

Components
----------
- fBm (:mod:`~sim.terrain.synthetic.noise`): Perlin octaves of spacing 2^k m from p/8..p/4 up to
  an outer scale max(8192 m, 512 p), amplitudes ~ spacing^h (PSD ~ k^-(2h+2)). The coarsest
  octave also carries the small-lag effect of the scales beyond it, modelled as a flatter
  tail of Hurst exponent min(h, 0.6) (lunar deviograms break to lower H at long baselines,
  Rosenburg et al. 2011); continuing h to infinity would put a third or more of the
  pixel-scale slope variance into map-wide tilts. The finite outer scale lowers the
  deviogram's log-log slope, so the weight exponent h (H <= h <= H + 0.05, <= 0.995) is
  solved for so that the *expected* deviogram has slope H over 1-32 px (reached for
  H <= ~0.85; H = 0.9 gives ~0.89, H = 0.95 gives ~0.91).
- regional relief: octaves of 16-131 km (amplitude ~ spacing), scaled so its standard
  deviation (over an unbounded map) is ``regional_relief_m``. Its wavelengths are fixed in
  metres: a 10-km map shows a piece of a regional slope, not a full hill.
- craters (:mod:`~sim.terrain.synthetic.craters`, :mod:`~sim.terrain.synthetic.morphology`): D from 2 p
  to ``max_crater_diameter_m``, cumulative SFD min(Neukum production at
  ``production_age_gyr``, ``crater_saturation`` x Gault saturation), i.e. equilibrium where
  production would exceed it; uniform positions and degradation; profiles added to the
  surface.

Octaves at least 128 px wide are evaluated exactly every 8 px on a global grid and
Catmull-Rom interpolated (gradient error ~0.2 % rms of those octaves), which makes the
regional relief and the coarse fBm nearly free.

``rms_slope_deg`` is the directional rms slope at the pixel baseline (arctan(nu(p)/p), see
:mod:`~sim.terrain.synthetic.stats`) of the *total* surface: the fBm amplitude is set so the
expected fBm + craters + regional slope variances add up to it. If craters and relief alone
exceed it, the fBm keeps 10 % of the variance budget and a RuntimeWarning says so
(:func:`slope_budget` gives the split in advance). The calibration is in expectation: a
small map's realised rms slope scatters around it (typically -10 %..+5 % for 512^2; more
when a crater comparable to the map falls in it). The same seed at two pixel sizes gives
the same crater population (above 2 px) and the same lattice noise (octaves are keyed by
their spacing in metres); the fBm amplitude differs because it is calibrated at each
pixel baseline.

Craters off: ``crater_saturation=0`` (or ``production_age_gyr=0``); relief off:
``regional_relief_m=0``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from sim.terrain.synthetic.craters import (CraterCatalogue, class_densities_per_m2, cumulative_per_km2,
                                   equilibrium_cumulative_per_km2, neukum_chronology_n1_per_km2,
                                   neukum_cumulative_per_km2, sample_craters)
from sim.terrain.synthetic.morphology import RHO_MAX, crater_dimensions_m, crater_dz2_m2, crater_profile_m, render_craters_m
from sim.terrain.synthetic.noise import PERLIN_VARIANCE, expected_dz2_m2, noise_field, octave_structure, octaves_for
from sim.terrain.synthetic.stats import deviogram_m, hurst_from_deviogram, rms_slope_deg, slope_deg

__all__ = [
    "generate_heights",
    "slope_budget",
    "SlopeBudget",
    "CraterCatalogue",
    "neukum_cumulative_per_km2",
    "neukum_chronology_n1_per_km2",
    "equilibrium_cumulative_per_km2",
    "cumulative_per_km2",
    "crater_dimensions_m",
    "crater_profile_m",
    "render_craters_m",
    "deviogram_m",
    "hurst_from_deviogram",
    "slope_deg",
    "rms_slope_deg",
    "crater_min_diameter_m",
]

_STREAM_FBM = 1
_STREAM_REGIONAL = 2
_FBM_K_TOP = 13                 # fBm outer scale >= 2^13 m
_FBM_TOP_PX = 512               # ... and >= 512 px
_TAIL_HURST = 0.6               # roughness beyond the outer scale (folded into the top octave)
_HURST_BOOST_MAX = 0.05         # the weight exponent may exceed H by at most this
_REGIONAL_K = (14, 17)          # regional relief octaves 16-131 km
_MIN_CRATER_PX = 2.0
_FBM_FLOOR = 0.1                # fBm keeps at least this fraction of the slope variance


def crater_min_diameter_m(pixel_size_m: float) -> float:
    """Smallest crater diameter the generator places: 2 pixels [m]."""
    return _MIN_CRATER_PX * float(pixel_size_m)


@dataclass(frozen=True)
class SlopeBudget:
    """Expected directional rms slope at the pixel baseline, by component.

    Attributes
    ----------
    fbm_deg, craters_deg, regional_deg : float
        Each component's rms slope [deg].
    total_deg : float
        The surface's: tan^2(total) = sum of tan^2(component) (independent components) [deg].
    fbm_floored : bool
        Craters and relief alone exceed the requested slope; the fBm was kept at 10 % of the
        variance budget.
    """

    fbm_deg: float
    craters_deg: float
    regional_deg: float
    total_deg: float
    fbm_floored: bool


@dataclass(frozen=True)
class _Plan:
    fbm: object
    fbm_scale: float
    regional: object
    regional_scale: float
    d_min_m: float
    d_max_m: float
    budget: SlopeBudget


def _check(name, value, ok, allowed):
    if not ok:
        raise ValueError(f"{name} = {value!r} is not allowed: {allowed}")


@lru_cache(maxsize=64)
def _crater_dz2_mean_m2(pixel_size_m, saturation, age_gyr, d_min_m, d_max_m) -> float:
    """Expected mean over pixels of the squared one-pixel step due to craters [m^2]."""
    if d_max_m <= d_min_m:
        return 0.0
    ks = np.arange(int(np.floor(4 * np.log2(d_min_m))), int(np.ceil(4 * np.log2(d_max_m))))
    d_lo, d_hi, _, _ = class_densities_per_m2(ks, saturation=saturation, production_age_gyr=age_gyr)
    tot = 0.0
    for k, a, b in zip(ks, np.maximum(d_lo, d_min_m), np.minimum(d_hi, d_max_m)):
        if b <= a:
            continue
        na, nb = (cumulative_per_km2(np.array([a, b]) * 1e-3, saturation=saturation,
                                     production_age_gyr=age_gyr) * 1e-6)
        if not na > nb:
            continue
        # E[depth^2] over the class's power-law D distribution, by inverse-CDF quadrature
        q = (np.arange(8) + 0.5) / 8
        beta = np.log(na / nb) / np.log(b / a)
        dq = a * ((na - q * (na - nb)) / na) ** (-1.0 / beta)
        dc = float(np.sqrt(a * b))
        shape = crater_dz2_m2(diameter_m=dc, pixel_size_m=pixel_size_m) / float(crater_dimensions_m(dc).depth_m) ** 2
        tot += (na - nb) * shape * float(np.mean(crater_dimensions_m(dq).depth_m ** 2))
    return tot * pixel_size_m ** 2


_HURST_LAGS_PX = (1, 2, 4, 8, 16, 32)


def _fbm_octaves(p: float, seed: int, hurst: float):
    """fBm octaves whose expected deviogram has log-log slope ``hurst`` over 1-32 px.

    Octave weights are ``s**h_w`` up to the outer scale, the top octave also carrying a tail
    of Hurst exponent min(h_w, 0.6); the weight exponent h_w (hurst <= h_w <= hurst + 0.05,
    <= 0.995) is found by bisection on the exact expected deviogram.
    """
    k_min = int(np.floor(np.log2(p / 4.0)))
    k_max = max(_FBM_K_TOP, int(np.ceil(np.log2(_FBM_TOP_PX * p))))
    base = octaves_for(seed=seed, stream=_STREAM_FBM, k_min=k_min, k_max=k_max, hurst=0.0)
    g = np.array([octave_structure(oc=base, lag_m=lag * p) for lag in _HURST_LAGS_PX])   # (lags, octaves)
    x = np.log(np.asarray(_HURST_LAGS_PX, dtype=np.float64))

    def weights(h_w):
        w = base.spacing_m ** h_w
        w[-1] *= np.sqrt(1.0 / (1.0 - 2.0 ** (2.0 * min(h_w, _TAIL_HURST) - 2.0)))
        return w

    def fitted(h_w):
        return np.polyfit(x, 0.5 * np.log(g @ weights(h_w) ** 2), 1)[0]

    lo, hi = float(hurst), min(float(hurst) + _HURST_BOOST_MAX, 0.995)
    if fitted(lo) < hurst:
        if fitted(hi) <= hurst:
            lo = hi
        else:
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if fitted(mid) < hurst else (lo, mid)
    return replace(base, weight=weights(lo))


@lru_cache(maxsize=64)
def _plan(pixel_size_m, seed, hurst, rms_slope, saturation, d_max_m, relief_m, age_gyr) -> _Plan:
    p = pixel_size_m
    fbm = _fbm_octaves(p, seed, hurst)
    reg = octaves_for(seed=seed, stream=_STREAM_REGIONAL, k_min=_REGIONAL_K[0], k_max=_REGIONAL_K[1], hurst=1.0)
    reg_scale = relief_m / np.sqrt(PERLIN_VARIANCE * np.sum(reg.weight ** 2))
    v_reg = reg_scale ** 2 * expected_dz2_m2(oc=reg, lag_m=p)
    d_min = crater_min_diameter_m(p)
    v_cr = _crater_dz2_mean_m2(p, saturation, age_gyr, d_min, d_max_m)
    target = (p * np.tan(np.radians(rms_slope))) ** 2
    v_fbm = target - v_cr - v_reg
    floored = bool(target > 0.0 and v_fbm < _FBM_FLOOR * target)
    if floored:
        v_fbm = _FBM_FLOOR * target
    fbm_scale = float(np.sqrt(v_fbm / expected_dz2_m2(oc=fbm, lag_m=p))) if v_fbm > 0 else 0.0

    def deg(v):
        return float(np.degrees(np.arctan(np.sqrt(max(v, 0.0)) / p)))

    budget = SlopeBudget(fbm_deg=deg(v_fbm), craters_deg=deg(v_cr), regional_deg=deg(v_reg),
                         total_deg=deg(v_fbm + v_cr + v_reg), fbm_floored=floored)
    return _Plan(fbm=fbm, fbm_scale=fbm_scale, regional=reg, regional_scale=float(reg_scale), d_min_m=d_min,
                 d_max_m=float(d_max_m), budget=budget)


def _validated(size_px, pixel_size_m, seed, hurst, rms_slope, saturation, d_max_m, relief_m, age_gyr, window):
    try:
        rows, cols = (int(v) for v in size_px)
    except (TypeError, ValueError):
        raise ValueError(f"size_px = {size_px!r} is not allowed: (rows, cols) positive integers") from None
    _check("size_px", size_px, rows >= 1 and cols >= 1, "(rows, cols) positive integers")
    p = float(pixel_size_m)
    _check("pixel_size_m", pixel_size_m, np.isfinite(p) and 0.01 <= p <= 1000.0, "0.01-1000 m (1-100 m tested)")
    _check("seed", seed, isinstance(seed, (int, np.integer)) and int(seed) >= 0, "an integer >= 0")
    _check("hurst", hurst, 0.0 < float(hurst) < 1.0, "0 < H < 1")
    _check("rms_slope_deg", rms_slope, 0.0 <= float(rms_slope) < 60.0, "0-60 deg")
    _check("crater_saturation", saturation, 0.0 <= float(saturation) <= 1.0, "0-1")
    _check("max_crater_diameter_m", d_max_m, 0.0 <= float(d_max_m) <= 1.0e6, "0-1e6 m (Neukum fit to 1000 km)")
    _check("regional_relief_m", relief_m, 0.0 <= float(relief_m) <= 20000.0, "0-20000 m")
    _check("production_age_gyr", age_gyr, 0.0 <= float(age_gyr) <= 4.5, "0-4.5 Gyr")
    if window is None:
        win = (0, 0, rows, cols)
    else:
        try:
            win = tuple(int(v) for v in window)
        except (TypeError, ValueError):
            raise ValueError(f"window = {window!r} is not allowed: (row0, col0, rows, cols) integers") from None
        _check("window", window, len(win) == 4 and win[0] >= 0 and win[1] >= 0 and win[2] >= 1 and win[3] >= 1
               and win[0] + win[2] <= rows and win[1] + win[3] <= cols,
               f"(row0, col0, rows, cols) inside the {rows} x {cols} map")
    return (rows, cols), p, win


def slope_budget(*, pixel_size_m: float, seed: int = 0, hurst: float = 0.9, rms_slope_deg: float = 10.0,
                 crater_saturation: float = 0.05, max_crater_diameter_m: float = 10000.0,
                 regional_relief_m: float = 2000.0, production_age_gyr: float = 4.0) -> SlopeBudget:
    """Expected rms slope of each component at the pixel baseline (see :func:`generate_heights`).

    Returns
    -------
    SlopeBudget
    """
    _, p, _ = _validated((1, 1), pixel_size_m, seed, hurst, rms_slope_deg, crater_saturation,
                         max_crater_diameter_m, regional_relief_m, production_age_gyr, None)
    return _plan(p, int(seed), float(hurst), float(rms_slope_deg), float(crater_saturation),
                 float(max_crater_diameter_m), float(regional_relief_m), float(production_age_gyr)).budget


def generate_heights(*, size_px: tuple[int, int], pixel_size_m: float, seed: int, hurst: float = 0.9,
                     rms_slope_deg: float = 10.0, crater_saturation: float = 0.05,
                     max_crater_diameter_m: float = 10000.0, regional_relief_m: float = 2000.0,
                     production_age_gyr: float = 4.0, window: tuple[int, int, int, int] | None = None,
                     return_craters: bool = False):
    """Synthetic lunar heights on a regular grid (or a window of it).

    Parameters
    ----------
    size_px : (rows, cols)
        Full map size [px].
    pixel_size_m : float
        Pixel size p [m] (1-100 m tested).
    seed : int
        >= 0; same arguments give the same bytes.
    hurst : float
        Hurst exponent H of the fBm, 0-1 (highlands ~0.95, maria ~0.76).
    rms_slope_deg : float
        Directional rms slope of the total surface at the pixel baseline [deg].
    crater_saturation : float
        Equilibrium crater density as a fraction of geometric saturation (0-1).
    max_crater_diameter_m : float
        Largest crater [m].
    regional_relief_m : float
        Standard deviation of the regional (16-131 km wavelength) relief [m].
    production_age_gyr : float
        Model age of the Neukum production population [Gyr]; default 4.0 (pre-Nectarian
        highlands).
    window : (row0, col0, rows, cols), optional
        Only this window of the full map (identical to that sub-array of the full map).
    return_craters : bool
        Also return the catalogue of craters that reach the window.

    Returns
    -------
    heights : (rows, cols) float32
        Heights above the reference sphere [m] (row 0 = the top edge).
    craters : CraterCatalogue
        Only if ``return_craters``; centres in full-map grid coordinates [m], may lie
        outside the window or the map.

    References
    ----------
    Neukum, G., Ivanov, B. A., Hartmann, W. K. (2001). Space Sci. Rev. 96, 55-86.
        doi:10.1023/A:1011989004263
    Rosenburg, M. A., et al. (2011). JGR 116, E02001. doi:10.1029/2010JE003716
    Pike, R. J. (1977). In Impact and Explosion Cratering, 489-509. Pergamon.
    """
    (rows, cols), p, win = _validated(size_px, pixel_size_m, seed, hurst, rms_slope_deg, crater_saturation,
                                      max_crater_diameter_m, regional_relief_m, production_age_gyr, window)
    plan = _plan(p, int(seed), float(hurst), float(rms_slope_deg), float(crater_saturation),
                 float(max_crater_diameter_m), float(regional_relief_m), float(production_age_gyr))
    b = plan.budget
    if b.fbm_floored:
        rest = np.degrees(np.arctan(np.hypot(np.tan(np.radians(b.craters_deg)), np.tan(np.radians(b.regional_deg)))))
        warnings.warn(f"craters ({b.craters_deg:.1f} deg) and regional relief ({b.regional_deg:.1f} deg) together give "
                      f"{rest:.1f} deg rms slope at the {p:.4g} m baseline, more than rms_slope_deg = {rms_slope_deg:.4g}; "
                      f"the fBm keeps {b.fbm_deg:.1f} deg and the surface ~{b.total_deg:.1f} deg "
                      f"(lower crater_saturation or regional_relief_m to reach the target)",
                      RuntimeWarning, stacklevel=2)
    h = noise_field(oc=plan.fbm, scale=plan.fbm_scale, pixel_size_m=p, window=win)
    if plan.regional_scale > 0.0:
        h += noise_field(oc=plan.regional, scale=plan.regional_scale, pixel_size_m=p, window=win)
    r0, c0, nr, nc = win
    bounds = ((c0 + 0.5) * p, (r0 + 0.5) * p, (c0 + nc - 0.5) * p, (r0 + nr - 0.5) * p)
    cat = sample_craters(seed=int(seed), bounds_m=bounds, d_min_m=plan.d_min_m, d_max_m=plan.d_max_m,
                         saturation=float(crater_saturation), production_age_gyr=float(production_age_gyr),
                         reach_radii=RHO_MAX)
    render_craters_m(cat, pixel_size_m=p, window=win, out=h)
    heights = h.astype(np.float32)
    return (heights, cat) if return_craters else heights
