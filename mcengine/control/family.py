"""The controller-family protocol: what every controller, built-in or a user's, provides.

A family is a :class:`Family` record of pure functions over its own pytrees (the shape
of optax's ``GradientTransformation``; no base class, no hidden state)::

    static  = family.build(view, switches)              # once per structure (host, NumPy)
    consts  = family.consts(params, static, switches)   # per episode (batchable leaves)
    state   = family.init(static, consts, obs0)
    state, qp, u_direct = family.pre(static, consts, state, obs)
    x, usable = <solver>(qp)                            # only if family.qp(static) is not None
    state, u, aux       = family.post(static, consts, state, u_direct, x, usable)

``u`` is the actuator force per axis (z[, x, y]) *without* the gravity feed-forward
``m_nom g``, which the tick driver adds on z for every controller. ``build`` sees only
the :class:`StaticView` of the dotted ``Params`` paths the family declares in
``static_fields``, so the compile key (:func:`static_key`) is derived from exactly
what the static part was built from, never kept by hand. ``switches`` are the
registry's per-name settings; those named in ``data_switches`` are per-episode data
(``consts`` reads them; the 2x2 ablation variants share one compile), the rest are
static and part of the key.

A family whose ``qp(static)`` returns a :class:`QPSpec` gets its QP solved by the path's
solver (OSQP on the CPU reference, ADMM / closed form on the batched path) between
``pre`` and ``post``. ``QPSpec.on_infeasible`` says what an unusable solve means:
``"end"`` ends the episode with status ``qp_infeasible`` (1-DOF MPC), ``"fallback"``
hands ``usable=False`` to ``post`` (hold-and-decay, :func:`hold_and_decay`).

A family whose ``merged`` names static switches with one value each, ``((switch, value),
...)``, can pose every value's QP inside the QP that value builds (a row another value
lacks gets an infinite bound, a variable it lacks is pinned at 0 by its bounds). Where one
program for several structures beats one each (the batched path on
:data:`mcengine.rollout.batched.MERGE_PLATFORMS`), episodes that differ only in those
switches are built with the merged values and share one compile; ``consts`` still gets each
episode's own switches and ``static`` tells it which structure was built.

A family whose ``shared`` is a :class:`Shared` has a part that is the same for every
episode of one design (the exosystem KF's covariance); ``pre`` reads its output as
``obs.shared``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Obs(NamedTuple):
    """What a controller sees at tick ``k`` (arrays of shape (n_ax,) unless noted)."""

    k: Any  # () int tick index
    t: Any  # () time k * Ts, s
    p: Any  # tip position (encoder, plus its noise)
    v: Any  # tip velocity (encoder)
    y: Any  # delayed, noisy, sample-and-held surface reading
    new: Any  # () bool: y is a fresh sample this tick
    f: Any = None  # contact-force reading: the tip's constraint force of the previous step plus
    #               N(0, sensor.force_noise_mN) (normal on z; force-sensor controllers only read it)
    shared: Any = None  # this tick's output of the family's Shared recursion (None without one)


class Aux(NamedTuple):
    """Per-tick diagnostics of a controller (metrics and traces)."""

    slack: Any  # () max slack of the solve in its own units (shear: m/s; force: m); 0 if none
    fallback: Any  # () bool: this tick's command came from the fallback
    d_hat: Any  # (n_ax,) the controller's estimate of the current surface; NaN if it has none
    f_hat: Any  # () estimated cardiac rate, Hz; NaN if the controller has no estimate


def aux(n_ax: int, dtype, slack=None, fallback=None, d_hat=None, f_hat=None) -> Aux:
    """An :class:`Aux` with the defaults filled in (no slack, no fallback, no estimates)."""
    nan = jnp.full((), jnp.nan, dtype)
    return Aux(
        jnp.zeros((), dtype) if slack is None else slack,
        jnp.asarray(False) if fallback is None else jnp.asarray(fallback, bool),
        jnp.full((n_ax,), jnp.nan, dtype) if d_hat is None else d_hat,
        nan if f_hat is None else f_hat,
    )


class QPSpec(NamedTuple):
    """The QP a family solves every tick: constant matrices of ``min ½x'Px + q'x,
    l <= Ax <= u`` (q, l, u come from ``pre``)."""

    P: np.ndarray
    A: np.ndarray
    on_infeasible: Literal["end", "fallback"]
    # the number of rows, the last of A, that an embedded QP holds as equalities (a variable
    # it lacks, pinned at 0) on top of its own active rows, when this QP is a merged
    # structure's (Family.merged); the batched tier's guesses may then hold this many more
    pinned: int = 0


class StaticView(Mapping):
    """Read-only ``{dotted Params path: value}`` of exactly the declared static fields."""

    def __init__(self, values: Mapping[str, Any]):
        self._values = dict(values)

    def __getitem__(self, path: str) -> Any:
        try:
            return self._values[path]
        except KeyError:
            raise KeyError(
                f"{path!r} is not among the family's static_fields ({', '.join(self._values)}): declare it"
            ) from None

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)


class Shared(NamedTuple):
    """A recursion of a family that reads no measurement, only constants and the sensor's
    sample times (a Kalman filter's covariance and gain): every episode with the same
    constants computes the same numbers, so the driver runs it once per tick per
    distinct design (the batched path: once per distinct ``consts(family consts)`` and
    ``sensor.rate_hz`` in the batch; the CPU path: in the episode's own state) and hands
    each episode its design's output as ``Obs.shared``::

        dc           = shared.consts(consts)              # the part of consts it reads
        dstate       = shared.init(static, dc)
        dstate, out  = shared.step(static, dc, dstate, new)  # new: a fresh sample this tick
    """

    consts: Callable[[Any], Any]
    init: Callable[[Any, Any], Any]
    step: Callable[[Any, Any, Any, Any], tuple[Any, Any]]


def _no_qp(static) -> None:
    return None


class Family(NamedTuple):
    """A controller family: its static fields and its pure functions (see module doc)."""

    name: str
    dofs: tuple[int, ...]
    static_fields: tuple[str, ...]
    build: Callable[[StaticView, Mapping[str, Any]], Any]
    consts: Callable[[Any, Any, Mapping[str, Any]], Any]
    init: Callable[[Any, Any, Obs], Any]
    pre: Callable[[Any, Any, Any, Obs], tuple[Any, Any, Any]]
    post: Callable[[Any, Any, Any, Any, Any, Any], tuple[Any, Any, Aux]]
    qp: Callable[[Any], QPSpec | None] = _no_qp
    data_switches: tuple[str, ...] = ()
    shared: Shared | None = None
    merged: tuple[tuple[str, Any], ...] = ()


def param_at(params, path: str) -> Any:
    """``params.<section>.<name>`` (or a whole section / top-level field) by dotted path."""
    obj = params
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def static_view(family: Family, params) -> StaticView:
    return StaticView({p: param_at(params, p) for p in family.static_fields})


def static_switches(family: Family, switches: Mapping[str, Any]) -> tuple:
    return tuple(sorted((k, v) for k, v in switches.items() if k not in family.data_switches))


def build_switches(family: Family, switches: Mapping[str, Any], merged: bool = False) -> Mapping[str, Any]:
    """The switches ``build`` sees: an episode's own, or with ``merged`` its
    :attr:`Family.merged` switches set to the values whose structure embeds the others."""
    return {**switches, **dict(family.merged)} if merged and family.merged else switches


def static_key(family: Family, switches: Mapping[str, Any], params, merged: bool = False) -> tuple:
    """What forces a separate compile: the family, its static switches (those ``build``
    sees, :func:`build_switches`) and the values of its declared static fields (nothing
    else reaches ``build``)."""
    return (
        family.name,
        static_switches(family, build_switches(family, switches, merged)),
        tuple((p, param_at(params, p)) for p in family.static_fields),
    )


def hold_and_decay(u_qp, usable, u_hold, n_infeasible, n_fallback, decay, from_qp):
    """Fallback of a QP controller on an unusable solve (SPEC §3.4): hold the last good
    command and decay it geometrically while infeasibility persists. ``from_qp`` marks
    the axes the QP commands (others keep ``u_qp`` as given).

    Returns ``(u, u_hold, n_infeasible, n_fallback)``.
    """
    usable = jnp.asarray(usable, bool)
    n_inf = jnp.where(usable, 0, n_infeasible + 1)
    held = u_hold * decay**n_inf
    u = jnp.where(usable | ~from_qp, u_qp, held)
    return u, jnp.where(usable, u, u_hold), n_inf, n_fallback + (~usable)


# --------------------------------------------------------------------------- build-time check


class FamilyShapeError(Exception):
    """A family's function fails on, or returns the wrong structure for, the documented
    inputs (:func:`check_shapes`). ``str()`` says which function and which output."""


def _describe(tree) -> str:
    if tree is None:
        return "None"
    leaves = jax.tree.leaves(tree)
    if len(leaves) == 1 and not isinstance(tree, (tuple, list, dict)):
        return f"{np.dtype(leaves[0].dtype).name}{list(np.shape(leaves[0]))}"
    text = str(jax.tree.map(lambda x: f"{np.dtype(x.dtype).name}{list(np.shape(x))}", tree))
    return text if len(text) <= 200 else text[:197] + "..."


def _one_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    text = lines[0] if lines else ""
    text = text if len(text) <= 300 else text[:297] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _same_state(fn: str, got, want) -> None:
    """A family's state is the carry of the tick loop: ``pre`` and ``post`` must return
    the structure, shapes and dtypes ``init`` made."""
    s_got, s_want = jax.tree.structure(got), jax.tree.structure(want)
    if s_got != s_want:
        raise FamilyShapeError(
            f"{fn} returned a state {_describe(got)}, expected the structure init returned: {_describe(want)}"
        )
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(got)[0], jax.tree.leaves(want)):
        if np.shape(a) != np.shape(b) or np.dtype(a.dtype) != np.dtype(b.dtype):
            raise FamilyShapeError(
                f"{fn} returned state{jax.tree_util.keystr(path)} as {_describe(a)}, "
                f"expected {_describe(b)} (as init returned it)"
            )


def _shape_of(name: str, x, shape: tuple, what: str) -> None:
    leaves = jax.tree.leaves(x)
    if x is None or len(leaves) != 1 or np.shape(leaves[0]) != shape or isinstance(x, (tuple, list, dict)):
        raise FamilyShapeError(f"{name} is {_describe(x)}, expected shape {list(shape)} ({what})")


def check_shapes(family: Family, static, consts, n_ax: int, dtype=None) -> None:
    """Trace ``init``, the :class:`Shared` recursion, ``pre`` and ``post`` once on the
    documented inputs (``jax.eval_shape``: abstract values, nothing compiled or run) and
    check what they return: ``pre`` -> ``(state, qp, u_direct)`` with the state ``init``
    made and, when ``family.qp(static)`` is a :class:`QPSpec`, ``qp.q`` (n,), ``qp.l`` and
    ``qp.u`` (m,) for its ``P`` (n x n) and ``A`` (m x n); ``post`` -> ``(state, u, aux)``
    with the same state, ``u`` of shape (n_ax,) and ``aux`` an :class:`Aux` (``slack`` (),
    ``fallback`` (), ``d_hat`` (n_ax,), ``f_hat`` ()). Raises :class:`FamilyShapeError`
    naming the function and the output (expected vs got), or the exception a function
    raised on these inputs."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    sds = jax.ShapeDtypeStruct
    vec, scalar = sds((n_ax,), dtype), sds((), dtype)
    k, new = sds((), jnp.result_type(int)), sds((), jnp.bool_)

    def call(fn: str, f, *args):
        try:
            return jax.eval_shape(f, *args)
        except FamilyShapeError:
            raise
        except Exception as e:  # noqa: BLE001 - any failure of the user's function is reported
            raise FamilyShapeError(
                f"{fn} raised {_one_line(e)} on the documented inputs "
                f"(vectors of shape [{n_ax}], {np.dtype(dtype).name})"
            ) from None

    obs0 = Obs(k, scalar, vec, vec, vec, new, vec)
    state0 = call("init", lambda ob: family.init(static, consts, ob), obs0)
    shared = None
    if family.shared is not None:
        sh = family.shared

        def shared_out(nw):
            dc = sh.consts(consts)
            return sh.step(static, dc, sh.init(static, dc), nw)

        out = call("shared.step", shared_out, new)
        if not isinstance(out, tuple) or len(out) != 2:
            raise FamilyShapeError(f"shared.step returned {_describe(out)}, expected a pair (state, out)")
        shared = out[1]
    obs = Obs(k, scalar, vec, vec, vec, new, vec, shared)

    out = call("pre", lambda st, ob: family.pre(static, consts, st, ob), state0, obs)
    if not isinstance(out, tuple) or len(out) != 3:
        raise FamilyShapeError(f"pre returned {_describe(out)}, expected a triple (state, qp, u_direct)")
    state1, qp, u_direct = out
    _same_state("pre", state1, state0)
    spec = family.qp(static)
    x = None
    if spec is not None:
        n, m = np.shape(spec.P)[0], np.shape(spec.A)[0]
        for field, size in (("q", n), ("l", m), ("u", m)):
            if not hasattr(qp, field):
                raise FamilyShapeError(
                    f"pre returned qp {_describe(qp)}, expected an object with q, l, u "
                    f"(the family's qp(static) is a QPSpec)"
                )
            _shape_of(f"pre's qp.{field}", getattr(qp, field), (size,), f"QPSpec.P is {n}x{n}, QPSpec.A is {m}x{n}")
        x = sds((n,), dtype)

    out = call("post", lambda st, ud, xx, us: family.post(static, consts, st, ud, xx, us), state1, u_direct, x, new)
    if not isinstance(out, tuple) or len(out) != 3:
        raise FamilyShapeError(f"post returned {_describe(out)}, expected a triple (state, u, aux)")
    state2, u, ax = out
    _same_state("post", state2, state0)
    _shape_of("post's u", u, (n_ax,), f"the actuator force per axis, plant.dof = {n_ax}")
    if not all(hasattr(ax, f) for f in Aux._fields):
        raise FamilyShapeError(
            f"post returned aux {_describe(ax)}, expected an Aux (mcengine.control.family.aux builds one)"
        )
    for field, shape in (("slack", ()), ("fallback", ()), ("d_hat", (n_ax,)), ("f_hat", ())):
        _shape_of(f"post's aux.{field}", getattr(ax, field), shape, "see mcengine.control.family.Aux")
