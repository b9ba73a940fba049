"""Compiled rollouts kept on disk and loaded without tracing, lowering or compiling.

JAX's persistent compilation cache (:mod:`mcengine.rollout.compile_cache`) skips XLA's
compile on a second run, but it is keyed by the lowered program, so every process still
traces and lowers each rollout to find its entry: seconds per structure (6.5 s of the
1-DOF ablation's 38 s cold run on the 2-core CPU). This module keeps the compiled
executable itself (``jax.experimental.serialize_executable``), keyed by what the process
keys its in-memory programs by (:data:`mcengine.rollout.batched._programs`: the
structure's compile key, the solver settings, the model indices, the step count, the
batch layout and the arguments' tree, shapes, dtypes and placement) together with
everything else a program depends on that the key does not name:

- the source of every mcengine module and of the modules that define the controller
  family's functions (a plugin's code), by content;
- the jax, jaxlib, mujoco and Python versions, the platform and the devices' kinds;
- the XLA flags (``$XLA_FLAGS``), the program's compiler options and its precision.

A process knows a program's key only once its arguments are built (the group's set-up,
seconds on a GPU), but the key is the same run after run. So each entry is also named by a
*hint* that the process knows before the set-up (the group's structure and batch size:
:func:`remember`, :func:`recall`), and the entry it names is loaded while the set-up runs
(:func:`mcengine.rollout.batched.run_batch`); it is used only where the key, once known,
names that same entry.

A key that cannot be written down exactly (a part that does not pickle) is no key: the
program is lowered and compiled as before. Entries live in ``mcengine-executables/``
inside the persistent cache's directory, only where that cache is on and local (the
commands that turn it on, :func:`mcengine.rollout.compile_cache.enable`; ``mcengine
bench`` does not, its compiles are cold by design), are written atomically and are never
trusted blindly: one that fails to load is deleted and the program compiled again. A
program that JAX took from its own persistent cache is not written (:func:`compile_fresh`).
"""

from __future__ import annotations

import hashlib
import inspect
import os
import pickle
import sys
import tempfile
import threading
from functools import cache
from pathlib import Path
from typing import Any

import jax

SUBDIR = "mcengine-executables"
FORMAT = 1  # bump when the entry's layout changes


def directory() -> Path | None:
    """Where the entries live: ``<persistent cache>/mcengine-executables`` when this
    process's JAX uses a persistent cache in a local directory, else None (no entries)."""
    return directory_of(jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)


def directory_of(enabled: bool, cache_dir: str | None) -> Path | None:
    """:func:`directory` for JAX's two cache settings."""
    if not enabled or not cache_dir or "://" in cache_dir:
        return None
    return Path(cache_dir) / SUBDIR


@cache
def _source_digest(paths: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.encode())
        try:
            h.update(Path(p).read_bytes())
        except OSError:
            h.update(b"<unreadable>")
    return h.hexdigest()


@cache
def _package_files() -> tuple[str, ...]:
    root = Path(__file__).resolve().parent.parent
    return tuple(sorted(str(p) for p in root.rglob("*.py")))


def _family_files(family) -> tuple[str, ...]:
    """The source files of the modules that define a controller family's functions (a
    :class:`~mcengine.control.family.Family` and its nested tuples, e.g. its Shared)."""
    files, stack = set(), [family]
    while stack:
        value = stack.pop()
        if isinstance(value, tuple):
            stack.extend(value)
        elif callable(value):
            try:
                files.add(inspect.getsourcefile(value) or "")
            except TypeError:  # a builtin or a C function: no source
                continue
    return tuple(sorted(f for f in files if f))


@cache
def _environment() -> tuple:
    import jaxlib
    import mujoco

    return (
        FORMAT,
        jax.__version__,
        jaxlib.__version__,
        mujoco.__version__,
        sys.version_info[:3],
        os.environ.get("XLA_FLAGS", ""),
    )


def key_digest(program_key: tuple, family, devices, compiler_options: dict, x64: bool) -> str | None:
    """The entry's name for a program (a hex digest), None when its key does not pickle."""
    try:
        material = pickle.dumps(
            (
                _environment(),
                _source_digest(_package_files()),
                _source_digest(_family_files(family)),
                tuple((d.platform, d.device_kind) for d in devices),
                sorted(compiler_options.items()),
                x64,
                program_key,
            ),
            protocol=5,
        )
    except Exception:  # noqa: BLE001 - a key part that does not pickle: no entry, compile as before
        return None
    return hashlib.sha256(material).hexdigest()


HINTS = "hints"  # the subdirectory of hint -> entry names


def remember(hint: str | None, digest: str | None) -> None:
    """Note that the program named by ``hint`` was last the entry ``digest`` (atomically; a
    failure to write only loses the early load next time)."""
    where = directory()
    if where is None or hint is None or digest is None or recall(hint) == digest:
        return
    try:
        (where / HINTS).mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where / HINTS, prefix=".tmp-")
        with os.fdopen(fd, "w") as f:
            f.write(digest)
        os.replace(tmp, where / HINTS / hint)
    except OSError:
        pass


def recall(hint: str | None) -> str | None:
    """The entry :func:`remember` noted for ``hint``, if it is still there."""
    where = directory()
    if where is None or hint is None:
        return None
    try:
        digest = (where / HINTS / hint).read_text().strip()
    except OSError:
        return None
    return digest if (where / f"{digest}.bin").exists() else None


def load(digest: str) -> Any | None:
    """The executable stored under ``digest`` on this process's devices, or None."""
    where = directory()
    if where is None:
        return None
    path = where / f"{digest}.bin"
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    try:
        from jax.experimental import serialize_executable

        payload, in_tree, out_tree = pickle.loads(blob)
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # noqa: BLE001 - a stale or torn entry: drop it, compile again
        path.unlink(missing_ok=True)
        return None


# JAX reports a hit of its persistent cache as a monitoring event, in the thread that
# compiles. An executable that came from that cache is not stored here: on XLA:CPU (jax
# 0.10.2) serialising such a deserialised executable again gives an entry that loads and
# then fails when run ("Function ... not found"). It is loaded from JAX's cache next time.
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_compiling = threading.local()


def _on_event(event: str, **_) -> None:
    if event == _CACHE_HIT_EVENT:
        _compiling.hit = True


jax.monitoring.register_event_listener(_on_event)


def compile_fresh(lowered):
    """``lowered.compile()`` and whether XLA compiled it in this call (False: it came from
    JAX's persistent cache, and :func:`store` must not write it)."""
    _compiling.hit = False
    compiled = lowered.compile()
    return compiled, not _compiling.hit


def store(digest: str, compiled) -> bool:
    """Write ``compiled`` under ``digest`` (atomically); False where it cannot be."""
    where = directory()
    if where is None:
        return False
    try:
        from jax.experimental import serialize_executable

        blob = pickle.dumps(serialize_executable.serialize(compiled), protocol=5)
        where.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where, prefix=".tmp-", suffix=".bin")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, where / f"{digest}.bin")
        return True
    except Exception:  # noqa: BLE001 - an executable that does not serialise, a full disk: no entry
        return False
