"""The batched QP's derivative at its active set (mcengine.qp.implicit), through the
batched solver (mcengine.qp.solvers.solve).

The solver's answer is returned unchanged; its tangent is the optimum's. The reference is
a central difference of the solver itself on the episodes the shortcut or the active-set
tier answered (their answers are the exact optimum, and the QP's optimum is affine in its
data while the active set stays put, so the difference is exact up to rounding). Reverse
mode is checked as the transpose of forward mode (``<c, J t> = <J^T c, t>``): it passes the
batched solver, whose loops JAX cannot transpose.
"""

import functools
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qp_helpers import previewed_mpc_qps  # noqa: E402

from mcengine.control import registry  # noqa: E402
from mcengine.params import Params  # noqa: E402
from mcengine.qp import batch, solvers  # noqa: E402
from mcengine.rollout import tick  # noqa: E402

DATA = Path(__file__).parent / "data"
CASES = ["mpc1", pytest.param("hard3", marks=pytest.mark.slow)]  # 3-DOF: a compile of minutes
FD_REL = 1e-6  # relative step of the central difference (of the data's scale)
TOL = 1e-6  # derivative vs difference, relative to the largest derivative entry


class QP:
    def __init__(self, q, l, u):
        self.q, self.l, self.u = q, l, u


jax.tree_util.register_pytree_node(QP, lambda p: ((p.q, p.l, p.u), None), lambda _, c: QP(*c))


def problem(name):
    """``(settings, factors, (q, l, u))`` of a batch of QPs of a shipped structure."""
    if name == "mpc1":
        P, A = tick.make_structure(Params(), registry.get("preview_mpc")).qp[:2]
        data = previewed_mpc_qps(24, seed=3)
        blocks = None
    else:  # the recorded 3-DOF coupled hard QPs of an episode (tests/test_qp_batch.py), by blocks
        P, A = tick.make_structure(Params.model_validate({"plant": {"dof": 3}}), registry.get("coupled_hard")).qp[:2]
        rec = np.load(DATA / "recorded_qps.npz")
        data = tuple(rec[f"hard3/{f}"] for f in ("q", "l", "u"))
        blocks = solvers.qp_blocks(P, A, "admm", True, "cpu")
        assert blocks is not None and len(blocks) == 2
    s = solvers.Settings(kind="admm").for_batch(None, blocks)
    return s, solvers.setup(P, A, "admm", s.rho, blocks), tuple(jnp.asarray(a) for a in data)


def solve_fn(s, factors, B, n, m):
    w0 = jax.tree.map(lambda a: jnp.broadcast_to(a, (B, *a.shape)), solvers.initial_state(s, n, m))

    def f(q, l, u):
        x, _, usable, used_admm = solvers.solve(s, factors, QP(q, l, u), w0, jnp.ones(B, bool))
        return x, (usable, used_admm)

    return f


@functools.cache
def compiled(name):
    s, factors, (q, l, u) = problem(name)
    f = solve_fn(s, factors, q.shape[0], q.shape[1], l.shape[1])
    primal = jax.jit(f)
    fwd = jax.jit(lambda a, t: jax.jvp(lambda *v: f(*v)[0], a, t))
    rev = jax.jit(lambda a, c: jax.vjp(lambda *v: f(*v)[0], *a)[1](c))
    return s, factors, (q, l, u), primal, fwd, rev


def directions(q, l, u, seed):
    """A random direction in ``(q, l, u)`` scaled like the data, moving finite bounds only."""
    rng = np.random.default_rng(seed)

    def d(a):
        a = np.asarray(a)
        scale = np.max(np.abs(np.where(np.isfinite(a), a, 0.0)))
        return jnp.asarray(np.where(np.isfinite(a), rng.normal(size=a.shape) * scale, 0.0))

    return d(q), d(l), d(u)


