"""Write the synthetic non-stationary surface trace shipped in configs/traces/.

    python benchmarks/make_synthetic_trace.py            # -> configs/traces/synthetic_nonstationary.csv

A stand-in for a recorded intraoperative cortical-motion trace (``surface.kind:
recorded``), built so that it is *not* what the harmonic exosystem assumes, yet of the
same size as the paper's harmonic surface (SPEC §2: 200 µm cardiac, 60 µm second
harmonic, 300 µm respiratory, 150/100 µm lateral slip):

* **Irregular beat-to-beat intervals.** 36 beats in 30 s (mean rate 1.2 Hz) with RR
  intervals from an AR(1) process (lag-1 correlation 0.6, 6 % coefficient of
  variation) plus respiratory sinus arrhythmia (±4 % of the RR interval in phase with
  breathing). The cardiac phase rises by exactly 2 pi per beat, smoothly (a cubic
  Hermite interpolation of the beat onsets, so the instantaneous rate is continuous).
* **Beat-to-beat amplitude.** Each beat's amplitude varies ±8 % (smoothly interpolated).
* **Respiration with rate drift.** 7 breaths in 30 s, rate drifting between about 0.19
  and 0.28 Hz, amplitude 300 µm ± 15 %.
* **Baseline drift.** A slow wander of about 40 µm RMS (the two lowest Fourier modes of the period).

Everything is periodic over the 30 s (whole beats, whole breaths, periodic drift),
so the periodic extension that ``surface.kind: recorded`` applies has no jump.
Sampled at 250 Hz (the engine resamples it to the 1 kHz control rate by linear
interpolation); columns ``time_s, z_um, x_um, y_um``. Deterministic: seed 20261215.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SEED = 20261215
T_S = 30.0
FS_HZ = 250.0
N_BEATS = 36
N_BREATHS = 7


def _periodic_warp(rng, n_events: int, T: float, cv: float, rho: float, rsa=None):
    """Event onset times over one period [0, T): AR(1)-correlated intervals rescaled to sum to T."""
    e = np.zeros(n_events)
    for i in range(n_events):
        e[i] = rho * e[i - 1] + np.sqrt(1 - rho**2) * rng.standard_normal() if i else rng.standard_normal()
    iv = 1.0 + cv * e
    if rsa is not None:
        iv = iv * (1.0 + rsa(np.cumsum(iv) / iv.sum() * T))
    iv = iv / iv.sum() * T
    return np.concatenate([[0.0], np.cumsum(iv)])  # n_events + 1 onsets, last = T


def _phase(t, onsets):
    """Cycle count at t: exactly i at onset i, C1-smooth between (periodic cubic Hermite)."""
    from scipy.interpolate import CubicHermiteSpline

    k = np.arange(len(onsets), dtype=float)
    iv = np.diff(onsets)
    rate = 1.0 / iv
    slope = np.concatenate([[0.5 * (rate[-1] + rate[0])], 0.5 * (rate[:-1] + rate[1:]), [0.5 * (rate[-1] + rate[0])]])
    return CubicHermiteSpline(onsets, k, slope)(t)


def make(seed: int = SEED) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(int(T_S * FS_HZ)) / FS_HZ
    breath_on = _periodic_warp(rng, N_BREATHS, T_S, cv=0.15, rho=0.5)
    phi_r = 2 * np.pi * _phase(t, breath_on)
    rsa = lambda tt: 0.04 * np.sin(2 * np.pi * _phase(np.mod(tt, T_S), breath_on))  # noqa: E731
    beat_on = _periodic_warp(rng, N_BEATS, T_S, cv=0.06, rho=0.6, rsa=rsa)
    phi_c = 2 * np.pi * _phase(t, beat_on)
    beat_amp = np.interp(t, beat_on, np.append(g := 1.0 + 0.08 * rng.standard_normal(N_BEATS), g[0]))
    breath_amp = np.interp(t, breath_on, np.append(h := 1.0 + 0.15 * rng.standard_normal(N_BREATHS), h[0]))
    w = 2 * np.pi / T_S
    c = rng.standard_normal(4) * 40.0 / np.sqrt(2)
    drift = c[0] * np.sin(w * t) + c[1] * np.cos(w * t) + 0.5 * (c[2] * np.sin(2 * w * t) + c[3] * np.cos(2 * w * t))
    drift -= drift[0]
    z = beat_amp * (200.0 * np.sin(phi_c) + 60.0 * np.sin(2 * phi_c)) + breath_amp * 300.0 * np.sin(phi_r) + drift
    slip = beat_amp * np.sin(phi_c + np.pi / 3)
    return {
        "time_s": t,
        "z_um": z,
        "x_um": 150.0 * slip,
        "y_um": 100.0 * slip,
        "rr_s": np.diff(beat_on),
        "breath_s": np.diff(breath_on),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="configs/traces/synthetic_nonstationary.csv")
    ap.add_argument("--seed", type=int, default=SEED)
    a = ap.parse_args(argv)
    cols = make(a.seed)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    header = (
        f"# synthetic non-stationary cortical surface motion; benchmarks/make_synthetic_trace.py seed {a.seed}\n"
        "time_s,z_um,x_um,y_um"
    )
    np.savetxt(
        out,
        np.column_stack([cols[k] for k in ("time_s", "z_um", "x_um", "y_um")]),
        delimiter=",",
        header=header,
        comments="",
        fmt=["%.4f", "%.3f", "%.3f", "%.3f"],
    )
    print(
        f"wrote {out}: {len(cols['time_s'])} samples, {T_S:g} s at {FS_HZ:g} Hz, "
        f"z {cols['z_um'].min():.0f}..{cols['z_um'].max():.0f} um; RR {cols['rr_s'].min():.3f}.."
        f"{cols['rr_s'].max():.3f} s (mean {cols['rr_s'].mean():.3f}); breaths {cols['breath_s'].min():.2f}.."
        f"{cols['breath_s'].max():.2f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
