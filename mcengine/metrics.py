"""Per-episode metrics (SPEC §5) as an online accumulator shared by both paths.

The batched path updates the accumulator inside its ``lax.scan`` (no trajectory is
stored); the CPU path records its trajectory and folds the *same* update over it
(:func:`from_traces`). ``e = r_ref - r`` with ``r = p_tip - s`` where ``s`` is
MuJoCo's actual tissue-body state, ``edot`` from MuJoCo velocities, ``force`` the
normal contact force on the tip.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.params import TaskParams

WINDOWS_1DOF = ("free", "contact")


class Acc(NamedTuple):
    sse: jnp.ndarray  # (W,) sum of e^2
    n: jnp.ndarray  # (W,) sample count
    peak_edot: jnp.ndarray  # (W,)
    fmax: jnp.ndarray  # (W,)
    fmin: jnp.ndarray  # (W,)


def windows(task: TaskParams) -> np.ndarray:
    return np.array([task.free_window_s, task.contact_window_s], dtype=float)


def init(n_windows: int, dtype=jnp.float64) -> Acc:
    z = jnp.zeros(n_windows, dtype)
    return Acc(z, z, z, jnp.full(n_windows, -jnp.inf, dtype), jnp.full(n_windows, jnp.inf, dtype))


def update(acc: Acc, win: jnp.ndarray, t, e, edot, force, valid=True) -> Acc:
    """Fold one tick in. ``win``: (W, 2) [start, end) times; ``valid`` masks failed ticks."""
    inside = (t >= win[:, 0]) & (t < win[:, 1]) & valid
    return Acc(
        sse=acc.sse + jnp.where(inside, e * e, 0.0),
        n=acc.n + inside,
        peak_edot=jnp.where(inside, jnp.maximum(acc.peak_edot, jnp.abs(edot)), acc.peak_edot),
        fmax=jnp.where(inside, jnp.maximum(acc.fmax, force), acc.fmax),
        fmin=jnp.where(inside, jnp.minimum(acc.fmin, force), acc.fmin),
    )


@jax.jit
def from_traces(win, t, e, edot, force) -> Acc:
    """The same accumulator folded over a recorded trajectory (CPU path)."""

    def body(acc, xs):
        return update(acc, win, *xs), None

    acc, _ = jax.lax.scan(body, init(win.shape[0], e.dtype), (t, e, edot, force))
    return acc


def finalize(acc: Acc) -> dict[str, float]:
    """Row values in table units (µm, mm/s, mN); NaN where a window saw no tick."""
    a = jax.tree.map(np.asarray, acc)
    n = np.where(a.n > 0, a.n, np.nan)
    rms = np.sqrt(a.sse / n) * 1e6
    edot = np.where(a.n > 0, a.peak_edot, np.nan) * 1e3
    fmax = np.where(a.n > 0, a.fmax, np.nan) * 1e3
    fmin = np.where(a.n > 0, a.fmin, np.nan) * 1e3
    row = {}
    for i, w in enumerate(WINDOWS_1DOF):
        row[f"rms_e_{w}_um"] = float(rms[i])
        row[f"peak_edot_{w}_mm_s"] = float(edot[i])
    row["peak_force_contact_mN"] = float(fmax[1])
    row["force_ripple_contact_mN"] = float(fmax[1] - fmin[1])
    return row
