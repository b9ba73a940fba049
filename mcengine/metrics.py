"""Per-episode metrics (SPEC §5) as an online accumulator shared by both paths.

The batched path updates the accumulator inside its ``lax.scan`` (no trajectory is
stored); the CPU path records its per-tick signals and folds the *same* update
over them (:func:`from_traces`).

Per tick (all SI): ``e`` = axial placement error ``r_ref - r`` with ``r = p_tip -
s`` from MuJoCo's actual tissue-body state; ``edot`` from MuJoCo velocities;
``e_lat`` = norm of the lateral relative position (target 0); ``shear`` = norm of
the lateral relative velocity; ``force`` = normal contact force on the tip;
``friction`` = norm of the lateral constraint force on the tip; ``slack`` = the
soft QP's max shear slack; ``fallback`` = the command came from the fallback.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.params import TaskParams

WINDOWS = ("free", "contact")


class Signals(NamedTuple):
    t: jnp.ndarray
    e: jnp.ndarray
    edot: jnp.ndarray
    e_lat: jnp.ndarray
    shear: jnp.ndarray
    force: jnp.ndarray
    friction: jnp.ndarray
    slack: jnp.ndarray
    fallback: jnp.ndarray


class Acc(NamedTuple):
    n: jnp.ndarray  # (W,) ticks in window
    sse: jnp.ndarray  # (W,) sum of e^2
    sse_lat: jnp.ndarray  # (W,)
    peak_edot: jnp.ndarray
    peak_shear: jnp.ndarray
    fmax: jnp.ndarray
    fmin: jnp.ndarray
    peak_friction: jnp.ndarray
    n_violation: jnp.ndarray  # (W,) ticks with shear above the budget
    max_slack: jnp.ndarray
    n_fallback: jnp.ndarray  # (W,)
    n_total: jnp.ndarray  # () valid ticks in the whole episode
    n_fallback_total: jnp.ndarray  # ()


def windows(task: TaskParams) -> np.ndarray:
    return np.array([task.free_window_s, task.contact_window_s], dtype=float)


def init(n_windows: int, dtype=jnp.float64) -> Acc:
    z = jnp.zeros(n_windows, dtype)
    ninf = jnp.full(n_windows, -jnp.inf, dtype)
    return Acc(z, z, z, ninf, ninf, ninf, jnp.full(n_windows, jnp.inf, dtype), ninf, z, ninf, z,
               jnp.zeros((), dtype), jnp.zeros((), dtype))


def update(acc: Acc, win, v_budget, s: Signals, valid=True) -> Acc:
    """Fold one tick in. ``win``: (W, 2) [start, end) times; ``valid`` masks failed ticks."""
    inside = (s.t >= win[:, 0]) & (s.t < win[:, 1]) & valid

    def peak(old, x):
        return jnp.where(inside, jnp.maximum(old, x), old)

    return Acc(
        n=acc.n + inside,
        sse=acc.sse + jnp.where(inside, s.e * s.e, 0.0),
        sse_lat=acc.sse_lat + jnp.where(inside, s.e_lat * s.e_lat, 0.0),
        peak_edot=peak(acc.peak_edot, jnp.abs(s.edot)),
        peak_shear=peak(acc.peak_shear, s.shear),
        fmax=peak(acc.fmax, s.force),
        fmin=jnp.where(inside, jnp.minimum(acc.fmin, s.force), acc.fmin),
        peak_friction=peak(acc.peak_friction, s.friction),
        n_violation=acc.n_violation + (inside & (s.shear > v_budget)),
        max_slack=peak(acc.max_slack, s.slack),
        n_fallback=acc.n_fallback + (inside & s.fallback),
        n_total=acc.n_total + jnp.asarray(valid, acc.n_total.dtype),
        n_fallback_total=acc.n_fallback_total + (jnp.asarray(valid) & s.fallback),
    )


@jax.jit
def from_traces(win, v_budget, signals: Signals) -> Acc:
    """The same accumulator folded over a recorded trajectory (CPU path)."""

    def body(acc, s):
        return update(acc, win, v_budget, s), None

    acc, _ = jax.lax.scan(body, init(win.shape[0], signals.e.dtype), signals)
    return acc


def finalize_batch(acc: Acc, dof: int, Ts: float) -> dict[str, np.ndarray]:
    """Metric arrays in table units (µm, mm/s, mN, ms) for an accumulator whose leaves
    may carry leading batch axes; NaN where a window saw no tick."""
    a = jax.tree.map(np.asarray, acc)
    seen = a.n > 0
    n = np.where(seen, a.n, np.nan)
    F, C = WINDOWS.index("free"), WINDOWS.index("contact")

    def w(x, scale=1.0):
        return np.where(seen, x, np.nan) * scale

    rms = np.sqrt(a.sse / n) * 1e6
    rms_lat = np.sqrt(a.sse_lat / n) * 1e6
    fmax, fmin = w(a.fmax, 1e3), w(a.fmin, 1e3)
    row: dict[str, np.ndarray] = {}
    if dof == 1:
        edot = w(a.peak_edot, 1e3)
        for i, name in enumerate(WINDOWS):
            row[f"rms_e_{name}_um"] = rms[..., i]
            row[f"peak_edot_{name}_mm_s"] = edot[..., i]
        row["peak_force_contact_mN"] = fmax[..., C]
        row["force_ripple_contact_mN"] = fmax[..., C] - fmin[..., C]
    else:
        shear = w(a.peak_shear, 1e3)
        row["rms_lat_contact_um"] = rms_lat[..., C]
        row["rms_ax_contact_um"] = rms[..., C]
        row["rms_lat_free_um"] = rms_lat[..., F]
        row["rms_ax_free_um"] = rms[..., F]
        row["peak_shear_free_mm_s"] = shear[..., F]
        row["peak_shear_contact_mm_s"] = shear[..., C]
        row["peak_force_contact_mN"] = fmax[..., C]
        row["peak_friction_contact_mN"] = w(a.peak_friction, 1e3)[..., C]
        row["shear_violation_contact_ms"] = w(a.n_violation, Ts * 1e3)[..., C]
        row["max_slack_contact_mm_s"] = np.maximum(w(a.max_slack, 1e3)[..., C], 0.0)
        row["fallback_contact_count"] = w(a.n_fallback)[..., C]
    row["fallback_count"] = a.n_fallback_total * 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        row["fallback_rate"] = np.where(a.n_total > 0, a.n_fallback_total / a.n_total, np.nan)
    return row


def finalize(acc: Acc, dof: int, Ts: float) -> dict[str, float]:
    """One episode's row values (see :func:`finalize_batch`)."""
    return {k: float(v) for k, v in finalize_batch(acc, dof, Ts).items()}


def metric_columns(dof: int) -> list[str]:
    """The metric column names of a row (excluding solver timing)."""
    return list(finalize(init(len(WINDOWS)), dof, 1e-3))
