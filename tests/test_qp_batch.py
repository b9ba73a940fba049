"""Batch QP solve with the exact unconstrained shortcut (mcengine.qp.batch) and the
ADMM usability rule (admm.admm_solve_usable), on QPs of real episodes.

Data (tests/data/): recorded_qps.npz holds 48 QPs each of a 1-DOF preview-MPC
episode and 3-DOF coupled_hard / coupled_soft episodes at 5 µm sensor noise, with
the warm start the rollout carries (tests/data/record_qps.py regenerates it);
soft_trips.npz the six soft-shear QPs that the old rule (50 iterations,
prim_res <= 1e-4) declared unusable in the noise study (15 µm, seeds 0..9), with
their warm starts from the batched path (found with a probe of the batched rollout).
Measured values are printed (``pytest -s``).

Where a property is checked over several workloads or options, the default run keeps the
cases that together cover every workload and option (each case is a compile of its
own); the others run under ``-m slow``.
"""

import functools
import re
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qp_helpers import kkt_violation, previewed_mpc_qps, qp_at_rest  # noqa: E402

from mcengine.control import mpc, registry  # noqa: E402
from mcengine.params import ControllerParams, Params  # noqa: E402
from mcengine.qp import admm, batch  # noqa: E402
from mcengine.qp.admm import ADMMSettings, ADMMState  # noqa: E402
from mcengine.qp.osqp_ref import OSQPSolver  # noqa: E402
from mcengine.qp.types import QPStatus  # noqa: E402
from mcengine.rollout import tick  # noqa: E402

DATA = Path(__file__).parent / "data"
RHO, ITERS, FAIL_RES = 0.03, 50, 1e-4
N = ControllerParams().horizon
FIRST_MOVE_TOL = 1e-6  # N: the ADMM-vs-OSQP tolerance of the equivalence tests
WORKLOADS = {  # recorded workload: (params, controller, first-move indices)
    "mpc1": ({}, "preview_mpc", [0]),
    "hard3": ({"plant": {"dof": 3}}, "coupled_hard", [0, N, 2 * N]),
    "soft3": ({"plant": {"dof": 3}}, "coupled_soft", [0, N, 2 * N]),
}


@functools.cache
def matrices(name):
    p, controller, _ = WORKLOADS[name]
    return tuple(tick.make_structure(Params.model_validate(p), registry.get(controller)).qp[:2])


@functools.cache
def factors(name, dtype=jnp.float64):
    P, A = matrices(name)
    return batch.batch_setup(jnp.asarray(P, dtype), jnp.asarray(A, dtype), ADMMSettings(rho=RHO))


@pytest.fixture(scope="module")
def recorded():
    d = np.load(DATA / "recorded_qps.npz")
    out = {}
    for name in WORKLOADS:
        g = {f: d[f"{name}/{f}"] for f in ("k", "q", "l", "u", "wx", "wz", "wy")}
        out[name] = dict(k=g["k"], q=g["q"], l=g["l"], u=g["u"], warm=ADMMState(g["wx"], g["wz"], g["wy"]))
    return out


@pytest.fixture(scope="module")
def synthetic():
    """40 1-DOF MPC QPs from random initial errors (10-300 µm, ~1 mm/s) about a
    previewed 200 µm / 1.2 Hz motion: most have active rows; cold starts."""
    P, A = matrices("mpc1")
    q, l, u = previewed_mpc_qps(40, seed=0)
    cold = ADMMState(np.zeros((40, P.shape[0])), np.zeros((40, A.shape[0])), np.zeros((40, A.shape[0])))
    return dict(q=q, l=l, u=u, warm=cold)


@functools.partial(jax.jit, static_argnames=("capacity", "iters", "max_iters", "rounds", "inverse"))
def run_batch(bf, q, l, u, warm, capacity=None, iters=ITERS, max_iters=None, active=None, rounds=0, inverse=None):
    """The batch solver; ``rounds=0`` (default here): shortcut + ADMM, the active-set tier
    off, so the ADMM tier is what these tests compare; the tier has its own tests."""
    return batch.solve_batch(
        bf,
        q,
        l,
        u,
        warm,
        iters=iters,
        capacity=capacity,
        fail_res=FAIL_RES,
        max_iters=max_iters,
        active=active,
        active_rounds=rounds,
        inverse=inverse,
    )


