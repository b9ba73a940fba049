"""The batched path's QP solvers, each with one shape: ``(solution, warm, usable)``.

The usability rule lives here, once: a fixed-iteration ADMM solve is usable when it
carries no infeasibility certificate (status SOLVED or MAX_ITER) *and* its primal
residual is at most ``fail_res`` (fixed iterations may stop before the certificate
forms; feasible warm-started solves stay below 1e-5). An unusable solve's warm start is
reset, so the next solve starts cold. (The CPU reference's OSQP is
:class:`mcengine.qp.osqp_ref.OSQPSolver`, which keeps its own warm start.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mcengine.qp import admm
from mcengine.qp.types import is_usable


def admm_usable(sol, fail_res):
    return is_usable(sol.status) & (sol.prim_res <= fail_res)


def admm_solve(factors, q, l, u, warm, iters: int, fail_res):
    """Warm-started fixed-iteration ADMM on one QP: ``(solution, warm, usable)``."""
    sol, warm = admm.admm_solve(factors, q, l, u, warm, iters)
    usable = admm_usable(sol, fail_res)
    warm = jax.tree.map(lambda a: jnp.where(usable, a, 0.0), warm)  # restart cold after a failure
    return sol, warm, usable


def unconstrained_solve(P_inv, q):
    """The closed form ``x = -P^-1 q``: ``(solution, None, usable)`` (usable if finite)."""
    sol = admm.unconstrained_solve(P_inv, q)
    return sol, None, is_usable(sol.status)
