"""How tests/data/soft_trips.npz was found (a one-off probe, not part of the suite).

    python tests/data/find_trips.py DOF CONTROLLER NOISE_UM N_SEEDS DURATION_S OUT [SNAP_EVERY]
    python tests/data/find_trips.py 3 coupled_soft 15 10 8 /tmp/soft_15

Runs the batched path (backend jax) with ``mcengine.rollout.batched._tick`` wrapped
(written against the pre-refactor rollout): every tick it re-solves the tick's QP
from the carried warm start with the rollout's 50-iteration ADMM and, on the host,
records whether the unconstrained minimiser is feasible, the ADMM status and
primal residual, and the full QP + warm start of every solve the old rule
(``is_usable & prim_res <= 1e-4``) declared unusable. Prints the per-episode
``fallback_count`` and the fraction of ticks whose unconstrained minimiser is
feasible. soft_trips.npz holds the six QPs flagged for coupled_soft at 15 µm,
seeds 0..9 (configs/noise.yaml), 8 s: keys k, seed, status, prim, q, l, u, wx, wz, wy.
"""
import sys, json, time
import numpy as np
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from mcengine.rollout import batched, common
from mcengine.qp import admm
from mcengine.qp.types import is_usable
from mcengine.params import Params
from mcengine.episode import EpisodeSpec

dof, ctrl, noise, nseeds, dur, out = int(sys.argv[1]), sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), sys.argv[6]
snap_every = int(sys.argv[7]) if len(sys.argv) > 7 else 400
orig = batched._tick
stats = []   # (k, ep, feas, status, prim_res, dual_res)
flagged = []
snaps = {}

def host(key, k, feas, status, prim, dual, q, l, u, wx, wz, wy, solx):
    k = np.asarray(k); B = k.shape[0] if k.ndim else 1
    key = np.asarray(key).reshape(B, -1); eps = [KEY2SEED[tuple(int(v) for v in kk)] for kk in key]
    k = np.atleast_1d(k); feas = np.atleast_1d(feas); status = np.atleast_1d(status)
    prim = np.atleast_1d(prim); dual = np.atleast_1d(dual)
    q, l, u, wx, wz, wy, solx = (np.asarray(a).reshape(B, -1) for a in (q, l, u, wx, wz, wy, solx))
    for i in range(B):
        stats.append((int(k[i]), eps[i], bool(feas[i]), int(status[i]), float(prim[i]), float(dual[i])))
    bad = ~(is_usable(status) & (prim <= 1e-4))
    for i in np.nonzero(bad)[0]:
        flagged.append(dict(k=int(k[i]), ep=eps[i], status=int(status[i]), prim=float(prim[i]),
                            q=q[i], l=l[i], u=u[i], wx=wx[i], wz=wz[i], wy=wy[i]))
    for i in range(B):
        if int(k[i]) % snap_every == 0:
            snaps.setdefault(int(k[i]), {})[eps[i]] = (q[i], l[i], u[i], wx[i], wz[i], wy[i])

def tick(S, model, ec, cc, factors, P_inv, c, k):
    res = orig(S, model, ec, cc, factors, P_inv, c, k)
    st, idx = S.structure, S.idx
    data = c.data
    tq, tv, sq, sv = (jnp.array(x) for x in (idx.tip_q, idx.tip_v, idx.tissue_q, idx.tissue_v))
    p, v = data.qpos[tq], data.qvel[tv]
    s, sdot = data.qpos[sq], data.qvel[sv]
    p, v, s, sdot = (jnp.where(jnp.isfinite(a), a, 0.0) for a in (p, v, s, sdot))
    z_s, z_p = common.draws(ec, k, st.dof)
    _, _, qp, _ = common.tick_pre(st, cc, ec, c.cs, c.ss, k, p, v, s, z_s, z_p)
    sol, _ = admm.admm_solve(factors, qp.q, qp.l, qp.u, c.qp, S.iters)
    xu = -jnp.linalg.solve(factors.P, qp.q)
    Ax = factors.A @ xu
    feas = jnp.all(Ax >= qp.l) & jnp.all(Ax <= qp.u)
    live = c.status == common.STATUS_OK
    jax.debug.callback(host, ec.key, k, feas, jnp.where(live, sol.status, 1), jnp.where(live, sol.prim_res, 0.0), sol.dual_res,
                       qp.q, qp.l, qp.u, c.qp.x, c.qp.z, c.qp.y, sol.x)
    return res

batched._tick = tick
p = {"plant": {"dof": dof}, "duration_s": dur}
if dof == 3:
    p["sensor"] = {"noise_um": noise}
params = Params.model_validate(p)
KEY2SEED = {tuple(int(v) for v in np.asarray(common.episode_key(s))): s for s in range(nseeds)}
specs = [EpisodeSpec(i, ctrl, s, params) for i, s in enumerate(range(nseeds))]
t0 = time.time()
rows = batched.run_batch(specs)
print("run", time.time() - t0, "s", flush=True)
st = np.array(stats)
np.save(out + "_stats.npy", st)
fb = [r.get("fallback_count") for r in rows]
print(ctrl, noise, "status", [r["status"] for r in rows], "fallback_count", fb)
print("ticks", len(st), "unconstrained feasible fraction", st[:, 2].mean())
print("flagged", [(f["k"], f["ep"], f["status"], f["prim"]) for f in flagged])
np.savez(out + "_flagged.npz", **{f"{key}_{j}": f[key] for j, f in enumerate(flagged) for key in f})
ks = sorted(snaps)
np.savez(out + "_snaps.npz", ks=np.array(ks), **{f"{n}_{k}": np.stack([snaps[k][e][j] for e in sorted(snaps[k])]) for k in ks for j, n in enumerate(("q","l","u","wx","wz","wy"))})
