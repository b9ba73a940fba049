"""Per-episode metrics (SPEC §5), declared once as data and shared by both paths.

Each metric is one :class:`Metric` entry in :data:`METRICS`: a per-tick signal, a
window, a reduction, the scale to its table unit, and the DOFs / task kind it applies
to. The online accumulator, the finalisation to table columns and the report's main
columns are generated from that list. The batched path folds the accumulator inside its
``lax.scan`` (no trajectory stored); the CPU path records its per-tick signals and folds
the *same* update over them (:func:`from_traces`).

Per tick (all SI): ``e`` = axial placement error ``r_ref - r`` with ``r = p_tip - s``
from MuJoCo's actual tissue-body state; ``edot`` from MuJoCo velocities; ``e_lat`` =
norm of the lateral relative position (target 0); ``shear`` = norm of the lateral
relative velocity; ``force`` = normal contact force on the tip; ``friction`` = norm of
the lateral constraint force on the tip; ``slack`` = the soft QP's max slack;
``fallback`` = the command came from the fallback.

Adding a metric: one entry below (and a signal in :class:`Signals` plus its line in
``rollout.tick.signals`` if it needs a new per-tick quantity).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING, Literal, NamedTuple

import numpy as np

from mcengine.params import TaskParams

if TYPE_CHECKING:
    import jax.numpy as jnp

# JAX is imported by the functions that compute (init, update, from_traces,
# finalize_batch), not here: the metric declarations (names, windows, DOFs) are read by
# config validation, which imports no JAX.

WINDOWS = ("free", "contact", "drift", "all")  # "all": every valid tick of the episode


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


Reduce = Literal["rms", "mean", "peak_abs", "max", "ripple", "time_above_budget", "count", "rate"]


class Metric(NamedTuple):
    """One result column: ``reduce`` of ``signal`` over ``window``, times ``scale``."""

    name: str
    signal: str
    window: str
    reduce: Reduce
    scale: float  # SI -> table unit (time_above_budget: seconds -> ms, times Ts)
    dofs: tuple[int, ...] = (1, 3)
    task: Literal["insert", "hover", "any"] = "insert"
    main: bool = False  # a column of the sweep summary
    floor: float | None = None  # values below are clipped to it (e.g. a slack >= 0)


UM, MM_S, MN = 1e6, 1e3, 1e3
METRICS: tuple[Metric, ...] = (
    # 1-DOF insertion (Table I)
    Metric("rms_e_free_um", "e", "free", "rms", UM, (1,), main=True),
    Metric("peak_edot_free_mm_s", "edot", "free", "peak_abs", MM_S, (1,)),
    Metric("rms_e_contact_um", "e", "contact", "rms", UM, (1,), main=True),
    Metric("peak_edot_contact_mm_s", "edot", "contact", "peak_abs", MM_S, (1,), main=True),
    Metric("peak_force_contact_mN", "force", "contact", "max", MN, (1,), main=True),
    Metric("force_ripple_contact_mN", "force", "contact", "ripple", MN, (1,)),
    # 3-DOF insertion (Table III)
    Metric("rms_lat_contact_um", "e_lat", "contact", "rms", UM, (3,), main=True),
    Metric("rms_ax_contact_um", "e", "contact", "rms", UM, (3,), main=True),
    Metric("rms_lat_free_um", "e_lat", "free", "rms", UM, (3,)),
    Metric("rms_ax_free_um", "e", "free", "rms", UM, (3,)),
    Metric("peak_shear_free_mm_s", "shear", "free", "max", MM_S, (3,)),
    Metric("peak_shear_contact_mm_s", "shear", "contact", "max", MM_S, (3,), main=True),
    Metric("peak_force_contact_mN", "force", "contact", "max", MN, (3,), main=True),
    Metric("peak_friction_contact_mN", "friction", "contact", "max", MN, (3,)),
    Metric("mean_force_contact_mN", "force", "contact", "mean", MN),
    Metric("shear_violation_contact_ms", "shear", "contact", "time_above_budget", 1e3, (3,), main=True),
    Metric("max_slack_contact_mm_s", "slack", "contact", "max", MM_S, (3,), floor=0.0),
    Metric("fallback_contact_count", "fallback", "contact", "count", 1.0, (3,)),
    # Cardiac-rate drift (Table IV): hover to the end; "pre" is the free window
    Metric("rms_e_pre_um", "e", "free", "rms", UM, (1,), "hover", main=True),
    Metric("rms_e_drift_um", "e", "drift", "rms", UM, (1,), "hover", main=True),
    Metric("peak_e_drift_um", "e", "drift", "peak_abs", UM, (1,), "hover"),
    Metric("peak_edot_drift_mm_s", "edot", "drift", "peak_abs", MM_S, (1,), "hover", main=True),
    # Force-constrained MPC (Table force): the soft force row's slack (m), per-tick max
    Metric("max_slack_f_contact_um", "slack", "contact", "max", UM, (1,), floor=0.0),
    Metric("mean_slack_f_contact_um", "slack", "contact", "mean", UM, (1,)),
    Metric("fallback_rate_contact", "fallback", "contact", "rate", 1.0, (1,)),
    # Solver
    Metric("fallback_count", "fallback", "all", "count", 1.0, task="any"),
    Metric("fallback_rate", "fallback", "all", "rate", 1.0, task="any", main=True),
)

# The accumulator statistics each reduction needs (besides the window tick count "n").
_STATS = {
    "rms": ("sumsq",),
    "mean": ("sum",),
    "peak_abs": ("maxabs",),
    "max": ("max",),
    "ripple": ("max", "min"),
    "time_above_budget": ("above",),
    "count": ("sum",),
    "rate": ("sum",),
}
_INIT = {"sumsq": 0.0, "sum": 0.0, "above": 0.0, "max": -np.inf, "maxabs": -np.inf, "min": np.inf}


@lru_cache(maxsize=16)
def select(dof: int, hover: bool = False) -> tuple[Metric, ...]:
    kind = "hover" if hover else "insert"
    return tuple(m for m in METRICS if dof in m.dofs and m.task in (kind, "any"))


def metric_columns(dof: int, hover: bool = False) -> list[str]:
    """The metric column names of a row (excluding solver timing)."""
    return [m.name for m in select(dof, hover)]


MAIN_METRICS: tuple[str, ...] = tuple(dict.fromkeys(m.name for m in METRICS if m.main))
"""Metrics the sweep summary shows when present (the report shows every metric)."""

_STAT_KEYS: tuple[tuple[str, str], ...] = tuple(
    dict.fromkeys((stat, m.signal) for m in METRICS for stat in _STATS[m.reduce])
)

Acc = dict  # {"n": (W,), "<stat>/<signal>": (W,)}: a pytree of window vectors


def windows(task: TaskParams) -> np.ndarray:
    """(W, 2) [start, end) times of :data:`WINDOWS`, s."""
    spans = {
        "free": task.free_window_s,
        "contact": task.contact_window_s,
        "drift": task.drift_window_s,
        "all": (0.0, np.inf),
    }
    return np.array([spans[w] for w in WINDOWS], dtype=float)


def init(dtype=None) -> Acc:
    """The empty accumulator (``dtype`` None: float64, as the x64 setting allows)."""
    import jax.numpy as jnp

    dtype = jnp.float64 if dtype is None else dtype
    W = len(WINDOWS)
    acc = {"n": jnp.zeros(W, dtype)}
    for stat, sig in _STAT_KEYS:
        acc[f"{stat}/{sig}"] = jnp.full(W, _INIT[stat], dtype)
    return acc


def update(acc: Acc, win, v_budget, s: Signals, valid=True) -> Acc:
    """Fold one tick in. ``win``: (W, 2) [start, end) times; ``valid`` masks failed ticks."""
    import jax.numpy as jnp

    inside = (s.t >= win[:, 0]) & (s.t < win[:, 1]) & valid
    out = {"n": acc["n"] + inside}
    for stat, sig in _STAT_KEYS:
        old, x = acc[f"{stat}/{sig}"], getattr(s, sig)
        if stat == "sumsq":
            new = old + jnp.where(inside, x * x, 0.0)
        elif stat == "sum":
            new = old + (inside & x) if x.dtype == bool else old + jnp.where(inside, x, 0.0)
        elif stat == "above":
            new = old + (inside & (x > v_budget))
        elif stat == "max":
            new = jnp.where(inside, jnp.maximum(old, x), old)
        elif stat == "maxabs":
            new = jnp.where(inside, jnp.maximum(old, jnp.abs(x)), old)
        else:  # min
            new = jnp.where(inside, jnp.minimum(old, x), old)
        out[f"{stat}/{sig}"] = new
    return out


def _from_traces(win, v_budget, signals: Signals) -> Acc:
    import jax

    def body(acc, s):
        return update(acc, win, v_budget, s), None

    acc, _ = jax.lax.scan(body, init(signals.e.dtype), signals)
    return acc


@lru_cache(maxsize=1)
def _from_traces_jit():
    import jax

    return jax.jit(_from_traces)


def from_traces(win, v_budget, signals: Signals) -> Acc:
    """The same accumulator folded over a recorded trajectory (CPU path), jitted."""
    return _from_traces_jit()(win, v_budget, signals)


def _value(m: Metric, a: dict, seen, Ts: float):
    i = WINDOWS.index(m.window)
    ok = seen[..., i]
    n = np.where(ok, a["n"][..., i], np.nan)
    st = lambda name: np.where(ok, a[f"{name}/{m.signal}"][..., i], np.nan)  # noqa: E731
    if m.reduce == "rms":
        v = np.sqrt(st("sumsq") / n) * m.scale
    elif m.reduce == "peak_abs":
        v = st("maxabs") * m.scale
    elif m.reduce == "max":
        v = st("max") * m.scale
    elif m.reduce == "ripple":
        v = st("max") * m.scale - st("min") * m.scale
    elif m.reduce == "time_above_budget":
        v = st("above") * (Ts * m.scale)
    elif m.reduce == "count":
        v = st("sum") * m.scale
    else:  # mean, rate
        v = st("sum") / n * m.scale
    return v if m.floor is None else np.maximum(v, m.floor)


def finalize_batch(acc: Acc, dof: int, Ts: float, hover: bool = False) -> dict[str, np.ndarray]:
    """Metric arrays in table units (µm, mm/s, mN, ms) for an accumulator whose leaves
    may carry leading batch axes; NaN where a window saw no tick."""
    import jax

    a = jax.tree.map(np.asarray, acc)
    seen = a["n"] > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        return {m.name: _value(m, a, seen, Ts) for m in select(dof, hover)}


def finalize(acc: Acc, dof: int, Ts: float, hover: bool = False) -> dict[str, float]:
    """One episode's row values (see :func:`finalize_batch`)."""
    return {k: float(v) for k, v in finalize_batch(acc, dof, Ts, hover).items()}
