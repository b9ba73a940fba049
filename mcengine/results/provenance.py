"""What produced a result: config identity (hash) and the software/hardware around it.

The **config hash** identifies the *results* a config produces: sha256 of the
canonical JSON of the fully resolved config (every default filled in) without the
pure execution keys :data:`EXECUTION_KEYS` (``chunk_size``, ``out``), which do not
change any row. ``backend`` *is* included: rows carry it and the JAX and CPU paths
agree only to a tolerance (SPEC §8). ``backend: ray`` is an executor, not a numerics
path: it is hashed as its ``ray.inner_backend`` and the ``ray:`` section (address,
actors, retries) is an execution key, so a ray sweep and a jax sweep of the same
config have the same hash and rows, and either can resume the other. Canonical JSON =
sorted keys, no whitespace, floats by ``repr`` (exact), ``inf`` as ``Infinity``; ``grid``/``zip`` are written as
ordered ``[path, values]`` pairs because their order fixes the episode order.
Code changes do not change the hash (the git commit is recorded beside it).

A recorded trace (``surface.trace``, or a ``grid``/``zip`` axis of it) is hashed by its
**contents**: each trace path is replaced by ``sha256:<hex of the file's bytes>`` before
hashing, so an edited trace is another config (its rows can never join the old
dataset) while the same file read from another checkout or directory is the same
config. A config without a trace hashes exactly as before this rule existed.
:func:`trace_files` gives ``{absolute path: sha256}`` for the record.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib.metadata
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

from mcengine.config.schema import ConfigError, Issue, StudyConfig

EXECUTION_KEYS = ("chunk_size", "out", "ray", "devices", "max_episodes", "max_points")
"""Config keys that change how a sweep runs but not what it computes."""

PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "osqp", "numpy", "pyarrow", "pandas", "pydantic")


def config_json(config: StudyConfig) -> str:
    """The resolved config (all keys, defaults included) as JSON; ``json.loads`` reads it back."""
    return json.dumps(config.model_dump(mode="python"), allow_nan=True)


TRACE_KEY = "surface.trace"


def _trace_digest(path: str) -> str:
    """``sha256:<hex>`` of a trace file; ConfigError naming ``surface.trace`` if it is gone."""
    from mcengine.scenario.recorded import trace_sha256

    try:
        return "sha256:" + trace_sha256(path)
    except ValueError as err:
        raise ConfigError([Issue(TRACE_KEY, f"cannot hash the trace: {err}")]) from None


def trace_paths(config: StudyConfig) -> list[str]:
    """Every trace file the config reads: ``surface.trace`` and the values of a ``grid``/``zip``
    axis ``surface.trace``, in that order, without repeats."""
    paths = [config.surface.trace] if config.surface.trace is not None else []
    for axes in (config.grid, config.zip):
        paths += [v for v in axes.get(TRACE_KEY, []) if v is not None]
    return list(dict.fromkeys(paths))


def trace_files(config: StudyConfig) -> dict[str, str]:
    """``{absolute trace path: sha256 hex}`` of every trace the config reads ({} for most
    configs): what a manifest or a part's provenance records about the traces."""
    return {p: _trace_digest(p).removeprefix("sha256:") for p in trace_paths(config)}


# Keys added to the model after datasets were written, with the value every earlier dataset
# ran with: left out of the hash at that value (an existing dataset keeps its hash and
# resumes), in it at any other (another value is another dataset).
ADDED_KEYS = {("controller", "qp_kernel"): "jnp", ("controller", "tracker_f0_hz"): None}


def canonical_config(config: StudyConfig) -> dict[str, Any]:
    data = config.model_dump(mode="python", exclude=set(EXECUTION_KEYS))
    for (section, key), before in ADDED_KEYS.items():
        if data[section].get(key) == before:
            del data[section][key]
    data["backend"] = config.numerics_backend
    if data["surface"]["trace"] is not None:
        data["surface"]["trace"] = _trace_digest(data["surface"]["trace"])
    for key in ("grid", "zip"):
        if TRACE_KEY in data[key]:
            data[key][TRACE_KEY] = [v if v is None else _trace_digest(v) for v in data[key][TRACE_KEY]]
        data[key] = [[path, list(values)] for path, values in data[key].items()]
    return data


def config_hash(config: StudyConfig) -> str:
    text = json.dumps(canonical_config(config), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def git_commit() -> str | None:
    """HEAD of the repository mcengine is imported from, or None outside git."""
    return _git("rev-parse", "HEAD") or None


def git_dirty() -> bool | None:
    status = _git("status", "--porcelain", "--untracked-files=no")
    return None if status is None else bool(status)


def _jax_state(backend: str) -> dict[str, Any]:
    """The device. (The arithmetic is the config's ``dtype``: each rollout scopes its own
    precision, so no global JAX flag describes it.) Imports jax only for backend=jax."""
    if backend != "jax":
        return {"device": "cpu", "jax_backend": None}
    import jax  # noqa: PLC0415 - lazy on purpose: importing jax costs seconds

    devices = jax.devices()
    return {
        "device": f"{jax.default_backend()}:{devices[0].device_kind}",
        "jax_backend": jax.default_backend(),
        "jax_device_count": len(devices),
    }


def mcengine_version() -> str | None:
    """The installed mcengine's version (its package metadata), None where it is not installed."""
    return _version("mcengine")


def float64_state(backend: str, config: StudyConfig | None = None) -> dict[str, Any]:
    """Whether the arithmetic was float64: always on the CPU reference (also under ray with
    ``ray.inner_backend: cpu``); on the batched
    path the config's ``dtype`` (each rollout scopes ``jax_enable_x64`` to it), or, where a
    ``grid``/``zip`` axis varies ``dtype``, ``float64: null`` and the ``dtypes`` used."""
    numerics = config.numerics_backend if config is not None else backend
    if numerics == "cpu":
        return {"float64": True}
    if config is None:
        return {"float64": None}
    axis = config.grid.get("dtype") or config.zip.get("dtype")
    dtypes = sorted(set(axis)) if axis else [config.dtype]
    if len(dtypes) == 1:
        return {"float64": dtypes[0] == "float64"}
    return {"float64": None, "dtypes": dtypes}


def collect(backend: str, config: StudyConfig | None = None) -> dict[str, Any]:
    """Software, code and device facts for a sweep (call after the first chunk ran).

    With ``config``, also ``traces``: :func:`trace_files` (``{path: sha256}``) where the
    config reads recorded traces, so a result names the exact trace contents it came from;
    ``float64``: whether the arithmetic was double (:func:`float64_state`)."""
    traces = trace_files(config) if config is not None else {}
    return {
        **({"traces": traces} if traces else {}),
        "mcengine_version": mcengine_version(),
        "git_commit": git_commit(),
        "git_dirty": git_dirty(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "versions": {name: _version(name) for name in PACKAGES},
        "backend": backend,
        **_jax_state(backend),
        **float64_state(backend, config),
    }


def now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
