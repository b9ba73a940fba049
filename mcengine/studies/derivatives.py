"""Forward-mode derivatives of a batch of episodes, each at its own point.

:func:`batch_jacobian` gives, for episodes that share one compiled rollout (one
:func:`mcengine.rollout.batched.compile_key`) but each carry their own :class:`Params`,
the smooth metrics (the RMS columns, ``reduce == "rms"``) per episode and their
derivatives with respect to a list of numeric config parameters, through one batched
rollout. It is the technique of ``mcengine gradient`` (:mod:`mcengine.studies.gradient`,
which imports its pieces from here) for a batch of different points:

- **Tangent of the construction.** The rollout is a function ``R(A)`` of its argument
  pytree ``A`` (:func:`mcengine.rollout.batched.prepare_group`). For parameter ``j`` the
  arguments are built with every episode's value moved to ``p_e + h_e`` and ``p_e - h_e``
  (``h_e = step_of(p_e, fd_step)``, each episode its own step), and their half difference
  ``dA = (A(p + h) - A(p - h)) / 2`` on the float leaves is the direction.
- **Exact derivative along it.** The ``jax.jvp`` of the metric of the whole batch along
  every parameter's ``dA`` in one pass (the jvp vmapped over the directions: the primal
  once). Episode ``e``'s output reads only its own rows of the batched leaves (and leaves
  shared by every episode, which move only where every episode has the same value, hence
  the same step), so its tangent is ``h_e dm_e/dp`` and dividing it by ``h_e`` gives the
  derivative. Leaves affine in the parameter are exact up to rounding;
  leaves MuJoCo's compiler derives nonlinearly get a central difference (error O(h^2)).

The base and shifted batches must line up row for row and leaf for leaf (same episode
order, same argument layout and shapes, same integer leaves); a parameter that changes
any of those is structural or integer-valued here, and is refused with a ValueError.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from mcengine import metrics
from mcengine.collector import while_paused
from mcengine.config.paths import LEAVES, with_param
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.rollout import xla_options

__all__ = [
    "Jacobian",
    "batch_jacobian",
    "contract",
    "diff_fns",
    "directions",
    "ints_differ",
    "merge",
    "metric",
    "param_value",
    "prepare",
    "secant",
    "secants",
    "shifted",
    "split",
    "step_of",
    "tangent",
]


@dataclass(frozen=True)
class Jacobian:
    """Outputs of a batch of episodes and their derivatives (episodes in the order given)."""

    value: np.ndarray  # (E, M) the outputs per episode, table units
    status: np.ndarray  # (E,) int, 0 = ok
    derivative: np.ndarray  # (P, E, M) d output / d parameter per episode (NaN where status != 0)


# --------------------------------------------------------------------------- shared pieces


def step_of(value: float, fd_step: float) -> float:
    """The central-difference step: relative ``fd_step`` of ``value``, absolute where it is 0."""
    return fd_step * abs(value) if value != 0 else fd_step


def param_value(params: Params, path: str) -> float:
    """The number at dotted ``path`` of ``params``."""
    leaf = LEAVES[path]
    return float(
        getattr(params, leaf.name) if leaf.section is None else getattr(getattr(params, leaf.section), leaf.name)
    )


def metric(name: str, dof: int, hover: bool) -> metrics.Metric | None:
    """The metric called ``name`` of ``dof``-DOF episodes (None: no such metric)."""
    return next((m for m in metrics.select(dof, hover) if m.name == name), None)


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.floating)


def split(args):
    """The float leaves of the rollout's arguments (what is differentiated), the others, and
    the layout :func:`merge` needs to put them back together."""
    leaves, tree = jax.tree.flatten(args)
    mask = tuple(_is_float(x) for x in leaves)
    flt = [jnp.asarray(x) for x, m in zip(leaves, mask) if m]
    ints = [x for x, m in zip(leaves, mask) if not m]
    return flt, ints, (tree, mask)


def merge(flt, ints, layout):
    tree, mask = layout
    fi, ii = iter(flt), iter(ints)
    return jax.tree.unflatten(tree, [next(fi) if m else next(ii) for m in mask])


def secant(a, b, width):
    """(a - b) / width, 0 where the leaf did not move (equal values, NaN or +-inf at both
    ends: ``t_fail``'s NaN, the accumulators' -inf/+inf starts)."""
    same = (a == b) | (jnp.isnan(a) & jnp.isnan(b))
    return jnp.where(same, 0.0, (a - b) / width).astype(a.dtype)


@jax.jit
def secants(a, b, width):
    """:func:`secant` of every leaf of two lists, in one compiled call (a few eager ops per
    leaf otherwise, each a device dispatch: hundreds of leaves per direction)."""
    return [secant(x, y, width) for x, y in zip(a, b)]


def ints_differ(ints0, ints1) -> bool:
    """Whether two lists of integer (or PRNG key) leaves differ anywhere."""
    for a, b in zip(ints0, ints1):
        if jnp.issubdtype(jnp.result_type(a), jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        if not np.array_equal(np.asarray(a), np.asarray(b)):
            return True
    return False


def _metric_fn(outputs: tuple[str, ...], dof: int, hover: bool):
    """final carry -> (B, M) metric values in table units (jnp), and the statuses."""
    ms = [metric(name, dof, hover) for name in outputs]
    for name, m in zip(outputs, ms):
        if m is None or m.reduce != "rms":
            raise ValueError(f"{name!r} is not a smooth (rms) metric of the {dof}-DOF episodes")

    def fn(final):
        acc = final.acc
        cols = []
        for m in ms:
            i = metrics.WINDOWS.index(m.window)
            cols.append(jnp.sqrt(acc[f"sumsq/{m.signal}"][:, i] / acc["n"][:, i]) * m.scale)
        return jnp.stack(cols, axis=1), final.ts.status

    return fn


@lru_cache(maxsize=16)
def diff_fns(rollout, metric_key, layout, checkpoint: int | str | None = "auto"):
    """Jitted (values, statuses) and the forward / reverse derivative functions of one
    compiled rollout, metric list ``(outputs, dof, hover)`` and argument layout (cached:
    one compile each).

    ``checkpoint``: how the reverse function runs the scan over ticks. ``"auto"``: in
    checkpointed segments of about √T ticks (:func:`mcengine.rollout.batched.checkpointed`),
    so it stores the carry at every segment's start and one segment's residuals, not
    every tick's (memory ~ √T, not T; each tick's forward runs twice); an int: segments
    of that many ticks; None: the plain scan (every tick's residuals stored). The primal
    and the forward (jvp) function always run the compiled rollout's plain scan."""
    metric_fn = _metric_fn(*metric_key)
    # the rollout's function inside these jits, not its own jit: a nested jit may not carry
    # compiler options (these jits carry the batched rollout's, xla_options)
    inner = getattr(rollout, "__wrapped__", rollout)
    if checkpoint is None:
        inner_rev = inner
    else:
        from mcengine.rollout.batched import checkpointed

        if checkpoint != "auto" and (isinstance(checkpoint, bool) or not isinstance(checkpoint, int) or checkpoint < 1):
            raise ValueError(f"checkpoint is 'auto', a segment length >= 1 or None, given {checkpoint!r}")
        inner_rev = checkpointed(rollout, None if checkpoint == "auto" else checkpoint)

    def f(flt, ints, fn=inner):
        return metric_fn(fn(*merge(flt, ints, layout)))

    def primal(flt, ints):
        return f(flt, ints)

    def forward(flt, ints, dflts):
        # every direction in one pass (each leaf of ``dflts`` has a leading axis, one row per
        # direction): the primal is computed once, the tangents side by side
        def one(d):
            (y, st), (dy, _) = jax.jvp(lambda x: f(x, ints), (flt,), (d,))
            return y, st, dy

        y, st, dy = jax.vmap(one)(dflts)
        return y[0], st[0], dy

    def reverse(flt, ints):
        (y, st), pull = jax.vjp(lambda x: f(x, ints, inner_rev), flt)
        B, M = y.shape
        basis = jnp.eye(B * M, dtype=y.dtype).reshape(B * M, B, M)
        zero_st = np.zeros(st.shape, jax.dtypes.float0)
        (g,) = jax.vmap(lambda ct: pull((ct, zero_st)))(basis)
        return y, st, g  # g: list of (B*M, *leaf.shape)

    opts = xla_options.of_devices()  # the batched rollout's XLA options
    return tuple(jax.jit(fn, compiler_options=opts) for fn in (primal, forward, reverse))


def directions(tangents) -> list:
    """The forward function's argument for several directions: ``tangents`` (one list of
    float leaves per direction) stacked leaf by leaf on a leading axis."""
    return [jnp.stack(leaves) for leaves in zip(*tangents)]


def contract(g, tangent, B: int, M: int) -> np.ndarray:
    """Reverse mode's pull-backs ``g`` (one (B*M, *leaf) array per leaf, :func:`diff_fns`)
    against one direction ``tangent``: the (B, M) derivatives along it. Only the leaves the
    direction moves: MJX's pull-back is NaN on some leaves no parameter reaches
    (``geom_solmix`` / ``geom_solimp``: 0 * inf in the mixing rule)."""
    tot = jnp.zeros(B * M)
    for gl, dl in zip(g, tangent):
        if bool(jnp.any(dl != 0)):
            tot = tot + jnp.where(dl != 0, gl * dl, 0.0).reshape(B * M, -1).sum(axis=1)
    return np.asarray(tot).reshape(B, M)


@while_paused
def prepare(specs: Sequence[EpisodeSpec]):
    """The batched rollout's :class:`~mcengine.rollout.batched.Prepared` group of ``specs``
    (one compile key; a ValueError naming the first two keys otherwise)."""
    from mcengine.rollout.batched import compile_key, prepare_group

    if not specs:
        raise ValueError("no episodes to differentiate")
    keys = {}
    for s in specs:
        keys.setdefault(compile_key(s.params, s.controller), s)
    if len(keys) > 1:
        a, b = list(keys.values())[:2]
        raise ValueError(
            f"the episodes do not share one compiled rollout: episode {a.episode_id} ({a.controller}) and "
            f"episode {b.episode_id} ({b.controller}) have different structures (controller, model layout, "
            "duration, solver settings or dtype); differentiate each structure's episodes apart"
        )
    if specs[0].params.dtype != "float64":
        raise ValueError(f"derivatives need float64 episodes, given dtype {specs[0].params.dtype!r}")
    return prepare_group(list(specs), specs[0].params)


@while_paused
def shifted(specs: Sequence[EpisodeSpec], path: str, k: float, fd_step: float) -> list[EpisodeSpec]:
    """``specs`` with each one's ``path`` moved by ``k`` of its own step (``step_of``); specs
    that share a Params object share the shifted one (so the batch groups alike), and
    points that share the moved section's instance share the moved section."""
    done: dict[int, Params] = {}
    sections: dict = {}  # points sharing the moved section's instance share the moved one
    out = []
    for s in specs:
        q = done.get(id(s.params))
        if q is None:
            p = param_value(s.params, path)
            q = done[id(s.params)] = with_param(s.params, {path: p + k * step_of(p, fd_step)}, sections)
        out.append(EpisodeSpec(s.episode_id, s.controller, s.seed, q, s.point))
    return out


@while_paused
def tangent(specs: Sequence[EpisodeSpec], path: str, fd_step: float, base) -> list:
    """The rollout's float arguments' direction along ``path``: the central secant (in units
    of each episode's step, :func:`step_of`) of the set-ups of ``specs`` shifted by ± one
    step, against ``base`` (:func:`prepare` of ``specs``). A ValueError where a difference
    point is invalid or the shift changes the arguments' layout or an integer argument."""
    from pydantic import ValidationError

    flt0, ints0, layout = split(base.args)
    ends = []
    for k in (1, -1):
        try:
            prep = prepare(shifted(specs, path, k, fd_step))
        except ValidationError as err:
            raise ValueError(
                f"`{path}`: a difference point p {'+-'[k < 0]} h of an episode is invalid ({err}); a "
                "central difference needs both sides (move the point inside the range, or lower fd_step)"
            ) from err
        flt, ints, lay = split(prep.args)
        if lay != layout or _shapes(flt) != _shapes(flt0) or list(prep.order) != list(base.order):
            raise ValueError(f"`{path}` changes the rollout's argument layout: structural, no derivative")
        if ints_differ(ints0, ints):
            raise ValueError(
                f"`{path}` changes an integer argument of the rollout (a tick count, an index, a seed): "
                "piecewise constant there, no derivative"
            )
        ends.append(flt)
    return secants(*ends, 2.0)


def _shapes(flt) -> tuple:
    return tuple((tuple(x.shape), str(x.dtype)) for x in flt)


# --------------------------------------------------------------------------- the Jacobian


def batch_jacobian(
    specs: Sequence[EpisodeSpec], parameters: Sequence[str], outputs: Sequence[str], fd_step: float = 1e-3
) -> Jacobian:
    """Outputs ``outputs`` (rms metrics) of every episode of ``specs`` and their derivatives
    with respect to ``parameters`` (dotted config paths), each episode at its own point;
    one forward-mode pass of the whole batch along every parameter's direction (see the module text)."""
    from mcengine.rollout.precision import float64

    return float64(_batch_jacobian)(list(specs), tuple(parameters), tuple(outputs), fd_step)


def _batch_jacobian(specs, parameters, outputs, fd_step) -> Jacobian:
    base = prepare(specs)
    flt0, ints0, layout = split(base.args)
    p0 = specs[0].params
    primal, forward, _ = diff_fns(base.fn.fn, (outputs, p0.plant.dof, p0.task.hover_only), layout)
    E, P, M = len(specs), len(parameters), len(outputs)
    rows = np.asarray(base.order)  # batch row b is specs[base.order[b]]
    steps = np.array([[step_of(param_value(s.params, x), fd_step) for s in specs] for x in parameters]).reshape(P, E)
    der = np.zeros((P, E, M))
    tangents = [tangent(specs, path, fd_step, base) for path in parameters]
    if tangents:  # every parameter's direction in one forward pass
        y, st, dy = forward(flt0, ints0, directions(tangents))
        dy = np.asarray(dy)
        for j in range(P):
            der[j, rows] = dy[j, :E] / steps[j, rows][:, None]
    else:
        y, st = primal(flt0, ints0)
    y0, st0 = np.asarray(y), np.asarray(st)
    value, status = np.zeros((E, M)), np.zeros(E, dtype=int)
    value[rows], status[rows] = y0[:E], st0[:E]
    der[:, status != 0, :] = np.nan
    return Jacobian(value, status, der)
