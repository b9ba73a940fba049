"""Preparing a batch (``batched.prepare_group``): per-point constants on the host, one vmap
of ``tick.initial_from`` over all episodes of a group.

* Several distinct non-plant points (sensor noise and latency, cardiac phase, KF
  tuning, broadband/ectopic, both ``sensor.prehistory`` choices, two controllers of one
  family; a 3-DOF pair) prepared together give the same world constants, controller
  constants and initial carry, leaf for leaf and bit for bit, as each point prepared
  alone.
* ``tick.initial_from`` of ``point_consts`` equals the former formula, op by op (the
  surface drawn with Python-float bounds, everything built eagerly from ``Params``), and
  ``observers.exo_consts`` (one jitted call for its tables) equals the former eager ops.
* The compiled init both paths run (:func:`tick.initial_batch`; the CPU path's
  ``tick.initial`` is a batch of one) equals that op-by-op evaluation up to XLA's
  contraction of multiply-adds (≤ 1e-13 relative on the float leaves, every other leaf
  bit for bit), and the CPU path's initial state is the batched path's row bit for bit.
* The kept constants (``observers.exo_consts``' tables, ``fields.model_fields``) are what a
  fresh computation gives, bit for bit, read-only, and kept apart per precision.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine import metrics
from mcengine.config.paths import with_param
from mcengine.control import exosystem as exo
from mcengine.control import family as fam
from mcengine.control import observers as obs
from mcengine.control import registry
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.rollout import batched, tick
from mcengine.scenario import sensor as sens
from mcengine.scenario import surface as surf

UM = 1e-6


def _args(prep):
    """(ec, cc, carry) of a prepared group: the per-episode leaves."""
    return jax.tree.leaves(prep.args[1:4])


def _assert_rows_equal(together, alone, j):
    for x, y in zip(_args(together), _args(alone)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape[1:] == y.shape[1:]
        np.testing.assert_array_equal(x[j], y[0])


def _check_together_equals_alone(specs):
    together = batched.prepare_group(specs, specs[0].params)
    assert len(_args(together)) > 0
    for j, s in enumerate(together.specs):
        alone = batched.prepare_group([s], specs[0].params)
        _assert_rows_equal(together, alone, j)


def test_distinct_points_together_equal_alone_1dof():
    base = Params()
    points = [
        base,
        base.model_copy(update={"sensor": base.sensor.model_copy(update={"noise_um": 2.0})}),
        base.model_copy(update={"surface": base.surface.model_copy(update={"phase_c": 1.3})}),
        base.model_copy(update={"controller": base.controller.model_copy(update={"kf_q_um": 0.4})}),
        base.model_copy(update={"sensor": base.sensor.model_copy(update={"latency_ms": 12.0})}),
        base.model_copy(update={"surface": base.surface.model_copy(update={"broadband_um": 10.0, "ectopic": True})}),
        base.model_copy(update={"sensor": base.sensor.model_copy(update={"prehistory": "true_motion"})}),
    ]
    specs = [
        EpisodeSpec(len(points) * 2 * k + 2 * i + j, c, seed, p)
        for k, seed in enumerate((0, 3))
        for i, p in enumerate(points)
        for j, c in enumerate(("full", "neither"))
    ]
    assert len(batched.groups(specs)) == 1
    _check_together_equals_alone(specs)


def test_distinct_points_together_equal_alone_3dof():
    base = Params.model_validate({"plant": {"dof": 3}})
    other = Params.model_validate(
        {
            "plant": {"dof": 3},
            "surface": {"slip_x_um": 80.0, "phase_c": 0.4},
            "sensor": {"noise_um": 3.0},
            "controller": {"kf_q_lat_um": 0.5},
        }
    )
    specs = [EpisodeSpec(i, "coupled_soft", s, p) for i, (p, s) in enumerate(((base, 0), (other, 0), (other, 5)))]
    _check_together_equals_alone(specs)


# --------------------------------------------------------------------------- the former formulas


def _old_draw_surface(p, key_bb, key_ect, contact_window, Ts):
    f0 = p.f_c_hz * (1.0 + p.detune)
    f1 = p.drift_to_hz if p.drift else f0
    kf, kp = jax.random.split(key_bb)
    lo, hi = p.broadband_band_hz
    bb_freq = jax.random.uniform(kf, (surf.N_BROADBAND,), minval=lo, maxval=hi)
    bb_phase = jax.random.uniform(kp, (surf.N_BROADBAND,), maxval=2 * jnp.pi)
    bb_amp = jnp.full((surf.N_BROADBAND,), p.broadband_um * UM * jnp.sqrt(2.0 / surf.N_BROADBAND))
    c0, c1 = contact_window
    ect_t = jax.random.uniform(key_ect, (), minval=c0 + 0.5, maxval=max(c0 + 0.5, c1 - 0.5))
    f = jnp.asarray
    assert p.kind == "harmonic"
    return surf.SurfaceTrue(
        a0=f(p.a0_um * UM),
        f_c0=f(f0),
        f_c1=f(f1),
        t_drift0=f(p.drift_window_s[0]),
        t_drift1=f(p.drift_window_s[1]),
        a_c=f(p.a_c_um * UM),
        a_2c=f(p.a_2c_um * UM),
        f_r=f(p.f_r_hz),
        a_r=f(p.a_r_um * UM),
        psi_c=f(p.phase_c),
        psi_2c=f(p.phase_2c),
        psi_r=f(p.phase_r),
        slip_x=f(p.slip_x_um * UM),
        slip_y=f(p.slip_y_um * UM),
        slip_phase=f(p.slip_phase),
        bb_amp=bb_amp,
        bb_freq=bb_freq,
        bb_phase=bb_phase,
        ect_amp=f(p.ectopic_um * UM if p.ectopic else 0.0),
        ect_t=ect_t,
        ect_width=f(p.ectopic_width_s),
        rec=jnp.zeros((3, 0)),
        rec_period=f(1.0),
    )


def _old_initial(S, params, cc, seed):
    key = tick.episode_key(seed)
    s = _old_draw_surface(
        params.surface,
        tick.stream(key, tick.STREAM_BROADBAND),
        tick.stream(key, tick.STREAM_ECTOPIC),
        params.task.contact_window_s,
        params.plant.timestep_s,
    )
    Ts_ms = params.plant.timestep_s * 1e3
    sc = sens.SensorConsts(
        jnp.asarray(int(round(params.sensor.latency_ms / Ts_ms))),
        jnp.asarray(int(round(1000.0 / params.sensor.rate_hz / Ts_ms))),
        jnp.asarray(params.sensor.noise_um * 1e-6),
    )
    ec = tick.EpisodeConsts(
        s,
        sc,
        jnp.asarray(params.sensor.tip_noise_um * 1e-6),
        key,
        jnp.asarray(metrics.windows(params.task)),
        jnp.asarray(params.task.shear_budget_mm_s * 1e-3),
        jnp.asarray(params.sensor.force_noise_mN * 1e-3),
    )
    s0 = surf.surface(ec.surface, jnp.asarray(0.0), S.dof)
    tip0 = s0.at[0].add(params.task.start_gap_mm * 1e-3)
    if params.sensor.prehistory == "true_motion":
        past = S.Ts * (jnp.arange(sens.BUFFER) - sens.BUFFER)
        ss = sens.sensor_init(s0, jax.vmap(lambda t: surf.surface(ec.surface, t, S.dof), out_axes=1)(past))
        sdot0 = jax.jacfwd(lambda t: surf.surface(ec.surface, t, S.dof))(jnp.asarray(0.0))
    else:
        ss = sens.sensor_init(s0)
        sdot0 = jnp.zeros_like(s0)
    z = jnp.zeros_like(tip0)
    cs = S.family.init(S.static, cc, fam.Obs(jnp.asarray(0), jnp.asarray(0.0), tip0, z, s0, jnp.asarray(True), z))
    dc = tick.shared_consts(S, cc, sc)  # the family's Shared state (the KF's p0 I per axis)
    ds = None if dc is None else tick.shared_init(S, dc)
    ts = tick.TickState(cs, ss, jnp.asarray(tick.STATUS_OK), jnp.asarray(jnp.nan, tip0.dtype), ds)
    return ec, ts, tip0, s0, sdot0


CASES = [
    ("preview_mpc", {}),
    (
        "neither",
        {
            "surface": {"broadband_um": 20.0, "ectopic": True, "drift": True, "phase_c": 1.1, "a0_um": 40.0},
            "sensor": {"noise_um": 2.0, "latency_ms": 13.0, "tip_noise_um": 0.5},
        },
    ),
    (
        "preview_only",
        {
            "sensor": {"prehistory": "true_motion", "rate_hz": 500.0},
            "surface": {"broadband_um": 5.0, "ectopic": True, "detune": 0.1},
        },
    ),
    ("preview_ekf", {"task": {"start_gap_mm": 1.5, "shear_budget_mm_s": 0.5}}),
    (
        "coupled_soft",
        {
            "plant": {"dof": 3},
            "surface": {"slip_x_um": 80.0, "broadband_um": 4.0},
            "sensor": {"prehistory": "true_motion"},
        },
    ),
]


def _case(controller, update):
    params = Params.model_validate(update)
    spec = registry.get(controller, params.plant.dof)
    S = tick.make_structure(params, spec)
    return params, spec, S, spec.family.consts(params, S.static, spec.switches)


def _eager_initial(S, params, cc, seed):
    return tick.initial_from(S, tick.point_consts(params), cc, jnp.asarray(seed), params.sensor.prehistory)


@pytest.mark.parametrize("controller, update", CASES)
def test_initial_equals_former_formula(controller, update):
    params, _, S, cc = _case(controller, update)
    for seed in (0, 11):
        new, old = _eager_initial(S, params, cc, seed), _old_initial(S, params, cc, seed)
        assert jax.tree.structure(new) == jax.tree.structure(old)
        for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(old)):
            assert np.asarray(x).dtype == np.asarray(y).dtype
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("controller, update", CASES)
def test_compiled_initial_equals_eager_to_rounding(controller, update):
    params, _, S, cc = _case(controller, update)
    for seed in (0, 11):
        new, eager = tick.initial(S, params, cc, seed), _eager_initial(S, params, cc, seed)
        assert jax.tree.structure(new) == jax.tree.structure(eager)
        for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(eager)):
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape
            if np.issubdtype(x.dtype, np.floating):
                np.testing.assert_allclose(x, y, rtol=1e-13, atol=0)
            else:
                np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("controller, update", CASES)
def test_cpu_initial_is_the_batched_row(controller, update):
    """The CPU path's initial state (``tick.initial``) is row j of a prepared batch, bit
    for bit: world constants, the family's state and the sensor's buffer."""
    params, _, S, cc = _case(controller, update)
    specs = [EpisodeSpec(i, controller, seed, params) for i, seed in enumerate((4, 0, 11))]
    prep = batched.prepare_group(specs, params)
    ec_b, carry = prep.args[1], prep.args[3]
    for j, s in enumerate(prep.specs):
        ec, ts, *_ = tick.initial(S, params, cc, s.seed)
        row = lambda t: [np.asarray(x)[j] for x in jax.tree.leaves(t)]  # noqa: E731
        for x, y in zip(jax.tree.leaves((ec, ts.cs, ts.ss)), row((ec_b, carry.ts.cs, carry.ts.ss))):
            np.testing.assert_array_equal(np.asarray(x), y)


def test_uniform_array_bounds_equal_float_bounds():
    """The surface's draws take their bounds as (batched) arrays now: same bits as floats."""
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    for lo, hi in ((0.5, 6.0), (3.5, 7.5), (0.1, 0.1 + 1e-9)):
        a = jax.vmap(lambda k: jax.random.uniform(k, (24,), minval=lo, maxval=hi))(keys)
        b = jax.vmap(lambda k, x, y: jax.random.uniform(k, (24,), minval=x, maxval=y))(
            keys, np.full(8, lo), np.full(8, hi)
        )
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_exo_tables_equal_eager_ops():
    rng = np.random.default_rng(0)
    for _ in range(20):
        f_c, f_r, tau = rng.uniform(0.5, 3.0), rng.uniform(0.1, 0.5), rng.uniform(0.0, 0.1)
        Ts, h = float(rng.choice([5e-4, 1e-3, 2e-3])), int(rng.integers(2, 60))
        om = exo.omegas_from(f_c, f_r)
        rows_p, rows_v = exo.preview_rows(om, tau + Ts * jnp.arange(h + 1))
        new = obs._exo_tables(f_c, f_r, tau + Ts * np.arange(h + 1), Ts)
        for x, y in zip(new, (exo.transition(om, Ts), rows_p, rows_v)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_kept_exo_tables_are_a_fresh_computation():
    p = Params.model_validate({"surface": {"f_c_hz": 1.3}, "controller": {"latency_ms": 14.0}})
    h = p.controller.horizon
    tau, Ts = p.controller.latency_ms * 1e-3, p.plant.timestep_s
    with jax.enable_x64(True):
        obs._exo_tables_host.cache_clear()
        kept = [obs.exo_consts(p, h) for _ in range(2)]
        assert obs._exo_tables_host.cache_info().hits == 1
        fresh = obs._exo_tables(p.surface.f_c_hz, p.surface.f_r_hz, tau + Ts * np.arange(h + 1), Ts)
    for k in kept:
        for x, y in zip((k.phi, k.rows_p, k.rows_v), fresh):
            np.testing.assert_array_equal(x, np.asarray(y))
            assert x.dtype == np.float64 and not x.flags.writeable
    # the tables computed in float32 are kept apart from the float64 ones
    with jax.enable_x64(False):
        single = obs.exo_consts(p, h)
    assert obs._exo_tables_host.cache_info().misses == 2
    assert not np.array_equal(single.rows_p, kept[0].rows_p)


def test_kept_model_fields_are_a_fresh_computation():
    from mcengine.plant import fields

    a = Params.model_validate({"plant": {"mass_ratio": 1.3}}).plant
    b = Params.model_validate({"plant": {"mass_ratio": 1.3}}).plant  # equal, another object
    fields._model_fields.cache_clear()
    first, again = fields.model_fields(a), fields.model_fields(b)
    assert fields._model_fields.cache_info().hits == 1
    fields._model_fields.cache_clear()
    fresh = fields.model_fields(a)
    other = fields.model_fields(Params.model_validate({"plant": {"mass_ratio": 1.4}}).plant)
    assert first.keys() == fresh.keys() == again.keys()
    for k in fresh:
        np.testing.assert_array_equal(first[k], fresh[k])
        np.testing.assert_array_equal(again[k], fresh[k])
        assert not first[k].flags.writeable
    assert not np.array_equal(other["body_mass"], fresh["body_mass"])


def test_by_identity_keeps_a_value_for_the_very_arguments():
    from mcengine.memo import ByIdentity

    calls = []
    kept = ByIdentity(lambda a, n: calls.append((a, n)) or (a.plant.mass_ratio, n), maxsize=2)
    p = Params.model_validate({"plant": {"mass_ratio": 1.3}})
    q = Params.model_validate({"plant": {"mass_ratio": 1.3}})  # equal, another object
    assert kept(p, 1) == kept(p, 1) == (1.3, 1)
    assert (kept.hits, kept.misses) == (1, 1)
    kept(q, 1)  # looked up by identity: computed again
    kept(p, 2)  # numbers by value
    assert (kept.hits, kept.misses) == (1, 3)
    kept(p, 1)  # the oldest of three went (maxsize 2)
    assert (kept.hits, kept.misses) == (1, 4) and len(calls) == 4


def test_the_collector_is_paused_inside_and_restored_after():
    import gc

    from mcengine import collector

    assert gc.isenabled()
    with collector.paused():
        with collector.paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # the outer context still holds it
    assert gc.isenabled()
    gc.disable()  # off before: off after
    try:
        with collector.paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()
    with pytest.raises(RuntimeError):
        with collector.paused():
            raise RuntimeError
    assert gc.isenabled()


def test_kept_world_constants_and_plants_are_a_fresh_computation():
    """A derivative's shifted set-up of a controller parameter reuses the base's world
    constants, layout and plant batch (the same section instances): its arguments are those
    of a set-up that keeps nothing."""
    from mcengine.plant import fields
    from mcengine.studies import derivatives

    base = Params.model_validate({"duration_s": 0.05})
    points = [base.model_copy(update={"plant": base.plant.model_copy(update={"mass_ratio": m})}) for m in (0.8, 1.2)]
    specs = [EpisodeSpec(i, "preview_mpc", i, points[i % 2]) for i in range(4)]
    memos = (tick._point_consts, batched._plant_rows, batched._stacked_kept, fields._layout)
    for memo in memos:
        memo.cache_clear()
    derivatives.prepare(specs)
    shifted = derivatives.shifted(specs, "controller.kf_q_um", 1, 1e-3)
    assert shifted[0].params.plant is specs[0].params.plant  # the untouched sections are the base's
    assert shifted[0].params.controller is shifted[1].params.controller  # the moved one validated once
    q = specs[0].params.controller.kf_q_um
    assert shifted[0].params == with_param(specs[0].params, {"controller.kf_q_um": q + derivatives.step_of(q, 1e-3)})
    kept = derivatives.prepare(shifted)
    assert all(memo.hits > 0 for memo in memos)
    for memo in memos:
        memo.cache_clear()
    fresh = derivatives.prepare(derivatives.shifted(specs, "controller.kf_q_um", 1, 1e-3))
    a, b = jax.tree.leaves(kept.args), jax.tree.leaves(fresh.args)
    assert len(a) == len(b) and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))
    pc = tick.point_consts(specs[0].params)
    assert not [x for x in jax.tree.leaves(pc) if isinstance(x, np.ndarray) and x.flags.writeable]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_prepared_args_are_device_arrays_of_the_run_dtype(dtype):
    """No host (NumPy) leaf reaches the compiled call: `mcengine bench` runs the AOT
    executable outside the float64 context, where a float64 NumPy leaf would be cast to
    float32 and rejected."""
    p = Params.model_validate({"duration_s": 0.1, "dtype": dtype})
    prep = batched.prepare_group([EpisodeSpec(0, "preview_mpc", 0, p)], p)
    leaves = jax.tree.leaves(prep.args)
    assert leaves and not [x for x in leaves if isinstance(x, np.ndarray)]
    # the world, controller and carry leaves (MJX keeps its rendering fields in float32)
    ours = jax.tree.leaves(prep.args[1:])
    assert {str(x.dtype) for x in ours if jnp.issubdtype(x.dtype, jnp.floating)} == {dtype}


