"""CPU reference path: the MuJoCo C plant + OSQP, one solver and one plant per episode.

The tick (:mod:`mcengine.rollout.tick`: status rules, sensor, controller, metrics
signals) is the shared jax.numpy code, compiled once per controller structure; only the
plant stepper (:class:`mcengine.plant.model.CPlant`) and the QP solver (OSQP) are this
path's own.

Speed (the per-tick cost is host overhead, not arithmetic: the tick's programs are a
few hundred tiny XLA:CPU ops, ~1 µs each whatever their size): episodes of one
structure run in lockstep, ``WIDTH`` at a time, so one call of each compiled half tick
serves all of them (:func:`run_cpu`); each half of the tick is an ahead-of-time
compiled executable called directly, the constants and the tick state cross the call as
flat vectors (the state stays a device array from one call to the next, and each call
writes back only the parts of it the tick changed: :func:`_repack`), the plant
readings go in as one array and everything the host needs comes out as one array (QP
vectors; command, servo target and diagnostics), recorded into preallocated arrays.
A structure without a QP runs its whole tick as one call. JAX's threefry hash is
lowered unrolled for these programs (:func:`_unrolled_threefry`): on CPU JAX lowers it
as a 5-trip loop, and each trip of a loop costs the executor a round of dispatch.

The programs always have ``WIDTH`` slots, whether one episode runs or eight: a
batched product rounds differently from an unbatched one (GEMM vs GEMV), and with a
fixed width an episode's arithmetic, and so its row, does not depend on which episodes
share its call or on how a sweep is chunked.
"""

from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from mcengine import metrics
from mcengine.control import registry
from mcengine.control.mpc import QPVectors
from mcengine.params import Params
from mcengine.plant.model import CPlant
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.rollout import tick, xla_options
from mcengine.rollout.precision import float64


