"""The one output-directory policy of every command that writes a directory of files.

``run``, ``boundary``, ``gradient``, ``sensitivity`` and ``reproduce`` (and, for the
checks that fit it, the sweep's dataset directory) decide where they write with
:func:`choose` and check it with :func:`prepare` *before any compute*, so a result is
never computed that cannot be written:

- an empty path is refused (``--out ""`` would otherwise mean the current directory);
- a path that exists and is not a directory is refused;
- a path that is a sweep dataset, or lies inside one where pyarrow's dataset discovery
  would read it, is refused: ``pandas.read_parquet(DATASET)`` reads every visible file
  below the dataset's directory, so the dataset would no longer read (nor resume).
  A component starting with ``_`` or ``.`` hides what is below it, so the default
  ``RESULTS_DIR/_sensitivity/`` stays allowed;
- the directory is created (with its parents) and probe-written (a temporary file is
  created and deleted), so an unwritable place fails now, naming the path, not after
  the compute with a ``PermissionError`` traceback.

:func:`check` is the same without creating or writing anything (``--dry-run``).
:func:`writing` wraps a command's compute and write: if the body fails, the
directories :func:`prepare` created are removed again while still empty, so a failed
command leaves nothing behind.

Every refusal is a :class:`mcengine.results.store.ResultsDirError` (CLI exit 2).
The store is imported only when an error is raised, so the store itself can use
:func:`dataset_containing` without an import cycle.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "RESULT_HASH_KEY",
    "OutDir",
    "check",
    "check_owner",
    "choose",
    "dataset_containing",
    "is_dataset",
    "non_empty",
    "prepare",
    "result_hash",
    "stored_result_hash",
    "writing",
]

# The dataset layout of mcengine.results.store (MANIFEST_NAME, PART_RE); a test checks they agree.
MANIFEST_NAME = "_manifest.json"
PART_RE = re.compile(r"^part-(\d{5,})\.parquet$")
HIDDEN_PREFIXES = ("_", ".")  # pyarrow's dataset discovery skips names starting with these
RESULT_HASH_KEY = (
    "mcengine.result_hash"  # a result file's identity (:func:`result_hash`): Parquet metadata or pandas attrs key
)


def _error(message: str) -> Exception:
    from mcengine.results.store import ResultsDirError

    return ResultsDirError(message)


@dataclass(frozen=True)
class OutDir:
    """Where a command writes and how the user named it (``--out``, the ``out`` key, or the default)."""

    path: Path
    origin: str = "--out"

    def __str__(self) -> str:
        return str(self.path)

    @property
    def label(self) -> str:
        return f"{self.origin} {self.path}"


def non_empty(value: str | os.PathLike | None, origin: str = "--out") -> Path | None:
    """``value`` as a Path, or None; an empty string is refused (``Path("")`` would be the CWD)."""
    if value is None:
        return None
    text = os.fspath(value)
    if not str(text).strip():
        raise _error(
            f"{origin}: an empty path; give a directory (e.g. {origin} results/NAME), "
            "or leave the option out for the default"
        )
    return Path(text)


def choose(given: str | os.PathLike | None, config_out: str | os.PathLike | None, default: Path) -> OutDir:
    """``given`` (--out) > the config's ``out`` key > ``default``; an empty one is refused."""
    p = non_empty(given, "--out")
    if p is not None:
        return OutDir(p, "--out")
    p = non_empty(config_out, "`out`")
    if p is not None:
        return OutDir(p, "`out`")
    return OutDir(Path(default), "the default")


def is_dataset(directory: str | os.PathLike) -> bool:
    """A sweep dataset: a directory holding ``_manifest.json`` or a ``part-*.parquet``."""
    d = Path(directory)
    if not d.is_dir():
        return False
    if (d / MANIFEST_NAME).exists():
        return True
    try:
        return any(PART_RE.match(name) for name in os.listdir(d))
    except OSError:
        return False


def dataset_containing(path: str | os.PathLike, include_self: bool = True) -> Path | None:
    """The sweep dataset that ``path`` is (with ``include_self``) or that would read it: an
    existing ancestor that is a dataset, with no component between them hidden from pyarrow
    (starting with ``_`` or ``.``). None if there is none."""
    p = Path(os.path.abspath(path))
    try:
        p = p.resolve()
    except (OSError, RuntimeError):
        pass
    below: list[str] = []  # components from the candidate ancestor down to path
    for anc in (p, *p.parents):
        if below and below[0].startswith(HIDDEN_PREFIXES):
            return None  # pyarrow does not look below a hidden component
        if (include_self or below) and is_dataset(anc):
            return anc
        below.insert(0, anc.name)
    return None


def _existing_ancestor(p: Path) -> Path:
    for anc in (p, *p.parents):
        if os.path.lexists(anc):
            return anc
    return Path(p.anchor or ".")


