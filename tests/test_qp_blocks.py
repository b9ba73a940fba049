"""Separable QPs solved block by block (mcengine.qp.blocks), on the recorded 3-DOF QPs
of tests/data/recorded_qps.npz (see tests/test_qp_batch.py) and on infeasible ones."""

import functools
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qp_helpers import kkt_violation, qp_at_rest  # noqa: E402

from mcengine.control import registry  # noqa: E402
from mcengine.params import ControllerParams, Params  # noqa: E402
from mcengine.qp import batch, blocks, solvers  # noqa: E402
from mcengine.qp.admm import ADMMState  # noqa: E402
from mcengine.qp.osqp_ref import OSQPSolver  # noqa: E402
from mcengine.qp.types import QPStatus  # noqa: E402
from mcengine.rollout import tick  # noqa: E402

DATA = Path(__file__).parent / "data"
N = ControllerParams().horizon
FIRST_MOVE_TOL = 1e-6  # N: the ADMM-vs-OSQP tolerance of the equivalence tests
CONTROLLERS = {"hard3": "coupled_hard", "soft3": "coupled_soft"}
FIRST_MOVES = [0, N, 2 * N]
RHO = 0.03  # controller.admm_rho


@functools.cache
def matrices(name):
    p = Params.model_validate({"plant": {"dof": 3}})
    return tuple(tick.make_structure(p, registry.get(CONTROLLERS[name])).qp[:2])


@functools.cache
def setups(name):
    """The QP's blocks and their factors, as the batched path builds them on the CPU."""
    P, A = matrices(name)
    bl = solvers.qp_blocks(P, A, "admm", True)
    return bl, solvers.setup(P, A, "admm", RHO, bl)


CAPACITY = 5  # every call below has the recorded batch's shape (48 QPs), with factor caches
# (one compile a form; the slow test compiles the form without caches too)


def _empty(bl, B):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), blocks.empty_caches(bl))


@functools.partial(jax.jit, static_argnames=("bl",))
def run_split(split, bl, q, l, u, warm, cache=None):
    return blocks.solve_blocks(
        split, bl, q, l, u, warm, cache=cache, capacity=CAPACITY, fail_res=1e-4, active_rounds=batch.ACTIVE_ROUNDS
    )


@functools.cache
def _recorded(name):
    d = np.load(DATA / "recorded_qps.npz")
    return tuple(d[f"{name}/{f}"] for f in ("q", "l", "u", "wx", "wz", "wy"))


@pytest.fixture(scope="module")
def recorded():
    return {name: _recorded(name) for name in CONTROLLERS}


@functools.cache
def _two_ticks(name):
    """The recorded QPs solved from their recorded warm starts with empty factor caches
    (and what a second solve needs)."""
    q, l, u, wx, wz, wy = _recorded(name)
    bl, split = setups(name)
    first = run_split(split, bl, q, l, u, ADMMState(wx, wz, wy), cache=_empty(bl, len(q)))
    return first, split, bl, (q, l, u)


@pytest.mark.parametrize("rows", ["hard", "soft"])
def test_coupled_qp_separates_into_axial_and_lateral(rows):
    """The coupled QP's axial inputs with the input box and axial velocity rows, and the
    lateral inputs (and slack) with theirs and the octagon's; a 1-DOF QP is one block."""
    name = rows + "3"
    P, A = matrices(name)
    (v0, r0), (v1, r1) = blocks.separable_blocks(P, A)
    n, m = P.shape[0], A.shape[0]
    assert v0 == tuple(range(N)) and r0 == tuple(range(N)) + tuple(range(3 * N, 4 * N))
    assert v1 == tuple(range(N, n))
    assert r1 == tuple(range(N, 3 * N)) + tuple(range(4 * N, m))
    # no entry couples the blocks: the split is exact
    assert not np.any(P[np.ix_(v0, v1)]) and not np.any(A[np.ix_(r0, v1)]) and not np.any(A[np.ix_(r1, v0)])
    assert solvers.qp_blocks(P, A, "admm", True) == ((v0, r0), (v1, r1))
    assert solvers.qp_blocks(P, A, "admm", False) is None  # plain ADMM stays unsplit
    assert solvers.qp_blocks(P, A, "admm", True, "gpu") is None  # GPUs solve it whole
    p1 = Params()
    P1, A1 = tick.make_structure(p1, registry.get("preview_mpc")).qp[:2]
    assert len(blocks.separable_blocks(P1, A1)) == 1 and solvers.qp_blocks(P1, A1, "admm", True) is None


