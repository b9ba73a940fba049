"""Backend ``ray``: a sweep's chunks run on long-lived Ray actors; the driver commits them.

The driver (``mcengine.studies.sweep.run_sweep``) plans and checks the sweep exactly as for the
local backends; :func:`run_chunks` then starts (or joins) Ray, creates ``ray.actors``
:class:`ChunkWorker` actors and keeps each one fed with up to :data:`DEPTH` chunks.
An actor runs a chunk with ``mcengine.episode.run_episodes(specs, ray.inner_backend)``
(or an injected runner with the same signature), so a compiled rollout stays in the
actor process and is reused by every later chunk of the same structure and size
(Ray would restart a GPU *task* worker after every call). Results come back in
completion order and each is committed through :meth:`SweepStore.write_chunk`, which
takes chunks in any order: resume, chunk ids and rows are those of any sweep.

Faults: actors are created with ``max_restarts`` / ``max_task_retries``, so when an
actor's process dies mid-chunk Ray restarts it and re-runs its unfinished chunks;
the driver writes each chunk index once, so no row is lost or duplicated. A chunk
whose runner *raises* is not retried (it would raise again): the sweep stops with
SweepError, completed chunks stay on disk and a rerun resumes. A killed driver takes
its actors with it (they are owned by the driver) and resumes like any sweep.

Cluster: ``ray.address`` (or RAY_ADDRESS) joins a running cluster, otherwise a local
instance is started and shut down at the end. The actors get the driver's mcengine
directory on PYTHONPATH, which is enough on one machine; on other nodes mcengine and
its dependencies must be installed (each part's provenance records the worker's
versions and git commit beside the driver's).

JAX + Ray: the driver never initialises a JAX backend (it only plans and writes);
Ray is started first. Each actor configures its own JAX (``jax_enable_x64`` as the
local path; ``JAX_PLATFORMS=cpu`` for CPU actors; ``XLA_PYTHON_CLIENT_PREALLOCATE=false``
where actors share a GPU). ``ray`` is imported only here, only for ``backend: ray``.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mcengine.config.schema import RAY_INSTALL_HINT, ConfigError, Issue, RaySettings
from mcengine.results import provenance
from mcengine.rollout import compile_cache

__all__ = ["DEPTH", "ChunkWorker", "actor_layout", "import_ray", "run_chunks"]

DEPTH = 2
"""Chunks queued per actor: one running, one waiting, so an actor never idles while the
driver commits the previous result."""

PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])
"""Directory holding the ``mcengine`` package; put on the actors' PYTHONPATH."""

Runner = Callable[[Sequence[Any], str], Sequence[Mapping[str, Any]]]