def test_admm_buffer_is_a_fraction_of_each_shard():
    """``controller.admm_buffer`` sizes the ADMM buffer of the batch one device runs: 50
    episodes at 0.25 are 13 rows on one device, 7 per shard on two (25 each) and 4 on
    four (13 each, the batch padded to 52); 1.0 is one full pass."""
    assert batched.admm_capacity(0.25, 50) == 13
    assert batched.admm_capacity(0.25, 50, 2) == 7
    assert batched.admm_capacity(0.25, 50, 4) == 4
    assert batched.admm_capacity(0.01, 3) == 1
    assert batched.admm_capacity(1.0, 50, 2) is None


@pytest.mark.parametrize("n, k", [(30, 2), (7, 4), (6, 4), (150, 2), (1, 2)])
def test_sharded_batch_order_samples_every_point(n, k):
    """On ``k`` devices the batch order is a permutation of the episodes whose contiguous
    shards each take a strided sample: with the group's episodes in runs of points (five
    noise levels, say), every full shard holds episodes of every point (within one)."""
    perm = batched._interleaved(n, k)
    assert sorted(perm) == list(range(n))
    shard = -(-n // k)
    points = 5 if n >= 5 * k else 1
    point_of = [i * points // n for i in range(n)]  # runs of consecutive episodes
    for d in range(k):
        block = [point_of[i] for i in perm[d * shard : (d + 1) * shard]]
        if len(block) == shard and shard >= points:
            counts = [block.count(p) for p in range(points)]
            assert max(counts) - min(counts) <= 1, (d, counts)


def test_initial_batch_over_several_chunks_equals_each_episode_alone(monkeypatch):
    """A batch of full chunks and a short last one (``tick.INIT_CHUNK`` set to 4, 10
    episodes): every episode's initial state is its batch-of-one state, bit for bit."""
    monkeypatch.setattr(tick, "INIT_CHUNK", 4)
    tick._initial_program.cache_clear()
    params, _, S, cc = _case(*CASES[0])
    pc = tick.point_consts(params)
    n = 10
    stack = lambda t: jax.tree.map(lambda x: np.stack([np.asarray(x)] * n), t)  # noqa: E731
    seeds = np.arange(100, 100 + n)
    batch = tick.initial_batch(S, stack(pc), stack(cc), seeds, params.sensor.prehistory)
    one = lambda t: jax.tree.map(lambda x: np.asarray(x)[None], t)  # noqa: E731
    for j in range(n):
        alone = tick.initial_batch(S, one(pc), one(cc), seeds[j : j + 1], params.sensor.prehistory)
        for x, y in zip(jax.tree.leaves(batch), jax.tree.leaves(alone)):
            assert x.shape[0] == n
            np.testing.assert_array_equal(x[j], y[0])
    tick._initial_program.cache_clear()


def test_batched_rows_of_ok_and_failed_episodes():
    """Rows from a final carry: a failed episode has its status, its failure time, the ticks
    it completed and NaN metrics; an ok one its metrics; ADMM share = ADMM ticks / ticks;
    rows past the specs (device padding) are not read."""
    p = Params.model_validate({"duration_s": 0.01})
    specs = [EpisodeSpec(i, "full", i, p) for i in range(3)]
    prep = batched.prepare_group(specs, p)
    final = prep.fn(*prep.args)
    names = metrics.metric_columns(1)
    ok = batched._rows(final, prep.specs)
    n = tick.n_steps(p)
    status = np.asarray([tick.STATUS_OK, tick.STATUS_DIVERGED, tick.STATUS_QP_INFEASIBLE, tick.STATUS_OK])
    t_fail = np.asarray([np.nan, 4 * p.plant.timestep_s, 7 * p.plant.timestep_s, np.nan])
    n_admm = np.asarray([3, 2, 1, 5], np.int32)
    pad = lambda x: np.concatenate([np.asarray(x), np.asarray(x)[:1]])  # noqa: E731 - a fourth row, padding
    faked = final._replace(
        ts=final.ts._replace(status=status, t_fail=t_fail), n_admm=n_admm, acc=jax.tree.map(pad, final.acc)
    )
    rows = batched._rows(faked, prep.specs)
    assert len(rows) == 3 and all(list(r) == list(ok[0]) for r in rows)
    assert [r["status"] for r in rows] == ["ok", "diverged", "qp_infeasible"]
    assert [r["steps"] for r in rows] == [n, 4, 7]
    assert [r["admm_fraction"] for r in rows] == [3 / n, 2 / 4, 1 / 7]
    assert rows[0]["t_fail_s"] != rows[0]["t_fail_s"] and rows[1]["t_fail_s"] == 4 * p.plant.timestep_s
    assert all(rows[0][k] == ok[0][k] or np.isnan(rows[0][k]) and np.isnan(ok[0][k]) for k in names)
    assert rows[0]["fallback_count"] == 0.0  # a 10-tick episode: the windowed metrics are NaN even when ok
    assert all(np.isnan(r[k]) for r in rows[1:] for k in names)
    assert all(np.isnan(r["solve_mean_us"]) for r in rows)
    assert all(type(r[k]) is float for r in rows for k in names) and all(type(r["steps"]) is int for r in rows)
