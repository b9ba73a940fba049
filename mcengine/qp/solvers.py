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

``controller.qp_kernel`` picks what runs the ADMM's fixed iterations in either ``admm`` form:
``jnp`` (XLA operations, the default and the reference) or ``pallas`` (one Pallas kernel per
pass, :mod:`mcengine.qp.pallas_admm`).

Derivatives: the ``admm`` forms run without them and give their answer the optimum's own
derivative at its active set (:mod:`mcengine.qp.implicit`), so forward mode costs one small
solve a tick and reverse mode passes the solver; ``unconstrained`` is differentiated directly.

The usability rule is :func:`mcengine.qp.admm.usable` (certificate or primal residual),
written once; an unusable solve's warm start is reset. (The CPU reference's OSQP is
:class:`mcengine.qp.osqp_ref.OSQPSolver`, which keeps its own warm start.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mcengine.qp import admm, batch, implicit
from mcengine.qp import blocks as blocks_mod
from mcengine.qp.types import is_usable


@dataclass(frozen=True)
class Settings:
    """The batched QP solver's settings: static in one compiled rollout, hashable, and part
    of its compile key (:func:`mcengine.rollout.batched.compile_key`).

    :meth:`from_params` reads every solver setting a study can set (the ``controller``
    fields in :data:`PARAMS`, and nothing else), so a key built from it cannot miss one.
    ``capacity`` and ``blocks`` follow from the batch and the device (:meth:`for_batch`);
    they are None in the key, which the batch shape and the platform complete."""

    kind: str  # "admm" | "unconstrained"
    iters: int = 50
    fail_res: float = 1e-4
    shortcut: bool = True
    capacity: int | None = None  # ADMM buffer rows per pass (None: the whole batch)
    active_rounds: int = batch.ACTIVE_ROUNDS  # active-set guesses before ADMM (0: none)
    blocks: tuple | None = None  # the QP's independent blocks (blocks.separable_blocks), or None
    rho: float = 0.03  # ADMM step size (the factors, :func:`setup`)
    buffer: float = 1.0  # the ADMM buffer as a fraction of the batch (>= 1: the whole batch)
    kernel: str = "jnp"  # what runs the ADMM's fixed iterations: "jnp" | "pallas" (batch.iterate_fn)
    # rows some episodes pin besides their own active ones (a merged structure's
    # QPSpec.pinned; batch.active_rows): 0 unless merged
    pinned: int = 0

    @classmethod
    def from_params(cls, params, qp) -> Settings | None:
        """The settings of a structure whose QP is ``qp`` (None: no QP, no solver)."""
        if qp is None:
            return None
        kind = params.controller.solver or "admm"
        if kind == "osqp":
            raise ValueError(
                "controller.solver=osqp is the CPU reference solver; backend=jax solves "
                "with admm (default) or unconstrained"
            )
        c = params.controller
        return cls(kind=kind, **{name: getattr(c, field) for name, field in PARAMS.items()})

    def for_batch(self, capacity: int | None, blocks: tuple | None) -> Settings:
        """These settings with the batch's ADMM buffer rows and the QP's blocks."""
        return replace(self, capacity=capacity, blocks=blocks)


# Each solver setting read from ``Params.controller`` (Settings field: controller field).
PARAMS = {
    "iters": "admm_iters",
    "fail_res": "admm_fail_res",
    "shortcut": "qp_shortcut",
    "active_rounds": "qp_active_set_rounds",
    "rho": "admm_rho",
    "buffer": "admm_buffer",
    "kernel": "qp_kernel",
}


# Where a separable QP is solved block by block: on the CPU each block takes the cheapest
# tier that answers it, which is faster; on a GPU the two blocks' pipelines are twice the
# small kernels, slower to run and to compile, so GPUs solve the QP whole.
SPLIT_PLATFORMS = ("cpu",)


