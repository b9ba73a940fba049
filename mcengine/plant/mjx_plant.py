"""The MJX plant (batched path): the same MJCF as :mod:`mcengine.plant.model`, put on the
device, stepped with ``mjx.step``; read / apply / step as pure functions of ``mjx.Data``.

MJX's constraint solver runs its Newton and line-search loops to the batch maximum
under ``vmap``, so they are capped per DOF (:data:`MJX_SOLVER`): for the frictionless
1-DOF contact one iteration is exact (MJX = MuJoCo C to ~1e-16 m); the 3-DOF elliptic
friction cone needs 3/6 (6e-8 m after 0.9 s of sliding contact, against 1.4e-5 m
with 1/4). Both are tested against MuJoCo C.

Stages MuJoCo C skips for this model are switched off in MJX too (:func:`disable_flags`):
MJX has no such test of its own and would run them as no-ops. The MuJoCo C model of the
reference path is left as it is.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mcengine.plant import fields
from mcengine.plant.mjcf import build_mjcf
from mcengine.plant.mjx_import import mjx
from mcengine.plant.model import Indices, indices

MJX_SOLVER = {1: (1, 4), 3: (3, 6)}  # (Newton iterations, line-search iterations) by DOF


def disable_flags(m: mujoco.MjModel) -> int:
    """MuJoCo disable flags (``mjDSBL_*``) for the stages of ``mjx.step`` that MuJoCo C skips
    on this model and MJX runs regardless: ``EULERDAMP``. MuJoCo C's Euler step adds the
    joints' damping implicitly (a second factorisation and solve of the mass matrix: three
    library calls a step in MJX) only if some joint has damping; MJX does it always. The
    plant's joints have none (``damping="0"``), so C takes the solver's ``qacc`` as it is,
    and with the flag MJX does the same (its trajectory moves by rounding, 7e-15 m over
    1.5 s of contact: ``benchmarks/plant_profile.py``).

    The other stages this model does not use (equality, friction loss, limits, springs,
    sensors) have no element in it, and MJX already leaves them out when tracing; clamping
    the unlimited controls compiles to nothing. Warm start is used (as in C)."""
    if np.any(m.dof_damping > 0):
        return 0
    return int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


@lru_cache(maxsize=64)
def mjx_model(plant) -> tuple[Any, Indices]:
    """(mjx.Model, Indices) of a plant point; same MJCF as the CPU path."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(plant))
    m.opt.iterations, m.opt.ls_iterations = MJX_SOLVER[plant.dof]
    m.opt.disableflags |= disable_flags(m)
    return mjx.put_model(m), indices(m, plant.dof)


def plant_batch(plants) -> tuple[Any, Any, Indices]:
    """One MJX model for a list of distinct plant points: ``(model, in_axes, idx)``.

    Plants that differ only in :data:`mcengine.plant.fields.KEYS` share their layout's
    model with the differing fields stacked on a leading axis (one row per plant,
    ``in_axes`` 0 on those leaves, None elsewhere); no model is compiled per plant.
    Plants of several layouts are compiled and stacked leaf by leaf
    (:func:`stack_models`). Row i of a batched leaf is ``plants[i]``'s.
    """
    layouts = list(dict.fromkeys(fields.layout(p) for p in plants))
    if len(layouts) > 1:
        stacked, axes = stack_models([with_fields(p) for p in plants])
        return stacked, axes, mjx_model(plants[0])[1]
    base, idx = mjx_model(layouts[0])
    per = [fields.model_fields(p) for p in plants]
    if len(plants) == 1:
        return _replace(base, per[0]), None, idx
    varying = {}
    for name in per[0]:
        col = np.stack([f[name] for f in per])
        if not (col == col[:1]).all():
            varying[name] = col
    # every field written: those the plants share too (the layout's model has the defaults)
    model = _replace(base, {**per[0], **varying})
    axes = _replace(jax.tree.map(lambda _: None, base), {k: 0 for k in varying})
    return model, axes, idx


def with_fields(plant):
    """The MJX model of one plant through its layout's model (== ``mjx_model(plant)``)."""
    model, _, _ = plant_batch([plant])
    return model


def _replace(model, values: dict):
    """``model`` with the named leaves replaced (``stat.x`` names model.stat's), in the
    leaves' own dtype (an int in_axes marker is left as it is)."""

    def cast(old, new):
        return new if isinstance(new, int) or old is None else jnp.asarray(new, dtype=jnp.asarray(old).dtype)

    top = {k: cast(getattr(model, k), v) for k, v in values.items() if not k.startswith("stat.")}
    stat = {k[5:]: cast(getattr(model.stat, k[5:]), v) for k, v in values.items() if k.startswith("stat.")}
    if stat:
        top["stat"] = model.stat.replace(**stat)
    return model.replace(**top)


def stack_models(models):
    """Stack distinct mjx models leaf by leaf: (model, in_axes) batching only what differs.

    MJX keeps some fields (geom types, ...) as static tree structure: models are
    grouped so that every model in one stack has the same structure.
    """
    treedefs = {jax.tree.structure(m) for m in models}
    if len(treedefs) != 1:
        raise ValueError("plant points with different MJX layouts (e.g. tip shapes) cannot share a batch")
    leaves0, treedef = jax.tree.flatten(models[0])
    all_leaves = [jax.tree.flatten(m)[0] for m in models]
    out, axes = [], []
    for i, leaf in enumerate(leaves0):
        vals = [lv[i] for lv in all_leaves]
        if all(np.array_equal(np.asarray(v), np.asarray(leaf)) for v in vals[1:]):
            out.append(leaf)
            axes.append(None)
        else:
            out.append(jnp.stack([jnp.asarray(v) for v in vals]))
            axes.append(0)
    return jax.tree.unflatten(treedef, out), jax.tree.unflatten(treedef, axes)


@jax.jit
def make_data(model):
    """A fresh ``mjx.Data`` of ``model``, as one compiled program (op by op, ``mjx.make_data``
    compiles a small program for each of its array operations in every new process)."""
    return mjx.make_data(model)


def reset(data, idx: Indices, tip0, s0, sdot0):
    """Initial ``mjx.Data`` of one episode from a fresh ``make_data`` template."""
    return data.replace(
        qpos=data.qpos.at[jnp.array(idx.tip_q)].set(tip0).at[jnp.array(idx.tissue_q)].set(s0),
        qvel=data.qvel.at[jnp.array(idx.tissue_v)].set(sdot0),
    )


def read(idx: Indices, data):
    """(p, v, s, sdot, bad) of one episode (``bad``: MJX has no reset warning; a blow-up
    shows as non-finite state, which the tick driver checks)."""
    return (
        data.qpos[jnp.array(idx.tip_q)],
        data.qvel[jnp.array(idx.tip_v)],
        data.qpos[jnp.array(idx.tissue_q)],
        data.qvel[jnp.array(idx.tissue_v)],
        jnp.asarray(False),
    )


def step(model, idx: Indices, data, u_cmd, servo):
    ctrl = data.ctrl.at[jnp.array(idx.tip_ctrl)].set(u_cmd).at[jnp.array(idx.servo_ctrl)].set(servo)
    return mjx.step(model, data.replace(ctrl=ctrl))


def tip_force(idx: Indices, data):
    return data.qfrc_constraint[jnp.array(idx.tip_v)]
