"""The MJX plant without the stage MuJoCo C skips (mjx_plant.disable_flags), and the
batched QP's loop forms (qp.batch.loop_forms), which change time, never an answer.

The trimmed MJX model against MuJoCo C is tests/test_equivalence.py's and tests/test_3dof.py's
(they step ``mjx_model``, which carries the flags); here: that the flag is set only where C
skips the stage, that the reference path's model is untouched and that setting the flag in C
changes nothing there either; and that the QP tier's one-loop and whole-batch forms give the
two-loop form's answers on the CPU.
"""

import jax

jax.config.update("jax_enable_x64", True)

import functools  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qp_helpers import previewed_mpc_qps  # noqa: E402

from mcengine.control import registry  # noqa: E402
from mcengine.params import Params, PlantParams  # noqa: E402
from mcengine.plant import mjx_plant  # noqa: E402
from mcengine.plant.mjcf import build_mjcf  # noqa: E402
from mcengine.plant.model import compile_model  # noqa: E402
from mcengine.qp import batch  # noqa: E402
from mcengine.qp.admm import ADMMSettings, ADMMState  # noqa: E402
from mcengine.rollout import tick  # noqa: E402

EULERDAMP = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
PLANTS = [PlantParams(dof=d, tip=t) for d in (1, 3) for t in ("capsule", "probe_box")]


@pytest.mark.parametrize("plant", PLANTS, ids=lambda p: f"{p.dof}dof-{p.tip}")
def test_eulerdamp_off_in_mjx_only(plant):
    m, _ = compile_model(plant)
    assert not np.any(m.dof_damping > 0)
    assert m.opt.disableflags == 0  # the reference path's model as the MJCF has it
    assert mjx_plant.disable_flags(m) == EULERDAMP
    mx, _ = mjx_plant.mjx_model(plant)
    assert int(mx.opt.disableflags) & EULERDAMP


def test_no_flag_where_a_joint_has_damping():
    xml = build_mjcf(PlantParams()).replace(
        'name="tip_z" type="slide" axis="0 0 1" damping="0"', 'name="tip_z" type="slide" axis="0 0 1" damping="0.01"'
    )
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.dof_damping.max() == pytest.approx(0.01)
    assert mjx_plant.disable_flags(m) == 0


@pytest.mark.parametrize("dof", [1, 3])
def test_the_flag_changes_nothing_in_mujoco_c(dof):
    """MuJoCo C skips the implicit damping itself when no joint has damping, so the flag
    leaves its trajectory bit for bit as it was (through contact, friction in 3-DOF)."""
    plant = PlantParams(dof=dof)
    runs = []
    for flags in (0, EULERDAMP):
        m, idx = compile_model(plant)
        m.opt.disableflags |= flags
        d = mujoco.MjData(m)
        d.qpos[idx.tip_q[0]] = 2e-3
        out = []
        for k in range(1500):
            d.ctrl[:] = 0.0
            d.ctrl[idx.tip_ctrl[0]] = -0.02 * (1.0 + 0.5 * np.sin(2 * np.pi * k / 400.0))
            if dof == 3:
                d.ctrl[idx.tip_ctrl[1]] = 2e-3 * np.sin(2 * np.pi * k / 300.0)
            mujoco.mj_step(m, d)
            out.append(np.concatenate([d.qpos, d.qvel, d.qfrc_constraint]))
        runs.append(np.asarray(out))
    assert np.abs(runs[0][:, len(d.qpos) + len(d.qvel) + idx.tip_v[0]]).max() > 1e-3, "must reach contact"
    np.testing.assert_array_equal(runs[0], runs[1])


def test_loop_forms_by_platform(monkeypatch):
    assert batch.loop_forms(120, 30, "cpu") == (True, False)
    assert batch.loop_forms(100_000, 25_000, "cpu") == (True, False)
    small, whole = batch.loop_forms(120, 30, "gpu")
    assert small is (30 > batch.ONE_LOOP_ROWS) and whole is (120 <= batch.WHOLE_TIER_ROWS)
    assert batch.loop_forms(100_000, 25_000, "gpu")[0]  # large buffers keep their small passes
    monkeypatch.setattr(batch, "ONE_LOOP_ROWS", 1024)
    monkeypatch.setattr(batch, "WHOLE_TIER_ROWS", 1000)
    assert batch.loop_forms(120, 30, "gpu") == (False, True)
    assert batch.loop_forms(10_000, 2_500, "gpu") == (True, False)
    assert batch.loop_forms(120, 30, "cpu") == (True, False)