@functools.partial(jax.jit, static_argnames=("iters", "max_iters"))
def run_plain(f, q, l, u, warm, iters=ITERS, max_iters=None):
    """The reference: the plain vmapped warm-started ADMM with the usability rule."""
    solve = functools.partial(admm.admm_solve_usable, iters=iters, fail_res=FAIL_RES, max_iters=max_iters)
    return jax.vmap(lambda qi, li, ui, wi: solve(f, qi, li, ui, wi))(q, l, u, warm)


def assert_same(r, ref):
    """Same statuses, flags and iteration counts; floats equal up to the rounding of a
    different batch layout (XLA vectorises a 7-row and a 40-row solve differently)."""
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(r), jax.tree.leaves(ref)):
        a, b = np.asarray(a), np.asarray(b)
        if "res" in jax.tree_util.keystr(path):  # residuals: differences of much larger terms
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-300)
        elif np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * max(np.abs(b).max(), 1e-300))
        else:
            np.testing.assert_array_equal(a, b)


def data_of(d):
    return d["q"], d["l"], d["u"], d["warm"]


# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(WORKLOADS))
def test_batch_equals_plain_admm_and_shortcut_is_exact(recorded, name):
    bf = factors(name)
    P, A = matrices(name)
    q, l, u, warm = data_of(recorded[name])
    res = run_batch(bf, q, l, u, warm)
    sol_p, warm_p, ok_p = run_plain(bf.admm, q, l, u, warm)
    used = np.asarray(res.used_admm)
    short = ~used
    fm = WORKLOADS[name][2]
    x, xp = np.asarray(res.sol.x), np.asarray(sol_p.x)
    d_first = np.abs(x[:, fm] - xp[:, fm]).max()
    print(
        f"\n{name}: {short.sum()}/{len(short)} recorded ticks take the shortcut; "
        f"max |first move - plain ADMM| {d_first:.1e} N (shortcut rows "
        f"{np.abs(x[short][:, fm] - xp[short][:, fm]).max():.1e})"
    )
    # both regimes are exercised (the 3-DOF start-up transient keeps rows active)
    assert short.sum() >= (10 if name == "mpc1" else 3) and used.sum() >= 10
    # the shortcut is exactly the unconstrained minimiser, feasible as computed
    x_u = -np.linalg.solve(P, q.T).T
    np.testing.assert_allclose(x[short], x_u[short], rtol=1e-9, atol=1e-12 * np.abs(x_u).max())
    x_b, _, feas = batch.unconstrained_batch(bf, q, l, u)
    np.testing.assert_array_equal(np.asarray(feas), short)
    np.testing.assert_array_equal(x[short], np.asarray(x_b)[short])
    Ax = x[short] @ A.T
    assert np.all(Ax >= l[short]) and np.all(Ax <= u[short])
    assert np.all(np.asarray(res.sol.status)[short] == QPStatus.SOLVED)
    assert np.all(np.asarray(res.sol.iters)[short] == 0)
    assert np.all(np.asarray(res.sol.prim_res)[short] == 0)
    assert np.all(np.asarray(res.sol.y)[short] == 0)
    # rows that needed ADMM are the plain solve's answers
    np.testing.assert_allclose(x[used], xp[used], rtol=0, atol=1e-12 * np.abs(xp).max())
    np.testing.assert_array_equal(np.asarray(res.sol.status)[used], np.asarray(sol_p.status)[used])
    np.testing.assert_array_equal(np.asarray(res.usable), np.asarray(ok_p))
    assert d_first <= FIRST_MOVE_TOL
    # the new warm state of a shortcut row is the exact pair (x, Ax, 0)
    np.testing.assert_array_equal(np.asarray(res.warm.x)[short], x[short])
    np.testing.assert_allclose(np.asarray(res.warm.z)[short], Ax, rtol=0, atol=1e-15 * np.abs(Ax).max())
    assert np.all(np.asarray(res.warm.y)[short] == 0)


