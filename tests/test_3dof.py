"""3-DOF: facet geometry, shear slack, ADMM vs OSQP on 3-DOF QPs, JAX vs CPU Table III."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcengine.control import mpc
from mcengine.episode import EpisodeSpec
from mcengine.params import ControllerParams, Params, PlantParams
from mcengine.qp import admm
from mcengine.qp.osqp_ref import OSQPSolver
from mcengine.qp.types import QPStatus
from mcengine.rollout.batched import run_batch
from mcengine.rollout.cpu import run_episode

V_SHEAR = 0.8e-3


@pytest.fixture(scope="module")
def axis():
    c, p = ControllerParams(), PlantParams()
    return mpc.build(c.horizon, p.timestep_s, p.tip_mass_kg, c.q_p, c.q_v, c.r)


def test_facets_are_the_inner_octagon_of_the_budget_disc():
    C = mpc.facet_normals()
    vf = mpc.facet_bound(V_SHEAR, 0.70)
    np.testing.assert_allclose(np.linalg.norm(C, axis=1), 1.0)
    assert vf == pytest.approx(0.70 * V_SHEAR * np.cos(np.pi / 8))
    # Vertices: intersections of neighbouring facets lie on the circle of radius 0.7 v_shear.
    for j in range(8):
        M = np.stack([C[j], C[(j + 1) % 8]])
        vertex = np.linalg.solve(M, [vf, vf])
        assert np.linalg.norm(vertex) == pytest.approx(0.70 * V_SHEAR, rel=1e-12)
    # Every point of the octagon is inside the disc; the inscribed circle is inside the octagon.
    rng = np.random.default_rng(0)
    pts = rng.uniform(-V_SHEAR, V_SHEAR, (20000, 2))
    inside = np.all(pts @ C.T <= vf, axis=1)
    assert np.all(np.linalg.norm(pts[inside], axis=1) <= 0.70 * V_SHEAR + 1e-15)
    assert np.all(inside[np.linalg.norm(pts, axis=1) <= vf])


def _lateral_qp(axis, rows, v_lat_mm_s, rho_s=1e8):
    cm = mpc.build_coupled(axis, rows, rho_s)
    N = axis.H.shape[0]
    x0 = jnp.array([[0.0, 0.0], [0.0, v_lat_mm_s[0] * 1e-3], [0.0, v_lat_mm_s[1] * 1e-3]])
    z = jnp.zeros((3, N))
    vf = mpc.facet_bound(V_SHEAR, 0.70)
    return cm, mpc.coupled_vectors(cm, x0, jnp.zeros(3), z, z, 0.05, 2e-3, vf)


def test_soft_slack_zero_when_hard_is_feasible(axis):
    cm_h, qp_h = _lateral_qp(axis, "hard", (0.3, 0.2))
    cm_s, qp_s = _lateral_qp(axis, "soft", (0.3, 0.2))
    (xh, _, sh, *_), _ = OSQPSolver(cm_h.H, cm_h.A, 1e-9).solve(*qp_h)
    (xs, _, ss, *_), _ = OSQPSolver(cm_s.H, cm_s.A, 1e-9).solve(*qp_s)
    assert sh == ss == QPStatus.SOLVED
    N = axis.H.shape[0]
    assert np.max(xs[3 * N :]) < 1e-9
    np.testing.assert_allclose(xs[: 3 * N], xh, atol=1e-7)


def test_soft_slack_positive_and_feasible_when_hard_is_not(axis):
    # Lateral velocity 60 mm/s: no input within |u| <= 0.05 N brings it inside the
    # octagon on the first predicted step, so the hard form is infeasible.
    cm_h, qp_h = _lateral_qp(axis, "hard", (60.0, 0.0))
    cm_s, qp_s = _lateral_qp(axis, "soft", (60.0, 0.0))
    (_, _, sh, *_), _ = OSQPSolver(cm_h.H, cm_h.A, 1e-9).solve(*qp_h)
    (xs, _, ss, *_), _ = OSQPSolver(cm_s.H, cm_s.A, 1e-9).solve(*qp_s)
    assert sh == QPStatus.PRIMAL_INFEASIBLE
    assert ss == QPStatus.SOLVED
    N = axis.H.shape[0]
    assert np.max(xs[3 * N :]) > 1e-3  # > 1 mm/s of slack on the first steps
    assert np.min(xs[3 * N :]) >= -1e-9


@pytest.fixture(scope="module")
def recorded3():
    params = Params.model_validate(
        {"plant": {"dof": 3}, "duration_s": 3.5, "sensor": {"noise_um": 10.0}, "task": {"contact_window_s": (3.0, 3.5)}}
    )
    out = {}
    for ctrl in ("coupled_hard", "coupled_soft"):
        qps = []
        run_episode(
            params,
            ctrl,
            2,
            on_qp=lambda k, qp, x: qps.append(([np.asarray(v) for v in qp], x)) if k % 157 == 0 else None,
        )
        out[ctrl] = qps
    return out


@pytest.mark.parametrize("rows, ctrl", [("hard", "coupled_hard"), ("soft", "coupled_soft")])
def test_admm_matches_osqp_on_recorded_3dof_qps(axis, recorded3, rows, ctrl):
    cm = mpc.build_coupled(axis, rows, ControllerParams().rho_s)
    factors = admm.admm_setup(cm.H, cm.A, admm.ADMMSettings(rho=0.03))
    ref = OSQPSolver(cm.H, cm.A, 1e-9)
    solve = jax.jit(lambda q, l, u: admm.admm_solve(factors, q, l, u, admm.admm_init_state(cm.n, cm.m), 1000))
    N = axis.H.shape[0]
    worst = 0.0
    for (q, l, u), _ in recorded3[ctrl]:
        (x_ref, _, st, *_), _ = ref.solve(q, l, u)
        assert st == QPStatus.SOLVED
        sol, _ = solve(q, l, u)
        assert int(sol.status) in (QPStatus.SOLVED, QPStatus.MAX_ITER)
        first = np.asarray(sol.x)[[0, N, 2 * N]]
        worst = max(worst, np.abs(first - x_ref[[0, N, 2 * N]]).max())
    assert len(recorded3[ctrl]) >= 20
    assert worst <= 1e-6


def test_admm_flags_infeasible_hard_3dof_qp(axis):
    """At the rollout's 50 iterations the certificate may not have formed yet; the
    residual test the batched path applies (prim_res > admm_fail_res) must flag it,
    and the certificate must form with more iterations."""
    cm, qp = _lateral_qp(axis, "hard", (60.0, 0.0))
    factors = admm.admm_setup(cm.H, cm.A, admm.ADMMSettings(rho=0.03))
    sol, _ = admm.admm_solve(factors, *qp, admm.admm_init_state(cm.n, cm.m), 50)
    fail_res = ControllerParams().admm_fail_res
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE or float(sol.prim_res) > fail_res
    assert float(sol.prim_res) > 10 * fail_res
    sol, _ = admm.admm_solve(factors, *qp, admm.admm_init_state(cm.n, cm.m), 1000)
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE


TABLE3_PARAMS = {"plant": {"dof": 3}, "duration_s": 3.5, "task": {"contact_window_s": (3.0, 3.5)}}


def _jax_equals_cpu_3dof(ctrls):
    params = Params.model_validate(TABLE3_PARAMS)
    jx = run_batch([EpisodeSpec(i, c, 0, params) for i, c in enumerate(ctrls)])
    for c, a in zip(ctrls, jx):
        b = run_episode(params, c, 0)
        assert a["status"] == b["status"] == "ok"
        for m in [
            "rms_lat_contact_um",
            "rms_ax_contact_um",
            "peak_shear_free_mm_s",
            "peak_shear_contact_mm_s",
            "peak_force_contact_mN",
            "peak_friction_contact_mN",
        ]:
            assert a[m] == pytest.approx(b[m], rel=0.05, abs=0.02), (c, m, a[m], b[m])
        assert a["fallback_count"] == b["fallback_count"]
    return jx


def test_coupled_soft_jax_equals_cpu_within_5_percent():
    """The default suite's 3-DOF closed-loop JAX-vs-CPU check: the coupled soft form
    (facet rows, shear slack, lateral friction); all four rows: the slow test below."""
    _jax_equals_cpu_3dof(["coupled_soft"])


@pytest.mark.slow
def test_table3_jax_equals_cpu_within_5_percent():
    lab, ax, hard, soft = _jax_equals_cpu_3dof(["lab_pd_3axis", "axial_only", "coupled_hard", "coupled_soft"])
    # The paper's ordering: only the coupled forms regulate the lateral axes.
    assert hard["rms_lat_contact_um"] < 10 < ax["rms_lat_contact_um"]
    assert ax["rms_ax_contact_um"] < 10 < lab["rms_ax_contact_um"]
    assert soft["peak_shear_contact_mm_s"] < 0.8 < ax["peak_shear_contact_mm_s"]


def test_mjx_matches_mujoco_c_3dof_with_friction():
    """MJX (3 Newton iterations, 6 line-search steps, elliptic cone) vs MuJoCo C (50/20)
    on the commands of a real 3-DOF episode through contact, lateral friction active.
    Tolerance 2e-7 m / 2e-5 N (measured 6.2e-8 m and 8.6e-6 N, the force at a few
    stick-slip ticks; with 1/4 iterations the position error was 1.4e-5 m)."""
    import mujoco

    from mcengine.plant.mjx_import import mjx
    from mcengine.plant.mjx_plant import mjx_model
    from mcengine.plant.model import compile_model
    from mcengine.rollout.tick import episode_consts
    from mcengine.scenario import surface as surf

    params = Params.model_validate({"plant": {"dof": 3}, "duration_s": 3.0, "task": {"contact_window_s": (2.5, 3.0)}})
    tr = run_episode(params, "coupled_soft", 0, record=True)["trace"]
    model, idx = compile_model(params.plant)
    mx, _ = mjx_model(params.plant)
    d = mujoco.MjData(model)
    d.qpos[list(idx.tip_q)] = tr["p"][0]
    d.qpos[list(idx.tissue_q)] = tr["s"][0]
    T = 3000
    ec = episode_consts(params, 0)
    targets = np.asarray(jax.vmap(lambda t: surf.surface(ec.surface, t, 3))(jnp.arange(T) * 1e-3))
    ctrl = np.zeros((T, model.nu))
    ctrl[:, list(idx.tip_ctrl)] = tr["u"][:T]
    ctrl[:, list(idx.servo_ctrl)] = targets
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel))

    def body(dx, c):
        dx = mjx.step(mx, dx.replace(ctrl=c))
        return dx, (dx.qpos, dx.qfrc_constraint)

    _, (q, f) = jax.jit(lambda dx, cs: jax.lax.scan(body, dx, cs))(dx, jnp.asarray(ctrl))
    qc, fc = np.zeros((T, model.nq)), np.zeros((T, model.nv))
    for k in range(T):
        d.ctrl[:] = ctrl[k]
        mujoco.mj_step(model, d)
        qc[k], fc[k] = d.qpos, d.qfrc_constraint
    lat = list(idx.tip_v[1:])
    assert np.abs(fc[:, lat]).max() > 1e-5, "friction must be active"
    np.testing.assert_allclose(np.asarray(q), qc, rtol=0, atol=2e-7)
    np.testing.assert_allclose(np.asarray(f), fc, rtol=0, atol=2e-5)


def _tier(cm, qps, ys, pinned=0):
    """The batched solver on a batch of ``cm``'s QPs, warm-started from the multipliers
    ``ys`` (so the tier's first guess is the optimum's set): (x, used_admm)."""
    from mcengine.qp import batch

    q, l, u = (jnp.stack([getattr(v, f) for v in qps]) for f in "qlu")
    B = q.shape[0]
    rep = lambda t: jax.tree.map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), t)  # noqa: E731
    warm = admm.admm_init_state(cm.n, cm.m)
    r = batch.solve_batch(
        batch.batch_setup(cm.H, cm.A),
        q,
        l,
        u,
        rep(warm)._replace(y=jnp.asarray(np.stack(ys))),
        cache=rep(batch.empty_cache(cm.n, cm.m, pinned=pinned)),
        pinned=pinned,
    )
    return np.asarray(r.sol.x), np.asarray(r.used_admm)


@pytest.mark.parametrize("rows", ["none", "hard"])
def test_the_soft_qp_poses_the_no_row_and_hard_qps(axis, rows):
    """A merged structure (Family.merged): the soft QP with the facets off (no_row) or the
    slack pinned at 0 (hard) has that QP's optimum (OSQP, eps 1e-9). The batched tier finds
    it where its guesses may hold the pinned slack rows on top of the QP's own active rows
    (QPSpec.pinned); without that allowance a hard set of 24-32 rows goes to ADMM."""
    rho_s = ControllerParams().rho_s
    own, soft = mpc.build_coupled(axis, rows, rho_s), mpc.build_coupled(axis, "soft", rho_s)
    N = axis.H.shape[0]
    rng = np.random.default_rng(1)
    kept_own, kept_soft, y_own, y_soft, active = [], [], [], [], []
    for _ in range(200):  # lateral set-points that make the facets bind on many predicted steps
        args = _lateral_args(axis, rng.uniform(0, 2 * np.pi), rng.uniform(0.02, 0.6) * 1e-3)
        qo = mpc.coupled_vectors(own, *args)
        qe = mpc.coupled_vectors(soft, *args, facets=rows != "none", soft=False)
        (xo, yo, so, *_), _ = OSQPSolver(own.H, own.A, 1e-9).solve(*qo)
        (xe, ye, se, *_), _ = OSQPSolver(soft.H, soft.A, 1e-9).solve(*qe)
        assert so == se == QPStatus.SOLVED
        np.testing.assert_allclose(xe[: 3 * N], xo, rtol=0, atol=1e-9)
        assert np.max(np.abs(xe[3 * N :])) <= 1e-12
        n_act = int(np.sum(np.abs(np.asarray(own.A @ xo) - np.asarray(qo.u)) <= 1e-9))
        if rows == "none" or 24 <= n_act <= 32:
            kept_own.append(qo), kept_soft.append(qe), active.append(n_act)
            y_own.append(yo), y_soft.append(ye)
            if len(kept_own) == 4:
                break
    assert len(kept_own) == 4, active
    x_own, admm_own = _tier(own, kept_own, y_own)
    x_soft, admm_soft = _tier(soft, kept_soft, y_soft, pinned=N)
    assert not admm_own.any() and not admm_soft.any(), (admm_own, admm_soft, active)
    np.testing.assert_allclose(x_soft[:, : 3 * N], x_own, rtol=0, atol=1e-12)
    if rows == "hard":
        assert _tier(soft, kept_soft, y_soft)[1].all()  # 25 pinned + 24..32 own rows > the 48 a guess holds


def _lateral_args(axis, angle, offset):
    """coupled_vectors' arguments for a tip at rest and a lateral set-point ``offset`` (m) away."""
    N = axis.H.shape[0]
    p_des = jnp.zeros((3, N)).at[1].set(offset * np.cos(angle)).at[2].set(offset * np.sin(angle))
    return jnp.zeros((3, 2)), jnp.zeros(3), p_des, jnp.zeros((3, N)), 0.05, 2e-3, mpc.facet_bound(V_SHEAR, 0.70)


def test_merged_structures_share_one_program_and_match_the_cpu_reference(monkeypatch):
    """On a merging platform (batched.MERGE_PLATFORMS, GPUs; here the CPU for the test)
    no_row, coupled_hard and coupled_soft run as one program over the soft QP, and each
    matches its own CPU reference episode within the JAX-vs-CPU tolerances."""
    from mcengine.rollout import batched

    params = Params.model_validate(TABLE3_PARAMS)
    ctrls = ["no_row", "coupled_hard", "coupled_soft"]
    specs = [EpisodeSpec(i, c, 0, params) for i, c in enumerate(ctrls)]
    monkeypatch.setattr(batched, "MERGE_PLATFORMS", ())
    assert len(batched.groups(specs)) == 3
    monkeypatch.setattr(batched, "MERGE_PLATFORMS", (jax.default_backend(),))
    assert len(batched.groups(specs)) == 1
    assert batched.group_structure(params, "no_row").solver.pinned == params.controller.horizon
    _jax_equals_cpu_3dof(ctrls)
