"""OSQP reference solver (CPU path): set up once per controller, update q/l/u per step."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from mcengine.qp.types import QPSolution, QPStatus, is_usable

_INFEASIBLE = {osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE}
_OK = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
       osqp.SolverStatus.OSQP_MAX_ITER_REACHED}


class OSQPSolver:
    """Warm-started OSQP on a fixed (P, A) structure.

    ``eps`` is applied to both ``eps_abs`` and ``eps_rel``; with the QP in SI
    units (forces ~1e-2 N, velocities ~1e-3 m/s) 1e-7 keeps the closed loop
    solver-independent (SPEC §4). Polishing is off: OSQP 1.x prints an
    unsilenceable line whenever polish finds no active set, and eps=1e-7 is
    already far below what the closed loop can feel. OSQP keeps its own warm start.
    """

    def __init__(self, P: np.ndarray, A: np.ndarray, eps: float = 1e-7, max_iter: int = 20000):
        n, m = P.shape[0], A.shape[0]
        self.n, self.m = n, m
        self.solve_time = float("nan")  # OSQP's own solve time of the last call, s
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.triu(sp.csc_matrix(P), format="csc"), np.zeros(n), sp.csc_matrix(A),
            -np.ones(m), np.ones(m), verbose=False, eps_abs=eps, eps_rel=eps,
            eps_prim_inf=1e-9, eps_dual_inf=1e-9, polishing=False, warm_starting=True,
            max_iter=max_iter,
        )

    def solve(self, q, l, u) -> tuple[QPSolution, bool]:
        """One QP: ``(solution, usable)``; ``x`` is zeros where the solve is not usable.
        Usable = SOLVED or MAX_ITER with a finite x (:func:`~mcengine.qp.types.is_usable`)."""
        self._solver.update(q=np.asarray(q, dtype=float), l=np.asarray(l, dtype=float),
                            u=np.asarray(u, dtype=float))
        res = self._solver.solve(raise_error=False)
        self.solve_time = res.info.solve_time
        sv = res.info.status_val
        if sv in _INFEASIBLE:
            status = QPStatus.PRIMAL_INFEASIBLE
        elif sv in _OK and res.x is not None and np.all(np.isfinite(res.x)):
            status = QPStatus.SOLVED if sv != osqp.SolverStatus.OSQP_MAX_ITER_REACHED else QPStatus.MAX_ITER
        else:
            status = QPStatus.NON_FINITE
        usable = bool(is_usable(status))
        x = res.x if usable else np.zeros(self.n)
        y = res.y if res.y is not None else np.full(self.m, np.nan)
        return QPSolution(x, y, status, res.info.prim_res, res.info.dual_res, res.info.iter), usable
