"""The batched path's QP solvers, on the whole batch at once: ``(x, warm, usable, used_admm)``.

* ``admm`` with the exact unconstrained shortcut (:func:`mcengine.qp.batch.solve_batch`,
  the default): ``x = -P^-1 q`` where that is feasible on every row (the QP's optimum),
  then the exact active-set tier (``active_rounds`` guesses of the active rows, accepted
  only where the KKT conditions hold; each episode keeps the factor of its last accepted
  set, :class:`mcengine.qp.batch.FactorCache`), and the warm-started fixed-iteration ADMM
  for the rest, compacted into a buffer of ``capacity`` rows.
* ``admm`` without the shortcut (``controller.qp_shortcut: false``): every episode runs the
  ADMM (:func:`mcengine.qp.admm.admm_solve_usable`, vmapped).
* ``unconstrained``: the closed form for every episode (ignores the constraints).

The usability rule is :func:`mcengine.qp.admm.usable` (certificate or primal residual),
written once; an unusable solve's warm start is reset. (The CPU reference's OSQP is
:class:`mcengine.qp.osqp_ref.OSQPSolver`, which keeps its own warm start.)
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcengine.qp import admm, batch
from mcengine.qp.types import is_usable


class Settings(NamedTuple):
    """Static solver settings of one compiled rollout (hashable)."""

    kind: str  # "admm" | "unconstrained"
    iters: int
    fail_res: float
    shortcut: bool
    capacity: int | None  # ADMM buffer rows per pass (None: the whole batch)
    active_rounds: int = batch.ACTIVE_ROUNDS  # active-set guesses before ADMM (0: none)


def setup(P, A, kind: str, rho: float):
    """The factors a solver needs (once per structure)."""
    if kind == "unconstrained":
        return jnp.asarray(np.linalg.inv(P))
    return _setup_program(admm.ADMMSettings(rho=rho))(jnp.asarray(P), jnp.asarray(A))


@lru_cache(maxsize=16)
def _setup_program(settings: admm.ADMMSettings):
    """:func:`mcengine.qp.batch.batch_setup` as one compiled program (its op-by-op
    evaluation compiles each of its ~100 small operations on first use)."""
    return jax.jit(lambda P, A: batch.batch_setup(P, A, settings))


def _has_cache(s: Settings) -> bool:
    """The state carries the tier's factor cache (the tier runs)."""
    return s.kind == "admm" and s.shortcut and s.active_rounds > 0


def initial_state(s: Settings, n: int, m: int):
    """One episode's solver state before its first QP (``n`` variables, ``m`` rows): the
    ADMM cold start, with the tier's empty factor cache when the tier runs."""
    w = admm.admm_init_state(n, m)
    return (w, batch.empty_cache(n, m)) if _has_cache(s) else w


def solve(s: Settings, factors, qp, warm, active):
    """Every episode's QP; ``active`` (B,) marks the episodes whose answer is applied;
    ``warm``: the batched :func:`initial_state` or the previous call's."""
    if s.kind == "unconstrained":
        sol = jax.vmap(lambda q: admm.unconstrained_solve(factors, q))(qp.q)
        return sol.x, warm, is_usable(sol.status), jnp.zeros_like(active)
    if s.shortcut:
        cache = None
        if _has_cache(s):
            warm, cache = warm
        r = batch.solve_batch(factors, qp.q, qp.l, qp.u, warm, iters=s.iters, capacity=s.capacity,
                              fail_res=s.fail_res, active=active, active_rounds=s.active_rounds,
                              cache=cache)
        return r.sol.x, (r.warm if cache is None else (r.warm, r.cache)), r.usable, r.used_admm
    sol, warm, ok = jax.vmap(lambda q, l, u, w, a: admm.admm_solve_usable(
        factors.admm, q, l, u, w, s.iters, s.fail_res, extend=a))(qp.q, qp.l, qp.u, warm, active)
    return sol.x, warm, ok, active
