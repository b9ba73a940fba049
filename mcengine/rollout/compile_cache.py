"""The persistent compilation cache: compiled XLA programs kept on disk between runs.

A study's rollout takes 10–40 s to compile per structure, and its set-up programs a few
seconds more; a second run of the same structure (the same study again, a resumed sweep,
another seed range or grid of the same shape) loads them from JAX's persistent
compilation cache instead. JAX keys an entry by the lowered program (without its debug
information), the jax/jaxlib versions, the backend and its devices, the XLA flags and the
compile options, and XLA:CPU refuses an entry built for another instruction set (it
compiles again), so a loaded program is the one a fresh compile gives.

The commands that compile rollouts (``sweep``, ``run``, ``reproduce``, ``boundary``,
``gradient``; not ``bench``, whose compile times are cold compiles) call :func:`enable`
before they import JAX; it sets JAX's own environment variables, which the Ray actors are
given too (:func:`for_workers`). In a process that has imported JAX already they change
nothing there, only in its children. Where the cache lives:

- ``$MCENGINE_COMPILE_CACHE`` if set and not empty (``off`` turns the cache off);
- else, unless ``$JAX_ENABLE_COMPILATION_CACHE`` is false, a ``$JAX_COMPILATION_CACHE_DIR``
  already set (passed on as given, so a ``gs://`` or other URL JAX accepts works);
- else ``$XDG_CACHE_HOME/mcengine/xla`` (an absolute ``XDG_CACHE_HOME`` only, as the XDG
  specification says), i.e. ``~/.cache/mcengine/xla``.

Programs that compile in under :data:`MIN_COMPILE_S` are not written (loading them would
cost about as much).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, MutableMapping
from pathlib import Path

ENV = "MCENGINE_COMPILE_CACHE"
OFF = frozenset({"off", "0", "false", "no", "none"})
MIN_COMPILE_S = 0.1
JAX_DIR, JAX_MIN_S, JAX_ENABLE = (
    "JAX_COMPILATION_CACHE_DIR",
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
    "JAX_ENABLE_COMPILATION_CACHE",
)
WORKER_PREFIXES = ("JAX_COMPILATION_CACHE_", "JAX_PERSISTENT_CACHE_", JAX_ENABLE)


def _local(value: str) -> str:
    """A local path made absolute (another process may run elsewhere); a URL as given."""
    return value if "://" in value else str(Path(value).expanduser().absolute())


def directory(environ: Mapping[str, str]) -> str | None:
    """The cache's directory (or URL) for this environment, None when it is turned off."""
    value = environ.get(ENV, "").strip()
    if value:
        return None if value.lower() in OFF else _local(value)
    if environ.get(JAX_ENABLE, "").strip().lower() in OFF:
        return None
    if environ.get(JAX_DIR, "").strip():
        return _local(environ[JAX_DIR].strip())
    xdg = environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path("~/.cache").expanduser()
    return str(base / "mcengine" / "xla")


def jax_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """JAX's environment variables that give a process this cache (or none)."""
    where = directory(environ)
    if where is None:
        return {JAX_ENABLE: "false"}
    return {JAX_ENABLE: "true", JAX_DIR: where, JAX_MIN_S: environ.get(JAX_MIN_S, str(MIN_COMPILE_S))}


def enable(environ: MutableMapping[str, str] = os.environ) -> str | None:
    """Put :func:`jax_environment` into ``environ`` (the process's, by default) and return
    the directory. JAX reads these when it is imported: call this first. A local directory
    that cannot be made or written turns the cache off, with one note on stderr."""
    where = directory(environ)
    if where is not None and "://" not in where:
        try:
            Path(where).mkdir(parents=True, exist_ok=True)
            usable = os.access(where, os.W_OK | os.X_OK)
        except OSError:
            usable = False
        if not usable:
            print(
                f"mcengine: note: the compilation cache directory {where} cannot be written; running without "
                f"the cache (set {ENV} to another directory, or to off)",
                file=sys.stderr,
            )
            environ[ENV] = "off"
            where = None
    environ.update(jax_environment(environ))
    return where


def for_workers(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """JAX's cache variables set in ``environ``, for processes started elsewhere (Ray)."""
    return {k: v for k, v in environ.items() if k.startswith(WORKER_PREFIXES)}


def active() -> str | None:
    """The persistent cache this process's JAX uses (its directory), None when off: what the
    bench reports beside its compile times, which are loads where the cache holds them."""
    import jax

    return jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