@contextmanager
def _unrolled_threefry():
    """While active, JAX lowers its threefry2x32 hash for CPU unrolled (its lowering for
    every other platform) instead of as a ``fori_loop``. Integer arithmetic, same
    rounds: bit-identical draws. Uses JAX internals; if they moved, nothing changes
    but speed."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        table = mlir._platform_specific_lowerings["cpu"]
        prim, old, rule = tf.threefry2x32_p, table[tf.threefry2x32_p], tf._threefry2x32_lowering_rule
    except (ImportError, AttributeError, KeyError):
        yield
        return
    table[prim] = mlir.LoweringRuleEntry(rule, False)
    try:
        yield
    finally:
        table[prim] = old


def _pack(*arrays):
    """One float64 vector of the given arrays (bools and ints as 0/1, exact)."""
    return jnp.concatenate([jnp.ravel(a).astype(jnp.float64) for a in arrays])


class _Tick:
    """The compiled tick of one controller structure, ``jax.vmap``-ed over ``WIDTH``
    episodes (see the module docstring): every array argument and result has a leading
    episode axis of ``WIDTH``.

    Calls (``sflat`` is donated; host vectors are NumPy float64):
    with a QP, ``pre(cflat, sflat, reading, k) -> (sflat, u_direct, [status, q, l, u])``
    and ``post(cflat, sflat, u_direct, [x, usable], k) -> (sflat, out)``;
    without, ``whole(cflat, sflat, reading, k) -> (sflat, [status_pre, *out])``;
    ``out = [status, u_cmd, servo, slack, fallback, f_hat, d_hat]`` (:attr:`out_slices`).
    """

    def __init__(self, st: tick.Structure, consts, state):
        cflat, unravel_c = ravel_pytree(consts)
        sflat, unravel_s = ravel_pytree(state)
        d = st.dof

        def reading(rd):
            return tick.Reading(
                rd[:d], rd[d : 2 * d], rd[2 * d : 3 * d], rd[3 * d : 4 * d], rd[4 * d] != 0, rd[4 * d + 1 : 5 * d + 1]
            )

        def pre(cflat, ts, rd, k):
            cc, ec = unravel_c(cflat)
            ts, qp, u_direct, _ = tick.pre(st, cc, ec, ts, reading(rd), k)
            return ts, qp, u_direct

        def post(cflat, ts, u_direct, x, usable, k):
            cc, ec = unravel_c(cflat)
            ts, u_cmd, servo, aux = tick.post(st, cc, ec, ts, u_direct, x, usable, k)
            return ts, (ts.status, u_cmd, servo, aux.slack, aux.fallback, aux.f_hat, aux.d_hat)

        def lockstep(fn, n_args):
            """``fn`` over a leading episode axis of its first ``n_args`` arguments."""
            return jax.vmap(fn, in_axes=(0,) * n_args + (None,))

        def batch(a):
            return np.zeros((WIDTH,) + np.shape(a))

        rd0 = np.zeros(5 * d + 1)
        if st.qp is not None:
            nx = st.qp.P.shape[0]

            def pre_call(cflat, sflat, rd, k):
                ts_in = unravel_s(sflat)
                ts, qp, u_direct = pre(cflat, ts_in, rd, k)
                return _repack(sflat, ts_in, ts), u_direct, _pack(ts.status, qp.q, qp.l, qp.u)

            def post_call(cflat, sflat, u_direct, xu, k):
                ts_in = unravel_s(sflat)
                ts, out = post(cflat, ts_in, u_direct, xu[:nx], xu[nx] != 0, k)
                return _repack(sflat, ts_in, ts), _pack(*out)

            u_direct0 = jax.tree.map(lambda a: np.zeros(a.shape), jax.eval_shape(pre_call, cflat, sflat, rd0, 0)[1])
            with _unrolled_threefry():
                self.pre = _aot(lockstep(pre_call, 3), batch(cflat), batch(sflat), batch(rd0), 0)
                self.post = _aot(
                    lockstep(post_call, 4),
                    batch(cflat),
                    batch(sflat),
                    jax.tree.map(batch, u_direct0),
                    np.zeros((WIDTH, nx + 1)),
                    0,
                )
            m = st.qp.A.shape[0]
            self.q_slices = _slices([1, nx, m, m])[1:]
        else:
            nx = None

            def whole(cflat, sflat, rd, k):
                ts_in = unravel_s(sflat)
                ts, _, u_direct = pre(cflat, ts_in, rd, k)
                ts_post, out = post(cflat, ts, u_direct, None, True, k)
                return _repack(sflat, ts_in, ts_post), _pack(ts.status, *out)

            with _unrolled_threefry():
                self.whole = _aot(lockstep(whole, 3), batch(cflat), batch(sflat), batch(rd0), 0)

        def out_of(cflat, sflat, rd):
            ts, _, u_direct = pre(cflat, unravel_s(sflat), rd, 0)
            return post(cflat, ts, u_direct, None if nx is None else jnp.zeros(nx), True, 0)[1]

        out_shapes = jax.eval_shape(out_of, cflat, sflat, rd0)
        sizes = [int(np.prod(o.shape)) for o in out_shapes]
        self.out_slices = dict(zip(("status", "u_cmd", "servo", "slack", "fallback", "f_hat", "d_hat"), _slices(sizes)))
        self.out_size = sum(sizes)
        self.unravel_state = unravel_s


def _repack(sflat, ts_in, ts):
    """``ravel_pytree(ts)[0]``, written into ``sflat`` (the flat form of ``ts_in``): the
    leaves ``ts`` passes through from ``ts_in`` (the same traced value) are left where they
    are and only the others are written, in place of the donated state. The same
    numbers as a fresh concatenation, in fewer and cheaper XLA:CPU ops."""
    leaves_in, tree_in = jax.tree.flatten(ts_in)
    leaves, tree = jax.tree.flatten(ts)
    if tree != tree_in or any(np.shape(a) != np.shape(b) for a, b in zip(leaves_in, leaves)):
        return ravel_pytree(ts)[0]
    offset = 0
    for a, b in zip(leaves_in, leaves):
        if b is not a:
            sflat = jax.lax.dynamic_update_slice(sflat, jnp.ravel(b).astype(sflat.dtype), (offset,))
        offset += int(np.size(a))
    return sflat


def _slices(sizes):
    ends = np.cumsum(sizes)
    return [slice(int(e - s), int(e)) for s, e in zip(sizes, ends)]


def _aot(fn, *args):
    """``fn`` compiled ahead of time for ``args``' shapes, its state argument donated."""
    return jax.jit(fn, donate_argnums=1, compiler_options=xla_options.for_platform("cpu")).lower(*args).compile()


@lru_cache(maxsize=32)
def _compiled_tick(st: tick.Structure, layout: tick.Keyed) -> _Tick:
    return _Tick(st, *layout.value)


WIDTH = 8  # episodes one compiled tick steps in lockstep (a short group is padded)


