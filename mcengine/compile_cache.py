"""The persistent compilation cache: compiled XLA programs kept on disk between runs.

A study's rollout takes 10–40 s to compile per structure, and its set-up programs a few
seconds more; a second run of the same structure (the same study again, a resumed sweep,
another seed range or grid of the same shape) loads them from JAX's persistent
compilation cache instead. JAX keys an entry by the lowered program, the jax/jaxlib
versions, the backend and its device kind, and the compile options, and XLA:CPU refuses an
entry built for another instruction set (it compiles again), so a loaded program is the
program a fresh compile would give: rows do not depend on the cache.

The command line turns the cache on for every command except ``mcengine bench``, whose
compile times are cold compiles, by setting JAX's own environment variables before JAX
is imported (the Ray actors are given the same ones). Where it lives:
``$MCENGINE_COMPILE_CACHE`` if set (``off`` turns the cache off), else a
``$JAX_COMPILATION_CACHE_DIR`` already set, else ``$XDG_CACHE_HOME/mcengine/xla``
(``~/.cache/mcengine/xla``). Programs that compile in under :data:`MIN_COMPILE_S` are not
written (loading them would cost about as much).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, MutableMapping
from pathlib import Path

ENV = "MCENGINE_COMPILE_CACHE"
OFF = frozenset({"off", "0", "false", "no", "none", ""})
MIN_COMPILE_S = 0.1
JAX_DIR, JAX_MIN_S, JAX_ENABLE = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                                  "JAX_ENABLE_COMPILATION_CACHE")


def directory(environ: Mapping[str, str]) -> Path | None:
    """The cache's directory for this environment, None when it is turned off."""
    value = environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in OFF else Path(value).expanduser()
    if environ.get(JAX_DIR):
        return Path(environ[JAX_DIR]).expanduser()
    return Path(environ.get("XDG_CACHE_HOME") or "~/.cache").expanduser() / "mcengine" / "xla"


def jax_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """JAX's environment variables that give a process this cache (or none)."""
    path = directory(environ)
    if path is None:
        return {JAX_ENABLE: "false"}
    return {JAX_DIR: str(path), JAX_MIN_S: environ.get(JAX_MIN_S, str(MIN_COMPILE_S))}


def enable(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """Put :func:`jax_environment` into ``environ`` (the process's, by default) and return
    the directory. JAX reads these when it is imported: call this first. A directory that
    cannot be made or written turns the cache off, with one note on stderr."""
    path = directory(environ)
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
            usable = os.access(path, os.W_OK | os.X_OK)
        except OSError:
            usable = False
        if not usable:
            print(f"mcengine: note: the compilation cache directory {path} cannot be written; running without "
                  f"the cache (set {ENV} to another directory, or to off)", file=sys.stderr)
            environ[ENV] = "off"
            path = None
    environ.update(jax_environment(environ))
    return path


def for_workers(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The cache's JAX variables set in ``environ``, for processes started elsewhere (Ray)."""
    return {k: environ[k] for k in (JAX_DIR, JAX_MIN_S, JAX_ENABLE) if k in environ}
