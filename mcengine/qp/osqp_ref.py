"""OSQP reference solver (CPU path): set up once per controller, update q/l/u per step."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from mcengine.qp.types import QPSolution, QPStatus, is_usable

# OSQP's status -> ours; any other (dual infeasible, non-convex, time limit, ...) is NON_FINITE,
# as is an answer with a nan or an inf in x.
_STATUS = {
    **dict.fromkeys(
        (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE),
        QPStatus.PRIMAL_INFEASIBLE,
    ),
    **dict.fromkeys((osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE), QPStatus.SOLVED),
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: QPStatus.MAX_ITER,
}


class OSQPSolver:
    """Warm-started OSQP on a fixed (P, A) structure.

    ``eps`` is applied to both ``eps_abs`` and ``eps_rel``; with the QP in SI
    units (forces ~1e-2 N, velocities ~1e-3 m/s) 1e-7 keeps the closed loop
    solver-independent (SPEC §4). Polishing is off: OSQP 1.x prints an
    unsilenceable line whenever polish finds no active set, and eps=1e-7 is
    already far below what the closed loop can feel. OSQP keeps its own warm start.

    Each call goes to the extension's solver object (``osqp.OSQP()._solver``, osqp 1.x)
    directly: the same two C calls as ``OSQP.update`` + ``OSQP.solve``, without their
    per-call Python (the wrapper's constant lookups, derivative cache, and a copy of
    every info field and certificate), which cost ~50 µs a solve next to OSQP's own
    ~100 µs on the 1-DOF QP. Bounds are clipped to ±OSQP_INFTY as ``OSQP.update`` does.
    """

    def __init__(self, P: np.ndarray, A: np.ndarray, eps: float = 1e-7, max_iter: int = 20000):
        n, m = P.shape[0], A.shape[0]
        self.n, self.m = n, m
        self.solve_time = float("nan")  # OSQP's own solve time of the last call, s
        self._solver = osqp.OSQP()
        self._solver.setup(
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
            max_iter=max_iter,
        )
        self._ext = self._solver._solver
        self._infty = float(self._solver.constant("OSQP_INFTY"))
        self._l, self._u = np.empty(m), np.empty(m)  # the clipped bounds, reused every call
        self._zeros = np.zeros(n)  # x @ 0 is nan exactly where x holds a nan or an inf

    def solve(self, q, l, u) -> tuple[QPSolution, bool]:
        """One QP: ``(solution, usable)``; ``x`` is zeros where the solve is not usable.
        Usable = SOLVED or MAX_ITER with a finite x (:func:`~mcengine.qp.types.is_usable`)."""
        ext, lo, hi = self._ext, self._l, self._u
        np.maximum(l, -self._infty, out=lo)
        np.minimum(u, self._infty, out=hi)
        ext.update_data_vec(q=np.asarray(q, dtype=float), l=lo, u=hi)
        ext.solve()
        info, sol = ext.info, ext.solution
        self.solve_time = info.solve_time
        status, x = _STATUS.get(info.status_val, QPStatus.NON_FINITE), sol.x
        if status != QPStatus.PRIMAL_INFEASIBLE and (x is None or np.isnan(x @ self._zeros)):
            status = QPStatus.NON_FINITE
        usable = bool(is_usable(status))
        x = x if usable else np.zeros(self.n)
        y = sol.y
        y = y if y is not None else np.full(self.m, np.nan)
        return QPSolution(x, y, status, info.prim_res, info.dual_res, info.iter), usable
