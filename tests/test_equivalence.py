"""The two execution paths agree: MJX vs MuJoCo C, ADMM vs OSQP, batched vs CPU rollout.

Stated tolerances (measured values in comments, this machine, float64):
* MJX (1 Newton iteration, 4 line-search steps) vs MuJoCo C (50/20) on the same
  control sequence through contact: |dq| <= 1e-12 m, |dv| <= 1e-9 m/s,
  |dF| <= 1e-9 N  (measured ~1e-16 m).
* ADMM (50 warm-started iterations, rho 0.03) vs OSQP (eps 1e-9) on QPs recorded
  from real episodes: first move within 1e-6 N (measured ~1e-8).
* Table I metrics, batched JAX vs CPU: within 2 % or 0.2 um / 0.05 mm/s / 0.05 mN,
  identical statuses (measured: 1e-4 relative or better).
* ``dtype=float32`` vs float64 on the batched path, zero sensor noise (float32 draws
  its own noise realization): the same Table I tolerance (measured: free RMS 7e-5
  relative, contact RMS 3e-3, 1-DOF and 3-DOF; with the covariance-form KF it was
  5 % and failed).
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mcengine.control import mpc, registry
from mcengine.episode import EpisodeSpec
from mcengine.params import Params
from mcengine.plant.mjx_import import mjx
from mcengine.plant.mjx_plant import mjx_model
from mcengine.plant.model import compile_model
from mcengine.qp import admm
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import QPStatus
from mcengine.rollout import tick
from mcengine.rollout.batched import prepare_group, run_batch
from mcengine.rollout.cpu import run_episode

SHORT = {"duration_s": 4.0, "task": {"contact_window_s": (3.0, 4.0)}}
METRICS = [
    "rms_e_free_um",
    "rms_e_contact_um",
    "peak_edot_free_mm_s",
    "peak_edot_contact_mm_s",
    "peak_force_contact_mN",
    "force_ripple_contact_mN",
]
ABS_TOL = {"um": 0.2, "mm_s": 0.05, "mN": 0.05}


def _close(metric, a, b):
    unit = "mm_s" if metric.endswith("mm_s") else metric.rsplit("_", 1)[1]
    return abs(a - b) <= max(0.02 * abs(b), ABS_TOL[unit])


@pytest.fixture(scope="module")
def recorded():
    """A CPU preview-MPC episode through contact, with its commands and QPs."""
    params = Params.model_validate(SHORT)
    qps = []
    row = run_episode(
        params,
        "preview_mpc",
        0,
        record=True,
        on_qp=lambda k, qp, x: qps.append((k, [np.asarray(v) for v in qp], x)) if k % 97 == 0 else None,
    )
    return params, row, qps


def test_mjx_matches_mujoco_c_on_recorded_controls(recorded):
    params, row, _ = recorded
    tr = row["trace"]
    model, idx = compile_model(params.plant)
    mx, _ = mjx_model(params.plant)
    d = mujoco.MjData(model)
    d.qpos[idx.tip_q[0]] = tr["p"][0, 0]
    d.qpos[idx.tissue_q[0]] = tr["s"][0, 0]
    dx = mjx.make_data(mx)
    dx = dx.replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel))
    from mcengine.rollout.tick import episode_consts
    from mcengine.scenario import surface as surf

    ec = episode_consts(params, 0)
    T = 3500  # through first contact (t ~ 2.1 s) and into the hold
    targets = np.asarray(jax.vmap(lambda t: surf.surface(ec.surface, t, 1))(jnp.arange(T) * 1e-3))
    ctrl = np.stack([tr["u"][:T, 0], targets[:, 0]], axis=1)

    def body(dx, c):
        dx = mjx.step(mx, dx.replace(ctrl=c))
        return dx, (dx.qpos, dx.qvel, dx.qfrc_constraint)

    _, (q, v, f) = jax.jit(lambda dx, cs: jax.lax.scan(body, dx, cs))(dx, jnp.asarray(ctrl))
    qc, vc, fc = np.zeros((T, 2)), np.zeros((T, 2)), np.zeros((T, 2))
    for k in range(T):
        d.ctrl[:] = ctrl[k]
        mujoco.mj_step(model, d)
        qc[k], vc[k], fc[k] = d.qpos, d.qvel, d.qfrc_constraint
    assert np.abs(fc[:, idx.tip_v[0]]).max() > 1e-3, "sequence must reach contact"
    np.testing.assert_allclose(np.asarray(q), qc, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(v), vc, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(f), fc, rtol=0, atol=1e-9)


def test_admm_matches_osqp_on_recorded_qps(recorded):
    params, _, qps = recorded
    c = params.controller
    mats = mpc.build(c.horizon, params.plant.timestep_s, params.plant.tip_mass_kg, c.q_p, c.q_v, c.r)
    factors = admm.admm_setup(mats.H, mats.A, admm.ADMMSettings(rho=c.admm_rho))
    ref = OSQPSolver(mats.H, mats.A, eps=1e-9)
    solve = jax.jit(lambda q, l, u: admm.admm_solve(factors, q, l, u, admm.admm_init_state(25, 50), 500))
    worst = 0.0
    for _, (q, l, u), _ in qps:
        (x_ref, _, st, *_), _ = ref.solve(q, l, u)
        assert st == QPStatus.SOLVED
        sol, _ = solve(q, l, u)
        assert int(sol.status) in (QPStatus.SOLVED, QPStatus.MAX_ITER)
        worst = max(worst, abs(float(sol.x[0]) - x_ref[0]))
    assert len(qps) > 30
    assert worst <= 1e-6


@pytest.fixture(scope="module")
def table1_both():
    params = Params.model_validate(SHORT)
    ctrls = ["lab_pd", "impedance", "preview_mpc"]
    specs = [EpisodeSpec(i, c, 0, params) for i, c in enumerate(ctrls)]
    return specs, run_batch(specs), [run_episode(params, c, 0) for c in ctrls]


def test_table1_jax_equals_cpu(table1_both):
    specs, jx, cp = table1_both
    for s, a, b in zip(specs, jx, cp):
        assert a["status"] == b["status"] == "ok", s.controller
        for m in METRICS:
            assert _close(m, a[m], b[m]), (s.controller, m, a[m], b[m])


@pytest.mark.parametrize("mass_ratio", [1.5, 0.5])
def test_off_nominal_jax_equals_cpu(mass_ratio):
    params = Params.model_validate({**SHORT, "plant": {"mass_ratio": mass_ratio}})
    a = run_batch([EpisodeSpec(0, "preview_mpc", 3, params)])[0]
    b = run_episode(params, "preview_mpc", 3)
    assert a["status"] == b["status"]
    if b["status"] == "ok":
        for m in METRICS:
            assert _close(m, a[m], b[m]), (m, a[m], b[m])
    else:
        assert b["status"] == "qp_infeasible" and mass_ratio == 0.5
        assert a["t_fail_s"] == pytest.approx(b["t_fail_s"], abs=0.02)


def test_vmap_equals_loop_of_single_rollouts():
    params = Params.model_validate({**SHORT, "sensor": {"noise_um": 8.0}})
    # four episodes: the batch shape of the ablation test below, whose compiled program this runs
    specs = [EpisodeSpec(i, "full", seed, params) for i, seed in enumerate([0, 5, 11, 17])]
    batched = run_batch(specs)
    single = [run_batch([s])[0] for s in specs]
    for a, b in zip(batched, single):
        for m in METRICS:
            assert a[m] == pytest.approx(b[m], rel=1e-12, abs=1e-12), m
    assert len({round(r["rms_e_free_um"], 9) for r in batched}) == 4, "seeds must differ"


def test_kf_covariance_runs_once_per_design_and_matches_single_runs():
    """The exosystem KF's covariance is stepped once per distinct design in a batch
    (``batched.SharedGroups``): points that differ only where the covariance does not look
    (the controller's assumed latency, the true sensor noise under the default fixed
    ``kf_r_um``, the ablation switches, the seed) share a design, the others (process
    and measurement variances, sample rate) get their own, and every episode's row
    equals its run alone."""
    base = Params.model_validate({**SHORT, "sensor": {"noise_um": 8.0}})

    def at(section, **kw):
        return base.model_copy(update={section: getattr(base, section).model_copy(update=kw)})

    points = [
        base,
        at("controller", latency_ms=12.0),
        at("sensor", noise_um=3.0),
        at("controller", kf_q_um=0.4),
        at("controller", kf_r_um=3.0),
        at("sensor", rate_hz=500.0),
    ]
    specs = [
        EpisodeSpec(len(points) * k + i, c, seed, p)
        for k, (c, seed) in enumerate((("full", 0), ("neither", 5)))
        for i, p in enumerate(points)
    ]
    prep = prepare_group(specs, base)
    designs = prep.args[5]
    assert jax.tree.leaves(designs.consts)[0].shape[0] == 4
    index = {(s.params, s.controller, s.seed): int(i) for s, i in zip(prep.specs, designs.index)}
    assert len({index[(p, c, sd)] for p in points[:3] for c, sd in (("full", 0), ("neither", 5))}) == 1
    assert len({index[(p, "full", 0)] for p in points[2:]}) == 4
    together = run_batch(specs)
    for s, a in zip(specs, together):
        b = run_batch([s])[0]
        assert a["status"] == b["status"] == "ok"
        for m in METRICS:
            assert a[m] == pytest.approx(b[m], rel=1e-12, abs=1e-12), (s.controller, m)


def test_ablation_variants_in_one_batch_match_their_single_runs():
    """The 2x2 variants share one compiled rollout; each must keep its own switches."""
    params = Params.model_validate(SHORT)
    variants = ["neither", "preview_only", "offset_free_only", "full"]
    together = run_batch([EpisodeSpec(i, v, 1, params) for i, v in enumerate(variants)])
    for v, a in zip(variants, together):
        b = run_episode(params, v, 1)
        for m in ("rms_e_free_um", "rms_e_contact_um"):
            assert _close(m, a[m], b[m]), (v, m, a[m], b[m])
    free = [r["rms_e_free_um"] for r in together]
    contact = [r["rms_e_contact_um"] for r in together]
    assert free[1] < free[0] and free[3] < free[2]  # preview helps in free space
    assert contact[2] < contact[0] and contact[3] < contact[1]  # offset-free helps in contact


@pytest.mark.parametrize(
    "dof,ctrls",
    [
        (1, ["preview_mpc"]),  # one float32 compile in the default run; the baselines and 3-DOF under -m slow
        pytest.param(1, ["lab_pd", "impedance"], marks=pytest.mark.slow),
        pytest.param(3, ["coupled_hard"], marks=pytest.mark.slow),
    ],
)
def test_float32_matches_float64_without_sensor_noise(dof, ctrls):
    p64 = Params.model_validate({**SHORT, "plant": {"dof": dof}, "sensor": {"noise_um": 0.0}})
    p32 = p64.model_copy(update={"dtype": "float32"})
    a = run_batch([EpisodeSpec(i, c, 0, p64) for i, c in enumerate(ctrls)])
    b = run_batch([EpisodeSpec(i, c, 0, p32) for i, c in enumerate(ctrls)])
    metrics = (
        METRICS
        if dof == 1
        else [
            "rms_ax_free_um",
            "rms_ax_contact_um",
            "rms_lat_contact_um",
            "peak_shear_contact_mm_s",
            "peak_force_contact_mN",
        ]
    )
    for c, r64, r32 in zip(ctrls, a, b):
        assert r64["status"] == r32["status"] == "ok", c
        for m in metrics:
            assert _close(m, r32[m], r64[m]), (c, m, r32[m], r64[m])


def test_float32_runs_in_float32():
    p = Params.model_validate({"duration_s": 0.05, "dtype": "float32"})
    prep = prepare_group([EpisodeSpec(0, "preview_mpc", 0, p)], p)
    floats = {x.dtype for x in jax.tree.leaves(prep.args) if jnp.issubdtype(x.dtype, jnp.floating)}
    assert floats == {jnp.dtype("float32")}
    final = prep.fn(*prep.args)
    assert final.data.qpos.dtype == jnp.float32 and final.ts.cs.w.dtype == jnp.float32
    # the KF's covariance (run once per design, not in the carry) steps in float32 too
    S = tick.make_structure(p, registry.get("preview_mpc", 1))
    dc = jax.tree.map(lambda x: x[0], prep.args[5].consts)
    out = jax.eval_shape(lambda d: tick.shared_step(S, d, tick.shared_init(S, d), 0), dc)
    assert {x.dtype for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating)} == {jnp.dtype("float32")}
    assert int(final.ts.status[0]) == tick.STATUS_OK
    with pytest.raises(ValueError, match="float64 only"):
        run_episode(p, "preview_mpc", 0)


@pytest.mark.slow
def test_float32_with_noise_matches_float64_in_distribution():
    """With sensor noise float32 draws other normals (same law), so compare across seeds:
    the means over 40 seeds agree within 3 standard errors of their difference
    (measured: free 7.173 vs 7.157 um, contact 1.093 vs 1.112 um; SE ~0.05 / 0.03)."""
    p64 = Params.model_validate(SHORT)
    p32 = p64.model_copy(update={"dtype": "float32"})
    a = run_batch([EpisodeSpec(i, "preview_mpc", i, p64) for i in range(40)])
    b = run_batch([EpisodeSpec(i, "preview_mpc", i, p32) for i in range(40)])
    for m in ("rms_e_free_um", "rms_e_contact_um"):
        x, y = (np.array([r[m] for r in rows]) for rows in (a, b))
        se = math.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y))
        assert abs(x.mean() - y.mean()) <= 3 * se, (m, x.mean(), y.mean(), se)