@pytest.mark.parametrize("name", ["mpc1", "soft3"])
def test_shortcut_warm_state_is_an_admm_fixed_point(recorded, name):
    """Warm-starting ADMM from a shortcut row's state on the same QP stays at the
    optimum (through the Ruiz scaling): the state is consistent with admm.py's."""
    bf = factors(name)
    q, l, u, warm = data_of(recorded[name])
    res = run_batch(bf, q, l, u, warm)
    short = ~np.asarray(res.used_admm)
    sol, _, ok = run_plain(bf.admm, q[short], l[short], u[short], jax.tree.map(lambda a: a[short], res.warm))
    x0 = np.asarray(res.sol.x)[short]
    dev = np.abs(np.asarray(sol.x) - x0).max() / np.abs(x0).max()
    print(f"\n{name}: 50 ADMM iterations from the shortcut's state move x by {dev:.1e} (relative)")
    assert dev <= 1e-9
    assert np.all(np.asarray(sol.status) == QPStatus.SOLVED) and np.all(np.asarray(ok))


@pytest.mark.parametrize("name", ["mpc1", "soft3"])
def test_warm_start_chain_over_consecutive_ticks(recorded, name):
    """The recorded start-up ticks 0..23 in sequence, each solve warm-started from the
    previous one's state: the batch solver's chain equals the plain ADMM chain."""
    bf = factors(name)
    d = recorded[name]
    sel = np.nonzero(d["k"] < 24)[0]
    assert np.array_equal(d["k"][sel], np.arange(24))
    q, l, u = (jnp.asarray(d[k][sel][:, None]) for k in ("q", "l", "u"))  # (T, B=1, .)
    cold = jax.tree.map(lambda a: jnp.zeros_like(jnp.asarray(a[:1])), d["warm"])

    @jax.jit
    def chains(q, l, u):
        def step_batch(w, x):
            r = batch.solve_batch(bf, *x, w, iters=ITERS, fail_res=FAIL_RES, active_rounds=0)
            return r.warm, (r.sol.x[0], r.used_admm[0])

        def step_plain(w, x):
            s, w, _ = admm.admm_solve_usable(bf.admm, x[0][0], x[1][0], x[2][0], w, ITERS, FAIL_RES)
            return w, s.x

        _, (xb, used) = jax.lax.scan(step_batch, cold, (q, l, u))
        _, xp = jax.lax.scan(step_plain, jax.tree.map(lambda a: a[0], cold), (q, l, u))
        return xb, used, xp

    xb, used, xp = (np.asarray(v) for v in chains(q, l, u))
    fm = WORKLOADS[name][2]
    d_first = np.abs(xb[:, fm] - xp[:, fm]).max()
    print(f"\n{name} ticks 0..23: ADMM on {used.sum()} of 24, max |first move| difference {d_first:.1e} N")
    assert d_first <= FIRST_MOVE_TOL


def _cache_chains(bf, step_qp, x0, T: int, B: int, active, inverse=None):
    """``T`` ticks of ``B`` episodes through :func:`batch.solve_batch` with the tier, with
    and without the factor cache: ``(results with, results without, cache hits)``.
    ``step_qp(state, k) -> (q, l, u)`` poses tick k's QPs; ``state`` (B, n) is advanced
    by the caller's model from the answers (``advance``); hits: episodes whose first
    guess was their cached set."""
    n = bf.P_inv.shape[0]
    m = bf.S.shape[0]
    cold = ADMMState(jnp.zeros((B, n)), jnp.zeros((B, m)), jnp.zeros((B, m)))
    empty = jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), batch.empty_cache(n, m))

    def chain(c0):
        def step(carry, k):
            st, w, c = carry
            q, l, u, advance = step_qp(st, k)
            r = batch.solve_batch(
                bf, q, l, u, w, iters=ITERS, fail_res=FAIL_RES, capacity=1, active=active, cache=c, inverse=inverse
            )
            hit = jnp.zeros(B, bool)
            if c is not None:
                _, Ax, feas = batch.unconstrained_batch(bf, q, l, u)
                side = jax.vmap(batch._first_guess)(Ax, l, u, w.y)
                hit = ~feas & active & jnp.all(side == c.side, axis=-1)
            return (advance(r.sol.x), r.warm, r.cache), (r, hit)

        return jax.lax.scan(step, (x0, cold, c0), jnp.arange(T))[1]

    (r_c, hits), (r_0, _) = jax.jit(lambda: (chain(empty), chain(None)))()
    return r_c, r_0, np.asarray(hits)