def run_episode(params: Params, controller: str, seed: int, record: bool = False, on_qp=None) -> dict:
    """One closed-loop episode; returns the result row (and ``row["trace"]`` if ``record``).

    ``on_qp(k, qp_vectors, x)``, if given, sees every QP and its OSQP answer
    (used to record real QPs for the solver-equivalence tests).
    """
    hook = None if on_qp is None else (lambda i, k, qp, x: on_qp(k, qp, x))
    return run_cpu([(params, controller, seed)], record, hook)[0]


def run_cpu(items, record: bool = False, on_qp=None) -> list[dict]:
    """Episodes ``(params, controller, seed)``: one result row each, in order.

    Episodes of one controller structure (same compiled tick, same length) run in
    lockstep, ``WIDTH`` at a time: one compiled call per half tick for all of them, each
    with its own MuJoCo C plant and its own warm-started OSQP solver. The programs
    always have ``WIDTH`` slots (a short group is padded with copies of its first
    episode, never read), so an episode's arithmetic is the same alone or in any group,
    in any slot: its row is bit-identical however the episodes are grouped (tested).
    ``on_qp(i, k, qp_vectors, x)`` sees episode ``i``'s QPs.
    """
    items = list(items)
    rows: list[dict | None] = [None] * len(items)
    groups: dict = {}
    for i, (params, controller, seed) in enumerate(items):
        if params.dtype != "float64":
            raise ValueError(f"dtype: the cpu reference path is float64 only, got {params.dtype!r}")
        ep = _Episode.start(params, controller, seed)
        groups.setdefault((ep.st, ep.layout, ep.T), []).append((i, ep))
    for (st, layout, T), members in groups.items():
        for j in range(0, len(members), WIDTH):
            part = members[j : j + WIDTH]
            hook = None if on_qp is None else [partial(on_qp, i) for i, _ in part]
            for (i, _), row in zip(part, _run_group(st, layout, T, [ep for _, ep in part], record, hook)):
                rows[i] = row
    return rows


class _Episode(NamedTuple):
    params: Params
    st: tick.Structure
    layout: tick.Keyed
    cflat: np.ndarray
    sflat: np.ndarray
    ec: tick.EpisodeConsts
    plant: CPlant
    T: int

    @staticmethod
    @float64
    def start(params: Params, controller: str, seed: int) -> _Episode:
        spec = registry.get(controller, params.plant.dof)
        st = tick.make_structure(params, spec)
        cc = spec.family.consts(params, st.static, spec.switches)
        ec, ts, tip0, s0, sdot0 = tick.initial(st, params, cc, seed)
        plant = CPlant(params.plant)
        plant.reset(np.asarray(tip0), np.asarray(s0), np.asarray(sdot0))
        layout = tick.Keyed(((cc, ec), ts), tick.layout_key((cc, ec), ts))
        return _Episode(
            params,
            st,
            layout,
            np.asarray(ravel_pytree((cc, ec))[0]),
            np.asarray(ravel_pytree(ts)[0]),
            ec,
            plant,
            tick.n_steps(params),
        )