def test_row_without_variables_goes_with_the_first_block():
    P = np.diag([1.0, 2.0, 3.0])
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    assert blocks.separable_blocks(P, A) == (((0, 2), (1, 2)), ((1,), (0,)))


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_block_answers_are_the_optimum_or_admm_within_tolerance(recorded, name):
    """Block by block, every recorded QP's first moves agree with a tight OSQP within the
    equivalence tests' tolerance; where no block ran ADMM the answer is the optimum (KKT
    to rounding, checked in NumPy) and its warm start the exact pair."""
    P, A = matrices(name)
    q, l, u = recorded[name][:3]
    r = _two_ticks(name)[0]
    x, y = np.asarray(r.sol.x), np.asarray(r.sol.y)
    assert np.all(np.asarray(r.usable))
    assert set(np.unique(np.asarray(r.sol.status))) <= {QPStatus.SOLVED, QPStatus.MAX_ITER}
    ref = OSQPSolver(P, A, 1e-10)
    err = max(np.abs(x[i, FIRST_MOVES] - ref.solve(q[i], l[i], u[i])[0].x[FIRST_MOVES]).max() for i in range(len(q)))
    used = np.asarray(r.used_admm)
    print(f"\n{name}: {used.sum()} of {len(q)} QPs reached ADMM in a block; worst first move vs OSQP {err:.1e} N")
    assert err <= FIRST_MOVE_TOL
    assert 10 <= (~used).sum() and used.sum() >= 3  # both regimes are exercised
    for i in np.nonzero(~used)[0]:
        assert kkt_violation(P, A, q[i], l[i], u[i], x[i], y[i]) <= 1e-11
    assert np.all(np.asarray(r.sol.iters)[~used] == 0)
    # an exact answer hands on its exact pair as the next warm start, block by block
    np.testing.assert_array_equal(np.asarray(r.warm.x)[~used], x[~used])
    np.testing.assert_array_equal(np.asarray(r.warm.y)[~used], y[~used])