@pytest.mark.parametrize("name", CASES)
def test_tangent_is_the_optimum_s_derivative(name):
    """Forward mode along random (dq, dl, du) equals the central difference of the solver,
    on every episode answered exactly; the primal answer is the solver's."""
    s, factors, (q, l, u), primal, fwd, _ = compiled(name)
    x, (usable, used_admm) = primal(q, l, u)
    exact = np.asarray(usable & ~used_admm)
    t = directions(q, l, u, seed=1)
    x_j, dx = fwd((q, l, u), t)
    np.testing.assert_array_equal(np.asarray(x_j), np.asarray(x))  # the answer is the solver's
    h = FD_REL
    xp, _ = primal(*(a + h * d for a, d in zip((q, l, u), t)))
    xm, _ = primal(*(a - h * d for a, d in zip((q, l, u), t)))
    fd = (np.asarray(xp) - np.asarray(xm)) / (2 * h)
    dx = np.asarray(dx)
    assert exact.sum() >= q.shape[0] // 2, "most episodes must be answered exactly for the check to mean something"
    x_u = -np.asarray(q) @ np.asarray(factors_P_inv(factors))
    constrained = np.abs(np.asarray(x) - x_u).max(1) > 1e-6 * np.abs(x_u).max()
    assert constrained[exact].sum() >= 3, "too few exactly answered episodes with an active row"
    err = np.abs(dx[exact] - fd[exact]).max() / np.abs(fd[exact]).max()
    print(f"{name}: {exact.sum()} of {len(exact)} exact ({constrained[exact].sum()} constrained), rel error {err:.2e}")
    assert err <= TOL


def factors_P_inv(factors):
    """The unconstrained minimiser's map ``P⁻¹`` of the whole QP (block diagonal by blocks)."""
    if isinstance(factors, batch.BatchFactors):
        return factors.P_inv
    return jax.scipy.linalg.block_diag(*(f.P_inv for f in factors))


@pytest.mark.parametrize("name", CASES)
def test_reverse_mode_is_the_transpose(name):
    """Reverse mode passes the batched solver and gives the optimum's derivative:
    ``<J^T c, t>`` equals the central difference ``<c, fd>`` for random c (on the exactly
    answered episodes) and t, and ``<c, J t>`` to rounding."""
    _, _, (q, l, u), primal, fwd, rev = compiled(name)
    _, (usable, used_admm) = primal(q, l, u)
    t = directions(q, l, u, seed=2)
    c = np.random.default_rng(3).normal(size=q.shape) * np.asarray(usable & ~used_admm)[:, None]
    _, dx = fwd((q, l, u), t)
    g = rev((q, l, u), jnp.asarray(c))
    rhs = sum(float(jnp.sum(gi * ti)) for gi, ti in zip(g, t))
    h = FD_REL
    xp, _ = primal(*(a + h * d for a, d in zip((q, l, u), t)))
    xm, _ = primal(*(a - h * d for a, d in zip((q, l, u), t)))
    fd = float(np.sum(c * (np.asarray(xp) - np.asarray(xm)) / (2 * h)))
    assert abs(rhs - fd) <= TOL * np.abs(c).sum() * np.abs(np.asarray(dx)).max()
    assert abs(float(jnp.sum(c * dx)) - rhs) <= 1e-10 * max(abs(rhs), 1e-300)


def test_no_row_is_active_where_the_unconstrained_minimiser_is_feasible():
    """Plain ADMM (no shortcut, every answer the ADMM's) on QPs whose bounds are far: the
    tangent is the unconstrained minimiser's, ``-P^-1 dq``, whatever the ADMM's multipliers'
    rounding residue."""
    P, A = tick.make_structure(Params(), registry.get("preview_mpc")).qp[:2]
    q, l, u = previewed_mpc_qps(8, seed=4)
    far = 1e3 * max(np.abs(l[np.isfinite(l)]).max(), np.abs(u[np.isfinite(u)]).max())
    l, u = l - far, u + far  # every bound far away (infinite ones stay infinite)
    s = solvers.Settings(kind="admm", shortcut=False)
    factors = solvers.setup(P, A, "admm", s.rho)
    q, l, u = (jnp.asarray(a) for a in (q, l, u))
    f = solve_fn(s, factors, q.shape[0], q.shape[1], l.shape[1])
    t = directions(q, l, u, seed=5)
    _, dx = jax.jit(lambda a, d: jax.jvp(lambda *v: f(*v)[0], a, d))((q, l, u), t)
    np.testing.assert_allclose(np.asarray(dx), -np.asarray(t[0]) @ np.asarray(factors.P_inv), rtol=1e-12, atol=0)


def test_marked_sides():
    y = jnp.array([0.0, 2.0, -1.0, 1e-5, -1e-4, 0.5])
    np.testing.assert_array_equal(np.asarray(batch.marked_sides(y)), [0, 1, -1, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(batch.marked_sides(y, True)), [0, 1, -1, 1, -1, 1])
