"""Reverse mode through a checkpointed scan (mcengine.rollout.batched.checkpointed, _scan;
mcengine.studies.derivatives.diff_fns's ``checkpoint``).

Default run (cheap, no rollout compiled): the segmented scan gives the plain scan's values
and gradients, with and without a tail, on a small nonlinear recursion; its compiled
gradient's temporary memory grows as about √T where the plain scan's grows as T (XLA's
``memory_analysis`` of the compiled program: deterministic, not a timing); the default
segment length and the refusals. Slow (compiles of the 1-DOF preview MPC's reverse-mode
derivative: minutes each on 2 cores): checkpointed reverse mode equals plain reverse mode
and forward mode on 2 episodes of 0.1 s, and its memory is sublinear in the rollout's length.

Tolerances. The segmented scan runs the same ticks in the same order, so values and
gradients agree to float64 rounding: 1e-12 relative on the recursion, 1e-10 on the rollout
(a 100-tick MJX rollout whose reverse pass re-runs each segment's ticks inside another
loop, which XLA may fuse differently: a few hundred ulps). Reverse against forward mode:
1e-9 relative, atol 1e-12, as tests/test_gradient.py's reverse-equals-forward test.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mcengine.rollout import batched  # noqa: E402
from mcengine.studies import derivatives as D  # noqa: E402

N = 32  # width of the recursion's state


def _recursion(T: int, segment: int | None, record: bool = True):
    """loss(x0, w): a T-step nonlinear recursion through :func:`batched._scan`, whose
    per-step residuals (tanh's output, the step's inputs) are what reverse mode stores;
    ``record``: each step also outputs a number (as ``mcengine run``'s trace), which the
    loss reads."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(N, N)) / np.sqrt(N))

    def body(carry, k):
        x, s = carry
        x = jnp.tanh(a @ x * w_scale(k) + 0.1 * jnp.sin(x)) + 0.01 * k / T
        return (x, s + jnp.sum(x * x)), (x[0] if record else None)

    def w_scale(k):
        return 1.0 + 0.1 * jnp.cos(0.01 * k)

    def loss(x0, w):
        (x, s), ys = batched._scan(body, (x0 * w, jnp.zeros(())), T, segment)
        return s + jnp.sum(x) + (jnp.sum(ys**2) if record else 0.0)

    return loss


def _x0():
    return jnp.asarray(np.random.default_rng(1).normal(size=N))


@pytest.mark.parametrize("T,segment", [(60, 6), (61, 7), (5, 8)])  # no tail, a tail, only a tail
def test_segmented_scan_gives_the_plain_values_and_gradients(T, segment):
    x0, w = _x0(), jnp.asarray(0.7)
    plain, seg = _recursion(T, None), _recursion(T, segment)
    both = jax.jit(lambda x, v: (plain(x, v), seg(x, v)))
    y_plain, y_seg = both(x0, w)
    np.testing.assert_allclose(y_seg, y_plain, rtol=1e-12)
    grads = jax.jit(lambda x, v: (jax.grad(plain, (0, 1))(x, v), jax.grad(seg, (0, 1))(x, v)))
    g_plain, g_seg = grads(x0, w)
    for a, b in zip(g_seg, g_plain):
        assert np.all(np.isfinite(b)) and np.any(b != 0)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def _grad_temp_bytes(T: int, segment: int | None) -> int:
    loss = _recursion(T, segment, record=False)
    exe = jax.jit(jax.grad(loss)).lower(_x0(), jnp.asarray(0.7)).compile()
    return int(exe.memory_analysis().temp_size_in_bytes)


def test_checkpointed_gradient_memory_grows_as_the_root_of_the_length():
    """T and 4T: the plain scan's stored residuals grow 4x (linear), the checkpointed
    scan's ~2x (T / L carries + L steps' residuals, L ~ √T: √4 = 2)."""
    T = 400
    plain = [_grad_temp_bytes(t, None) for t in (T, 4 * T)]
    ck = [_grad_temp_bytes(t, batched.segment_length(t)) for t in (T, 4 * T)]
    assert plain[1] / plain[0] > 3.5  # the plain scan: linear in T
    assert ck[1] / ck[0] < 2.5  # checkpointed: ~ √T
    assert ck[1] < plain[1] / 10


def test_default_segment_is_a_divisor_near_the_root():
    for T in (100, 750, 800, 3000, 6000):
        L = batched.segment_length(T)
        root = np.sqrt(T)
        assert T % L == 0 and root / 2 <= L <= 2 * root + 1, (T, L)
    assert batched.segment_length(3000) == 50 and batched.segment_length(750) == 25
    for T in (97, 3001):  # no divisor near the root: ⌈√T⌉ and a tail
        assert batched.segment_length(T) == int(np.ceil(np.sqrt(T)))
    assert batched.segment_length(1) == 1


def test_refusals():
    with pytest.raises(TypeError, match="not a batched rollout"):
        batched.checkpointed(lambda *a: None)
    for bad in (0, -3, 2.5, True, "yes"):
        with pytest.raises(ValueError, match="checkpoint"):
            D.diff_fns(lambda *a: None, (("rms_e_free_um",), 1, False), None, bad)
    with pytest.raises(ValueError, match="at least one tick"):
        batched._scan(lambda c, k: (c, None), 0.0, 10, 0)


# ------------------------------------------------------------------ the real rollout (slow)

DEMO = "configs/gradient_demo.yaml"
SHORT = [
    "duration_s=0.1",
    "task.free_window_s=[0.05,0.1]",
    "seeds.count=2",
    "controller.solver=unconstrained",  # the closed-form gain, as the memory figures of the log
]
OUTPUTS = ("rms_e_free_um",)
PARAMETERS = ("sensor.noise_um", "controller.kf_q_um")


def _specs(overrides):
    from mcengine.config.load import load_config
    from mcengine.config.plan import make_plan

    return list(make_plan(load_config(DEMO, overrides)).episodes)


@pytest.mark.slow  # three compiles (forward, reverse, checkpointed reverse) of a 1-DOF rollout: minutes on 2 cores
def test_checkpointed_reverse_equals_plain_reverse_and_forward():
    from mcengine.rollout.precision import float64

    @float64
    def run():
        specs = _specs(SHORT)
        assert len(specs) == 2 and specs[0].controller == "preview_mpc"
        base = D.prepare(specs)
        flt0, ints0, layout = D.split(base.args)
        p0 = specs[0].params
        key = (OUTPUTS, p0.plant.dof, p0.task.hover_only)
        _, forward, reverse = D.diff_fns(base.fn.fn, key, layout, None)
        reverse_ck = D.diff_fns(base.fn.fn, key, layout, "auto")[2]
        assert batched.segment_length(int(round(p0.duration_s / p0.plant.timestep_s))) == 10
        y, st, g = reverse(flt0, ints0)
        y_ck, st_ck, g_ck = reverse_ck(flt0, ints0)
        assert np.all(np.asarray(st) == 0)
        np.testing.assert_allclose(np.asarray(y_ck), np.asarray(y), rtol=1e-12)
        B, M = np.asarray(y).shape
        moved = 0
        for a, b in zip(g_ck, g):
            a, b = np.asarray(a), np.asarray(b)
            np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
            ok = np.isfinite(b)
            moved += int(np.count_nonzero(b[ok]))
            scale = np.abs(b[ok]).max() if ok.any() else 0.0
            np.testing.assert_allclose(a[ok], b[ok], rtol=1e-10, atol=1e-10 * scale)
        assert moved > 0
        for path in PARAMETERS:  # each parameter's tangent of the construction, as batch_jacobian builds it
            ends = [D.split(D.prepare(D.shifted(specs, path, k, 1e-3)).args)[0] for k in (1, -1)]
            tangent = [D.secant(a, b, 2.0) for a, b in zip(*ends)]
            _, _, dy = forward(flt0, ints0, D.directions([tangent]))
            dy = dy[0]
            dy = np.asarray(dy)
            assert np.all(np.abs(dy) > 0), path
            np.testing.assert_allclose(D.contract(g_ck, tangent, B, M), dy, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(D.contract(g, tangent, B, M), dy, rtol=1e-9, atol=1e-12)

    run()


def _reverse_temp_bytes(duration_s: float, checkpoint) -> int:
    """The compiled reverse function's temporaries for the bench's memory problem
    (mcengine.bench.optimize_step.memory: 2 scenario episodes, rms_e_contact_um)."""
    from mcengine.bench import optimize_step as ob
    from mcengine.studies import optimize as opt

    config = ob._config(duration_s, 2, "gradient", solver=ob.MEMORY_SOLVER)
    _, box, sc, x0 = ob._problem(config)
    specs = opt.candidate_specs(opt._base(config), "preview_mpc", box.point(x0), sc)
    base = D.prepare(specs)
    flt, ints, layout = D.split(base.args)
    p0 = specs[0].params
    key = (("rms_e_contact_um",), p0.plant.dof, p0.task.hover_only)
    reverse = D.diff_fns(base.fn.fn, key, layout, checkpoint)[2]
    return int(reverse.lower(flt, ints).compile().memory_analysis().temp_size_in_bytes)


@pytest.mark.slow  # three compiles of the reverse-mode derivative (750 and 3 000 ticks): minutes each on 2 cores
def test_checkpointed_reverse_memory_is_sublinear_in_the_rollout_length():
    """750 and 3 000 ticks (segments of 25 and 50): the checkpointed reverse function's
    temporaries grow ~2x for 4x the ticks; the plain one's at 3 000 ticks are many times
    larger (18.7 kB a tick and episode)."""
    from mcengine.rollout.precision import float64

    short, long_ = (float64(_reverse_temp_bytes)(d, "auto") for d in (0.75, 3.0))
    assert long_ / short < 2.5
    plain = float64(_reverse_temp_bytes)(3.0, None)
    assert plain > 10 * long_
