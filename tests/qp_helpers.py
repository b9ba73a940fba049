"""QP helpers shared by tests/test_qp_batch.py, tests/test_qp_blocks.py and
tests/test_plant_trim.py: a KKT check in NumPy, independent of the solvers under test, the
3-DOF MPC's QP at rest, and 1-DOF MPC QPs about a previewed motion."""

import jax.numpy as jnp
import numpy as np

from mcengine.control import mpc
from mcengine.params import ControllerParams, Params


def kkt_violation(P, A, q, l, u, x, y):
    """Independent NumPy check of the QP's KKT conditions at (x, y), OSQP's convention
    (y > 0 on an upper bound): stationarity, primal feasibility, complementarity and
    dual signs, each relative to the scale of its terms."""
    Ax = A @ x
    scale_x = np.abs(A).sum(1) * np.abs(x).max() + np.abs(np.where(np.isfinite(u), u, 0))
    stat = np.abs(P @ x + q + A.T @ y).max() / (np.abs(P @ x).max() + np.abs(q).max() + np.abs(A.T @ y).max())
    prim = np.max(np.maximum(l - Ax, Ax - u) / scale_x)
    upper, lower = y > 0, y < 0
    comp = max(
        np.max(np.abs(Ax - u)[upper] / scale_x[upper], initial=0.0),
        np.max(np.abs(Ax - l)[lower] / scale_x[lower], initial=0.0),
    )
    return max(stat, prim, comp)


def qp_at_rest(rows, v_mm_s, axis_index):
    """The default 3-DOF coupled QP (``rows``: hard | soft) at rest with a velocity error of
    ``v_mm_s`` on one axis (0 = axial): ``(A, (q, l, u))``, host NumPy."""
    c = ControllerParams()
    pl = Params().plant
    ax = mpc.build(c.horizon, pl.timestep_s, pl.tip_mass_kg, c.q_p, c.q_v, c.r)
    cm = mpc.build_coupled(ax, rows, c.rho_s)
    x0 = np.zeros((3, 2))
    x0[axis_index, 1] = v_mm_s * 1e-3
    z = jnp.zeros((3, c.horizon))
    vf = mpc.facet_bound(c.v_shear_mm_s * 1e-3, c.facet_backoff)
    v = mpc.coupled_vectors(cm, jnp.asarray(x0), jnp.zeros(3), z, z, c.u_max_N, c.v_max_mm_s * 1e-3, vf)
    return cm.A, tuple(np.asarray(a) for a in v)


def previewed_mpc_qps(n: int, seed: int):
    """``n`` default 1-DOF MPC QP vectors from random initial errors (10-300 µm, ~1 mm/s)
    about a previewed 200 µm / 1.2 Hz motion (most have active rows): stacked host
    ``(q, l, u)``, each (n, rows)."""
    c, pl = ControllerParams(), Params().plant
    mats = mpc.build(c.horizon, pl.timestep_s, pl.tip_mass_kg, c.q_p, c.q_v, c.r)
    rng = np.random.default_rng(seed)
    w = 2 * np.pi * 1.2
    t = pl.timestep_s * np.arange(1, c.horizon + 1)
    qs, ls, us = [], [], []
    for _ in range(n):
        ph = rng.uniform(0, 2 * np.pi)
        e = np.array([rng.choice([-1, 1]) * rng.uniform(10e-6, 300e-6), rng.normal(0, 1e-3)])
        x0 = 200e-6 * np.array([np.sin(ph), w * np.cos(ph)]) + e
        v = mpc.qp_vectors(
            mats,
            jnp.asarray(x0),
            0.0,
            200e-6 * np.sin(w * t + ph),
            200e-6 * w * np.cos(w * t + ph),
            c.u_max_N,
            c.v_max_mm_s * 1e-3,
        )
        qs.append(np.asarray(v.q)), ls.append(np.asarray(v.l)), us.append(np.asarray(v.u))
    return np.stack(qs), np.stack(ls), np.stack(us)