def import_ray():
    """The ``ray`` module, or a one-line error naming the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError([Issue("backend", f"backend=ray needs Ray ({err}): {RAY_INSTALL_HINT}")]) from None
    return ray


# --------------------------------------------------------------------------- the actor


class ChunkWorker:
    """One actor: runs chunks with the inner backend, keeping its compiled rollouts between them."""

    def __init__(self, inner_backend: str, runner: Runner | None = None):
        import jax  # this process's own JAX, configured before its first computation

        jax.config.update("jax_enable_x64", True)  # as the local path; float32 groups trace with it off
        self.inner_backend = inner_backend
        self.runner = runner
        self.chunks_run = 0
        self._facts: dict[str, Any] | None = None

    def pid(self) -> int:
        return os.getpid()

    def echo(self, payload: Any = None) -> Any:
        """Round trip only (the overhead benchmark)."""
        return payload

    def run_chunk(self, index: int, specs: Sequence[Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        if self.runner is None:
            from mcengine import episode

            rows = episode.run_episodes(specs, self.inner_backend)
        else:
            rows = self.runner(specs, self.inner_backend)
        seconds = time.perf_counter() - t0
        if self._facts is None:  # after a chunk ran, so JAX's device and x64 flag are final
            self._facts = self._collect()
        self.chunks_run += 1
        worker = {**self._facts, "chunk_seconds": seconds, "chunks_run": self.chunks_run}
        return {"index": index, "rows": list(rows), "worker": worker}

    def _collect(self) -> dict[str, Any]:
        import ray

        facts = provenance.collect(self.inner_backend)
        ctx = ray.get_runtime_context()
        return {
            "hostname": socket.gethostname(),
            "pid": os.getpid(),
            "node_id": ctx.get_node_id(),
            "actor_id": ctx.get_actor_id(),
            "gpu_ids": [str(g) for g in ray.get_gpu_ids()],
            **{
                k: facts.get(k)
                for k in ("device", "jax_backend", "jax_device_count", "python", "git_commit", "git_dirty")
            },
            "versions": facts["versions"],
        }


# --------------------------------------------------------------------------- layout


def actor_layout(settings: RaySettings, resources: Mapping[str, float]) -> tuple[int, dict[str, Any]]:
    """(number of actors, ``ray.remote`` options) for a cluster with these total resources.

    Raises ConfigError (naming ``ray.actors`` / ``ray.gpus_per_actor`` / ``ray.cpus_per_actor``)
    when the actors cannot all be placed: Ray would wait for them forever.
    """
    cpus, gpus = float(resources.get("CPU", 0)), float(resources.get("GPU", 0))
    gpa = settings.gpus_per_actor if settings.gpus_per_actor is not None else (1.0 if gpus >= 1 else 0.0)
    cpa = settings.cpus_per_actor
    if settings.actors is not None:
        n = settings.actors
    elif gpa > 0:
        n = int(gpus // gpa)
    else:
        n = int(cpus // cpa)
    where = "ray.actors" if settings.actors is not None else ("ray.gpus_per_actor" if gpa > 0 else "ray.cpus_per_actor")
    if n < 1 or n * cpa > cpus + 1e-9 or n * gpa > gpus + 1e-9:
        raise ConfigError(
            [
                Issue(
                    where,
                    f"{max(n, 0)} actors x ({cpa:g} CPU, {gpa:g} GPU) do not fit the Ray cluster "
                    f"({cpus:g} CPUs, {gpus:g} GPUs); lower ray.actors or the per-actor resources",
                )
            ]
        )
    env = {"PYTHONPATH": os.pathsep.join(p for p in (PACKAGE_PARENT, os.environ.get("PYTHONPATH", "")) if p)}
    env.update(compile_cache.for_workers())  # the driver's persistent compilation cache, if any
    if gpa == 0:
        env["JAX_PLATFORMS"] = "cpu"
    elif gpa < 1:  # several actors on one GPU: no actor may take 75 % of its memory up front
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    options = {
        "num_cpus": cpa,
        "num_gpus": gpa,
        "max_restarts": settings.max_restarts,
        "max_task_retries": settings.max_task_retries,
        "runtime_env": {"env_vars": env},
    }
    return n, options


# --------------------------------------------------------------------------- the driver


def _jax_initialised_in_driver() -> bool:
    jax = sys.modules.get("jax")
    if jax is None:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # noqa: BLE001 - a private API; not knowing is not an error
        return False


def start_ray(settings: RaySettings, quiet: bool):
    """``(ray, started)``: join the running Ray, or ``ray.init`` (``ray.address``, else RAY_ADDRESS, else local)."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    from mcengine.backends import SweepError

    try:
        ray.init(address=settings.address, logging_level="WARNING", log_to_driver=not quiet, include_dashboard=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        target = settings.address or os.environ.get("RAY_ADDRESS") or "a local instance"
        raise SweepError(f"could not start or join Ray ({target}): {type(err).__name__}: {err}") from err
    return ray, True


def run_chunks(store, pending: Sequence[int], bar, runner: Runner | None = None, quiet: bool = False) -> None:
    """Run ``pending`` chunks of ``store.plan`` on Ray actors, committing each as it returns."""
    from mcengine.backends import SweepError

    plan = store.plan
    settings: RaySettings = plan.config.ray
    if _jax_initialised_in_driver() and not quiet:
        print(
            "warning: JAX was initialised in the driver before Ray started; on a GPU host it holds "
            "memory the actors need",
            file=sys.stderr,
            flush=True,
        )
    ray, started = start_ray(settings, quiet)
    actors: list[Any] = []
    try:
        n, options = actor_layout(settings, ray.cluster_resources())
        n = min(n, len(pending))
        worker_cls = ray.remote(**options)(ChunkWorker)
        actors = [worker_cls.remote(settings.inner_backend, runner) for _ in range(n)]
        info = {
            "version": ray.__version__,
            "address": settings.address or os.environ.get("RAY_ADDRESS") or "local",
            "gcs_address": ray.get_runtime_context().gcs_address,
            "actors": n,
            "inner_backend": settings.inner_backend,
            "cpus_per_actor": options["num_cpus"],
            "gpus_per_actor": options["num_gpus"],
            "max_restarts": settings.max_restarts,
            "max_task_retries": settings.max_task_retries,
        }
        queue = deque(pending)
        inflight: dict[Any, tuple[int, int, float]] = {}

        def submit(a: int) -> None:
            index = queue.popleft()
            ref = actors[a].run_chunk.remote(index, list(plan.chunk(index)))
            inflight[ref] = (index, a, time.perf_counter())

        for _ in range(DEPTH):
            for a in range(n):
                if queue:
                    submit(a)
        base: dict[str, Any] | None = None
        while inflight:
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            index, a, t_submit = inflight.pop(ref)
            r = plan.chunk_range(index)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayTaskError as err:
                cause = getattr(err, "cause", None) or err
                raise SweepError(
                    f"chunk {index} (episodes {r.start}..{r.stop - 1}) failed on a Ray actor: {type(cause).__name__}: {cause}"
                ) from err
            except ray.exceptions.RayActorError as err:
                raise SweepError(
                    f"chunk {index} (episodes {r.start}..{r.stop - 1}): its Ray actor died and the retries "
                    f"(ray.max_restarts={settings.max_restarts}, ray.max_task_retries={settings.max_task_retries}) "
                    f"are spent: {err}"
                ) from err
            if base is None:
                base = {**provenance.collect("ray", store.plan.config), "sweep_started_at": provenance.now()}
            worker = {**out["worker"], "submit_to_result_seconds": time.perf_counter() - t_submit}
            prov = {
                **base,
                **{k: worker.get(k) for k in ("device", "jax_backend", "jax_device_count")},
                "ray": info,
                "worker": worker,
            }
            store.write_chunk(index, out["rows"], prov)
            bar.update(len(r))
            if queue:
                submit(a)
    finally:
        for actor in actors:
            try:
                ray.kill(actor)
            except Exception:  # noqa: BLE001 - already dead
                pass
        if started:
            ray.shutdown()
