"""The CPU reference's OSQP wrapper calls the extension's solver directly (no per-call
Python of ``osqp.OSQP``); it must answer exactly as the public interface does."""

import numpy as np
import osqp
import scipy.sparse as sp

from mcengine.control import mpc
from mcengine.params import ControllerParams, PlantParams
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import QPStatus


def _public(P, A, eps):
    """``osqp.OSQP`` set up as :class:`OSQPSolver` sets up its own."""
    n, m = P.shape[0], A.shape[0]
    s = osqp.OSQP()
    s.setup(
        sp.triu(sp.csc_matrix(P), format="csc"),
        np.zeros(n),
        sp.csc_matrix(A),
        -np.ones(m),
        np.ones(m),
        verbose=False,
        eps_abs=eps,
        eps_rel=eps,
        eps_prim_inf=1e-9,
        eps_dual_inf=1e-9,
        polishing=False,
        warm_starting=True,
        max_iter=20000,
    )
    return s


def test_direct_calls_answer_as_the_public_interface():
    c, p = ControllerParams(), PlantParams()
    mats = mpc.build(c.horizon, p.timestep_s, p.tip_mass_kg, c.q_p, c.q_v, c.r)
    P, A = np.asarray(mats.H), np.asarray(mats.A)
    A = np.vstack([A, A[:1]])  # row 0 twice: contradictory bounds make an infeasible QP
    n, m = P.shape[0], A.shape[0]
    rng = np.random.default_rng(3)
    ours, public = OSQPSolver(P, A, 1e-7), _public(P, A, 1e-7)
    statuses = set()
    for k in range(40):  # one warm-started sequence, as in an episode
        q = rng.normal(0.0, 1e-3, n)
        l, u = -rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 2.0, m)
        if k % 7 == 3:  # one-sided rows: OSQP clips ±inf to ±OSQP_INFTY
            l[: m // 2], u[m // 2 :] = -np.inf, np.inf
        if k == 20:  # infeasible (row 0 in [1, 2] and in [-2, -1]), then feasible again
            l[0], u[0], l[-1], u[-1] = 1.0, 2.0, -2.0, -1.0
        sol, usable = ours.solve(q, l, u)
        public.update(q=q, l=l, u=u)
        ref = public.solve(raise_error=False)
        statuses.add(int(sol.status))
        assert 0.0 < ours.solve_time < 1.0  # OSQP's own timing of this call, s
        assert sol.iters == ref.info.iter
        if ref.info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE:
            assert sol.status == QPStatus.PRIMAL_INFEASIBLE and not usable
            assert np.all(sol.x == 0.0)
        else:
            assert usable and sol.status == QPStatus.SOLVED
            np.testing.assert_array_equal(sol.x, ref.x)
            np.testing.assert_array_equal(sol.y, ref.y)
            assert sol.prim_res == ref.info.prim_res and sol.dual_res == ref.info.dual_res
    assert statuses == {QPStatus.SOLVED, QPStatus.PRIMAL_INFEASIBLE}