def qp_blocks(P, A, kind: str, shortcut: bool, platform: str = "cpu") -> tuple | None:
    """The independent blocks the solver takes one by one (:func:`blocks.separable_blocks`)
    on a device of ``platform``: only with the shortcut (plain ADMM stays the unsplit
    reference) and on :data:`SPLIT_PLATFORMS`; None: the QP is solved whole."""
    if kind != "admm" or not shortcut or platform not in SPLIT_PLATFORMS:
        return None
    found = blocks_mod.separable_blocks(P, A)
    return found if len(found) > 1 else None


def setup(P, A, kind: str, rho: float, blocks: tuple | None = None, store: Callable | None = None):
    """The factors a solver needs (once per structure); with ``blocks``, one set per block.
    ``store(jitted, key)``: the program run instead of the jitted one (the batched path's
    stored programs, :func:`mcengine.rollout.executables.stored`)."""
    if kind == "unconstrained":
        return jnp.asarray(np.linalg.inv(P))
    settings = admm.ADMMSettings(rho=rho)
    program = _setup_program(settings)
    if store is not None:
        program = store(program, ("qp setup", settings))
    # NumPy arrays go to the program as they are (jnp.asarray would compile a small program
    # per shape to put each on the device)
    if blocks is not None:
        return tuple(program(np.asarray(Pb), np.asarray(Ab)) for Pb, Ab in blocks_mod.block_matrices(P, A, blocks))
    return program(np.asarray(P), np.asarray(A))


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
    if s.blocks is None:
        return w, batch.empty_cache(n, m, pinned=s.pinned)
    return w, blocks_mod.empty_caches(s.blocks, None, s.pinned)


def solve(s: Settings, factors, qp, warm, active):
    """Every episode's QP; ``active`` (B,) marks the episodes whose answer is applied;
    ``warm``: the batched :func:`initial_state` or the previous call's."""
    if s.kind == "unconstrained":
        sol = jax.vmap(lambda q: admm.unconstrained_solve(factors, q))(qp.q)
        return sol.x, warm, is_usable(sol.status), jnp.zeros_like(active)
    # the solver runs without derivatives; its answer takes the optimum's (implicit.solution)
    blocks = s.blocks if s.shortcut else None
    x_out, y, warm, usable, used_admm, exact = _solve_admm(
        s, factors, lax.stop_gradient(qp), lax.stop_gradient(warm), active
    )
    x = implicit.solution(factors, blocks, qp.q, qp.l, qp.u, x_out, y, exact, s.pinned)
    return x, warm, usable, used_admm


def _solve_admm(s: Settings, factors, qp, warm, active):
    """:func:`solve`'s ``admm`` forms: ``(x, y, warm, usable, used_admm, exact)``; ``exact``
    (B,) bool, or by blocks one per block: the answer is the shortcut's or the tier's exact
    optimum, not the ADMM's (:func:`mcengine.qp.implicit.solution`)."""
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
            kernel=s.kernel,
            pinned=s.pinned,
        )
        if s.blocks is None:
            r = batch.solve_batch(factors, qp.q, qp.l, qp.u, warm, **kw)
        else:
            r = blocks_mod.solve_blocks(factors, s.blocks, qp.q, qp.l, qp.u, warm, **kw)
        exact = ~r.used_admm if s.blocks is None else tuple(~u for u in r.block_used_admm)
        return r.sol.x, r.sol.y, (r.warm if cache is None else (r.warm, r.cache)), r.usable, r.used_admm, exact
    iterate = batch.iterate_fn(s.kernel)
    sol, warm, ok = jax.vmap(
        lambda q, l, u, w, a: admm.admm_solve_usable(
            factors.admm, q, l, u, w, s.iters, s.fail_res, extend=a, iterate=iterate
        )
    )(qp.q, qp.l, qp.u, warm, active)
    return sol.x, sol.y, warm, ok, active, jnp.zeros_like(active)  # every answer the ADMM's
