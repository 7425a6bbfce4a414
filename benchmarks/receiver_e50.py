"""E50 table (issue 11.2): pulse energy for 50 % first-return detection on a flat plate at 10 km.

Monte Carlo through :func:`sim.sensor.waveform.simulate_returns` (3000 shots per point, random
sub-sample phases, first return fired on the echo and not on noise), log-interpolated over a
grid of echo photoelectrons and converted to pulse energy with the quickstart's optics (Lambert
plate, albedo 0.3, 14 cm, optics 0.7, QE 0.4, 1064 nm; :func:`sim.sensor.linkbudget.target_signal_pe`).
Rows: digitiser sample period 0.25 / 0.5 / 1 ns at the matched bandwidth, and bandwidth 0.5 /
1 / 2 x matched at 0.5 ns, each with the fixed threshold (20 pe-eq) and with the threshold set
for a 1 kHz false-alarm rate, for the default amplifier (0.5 pA/sqrt(Hz), shot-noise limited)
and an amplifier-limited one (3 pA/sqrt(Hz); fixed threshold omitted there: 20 pe-eq is only
1.6 sigma of its noise, every shot fires on noise first). Prints a Markdown table (the README's).

Photon counting (``--detector photon_counting``): the same plate and energy scale, threshold k =
1 / 2 / 3 registered photo-events within the coincidence window (the pulse FWHM, 6 ns) without
dark counts (as the README's old-model figures), and k set for a 1 kHz false-alarm rate under a
1e8 /s solar background + the default 1e6 /s dark counts, each at 0.25 / 0.5 / 1 ns; with the analytic E50 (where the mean analytic p_detect
reaches 0.5) beside the simulated one.

    PYTHONPATH=. python benchmarks/receiver_e50.py [--shots 3000] [--detector apd|photon_counting|all]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from sim.sensor import coincidence
from sim.sensor import linkbudget as lb
from sim.sensor.detection import DetectorParams
from sim.sensor.receiver import FWHM_PER_SIGMA, receiver_chain
from sim.sensor.waveform import simulate_returns

RANGE_M = 10_000.0
B_MATCHED = float(np.sqrt(np.log(2)) / (2 * np.pi * 6e-9 / FWHM_PER_SIGMA))


def _plate(det, n_pe, *, sample_period_ns, n_shots, seed=1, background_pe_per_s=0.0):
    rr = RANGE_M + np.random.default_rng(seed).uniform(0, 1, (n_shots, 1))
    return simulate_returns(ray_range_m=rr, ray_signal_pe=np.full((n_shots, 1), n_pe),
                            background_pe_per_s=background_pe_per_s, detector=det, pulse_width_ns=6.0,
                            sample_period_ns=sample_period_ns, min_range_m=RANGE_M - 1000.0,
                            max_range_m=RANGE_M + 1000.0, range_noise_m=0.0, range_bias_m=0.0, seed=seed)


def fired_fraction(det, n_pe, *, sample_period_ns, n_shots, seed=1):
    res = _plate(det, n_pe, sample_period_ns=sample_period_ns, n_shots=n_shots, seed=seed)
    return float(np.mean(res.detected_first & ~res.false_alarm_first)), float(res.threshold_pe[0])


def e50_pe(det, *, sample_period_ns, n_shots):
    grid = np.geomspace(2.0, 400.0, 40)
    frac, thr = [], None
    for n_pe in grid:
        f, thr = fired_fraction(det, n_pe, sample_period_ns=sample_period_ns, n_shots=n_shots)
        frac.append(f)
        if f > 0.9:
            break
    frac = np.maximum.accumulate(frac)
    return float(np.exp(np.interp(0.5, frac, np.log(grid[:len(frac)])))), thr


def pe_per_joule() -> float:
    return float(lb.target_signal_pe(range_m=RANGE_M, reflectance=0.3, pulse_energy_j=1.0, optics_efficiency=0.7,
                                     quantum_efficiency=0.4, receiver_area_m2=lb.receiver_area_m2(0.14),
                                     wavelength_m=1064e-9))


def table(n_shots: int) -> str:
    k = pe_per_joule()
    lines = ["| amplifier | threshold | sample period (ns) | bandwidth (x matched) | threshold (pe-eq) | "
             "noise rms (pe-eq) | FA rate (Hz) | E50 (pe) | E50 (uJ) |", "|---|---|---|---|---|---|---|---|---|"]
    for amp in (0.5e-12, 3e-12):
        modes = (("20 pe-eq", dict(threshold_pe=20.0)), ("1 kHz FAR", dict(false_alarm_rate_hz=1e3)))
        for label, kw in modes if amp < 1e-12 else modes[1:]:  # 20 pe-eq is 1.6 sigma of a 3 pA/rtHz amplifier
            cases = [(sp, 1.0) for sp in (0.25, 0.5, 1.0)] + [(0.5, 0.5), (0.5, 2.0)]
            for sp, f in cases:
                det = DetectorParams(bandwidth_hz=f * B_MATCHED, amplifier_noise_a_per_rthz=amp, **kw)
                e, thr = e50_pe(det, sample_period_ns=sp, n_shots=n_shots)
                ch = receiver_chain(det, pulse_width_ns=6.0, sample_period_ns=sp)
                sig = float(ch.background_sigma_pe(det.dark_rate_pe_per_s))
                far = ch.rice_rate0_hz * np.exp(-0.5 * (thr / sig) ** 2)
                lines.append(f"| {amp * 1e12:g} pA/rtHz | {label} | {sp:g} | {f:g} | {thr:.2f} | {sig:.2f} | "
                             f"{far:.3g} | {e:.2f} | {e / k * 1e6:.3f} |")
    return "\n".join(lines)


def _e50_interp(grid, frac) -> float:
    frac = np.maximum.accumulate(np.asarray(frac))
    return float(np.exp(np.interp(0.5, frac, np.log(grid[:len(frac)]))))


def photon_counting_table(n_shots: int) -> str:
    """E50 of the photon-counting receiver (simulated and analytic) vs the digitiser's sample period."""
    k_uj = pe_per_joule()
    lines = ["| threshold | background (1/s) | sample period (ns) | k | FA rate (Hz) | E50 (pe) | E50 analytic (pe) | "
             "E50 (uJ) |", "|---|---|---|---|---|---|---|---|"]
    grid = np.geomspace(0.1, 100.0, 52)
    cases = [(f"k = {k}", dict(threshold_pe=k, dark_count_rate_hz=0.0), 0.0) for k in (1, 2, 3)]
    cases.append(("1 kHz FAR", dict(false_alarm_rate_hz=1e3), 1e8))
    for label, kw, bg in cases:
        det = DetectorParams(detector="photon_counting", **kw)
        for sp in (0.25, 0.5, 1.0):
            frac, ana, res = [], [], None
            for n_pe in grid:
                res = _plate(det, n_pe, sample_period_ns=sp, n_shots=n_shots, background_pe_per_s=bg)
                frac.append(float(np.mean(res.detected_first & ~res.false_alarm_first)))
                ana.append(float(np.mean(res.p_detect)))
                if min(frac[-1], ana[-1]) > 0.9:
                    break
            k = float(res.threshold_pe[0])
            far = float(coincidence.photon_counting_false_alarm_rate_hz(
                background_rate_hz=bg + det.dark_count_rate_hz, threshold_counts=k, coincidence_window_s=6e-9))
            e, e_a = _e50_interp(grid, frac), _e50_interp(grid, ana)
            lines.append(f"| {label} | {bg + det.dark_count_rate_hz:.3g} | {sp:g} | {k:g} | {far:.3g} | {e:.3f} | "
                         f"{e_a:.3f} | {e / k_uj * 1e6:.4f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", type=int, default=3000)
    ap.add_argument("--detector", choices=("apd", "photon_counting", "all"), default="all")
    args = ap.parse_args(argv)
    if args.detector in ("apd", "all"):
        print(f"flat Lambert plate at {RANGE_M / 1e3:g} km, 6 ns pulse, APD gain 100 k 0.02 (F = "
              f"{DetectorParams().excess_noise_factor:.2f}), dark 0.16 pA; {args.shots} shots per point; "
              f"{pe_per_joule() * 1e-6:.3f} pe per uJ; load average {os.getloadavg()[0]:.2f}")
        print(table(args.shots))
    if args.detector in ("photon_counting", "all"):
        print(f"photon counting: flat Lambert plate at {RANGE_M / 1e3:g} km, 6 ns pulse, coincidence window 6 ns, "
              f"no dead time; {args.shots} shots per point; load average {os.getloadavg()[0]:.2f}")
        print(photon_counting_table(args.shots))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