def _assert_identical(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("inverse", [pytest.param(False, marks=pytest.mark.slow), True])
def test_factor_cache_changes_no_answer_on_a_saturated_approach(inverse):
    """A 1-DOF closed loop from 1 mm off target (the relative-velocity rows active for
    most of the 60 ticks): with the per-episode factor cache every answer, warm state and
    flag is bit-identical to the chain without it, and the cached factor serves most
    constrained ticks. Three episodes (0.4, 1 and -0.7 mm off), the second inactive.
    ``inverse``: the guesses solved with their blocks' inverses (GPUs' choice), whose
    products once rounded by the inverse's memory layout (batch._product)."""
    bf = factors("mpc1")
    c, pl = ControllerParams(), Params().plant
    mats = mpc.build(c.horizon, pl.timestep_s, pl.tip_mass_kg, c.q_p, c.q_v, c.r)
    Ts, mass = pl.timestep_s, pl.tip_mass_kg
    zero = jnp.zeros(N)
    active = jnp.array([True, False, True])

    def step_qp(st, k):
        v = jax.vmap(lambda x0: mpc.qp_vectors(mats, x0, 0.0, zero, zero, c.u_max_N, c.v_max_mm_s * 1e-3))(st)

        def advance(x):
            a = x[:, 0] / mass
            return jnp.stack([st[:, 0] + Ts * st[:, 1] + 0.5 * Ts**2 * a, st[:, 1] + Ts * a], axis=1)

        return v.q, v.l, v.u, advance

    x0 = jnp.array([[0.4e-3, 0.0], [1e-3, 0.0], [-0.7e-3, 0.5e-3]])
    r_c, r_0, hits = _cache_chains(bf, step_qp, x0, 60, 3, active, inverse)
    _assert_identical(r_c, r_0)
    constrained = np.asarray(r_0.used_admm) | (np.asarray(r_0.sol.iters) == 0) & (
        np.abs(np.asarray(r_0.sol.y)).max(-1) > 0
    )
    print(
        f"\nsaturated approach: the cached factor served {hits[:, 0].sum()} and {hits[:, 2].sum()} "
        f"of {constrained[:, 0].sum()} and {constrained[:, 2].sum()} constrained ticks"
    )
    assert not hits[:, 1].any()
    assert (
        hits[:, 0].sum() >= 0.5 * constrained[:, 0].sum() > 0 and hits[:, 2].sum() >= 0.5 * constrained[:, 2].sum() > 0
    )
    assert not np.asarray(r_0.used_admm).any()  # every constrained tick was exact


@pytest.mark.parametrize("name", [pytest.param("mpc1", marks=pytest.mark.slow), "soft3"])
def test_factor_cache_changes_no_answer_on_recorded_start_up(recorded, name):
    """The recorded start-up ticks 0..23 (active sets changing from tick to tick), one
    episode posed three times, the second inactive: bit-identical with and without the cache."""
    bf = factors(name)
    d = recorded[name]
    sel = np.nonzero(d["k"] < 24)[0]
    q, l, u = (jnp.asarray(np.repeat(d[k][sel][:, None], 3, axis=1)) for k in ("q", "l", "u"))
    r_c, r_0, hits = _cache_chains(
        bf, lambda st, k: (q[k], l[k], u[k], lambda x: st), jnp.zeros(3), 24, 3, jnp.array([True, False, True])
    )
    _assert_identical(r_c, r_0)
    assert not hits[:, 1].any()


def test_synthetic_active_constraints_and_overflow(synthetic):
    """Capacity smaller than the number of constrained episodes: further passes give the
    same answers as one full pass; also no constrained episode at all, and exactly
    `capacity` of them."""
    bf = factors("mpc1")
    q, l, u, warm = data_of(synthetic)
    full = run_batch(bf, q, l, u, warm)
    n_used = int(np.asarray(full.used_admm).sum())
    print(f"\nsynthetic: {n_used}/40 need ADMM")
    assert 20 <= n_used < 40
    for cap in (1, 7, n_used):
        assert_same(run_batch(bf, q, l, u, warm, capacity=cap), full)
    # first moves against OSQP (tight) on the constrained rows
    P, A = matrices("mpc1")
    ref = OSQPSolver(P, A, 1e-9)
    x_ref = np.stack([ref.solve(*d)[0].x for d in zip(q, l, u)])
    err = np.abs(np.asarray(full.sol.x)[:, 0] - x_ref[:, 0]).max()
    print(f"synthetic: max |u0 - OSQP| {err:.1e} N (cold, 50 iterations)")
    assert err <= FIRST_MOVE_TOL
    # only shortcut rows (the while loop takes no pass) and a batch of 8 with 3 constrained
    short = np.nonzero(~np.asarray(full.used_admm))[0]
    cons = np.nonzero(np.asarray(full.used_admm))[0]
    pick = np.concatenate([short, cons[: 8 - len(short)]]) if len(short) < 8 else short[:8]
    for rows in (short, pick):
        sub = jax.tree.map(lambda a: a[rows], (q, l, u, warm))
        assert_same(run_batch(bf, *sub, capacity=2), jax.tree.map(lambda a: a[rows], full))


def test_float32(recorded, synthetic):
    bf32 = factors("mpc1", jnp.float32)
    assert all(v.dtype == jnp.float32 for v in jax.tree.leaves(bf32))
    bf64 = factors("mpc1")
    for d in (recorded["mpc1"], synthetic):
        q, l, u, warm = data_of(d)
        r32 = run_batch(bf32, *(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), (q, l, u, warm))), capacity=8)
        r64 = run_batch(bf64, q, l, u, warm, capacity=8)
        assert r32.sol.x.dtype == jnp.float32 and r32.warm.y.dtype == jnp.float32
        assert np.all(np.asarray(r32.usable))
        diff = np.abs(np.asarray(r32.sol.x[:, 0], np.float64) - np.asarray(r64.sol.x[:, 0])).max()
        agree = np.mean(np.asarray(r32.used_admm) == np.asarray(r64.used_admm))
        print(f"\nfloat32 vs float64: max |du0| {diff:.1e} N; shortcut decision agrees on {agree:.0%}")
        assert diff <= 2e-7


