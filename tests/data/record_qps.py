"""Regenerate tests/data/recorded_qps.npz: QPs of real episodes (CPU reference path).

    python tests/data/record_qps.py

Each workload runs one short episode on the CPU path (MuJoCo C + OSQP) and records
every QP through ``run_episode(on_qp=...)``. The warm start each QP would see on the
batched path is rebuilt by replaying the episode's QP sequence through the
warm-started 50-iteration ADMM with the usability rule (``admm_solve_usable``,
rho 0.03), as the rollout carries it. A subsample of ticks is kept: the first
``N_FIRST`` (the start-up transient, where constraints are active) and every
``STRIDE``-th after. Keys: ``<workload>/<field>``, fields q, l, u, wx, wz, wy, k.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from mcengine.control import registry  # noqa: E402
from mcengine.params import Params  # noqa: E402
from mcengine.qp import admm  # noqa: E402
from mcengine.rollout import tick  # noqa: E402
from mcengine.rollout.cpu import run_episode  # noqa: E402

DURATION = 1.0
WINDOWS = {"free_window_s": (0.2, 0.6), "contact_window_s": (0.6, 1.0)}
WORKLOADS = {  # name: (params, controller, seed)
    "mpc1": ({"duration_s": DURATION, "task": WINDOWS}, "preview_mpc", 0),
    "hard3": (
        {"plant": {"dof": 3}, "sensor": {"noise_um": 5.0}, "duration_s": DURATION, "task": WINDOWS},
        "coupled_hard",
        1,
    ),
    "soft3": (
        {"plant": {"dof": 3}, "sensor": {"noise_um": 5.0}, "duration_s": DURATION, "task": WINDOWS},
        "coupled_soft",
        1,
    ),
}
N_FIRST, STRIDE = 24, 40


def record(p, controller, seed):
    params = Params.model_validate(p)
    qps = []
    row = run_episode(params, controller, seed, on_qp=lambda k, qp, x: qps.append((k, *(np.asarray(v) for v in qp))))
    assert row["status"] == "ok", row["status"]
    P, A = tuple(tick.make_structure(params, registry.get(controller)).qp[:2])
    c = params.controller
    f = admm.admm_setup(P, A, admm.ADMMSettings(rho=c.admm_rho))
    k, q, l, u = (np.stack(v) for v in zip(*qps))

    def step(w, d):
        sol, w_next, _ = admm.admm_solve_usable(f, *d, w, c.admm_iters, c.admm_fail_res)
        return w_next, w

    _, warm = jax.lax.scan(
        step, admm.admm_init_state(P.shape[0], A.shape[0]), (jnp.asarray(q), jnp.asarray(l), jnp.asarray(u))
    )
    keep = np.nonzero((k < N_FIRST) | (k % STRIDE == 0))[0]
    return dict(
        k=k[keep],
        q=q[keep],
        l=l[keep],
        u=u[keep],
        wx=np.asarray(warm.x)[keep],
        wz=np.asarray(warm.z)[keep],
        wy=np.asarray(warm.y)[keep],
    )


def main():
    out = {}
    for name, (p, controller, seed) in WORKLOADS.items():
        for field, v in record(p, controller, seed).items():
            out[f"{name}/{field}"] = v
        print(name, len(out[f"{name}/k"]), "QPs", flush=True)
    np.savez_compressed(Path(__file__).with_name("recorded_qps.npz"), **out)


if __name__ == "__main__":
    main()
