"""The batched path's QP solvers, on the whole batch at once: ``(x, warm, usable, used_admm)``.

* ``admm`` with the exact unconstrained shortcut (:func:`mcengine.qp.batch.solve_batch`,
  the default): ``x = -P^-1 q`` where that is feasible on every row (the QP's optimum),
  then the exact active-set tier (``active_rounds`` guesses of the active rows, accepted
  only where the KKT conditions hold; each episode keeps the factor of its last accepted
  set, :class:`mcengine.qp.batch.FactorCache`), and the warm-started fixed-iteration ADMM
  for the rest, compacted into a buffer of ``capacity`` rows. A QP that separates into
  independent blocks (the 3-DOF coupled MPC: axial and lateral) is solved block by block
  on the CPU (:mod:`mcengine.qp.blocks`, :data:`SPLIT_PLATFORMS`), so each block takes the
  cheapest tier that answers it.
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
from mcengine.qp import blocks as blocks_mod
from mcengine.qp.types import is_usable


class Settings(NamedTuple):
    """Static solver settings of one compiled rollout (hashable)."""

    kind: str  # "admm" | "unconstrained"
    iters: int
    fail_res: float
    shortcut: bool
    capacity: int | None  # ADMM buffer rows per pass (None: the whole batch)
    active_rounds: int = batch.ACTIVE_ROUNDS  # active-set guesses before ADMM (0: none)
    blocks: tuple | None = None  # the QP's independent blocks (blocks.separable_blocks), or None


# Where a separable QP is solved block by block. On the 2-core CPU the 3-DOF noise workload's
# QP groups ran 1.25x faster split (benchmarks/ab_bench.py, 150 x 2 s episodes); on one H200 at
# 15 000 episodes the split ran 5 % slower (30.75 vs 29.16 s: the two blocks' pipelines are
# twice the small kernels) and compiled 26 % longer, so GPUs solve the QP whole.
SPLIT_PLATFORMS = ("cpu",)


def qp_blocks(P, A, kind: str, shortcut: bool, platform: str = "cpu") -> tuple | None:
    """The independent blocks the solver takes one by one (:func:`blocks.separable_blocks`)
    on a device of ``platform``: only with the shortcut (plain ADMM stays the unsplit
    reference) and on :data:`SPLIT_PLATFORMS`; None: the QP is solved whole."""
    if kind != "admm" or not shortcut or platform not in SPLIT_PLATFORMS:
        return None
    found = blocks_mod.separable_blocks(P, A)
    return found if len(found) > 1 else None


def setup(P, A, kind: str, rho: float, blocks: tuple | None = None):
    """The factors a solver needs (once per structure); with ``blocks``, one set per block."""
    if kind == "unconstrained":
        return jnp.asarray(np.linalg.inv(P))
    program = _setup_program(admm.ADMMSettings(rho=rho))
    if blocks is not None:
        return tuple(program(jnp.asarray(Pb), jnp.asarray(Ab)) for Pb, Ab in blocks_mod.block_matrices(P, A, blocks))
    return program(jnp.asarray(P), jnp.asarray(A))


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
    if not _has_cache(s):
        return w
    return w, (batch.empty_cache(n, m) if s.blocks is None else blocks_mod.empty_caches(s.blocks))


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
        kw = dict(
            iters=s.iters,
            capacity=s.capacity,
            fail_res=s.fail_res,
            active=active,
            active_rounds=s.active_rounds,
            cache=cache,
        )
        if s.blocks is None:
            r = batch.solve_batch(factors, qp.q, qp.l, qp.u, warm, **kw)
        else:
            r = blocks_mod.solve_blocks(factors, s.blocks, qp.q, qp.l, qp.u, warm, **kw)
        return r.sol.x, (r.warm if cache is None else (r.warm, r.cache)), r.usable, r.used_admm
    sol, warm, ok = jax.vmap(
        lambda q, l, u, w, a: admm.admm_solve_usable(factors.admm, q, l, u, w, s.iters, s.fail_res, extend=a)
    )(qp.q, qp.l, qp.u, warm, active)
    return sol.x, warm, ok, active