def test_soft_qp_false_fallbacks_are_fixed():
    """The six soft-shear QPs the old rule declared unusable (feasible by OSQP) are
    usable now, and their first moves match OSQP within the equivalence tolerance."""
    d = np.load(DATA / "soft_trips.npz")
    bf = factors("soft3")
    P, A = matrices("soft3")
    warm = ADMMState(d["wx"], d["wz"], d["wy"])
    q, l, u = d["q"], d["l"], d["u"]
    old = jax.jit(jax.vmap(lambda *a: admm.admm_solve(bf.admm, *a, ITERS)))(q, l, u, warm)[0]
    assert not np.any(np.asarray(admm.usable(old, FAIL_RES)))  # what the study tripped on
    np.testing.assert_allclose(np.asarray(old.prim_res), d["prim"], rtol=1e-6)
    sol, w, ok = run_plain(bf.admm, q, l, u, warm)
    res = run_batch(bf, q, l, u, warm, capacity=2)
    ref = OSQPSolver(P, A, 1e-9)
    fm = WORKLOADS["soft3"][2]
    errs = []
    for i in range(len(q)):
        (x_ref, _, st, *_), _ = ref.solve(q[i], l[i], u[i])
        assert st == QPStatus.SOLVED
        errs.append(np.abs(np.asarray(sol.x)[i, fm] - x_ref[fm]).max())
    print(
        f"\nsoft trips (seed, tick) {list(zip(d['seed'], d['k']))}: old prim_res {d['prim']}; now "
        f"iterations {np.asarray(sol.iters)}, prim_res {np.asarray(sol.prim_res).max():.1e}, "
        f"max |first move - OSQP| {max(errs):.1e} N"
    )
    assert np.all(np.asarray(ok)) and np.all(np.asarray(res.usable))
    assert np.all(np.asarray(sol.status) == QPStatus.SOLVED)
    assert max(errs) <= FIRST_MOVE_TOL
    assert np.all(np.asarray(res.used_admm))
    np.testing.assert_array_equal(np.asarray(res.sol.x), np.asarray(sol.x))
    # without the extension (max_iters = iters) the old verdict comes back
    _, _, ok_old = run_plain(bf.admm, q, l, u, warm, max_iters=ITERS)
    assert not np.any(np.asarray(ok_old))


