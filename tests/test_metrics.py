"""Every declared metric against a plain-numpy reduction of random signals (independent of
the accumulator: both paths share metrics.update, so only this catches its bugs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine import metrics
from mcengine.params import TaskParams

Ts = 1e-3


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(3)
    T = 9000
    t = np.arange(T) * Ts
    sig = {name: rng.normal(size=T) * 1e-4 for name in ("e", "edot", "e_lat", "shear", "force", "friction", "slack")}
    sig["shear"] = np.abs(sig["shear"]) * 10
    sig["fallback"] = rng.random(T) < 0.05
    task = TaskParams(contact_window_s=(3.0, 8.0), drift_window_s=(5.5, 8.0))
    budget = 1.2e-4
    s = metrics.Signals(t=jnp.asarray(t), **{k: jnp.asarray(v) for k, v in sig.items()})
    with jax.enable_x64(True):
        acc = metrics.from_traces(jnp.asarray(metrics.windows(task)), jnp.asarray(budget), s)
    return t, sig, task, budget, acc


def _reference(m: metrics.Metric, t, sig, task, budget):
    span = {
        "free": task.free_window_s,
        "contact": task.contact_window_s,
        "drift": task.drift_window_s,
        "all": (0.0, np.inf),
    }[m.window]
    x = sig[m.signal][(t >= span[0]) & (t < span[1])]
    v = {
        "rms": lambda: np.sqrt(np.mean(x**2)),
        "mean": lambda: np.mean(x),
        "peak_abs": lambda: np.max(np.abs(x)),
        "max": lambda: np.max(x),
        "ripple": lambda: np.max(x) - np.min(x),
        "time_above_budget": lambda: np.sum(x > budget) * Ts,
        "count": lambda: np.sum(x),
        "rate": lambda: np.mean(x),
    }[m.reduce]()
    v = v * m.scale
    return max(v, m.floor) if m.floor is not None else v


@pytest.mark.parametrize("dof,hover", [(1, False), (3, False), (1, True)])
def test_every_metric_equals_its_numpy_reduction(case, dof, hover):
    t, sig, task, budget, acc = case
    row = metrics.finalize(acc, dof, Ts, hover)
    chosen = metrics.select(dof, hover)
    assert list(row) == [m.name for m in chosen] and len(chosen) >= 4
    for m in chosen:
        assert row[m.name] == pytest.approx(_reference(m, t, sig, task, budget), rel=1e-12, abs=1e-15), m.name


def test_a_window_without_ticks_gives_nan_and_masked_ticks_do_not_count():
    acc = metrics.init()
    win = jnp.asarray(metrics.windows(TaskParams()))
    s = metrics.Signals(
        t=jnp.asarray(1.5),
        e=jnp.asarray(1e-3),
        edot=jnp.asarray(0.0),
        e_lat=jnp.asarray(0.0),
        shear=jnp.asarray(0.0),
        force=jnp.asarray(2e-3),
        friction=jnp.asarray(0.0),
        slack=jnp.asarray(0.0),
        fallback=jnp.asarray(False),
    )
    acc = metrics.update(acc, win, 1.0, s, valid=True)
    acc = metrics.update(acc, win, 1.0, s._replace(e=jnp.asarray(5.0)), valid=False)  # a failed tick
    row = metrics.finalize(acc, 1, Ts)
    assert row["rms_e_free_um"] == pytest.approx(1e-3 * 1e6)
    assert np.isnan(row["rms_e_contact_um"]) and np.isnan(row["peak_force_contact_mN"])


def test_shear_metric_budget_is_the_task_key_not_the_controller_tuning():
    """The violation metric's budget is ``task.shear_budget_mm_s`` (default 0.80 mm/s):
    sweeping the controllers' ``v_shear_mm_s`` tuning leaves it where it is, and a
    constant 0.7 mm/s shear violates 0.5 mm/s for the whole contact window but not 0.8."""
    from mcengine.params import Params
    from mcengine.rollout import tick

    base = Params.model_validate({"plant": {"dof": 3}})
    assert base.task.shear_budget_mm_s == 0.80
    budgets = {
        v: float(
            tick.point_consts(
                base.model_copy(update={"controller": base.controller.model_copy(update={"v_shear_mm_s": v})})
            ).v_budget
        )
        for v in (0.3, 0.8, 2.0)
    }
    assert set(budgets.values()) == {0.8e-3}
    tighter = Params.model_validate({"plant": {"dof": 3}, "task": {"shear_budget_mm_s": 0.5}})
    assert float(tick.point_consts(tighter).v_budget) == 0.5e-3
    t = np.arange(9000) * Ts
    z = jnp.zeros_like(jnp.asarray(t))
    s = metrics.Signals(
        t=jnp.asarray(t), e=z, edot=z, e_lat=z, shear=z + 0.7e-3, force=z, friction=z, slack=z, fallback=z
    )
    win = jnp.asarray(metrics.windows(base.task))
    with jax.enable_x64(True):
        for p, want in ((base, 0.0), (tighter, 5000.0)):
            acc = metrics.from_traces(win, jnp.asarray(tick.point_consts(p).v_budget), s)
            got = metrics.finalize(acc, 3, Ts)["shear_violation_contact_ms"]
            assert got == pytest.approx(want, abs=1.0), p.task.shear_budget_mm_s