@float64
def _run_group(st: tick.Structure, layout: tick.Keyed, T: int, eps: list, record: bool, on_qp) -> list[dict]:
    n, dof = len(eps), st.dof
    step = _compiled_tick(st, layout)
    pad = [eps[0]] * (WIDTH - n)  # slots past n compute a copy of the first episode, unread
    cflat = np.stack([e.cflat for e in eps + pad])
    sflat = jnp.asarray(np.stack([e.sflat for e in eps + pad]))
    solvers = [OSQPSolver(st.qp.P, st.qp.A, e.params.controller.osqp_eps) for e in eps] if st.qp is not None else None
    # Raw per-tick record of each episode: the plant reading at t_k (p, v, s, sdot, bad),
    # the tip's constraint force of the step taken from it and the tick's host vector
    # (command, servo target, diagnostics); signals and metrics come from the shared
    # functions after the loop.
    reads = np.full((n, T, 5 * dof + 1), np.nan)
    rd = np.zeros((WIDTH, 5 * dof + 1))
    qfrc = np.full((n, T, dof), np.nan)
    outs = np.full((n, T, step.out_size), np.nan)
    solve_times = np.empty((n, T))
    i_st, i_cmd = step.out_slices["status"].start, slice(step.out_slices["u_cmd"].start, step.out_slices["servo"].stop)
    if solvers is not None:
        sq, sl, su = step.q_slices
        xu = np.zeros((WIDTH, st.qp.P.shape[0] + 1))
    ok = float(tick.STATUS_OK)
    n_solves, steps_done = np.zeros(n, int), np.zeros(n, int)
    final: list = [None] * n  # an ended episode's tick state (flat), taken when it ends
    live = list(range(n))
    for k in range(T):
        for e in live:
            eps[e].plant.read_into(rd[e])  # the previous step's tip force rides along (force sensor)
        reads[live, k] = rd[live]
        if solvers is None:
            sflat, out = step.whole(cflat, sflat, rd, k)
            out = np.asarray(out)
            pre_failed = out[:, 0] != ok
            out = out[:, 1:]
        else:
            sflat, u_direct, host = step.pre(cflat, sflat, rd, k)
            host = np.asarray(host)
            live = _retire(live, [e for e in live if host[e, 0] != ok], sflat, final)
            pre_failed = np.zeros(WIDTH, bool)
            for e in live:
                h, solver = host[e], solvers[e]
                sol, usable = solver.solve(h[sq], h[sl], h[su])
                solve_times[e, n_solves[e]] = solver.solve_time
                n_solves[e] += 1
                if on_qp is not None:
                    on_qp[e](k, QPVectors(h[sq], h[sl], h[su]), sol.x if usable else None)
                xu[e, :-1], xu[e, -1] = sol.x, usable
            sflat, out = step.post(cflat, sflat, u_direct, xu, k)
            out = np.asarray(out)
        live = _retire(live, [e for e in live if pre_failed[e] or out[e, i_st] != ok], sflat, final)
        for e in live:
            outs[e, k] = out[e]
            eps[e].plant.step_packed(out[e, i_cmd])
            qfrc[e, k] = eps[e].plant.tip_force()
            steps_done[e] = k + 1
        if not live:
            break
    flat = np.asarray(sflat)
    return [
        _row(
            st,
            eps[e],
            step,
            reads[e],
            qfrc[e],
            outs[e],
            int(steps_done[e]),
            step.unravel_state(final[e] if final[e] is not None else flat[e]),
            solve_times[e, : n_solves[e]],
            record,
        )
        for e in range(n)
    ]


def _retire(live: list, ended: list, sflat, final: list) -> list:
    """``live`` without the ``ended`` episodes, whose tick state (their row of ``sflat``)
    is kept in ``final``: later calls still compute their slots, unread."""
    if not ended:
        return live
    flat = np.asarray(sflat)
    for e in ended:
        final[e] = flat[e].copy()
    return [e for e in live if e not in ended]


def _row(
    st: tick.Structure, ep: _Episode, step: _Tick, reads, qfrc, outs, steps_done: int, final, solve_times, record: bool
) -> dict:
    """An episode's result row from its raw per-tick record (shared signals and metrics)."""
    dof, Ts, T, ec = st.dof, st.Ts, ep.T, ep.ec
    status = int(final.status)
    hover = ep.params.task.hover_only
    times = np.arange(T) * Ts
    col = {k: outs[:, s] for k, s in step.out_slices.items()}
    raw = {
        "p": reads[:, :dof],
        "v": reads[:, dof : 2 * dof],
        "s": reads[:, 2 * dof : 3 * dof],
        "sdot": reads[:, 3 * dof : 4 * dof],
        "qfrc": qfrc,
        "u": col["u_cmd"],
        "d_hat": col["d_hat"],
    }
    for k in ("p", "v", "s", "sdot"):  # a tick that was not completed records nothing
        raw[k][steps_done:] = np.nan
    slack, fallback, f_hat = np.zeros(T), np.zeros(T, dtype=bool), col["f_hat"][:, 0]
    slack[:steps_done], fallback[:steps_done] = col["slack"][:steps_done, 0], col["fallback"][:steps_done, 0] == 1.0
    values = {}
    if status == tick.STATUS_OK:
        sig = _signals(
            st.task,
            jnp.asarray(times),
            *(jnp.asarray(raw[k]) for k in ("p", "v", "s", "sdot", "qfrc")),
            jnp.asarray(slack),
            jnp.asarray(fallback),
        )
        values = metrics.finalize(metrics.from_traces(ec.win, ec.v_budget, sig), dof, Ts, hover)
    row = tick.result_row(status, float(final.t_fail), values, dof, hover, steps_done, solve_us=solve_times * 1e6)
    if record:
        raw.update(slack=slack, fallback=fallback, f_hat=f_hat)
        row["trace"] = {k: np.array(v[:steps_done]) for k, v in raw.items()}
    return row


@partial(jax.jit, static_argnums=0)
def _signals(task, t, p, v, s, sdot, qfrc, slack, fallback):
    return jax.vmap(lambda *a: tick.signals(task, *a))(t, p, v, s, sdot, qfrc, slack, fallback)