@pytest.mark.parametrize(
    "name, inverse",  # one case per controller and option in the default run, the other two under -m slow
    [
        ("hard3", False),
        ("soft3", True),
        pytest.param("hard3", True, marks=pytest.mark.slow),
        pytest.param("soft3", False, marks=pytest.mark.slow),
    ],
)
def test_dependent_guesses_do_not_stall_the_tier(recorded, name, inverse):
    """Three facet rows of one predicted step are dependent (eight rows of rank two; with the
    soft form's step slack, four of rank three). Such a guess's factor is finite (the
    shifted factor of batch._factor; unshifted it was NaN, and the rounds alternated
    between that guess and none), and on the recorded QPs' lateral block the tier's rounds
    (batch.ACTIVE_ROUNDS = 6), from the recorded warm starts,
    find the optimum of at least 3/4 of the QPs the unconstrained minimiser violates (23 of
    28; before the shift 8 in hard3 and 12 in soft3); each is the optimum by an
    independent KKT check. ``inverse``: the guesses solved with the inverse (GPUs)."""
    bl, split = setups(name)
    (_, rows_lat), bf = bl[1], split[1]
    vi = list(bl[1][0])
    Pb, Ab = blocks.block_matrices(*matrices(name), bl)[1]
    facet0 = 2 * N  # the lateral block's rows: the U_x, U_y box, then 8 facet rows a step
    rank = np.linalg.matrix_rank(Ab[facet0 : facet0 + 8])  # 2 (hard), 3 (soft: the step's slack)
    side = np.zeros(len(rows_lat), np.int32)
    side[facet0 : facet0 + rank + 1] = 1  # a dependent guess
    assert rank == (2 if name == "hard3" else 3)
    k = batch.active_rows(*bf.W.shape)
    _, L = batch._factor(bf, jnp.asarray(side), k)
    assert np.all(np.isfinite(np.asarray(L))) and np.all(np.isfinite(np.asarray(batch._inverse(L))))
    rec, cols = recorded[name], list(rows_lat)
    q, l, u, wy = rec[0][:, vi], rec[1][:, cols], rec[2][:, cols], rec[5][:, cols]
    x_u, Ax, feasible = batch.unconstrained_batch(bf, q, l, u)
    one = jax.jit(jax.vmap(lambda *a: batch._active_set_one(bf, *a, batch.ACTIVE_ROUNDS, k, inverse)))
    x, _, y, ok = (np.asarray(a) for a in one(x_u, Ax, jnp.asarray(l), jnp.asarray(u), jnp.asarray(wy)))
    hard = ~np.asarray(feasible)
    print(f"\n{name}: the tier answered {np.sum(ok & hard)} of {hard.sum()} infeasible lateral QPs")
    assert hard.sum() >= 20 and np.sum(ok & hard) >= 0.75 * hard.sum()
    for i in np.nonzero(ok)[0]:
        assert kkt_violation(Pb, Ab, q[i], l[i], u[i], x[i], y[i]) <= 1e-11


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_block_factor_caches_change_no_answer(name):
    """A second solve from the first's warm starts and factor caches (so the sets the
    first solve accepted are the cached ones) equals, bit for bit, the same solve without
    the caches. (The unsplit solver's cache has its fast tests in test_qp_batch.py.)"""
    first, split, bl, (q, l, u) = _two_ticks(name)
    cached = run_split(split, bl, q, l, u, first.warm, cache=first.cache)
    plain = run_split(split, bl, q, l, u, first.warm)
    for a, b in zip(
        jax.tree.leaves((cached.sol, cached.warm, cached.usable, cached.used_admm)),
        jax.tree.leaves((plain.sol, plain.warm, plain.usable, plain.used_admm)),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("rows, axis_index", [("hard", 1), ("soft", 0)])
def test_an_infeasible_block_flags_the_episode(rows, axis_index):
    """The hard octagon at 60 mm/s lateral (its lateral block is infeasible) and the soft
    form at 60 mm/s axial (its axial block is): the episode is unusable, its status the
    infeasible block's, and its whole warm start (the other block's too) is reset; a
    feasible QP in the same batch is unaffected."""
    name = rows + "3"
    P, A = matrices(name)
    bad, good = qp_at_rest(rows, 60.0, axis_index)[1], qp_at_rest(rows, 0.3, 1)[1]
    assert OSQPSolver(P, A, 1e-9).solve(*bad)[0].status == QPStatus.PRIMAL_INFEASIBLE
    B = 48  # the recorded batch's shape (the compile of the tests above)
    q, l, u = (np.stack([b] + [g] * (B - 1)) for b, g in zip(bad, good))
    rng = np.random.default_rng(1)
    warm = ADMMState(
        rng.normal(0, 1e-3, (B, P.shape[0])), rng.normal(0, 1e-3, (B, A.shape[0])), rng.normal(0, 1.0, (B, A.shape[0]))
    )
    bl, split = setups(name)
    r = run_split(split, bl, q, l, u, warm, cache=_empty(bl, B))
    ok = np.asarray(r.usable)
    assert not ok[0] and np.all(ok[1:])
    assert int(r.sol.status[0]) == QPStatus.PRIMAL_INFEASIBLE and bool(r.used_admm[0])
    assert all(np.all(np.asarray(a)[0] == 0) for a in r.warm)
    assert np.any(np.asarray(r.warm.x)[1] != 0)


@pytest.mark.slow
def test_split_and_whole_rollouts_agree(monkeypatch):
    """A short batched 3-DOF run of each coupled form, split (the CPU's default) and whole
    (the GPU's): the same statuses and metrics within the JAX-vs-CPU tolerance of
    tests/test_3dof.py (5 %, 0.02 absolute); the split run carries one cache per block."""
    from mcengine.episode import EpisodeSpec
    from mcengine.rollout import batched

    p = Params.model_validate(
        {
            "plant": {"dof": 3},
            "sensor": {"noise_um": 15.0},
            "duration_s": 1.0,
            "task": {"free_window_s": [0.2, 0.6], "contact_window_s": [0.6, 1.0]},
        }
    )
    for controller in CONTROLLERS.values():
        specs = [EpisodeSpec(seed, controller, seed, p) for seed in range(3)]
        split = batched.prepare_group(specs, p)
        assert type(split.fn(*split.args).qp[1]) is tuple  # one factor cache per block
        rows_split = batched.execute(split)
        monkeypatch.setattr(solvers, "SPLIT_PLATFORMS", ())
        whole = batched.prepare_group(specs, p)
        assert isinstance(whole.fn(*whole.args).qp[1], batch.FactorCache)
        rows_whole = batched.execute(whole)
        monkeypatch.undo()
        for a, b in zip(rows_split, rows_whole):
            assert a["status"] == b["status"] == "ok"
            for k in ("rms_lat_contact_um", "rms_ax_contact_um", "peak_shear_contact_mm_s", "peak_force_contact_mN"):
                assert a[k] == pytest.approx(b[k], rel=0.05, abs=0.02), (controller, k, a[k], b[k])
