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

The set-up's small programs (the initial states, the fresh ``mjx.Data``, the solver's
factors: :func:`stored`) are kept the same way, keyed by what their function closes over
and their arguments' layout, so a warm process neither traces nor lowers them either.

A command names the entries it used too, its rollouts and its set-up's programs
(:func:`command_name`, :func:`remember_command`, files under
``mcengine-executables/commands/``): the same command run again starts loading them as soon
as its config is read (:func:`preload`, in a thread beside the devices' start:
:func:`preload_command`), before the imports, the plan and the set-up that come before its
first rollout.

A key that cannot be written down exactly (a part that does not pickle) is no key: the
program is lowered and compiled as before. Entries live in ``mcengine-executables/``
inside the persistent cache's directory, only where that cache is on and local (the
commands that turn it on, :func:`mcengine.rollout.compile_cache.enable`; ``mcengine
bench`` does not, its compiles are cold by design), are written atomically and are never
trusted blindly: one that fails to load is deleted and the program compiled again. A
program that JAX took from its own persistent cache is not written (:func:`compile_fresh`).
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import io
import os
import pickle
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from functools import cache
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mcengine.rollout.compiled import ProgramCache

SUBDIR = "mcengine-executables"
FORMAT = 2  # bump when the entry's layout changes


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


def _canonical_pickle(value) -> bytes:
    """``value`` pickled without the memo, so equal values give equal bytes however their
    parts are shared: an ``mjx.Data``'s tree holds NumPy arrays as static fields, and one
    built by a compiled program shares them differently from one a loaded program built
    (the same layout, other pickle bytes, another entry's name)."""
    buffer = io.BytesIO()
    pickler = pickle.Pickler(buffer, protocol=5)
    pickler.fast = True  # no memo: every object written out where it occurs
    pickler.dump(value)
    return buffer.getvalue()


def key_digest(program_key: tuple, family, devices, compiler_options: dict, x64: bool) -> str | None:
    """The entry's name for a program (a hex digest), None when its key does not pickle."""
    try:
        material = _canonical_pickle(
            (
                _environment(),
                _source_digest(_package_files()),
                _source_digest(_family_files(family)),
                tuple((d.platform, d.device_kind) for d in devices),
                sorted(compiler_options.items()),
                x64,
                program_key,
            )
        )
    except Exception:  # noqa: BLE001 - a key part that does not pickle: no entry, compile as before
        return None
    return hashlib.sha256(material).hexdigest()


HINTS = "hints"  # the subdirectory of hint -> entry names
SETUP = "setup"  # the subdirectory of the set-up's programs (:func:`stored`)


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


@cache
def _lapack_ready() -> None:
    """Give XLA:CPU's LAPACK kernels their routines. jaxlib looks them up when JAX lowers a
    linear-algebra operation (a Cholesky factorisation, a triangular solve), not when it
    loads an executable that calls them: a process that runs a loaded program using them
    before it has lowered one calls through null pointers (a segmentation fault; seen on
    jax 0.10.2 once the solver's set-up program was loaded too)."""
    from jax._src.lax import linalg  # JAX's own hook, where it has one

    initialize = getattr(linalg, "initialize_lapack", None)
    if initialize is not None:
        initialize()
    else:  # lowering one does it
        jax.jit(jax.numpy.linalg.cholesky).lower(np.eye(2))


def load(digest: str, sub: str = "") -> Any | None:
    """The executable stored under ``digest`` (in the subdirectory ``sub``) on this
    process's devices, or None."""
    where = directory()
    if where is None:
        return None
    path = where / sub / f"{digest}.bin"
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    _lapack_ready()
    from jax.experimental import serialize_executable

    for again in (False, True):
        try:
            # a second try alone, after the other loads in flight (the command's preloads,
            # in threads): one failure was seen beside them and not reproduced; a torn or
            # stale entry fails again
            with _load_lock if again else contextlib.nullcontext():
                payload, in_tree, out_tree = pickle.loads(blob)
                return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
        except Exception:  # noqa: BLE001 - a stale or torn entry: drop it, compile again
            counts["failed"] += 1
    path.unlink(missing_ok=True)
    return None


_load_lock = threading.Lock()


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


def store(digest: str, compiled, sub: str = "") -> bool:
    """Write ``compiled`` under ``digest`` (in the subdirectory ``sub``; atomically); False
    where it cannot be."""
    where = directory()
    if where is None:
        return False
    where = where / sub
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


# ------------------------------------------------------------------ the set-up's programs

_stored = ProgramCache()  # (key, arguments' layout, x64) -> this process's executable
_stored_lock = threading.Lock()
# set-up programs "loaded" from entries, "compiled" and, of those, "stored"; loads of any
# entry that "failed" (each try: an entry that fails twice is deleted)
counts: Counter = Counter()


def _leaf_layout(x) -> tuple | None:
    """What a program compiled for argument leaf ``x`` depends on: shape, dtype, weak type
    and, for a device array, its placement; None for a leaf this module does not key."""
    if isinstance(x, jax.core.Tracer):
        return None  # called inside a trace: the jitted function itself
    if isinstance(x, jax.Array):
        if x.sharding.device_set != {jax.devices()[0]}:
            return None  # a program over other devices than the one an entry loads onto
        return (x.shape, x.dtype.str, x.weak_type, repr(x.sharding))
    if isinstance(x, (np.ndarray, np.generic)):
        return (x.shape, x.dtype.str, False, "host")
    if type(x) in (bool, int, float, complex):
        return (type(x).__name__,)  # a weakly typed scalar: its value is an argument
    return None