def _lateral_qp(rows, v_mm_s, axis_index):
    """3-DOF QP at rest with a velocity error of v_mm_s on one axis (0 = axial)."""
    name = {"hard": "hard3", "soft": "soft3"}[rows]
    A, v = qp_at_rest(rows, v_mm_s, axis_index)
    np.testing.assert_array_equal(A, matrices(name)[1])
    return name, v


@pytest.mark.parametrize(
    "rows, axis_index, rounds",
    [
        ("hard", 1, batch.ACTIVE_ROUNDS),
        ("soft", 0, 0),
        pytest.param("hard", 1, 0, marks=pytest.mark.slow),
        pytest.param("soft", 0, batch.ACTIVE_ROUNDS, marks=pytest.mark.slow),
    ],
)
def test_infeasible_qps_still_flagged(rows, axis_index, rounds):
    """The hard octagon with 60 mm/s of lateral velocity, and the *soft* form with 60
    mm/s of axial velocity (its input box and axial rows can conflict: the soft QP
    is not feasible by construction), are infeasible (OSQP) and flagged unusable,
    with the warm state reset; a feasible QP in the same batch is unaffected."""
    name, bad = _lateral_qp(rows, 60.0, axis_index)
    _, good = _lateral_qp(rows, 0.3, 1)
    P, A = matrices(name)
    assert OSQPSolver(P, A, 1e-9).solve(*bad)[0].status == QPStatus.PRIMAL_INFEASIBLE
    assert OSQPSolver(P, A, 1e-9).solve(*good)[0].status == QPStatus.SOLVED
    q, l, u = (np.stack([b, g]) for b, g in zip(bad, good))
    rng = np.random.default_rng(1)
    warm = ADMMState(
        rng.normal(0, 1e-3, (2, P.shape[0])), rng.normal(0, 1e-3, (2, A.shape[0])), rng.normal(0, 1.0, (2, A.shape[0]))
    )
    bf = factors(name)
    for r in (
        run_batch(bf, q, l, u, warm, capacity=1, rounds=rounds),
        batch.BatchResult(*run_plain(bf.admm, q, l, u, warm), used_admm=None),
    ):
        ok = np.asarray(r.usable)
        assert not ok[0] and ok[1]
        assert all(np.all(np.asarray(a)[0] == 0) for a in r.warm)  # cold restart after a failure
        assert np.any(np.asarray(r.warm.x)[1] != 0)
    print(
        f"\n{rows}: infeasible QP status {int(r.sol.status[0])} after {int(r.sol.iters[0])} iterations, "
        f"prim_res {float(r.sol.prim_res[0]):.1e}"
    )
    # an inactive (parked) episode costs nothing and is not usable; the rest is unchanged
    r = run_batch(bf, q, l, u, warm, capacity=1, active=np.array([False, True]), rounds=rounds)
    assert not r.used_admm[0] and list(np.asarray(r.usable)) == [False, True]
    assert int(r.sol.iters[0]) == 0 and all(np.all(np.asarray(a)[0] == 0) for a in r.warm)
    # extend=False: the fixed budget only (the old rule's verdict, from 50 iterations)
    sol, _, ok = admm.admm_solve_usable(
        bf.admm, q[0], l[0], u[0], jax.tree.map(lambda a: a[0], warm), ITERS, FAIL_RES, extend=False
    )
    assert int(sol.iters) == ITERS and not bool(ok)


@pytest.mark.parametrize("rounds", [pytest.param(0, marks=pytest.mark.slow), batch.ACTIVE_ROUNDS])
def test_non_finite_episode_is_isolated(synthetic, rounds):
    bf = factors("mpc1")
    q, l, u = (np.array(a) for a in data_of(synthetic)[:3])
    warm = synthetic["warm"]
    q[3, 2] = np.nan
    l[5, 30] = np.nan
    full = run_batch(bf, q, l, u, warm, capacity=4, rounds=rounds)
    clean = run_batch(bf, *data_of(synthetic), capacity=4, rounds=rounds)
    st, ok = np.asarray(full.sol.status), np.asarray(full.usable)
    assert st[3] == st[5] == QPStatus.NON_FINITE and not ok[3] and not ok[5]
    assert all(np.all(np.asarray(a)[[3, 5]] == 0) for a in full.warm)
    keep = np.setdiff1d(np.arange(40), [3, 5])
    np.testing.assert_array_equal(np.asarray(full.sol.x)[keep], np.asarray(clean.sol.x)[keep])