@functools.cache
def _synthetic(n=40):
    """1-DOF MPC QPs from random initial errors about a previewed motion: most constrained."""
    st = tick.make_structure(Params(), registry.get("preview_mpc"))
    P, A = st.qp[:2]
    q, l, u = previewed_mpc_qps(n, seed=1)
    bf = batch.batch_setup(jnp.asarray(P), jnp.asarray(A), ADMMSettings(rho=0.03))
    cold = ADMMState(np.zeros((n, P.shape[0])), np.zeros((n, A.shape[0])), np.zeros((n, A.shape[0])))
    cache = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), batch.empty_cache(P.shape[0], A.shape[0]))
    return bf, q, l, u, cold, cache


@functools.partial(jax.jit, static_argnames=("small_passes", "whole_tier", "looped_rounds_after"))
def _solve(bf, q, l, u, warm, cache, small_passes, whole_tier, looped_rounds_after=None):
    return batch.solve_batch(
        bf,
        q,
        l,
        u,
        warm,
        capacity=7,
        cache=cache,
        small_passes=small_passes,
        whole_tier=whole_tier,
        inverse=False,
        looped_rounds_after=looped_rounds_after,
    )


@pytest.mark.slow
def test_loop_forms_give_the_same_answers():
    """Two loops (the CPU's form), one loop of full passes, and the tier on the whole batch
    (the GPU's forms at small batches), with its rounds after the first one or two in a
    ``while`` loop, on QPs where the tier answers more rows than the buffer (7 rows) holds:
    the same answers, warm starts and factor caches, bit for bit. (Five compiles of the
    tier: minutes on a loaded 2-core CPU; the default run checks the pass structure itself,
    below.)"""
    bf, q, l, u, warm, cache = _synthetic()
    ref = _solve(bf, q, l, u, warm, cache, True, False)
    accepted = int(np.asarray(ref.cache.side[:, 0] != 2).sum())
    print(f"\n{accepted}/40 answered by the tier, {int(np.asarray(ref.used_admm).sum())} by the ADMM")
    assert accepted > 7
    for forms in ((False, False), (False, True), (False, True, 1), (False, True, 2)):
        r = _solve(bf, q, l, u, warm, cache, *forms)
        for a, b in zip(jax.tree.leaves(r), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("n_masked", [0, 3, 11, 40])
def test_compacted_passes_do_not_change_the_answer(n_masked):
    """``_compacted``'s forms (two loops, one loop, one select over the batch) give the same
    rows: none masked, fewer than a small pass, several full passes, all; ``fn`` sees only
    real rows where it writes, and the rows not masked keep their outputs."""
    B, cap = 40, 8
    rng = np.random.default_rng(n_masked)
    mask = np.zeros(B, bool)
    mask[rng.permutation(B)[:n_masked]] = True
    x = rng.normal(size=(B, 3))
    out0 = (np.full((B, 3), -1.0), np.zeros(B, np.int32))

    def fn(rows, valid):
        return jnp.sin(rows) * 2.0 + rows.sum(-1, keepdims=True), valid.astype(jnp.int32) * 7

    run = jax.jit(
        lambda m, x, c, small: batch._compacted(fn, m, c, (x,), out0, small_passes=small), static_argnums=(2, 3)
    )
    ref = run(mask, x, cap, True)
    want = np.where(mask[:, None], np.sin(x) * 2.0 + x.sum(-1, keepdims=True), -1.0)
    np.testing.assert_allclose(np.asarray(ref[0]), want, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(np.asarray(ref[1]), np.where(mask, 7, 0))
    for c, small in ((cap, False), (B, True)):
        got = run(mask, x, c, small)
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