def check(out: OutDir | str | os.PathLike, origin: str = "--out", allow_dataset: bool = False) -> OutDir:
    """Refuse, without creating or writing anything, an output that cannot or must not be
    written. ``allow_dataset``: the sweep writing its own dataset (inside another one is still refused)."""
    if not isinstance(out, OutDir):
        out = OutDir(non_empty(out, origin), origin)
    path = out.path
    if not str(path).strip():
        raise _error(f"{out.origin}: an empty path")
    if os.path.lexists(path) and not path.is_dir():
        raise _error(f"{out.label} exists and is not a directory; give a directory for the output files")
    ds = dataset_containing(path, include_self=not allow_dataset)
    if ds is not None:
        where = "is" if Path(os.path.abspath(path)).resolve() == ds else "is inside"
        raise _error(
            f"{out.label} {where} the sweep dataset {ds} (it holds {MANIFEST_NAME} or part-*.parquet): "
            "files written there would be read with it by pandas.read_parquet and break its resume; "
            "use another directory (a name starting with _ inside it is skipped by readers, "
            "e.g. DATASET/_sensitivity)"
        )
    anc = _existing_ancestor(Path(os.path.abspath(path)))
    if not anc.is_dir():
        raise _error(f"{out.label} cannot be created: {anc} exists and is not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise _error(f"{out.label} is not writable ({anc}: permission denied)")
    return out


@dataclass
class _Created:
    dirs: list[Path] = field(default_factory=list)


def prepare(
    out: OutDir | str | os.PathLike,
    origin: str = "--out",
    allow_dataset: bool = False,
    _created: _Created | None = None,
) -> OutDir:
    """:func:`check`, then create the directory (and parents) and probe-write it: a temporary
    file created and deleted. Any OSError becomes a ResultsDirError naming the path."""
    out = check(out, origin, allow_dataset)
    path = Path(os.path.abspath(out.path))
    missing = [a for a in (path, *path.parents) if not os.path.lexists(a)]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _error(f"{out.label} cannot be created: {e.strerror or e}") from None
    if _created is not None:
        _created.dirs += missing  # deepest first: removed in this order
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise _error(f"{out.label} is not writable: {e.strerror or e}") from None
    return out


def result_hash(config, *sections: str) -> str:
    """The identity of a command's results: the config hash
    (:func:`mcengine.results.provenance.config_hash`), combined with the config sections
    that hash leaves out on purpose (``boundary``, ``gradient``: not part of a sweep's
    identity) where the command's results depend on them."""
    import hashlib
    import json

    from mcengine.results.provenance import config_hash

    base = config_hash(config)
    if not sections:
        return base
    extra = {
        name: (None if getattr(config, name) is None else getattr(config, name).model_dump(mode="python"))
        for name in sections
    }
    text = json.dumps([base, extra], sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def stored_result_hash(path: str | os.PathLike) -> str | None:
    """The result hash a file was written with: the key :data:`RESULT_HASH_KEY` of its
    Parquet metadata (``traces.parquet``) or of its pandas ``attrs`` (``boundary.parquet``,
    ``gradient.parquet``); None if it has none or cannot be read."""
    import json

    import pyarrow.parquet as pq

    key = RESULT_HASH_KEY.encode()
    try:
        meta = pq.read_schema(path).metadata or {}
    except Exception:  # noqa: BLE001 - an unreadable file has no owner we can name
        return None
    if key in meta:
        return meta[key].decode()
    try:
        attrs = json.loads(meta.get(b"PANDAS_ATTRS", b"{}"))
    except ValueError:
        return None
    value = attrs.get(RESULT_HASH_KEY) if isinstance(attrs, dict) else None
    return value if isinstance(value, str) else None


def check_owner(path: str | os.PathLike, result_hash: str, force: bool = False) -> None:
    """Refuse to overwrite a result file written by another config, unless ``force``.

    The same config overwrites (a deterministic rerun gives the same rows); a file of
    another config, or one whose config cannot be told, is kept unless ``--force``."""
    p = Path(path)
    if force or not p.exists():
        return
    stored = stored_result_hash(p)
    if stored == result_hash:
        return
    whose = (
        f"written by another config (hash {stored[:12]}, this config {result_hash[:12]})"
        if stored
        else f"of an unknown config (no {RESULT_HASH_KEY} readable in it: an older mcengine, or not ours; "
        f"this config {result_hash[:12]})"
    )
    raise _error(f"{p} holds results {whose}; use another --out DIR, or --force to overwrite it")


@contextmanager
def writing(out: OutDir | str | os.PathLike, origin: str = "--out") -> Iterator[OutDir]:
    """``with writing(out) as o: compute; write``: :func:`prepare` first; if the body raises,
    the directories created here are removed again where still empty (a failed command
    leaves nothing behind), and the exception goes on."""
    created = _Created()
    try:
        o = prepare(out, origin, _created=created)
        yield o
    except BaseException:
        for d in created.dirs:
            try:
                d.rmdir()
            except OSError:
                break  # not empty (or gone): leave it and its parents
        raise