# --- the exact active-set tier ---------------------------------------------------------


@pytest.mark.parametrize(
    "name, inverse",
    [
        ("mpc1", False),
        ("hard3", True),
        ("soft3", False),
        pytest.param("mpc1", True, marks=pytest.mark.slow),
        pytest.param("hard3", False, marks=pytest.mark.slow),
        pytest.param("soft3", True, marks=pytest.mark.slow),
    ],
)
def test_active_set_tier_is_exact(recorded, synthetic, name, inverse):
    """Where the unconstrained minimiser is infeasible, an accepted active-set guess is
    the QP's optimum: KKT to rounding (checked in NumPy), status SOLVED, 0 iterations,
    and at least as close to a tight OSQP as the 50-iteration ADMM it replaces; its warm
    state is an ADMM fixed point; the rest runs the ADMM exactly as without the tier.
    ``inverse``: the guesses solved with their blocks' inverses (GPUs) or factors (CPUs)."""
    bf = factors(name)
    P, A = matrices(name)
    sets = [recorded[name]] + ([synthetic] if name == "mpc1" else [])
    ref = OSQPSolver(P, A, 1e-10)
    fm = WORKLOADS[name][2]
    for d in sets:
        q, l, u, warm = data_of(d)
        tier = run_batch(bf, q, l, u, warm, rounds=batch.ACTIVE_ROUNDS, inverse=inverse)
        plain = run_batch(bf, q, l, u, warm, rounds=0)
        cons = np.asarray(plain.used_admm)  # the unconstrained minimiser is infeasible
        exact = cons & ~np.asarray(tier.used_admm)
        print(f"\n{name}: {exact.sum()} of {cons.sum()} constrained QPs solved exactly by the tier")
        # 1-DOF: nearly all; 3-DOF start-up ticks (ADMM warm starts, up to 45 active rows,
        # many rows changing at once) 50-60 % at the default 4 rounds
        assert exact.sum() >= (0.8 if name == "mpc1" else 0.33) * cons.sum() and exact.sum() >= 3
        assert not np.any(np.asarray(tier.used_admm) & ~cons)  # the tier never adds ADMM work
        x, y = np.asarray(tier.sol.x), np.asarray(tier.sol.y)
        for i in np.nonzero(exact)[0]:
            assert kkt_violation(P, A, q[i], l[i], u[i], x[i], y[i]) <= 1e-11
            x_ref = ref.solve(q[i], l[i], u[i])[0].x
            e_tier = np.abs(x[i, fm] - x_ref[fm]).max()
            e_admm = np.abs(np.asarray(plain.sol.x)[i, fm] - x_ref[fm]).max()
            assert e_tier <= max(e_admm, 1e-9)
        assert np.all(np.asarray(tier.sol.status)[exact] == QPStatus.SOLVED)
        assert np.all(np.asarray(tier.sol.iters)[exact] == 0) and np.all(np.asarray(tier.usable)[exact])
        np.testing.assert_array_equal(np.asarray(tier.warm.x)[exact], x[exact])
        np.testing.assert_array_equal(np.asarray(tier.warm.y)[exact], y[exact])
        rest = np.asarray(tier.used_admm)
        np.testing.assert_array_equal(x[rest], np.asarray(plain.sol.x)[rest])
        np.testing.assert_array_equal(np.asarray(tier.usable), np.asarray(plain.usable))
        # 50 ADMM iterations from an accepted pair stay there (a fixed point, through the scaling)
        sel = np.nonzero(exact)[0][:8]
        sol, _, ok = run_plain(bf.admm, q[sel], l[sel], u[sel], jax.tree.map(lambda a: np.asarray(a)[sel], tier.warm))
        assert np.abs(np.asarray(sol.x) - x[sel]).max() <= 1e-7 * np.abs(x[sel]).max() and np.all(np.asarray(ok))