class Stored:
    """A jitted set-up function whose compiled programs are kept as entries: called, it
    runs this process's executable for the arguments' layout, else loads the stored one,
    else lowers and compiles (and stores what XLA compiled). ``key`` names everything the
    function closes over, written down exactly (what it computes from that, given the
    package's source, is the same run after run); ``family``: a controller family whose
    modules' source the programs depend on as well. Without entries (:func:`directory` is
    None), on a default device set by ``jax.default_device`` or for arguments it cannot key,
    it is the jitted function itself."""

    def __init__(self, jitted, key: tuple, family=None):
        self.jitted, self.key, self.family = jitted, key, family

    def __call__(self, *args):
        if directory() is None or jax.config.jax_default_device is not None:
            return self.jitted(*args)
        leaves, treedef = jax.tree.flatten(args)
        layout = [_leaf_layout(x) for x in leaves]
        if any(sig is None for sig in layout):
            return self.jitted(*args)
        memo = (self.key, treedef, tuple(layout), jax.config.jax_enable_x64)
        exe = _stored.get(memo)
        if exe is None:
            exe = self._executable(memo, args)
        return exe(*args)

    def _executable(self, memo: tuple, args):
        device = jax.devices()[0]  # where a program of uncommitted arguments runs
        digest = key_digest(("setup",) + memo, self.family, [device], {}, memo[-1])
        entry = None if digest is None else f"{SETUP}/{digest}"  # as a command names it
        started = preloaded(entry)
        exe = started.result()[0] if started is not None else None
        if exe is None and digest is not None:
            exe = load(digest, SETUP)
        if exe is not None:
            counts["loaded"] += 1
            used(entry, memo[-1])
        else:
            compiled, fresh = compile_fresh(self.jitted.lower(*args))
            if digest is not None and fresh and store(digest, compiled, SETUP):
                counts["stored"] += 1
                used(entry, memo[-1])
            counts["compiled"] += 1
            exe = compiled
        with _stored_lock:
            _stored[memo] = exe
        return exe


def stored(jitted, key: tuple, family=None) -> Stored:
    """:class:`Stored` of a jitted function."""
    return Stored(jitted, key, family)


# ------------------------------------------------------------------ a command's programs, loaded first

COMMANDS = "commands"  # the subdirectory of command name -> the entries its last run used
PRELOAD_THREADS = 4
_preloads = ProgramCache()  # entry -> the load preload() started: Future of (executable or None, seconds)
_used: dict[str, bool] = {}  # the rollout entries this process ran (entry -> its precision, x64)
_commands_lock = threading.Lock()


def command_name(*parts) -> str | None:
    """The name of a command run by what defines it (``parts``: the command and its
    validated config), on this process's devices, sources and versions; None without
    entries."""
    if directory() is None:
        return None
    return key_digest(("command",) + parts, None, jax.local_devices()[:1], {}, False)


def used(digest: str | None, x64: bool) -> None:
    """Note that this process ran the program stored (or now stored) under ``digest`` (a
    rollout's digest, or a set-up program's ``setup/<digest>``)."""
    if digest is not None:
        with _commands_lock:
            _used[digest] = x64


def remember_command(name: str | None) -> None:
    """Note the entries this process ran as the ones the command ``name`` uses (atomically;
    only when they changed; a failure to write only loses the preload next time)."""
    where = directory()
    with _commands_lock:
        text = "".join(f"{d} {int(x64)}\n" for d, x64 in _used.items())
    if where is None or name is None or not text:
        return
    path = where / COMMANDS / name
    try:
        if path.exists() and path.read_text() == text:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError:
        pass


def load_timed(digest: str, x64: bool) -> tuple[Any | None, float]:
    """:func:`load` under the precision ``x64`` (a worker thread's own context), and its seconds."""
    t0 = time.perf_counter()
    with jax.enable_x64(x64):
        return load(digest), time.perf_counter() - t0


def preload(name: str | None) -> int:
    """Start loading, in threads, the entries the last run of the command ``name`` used
    (those still stored): :func:`preloaded` hands each one out. Returns how many started."""
    where = directory()
    if where is None or name is None:
        return 0
    try:
        lines = (where / COMMANDS / name).read_text().split("\n")
    except OSError:
        return 0
    entries = []
    for line in lines:
        digest, _, x64 = line.partition(" ")
        if digest and digest not in _preloads and (where / f"{digest}.bin").exists():
            entries.append((digest, x64 == "1"))
    if not entries:
        return 0
    entries.sort(key=lambda e: e[0].startswith(f"{SETUP}/"))  # the rollouts first: the longest loads
    pool = ThreadPoolExecutor(max_workers=min(len(entries), PRELOAD_THREADS), thread_name_prefix="preload")
    with _commands_lock:
        for digest, x64 in entries:
            _preloads[digest] = pool.submit(load_timed, digest, x64)
    pool.shutdown(wait=False)  # the workers finish their loads; nothing waits for an unused one
    return len(entries)


_starting: Future | None = None  # preload_command's thread: naming the command, starting its loads


def preload_command(*parts) -> Future:
    """:func:`command_name` and :func:`preload` in a thread, so that the devices' start (a
    second or more on a GPU) may overlap what the caller does next, the study's imports.
    The Future gives the name, for :func:`remember_command`."""
    global _starting

    def start() -> str | None:
        name = command_name(*parts)
        preload(name)
        return name

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="preload-command")
    _starting = pool.submit(start)
    pool.shutdown(wait=False)
    return _starting


def preloaded(digest: str | None) -> Future | None:
    """The load :func:`preload` started for ``digest`` (handed out once), or None; first
    waits for :func:`preload_command`'s thread to have started its loads (a digest is known
    only once the devices are up, so that wait is short)."""
    if digest is None:
        return None
    if _starting is not None:
        _starting.exception()  # done, or failed (then nothing was preloaded)
    with _commands_lock:
        return _preloads.pop(digest, None)