def test_active_set_guesses_rejected_when_not_optimal(synthetic):
    """A guess is accepted only if it is the optimum: with one round from a cold start
    (the violated rows of the unconstrained minimiser) few guesses hold, and every one
    that is rejected goes to ADMM; more rounds accept more. Dependent active rows (the
    input row j with the velocity rows j and j+1 of the 1-DOF QP) are never accepted."""
    bf = factors("mpc1")
    P, A = matrices("mpc1")
    q, l, u, warm = data_of(synthetic)
    acc = [int((~np.asarray(run_batch(bf, q, l, u, warm, rounds=r).used_admm)).sum()) for r in (0, 1, 2, 3)]
    print(f"\nsynthetic (cold): QPs taken without ADMM at 0..3 rounds: {acc}")
    assert acc[0] <= acc[1] <= acc[2] <= acc[3] and acc[3] > acc[1]
    # a dependent set: u_j fixed at its bound and v_{j+1} - v_j = Ts/m u_j both fixed
    n = P.shape[0]
    x_u, Ax, _ = (np.asarray(v) for v in batch.unconstrained_batch(bf, q[:1], l[:1], u[:1]))
    y = np.zeros(A.shape[0])
    y[[3, n + 3, n + 4]] = 1.0  # rows: u_3, v_4 (= v_3 + Ts/m u_3), v_3 -> dependent
    lo, hi = l[0].copy(), u[0].copy()
    xa, Axa, ya, ok = batch._active_set_one(bf, x_u[0], Ax[0], lo, hi, y, 1, 25)
    assert not bool(ok)


def _lapack_calls(hlo: str):
    """(target, operand shapes) of every LAPACK custom call in a compiled module's text."""
    calls = []
    for line in hlo.splitlines():
        target = re.search(r'custom_call_target="(lapack_\w+)"', line)
        if target:
            operands = line.split("operand_layout_constraints=", 1)[1].split("output_to_operand_aliasing", 1)[0]
            shapes = [tuple(int(d) for d in s.split(",") if d) for s in re.findall(r"f(?:32|64)\[([\d,]*)\]", operands)]
            calls.append((target.group(1), shapes))
    return calls


@pytest.mark.parametrize(
    "name, capacity, inverse",
    [
        ("soft3", 13, False),
        ("hard3", None, True),
        pytest.param("hard3", None, False, marks=pytest.mark.slow),
        pytest.param("mpc1", None, False, marks=pytest.mark.slow),
    ],
)
def test_lapack_batches_stay_below_jaxlibs_thread_split(recorded, name, capacity, inverse):
    """jaxlib 0.10 splits a LAPACK batch of >= 2e5 flop (its estimate) over the CPU thread
    pool and blocks on it; two executions doing that at once (two CPU devices) deadlocked
    the 3-DOF noise bench. Every factorisation and triangular solve of the tier must come
    in batches below that, whatever the buffer (and with the inverse, whose solve has the
    block's columns as right-hand sides), and the chunked factorisation must equal one
    batched call bit for bit."""
    bf = factors(name)
    d = recorded[name]
    B = 40
    take = lambda a: jnp.asarray(np.resize(a, (B,) + a.shape[1:]))  # noqa: E731
    args = (bf, take(d["q"]), take(d["l"]), take(d["u"]), jax.tree.map(take, d["warm"]))
    fn = jax.jit(
        functools.partial(batch.solve_batch, capacity=capacity, active_rounds=batch.ACTIVE_ROUNDS, inverse=inverse)
    )
    calls = _lapack_calls(fn.lower(*args).compile().as_text())
    assert any(t.endswith("potrf_ffi") for t, _ in calls) and any(t.endswith("trsm_ffi") for t, _ in calls)
    for target, shapes in calls:
        if target.endswith("potrf_ffi"):
            ((*lead, k, _),) = shapes
            cost = k**3 // 3
        else:  # trsm: a (..., k, k) factor and a (..., k, c) right-hand side
            (*lead, k, _), (*_, r, c) = shapes
            cost = r * c * r
        assert int(np.prod(lead)) * cost < batch._LAPACK_SPLIT_FLOP, (target, shapes)
    rows = batch.active_rows(*bf.W.shape)
    M = jax.random.normal(jax.random.PRNGKey(0), (B, rows, rows), jnp.float64)
    M = M @ jnp.swapaxes(M, 1, 2) + rows * jnp.eye(rows)
    chol = lambda m: jax.lax.linalg.cholesky(m, symmetrize_input=False)  # noqa: E731
    chunked = jax.jit(lambda m: batch._vmap_lapack(chol, batch._potrf_flop(rows), m))(M)
    np.testing.assert_array_equal(np.asarray(chunked), np.asarray(jax.jit(jax.vmap(chol))(M)))
