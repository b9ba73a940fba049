"""The Parquet dataset of a sweep: atomic chunk files, manifest, resume (the only pyarrow import).

Layout of an output directory (``pandas.read_parquet(DIR)`` reads it as is)::

    part-00000.parquet   one per chunk of ``chunk_size`` consecutive episodes
    part-00001.parquet
    _manifest.json       config hash, config, totals, completed chunk ids
    .tmp-*               only while a file is being written

pyarrow's dataset reader ignores names starting with ``_`` or ``.``, so the manifest
and temp files never reach ``read_parquet``. Anything else in the directory would,
so a directory holding other visible files is refused.

Writes are atomic: a part (and the manifest) is written to ``.tmp-<name>.<pid>`` in
the same directory, fsynced, renamed with ``os.replace`` and the directory fsynced.
A crash therefore leaves whole part files only (plus maybe a stale temp file).

Resume: when ``DIR/_manifest.json`` has the same config hash, every chunk whose part
file is present *and* verifies (readable footer, same config hash in its metadata,
the expected episode ids) is skipped, whether or not the manifest lists it (a crash
between rename and manifest update leaves such a part); a part that does not verify
is deleted and recomputed; stale temp files are deleted. A different config hash is
refused unless ``force`` (which deletes the parts, manifest and temp files, and
nothing else). ``chunk_size`` is not part of the hash: a *complete* sweep is read back
whatever ``chunk_size`` is given now; resuming a *partial* sweep with another
``chunk_size`` is refused (the part boundaries would not line up) -- rerun with the
stored chunk size, or ``force``. A sweep holds an exclusive ``flock`` on the directory,
so two sweeps cannot write into one directory at once.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from mcengine.config.plan import Plan
from mcengine.results import provenance

__all__ = [
    "MANIFEST_NAME",
    "ResultsDirError",
    "RunnerOutputError",
    "SweepStore",
    "read_results",
    "part_name",
    "write_table",
]

MANIFEST_NAME = "_manifest.json"
TMP_PREFIX = ".tmp-"
PART_RE = re.compile(r"^part-(\d{5,})\.parquet$")
FORMAT = "mcengine-results/1"

META_CONFIG = b"mcengine.config"
META_HASH = b"mcengine.config_hash"
META_PROVENANCE = b"mcengine.provenance"


class ResultsDirError(Exception):
    """The output directory cannot take this sweep (CLI exit 2; nothing was written)."""


class RunnerOutputError(RuntimeError):
    """The episode runner returned something that is not one row per spec."""


def write_table(df: pd.DataFrame, path: str | Path, metadata: Mapping[str, str] | None = None) -> Path:
    """Write one Parquet table atomically (temp file in the same directory, fsync, rename)."""
    path = Path(path)
    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                               **{k.encode(): v.encode() for k, v in metadata.items()}})
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            pq.write_table(table, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def part_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


def _fsync_dir(fd: int) -> None:
    try:
        os.fsync(fd)
    except OSError:  # some filesystems do not support fsync on directories
        pass


# --------------------------------------------------------------------------- rows -> Arrow


def _py(v: Any) -> Any:
    """numpy/JAX scalars and arrays -> plain Python (lists for arrays, tuples -> lists)."""
    if hasattr(v, "shape") and hasattr(v, "tolist"):
        return v.tolist()
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        return v.item()
    if isinstance(v, tuple):
        return [_py(x) for x in v]
    return v


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _array(values: Sequence[Any]) -> pa.Array:
    vals = [_py(v) for v in values]
    present = [v for v in vals if v is not None]
    if not present or (all(_is_number(v) for v in present) and any(isinstance(v, float) for v in present)):
        return pa.array([math.nan if v is None else float(v) for v in vals], type=pa.float64())
    return pa.array(vals)


IDENTITY = ("study", "episode_id", "controller", "seed")
RUN_COLUMNS = ("backend", "status", "t_fail_s")


def fixed_columns(axes: Sequence[str]) -> tuple[str, ...]:
    """Leading result columns, in order: identity, one per grid/zip axis, backend, status, t_fail_s."""
    return IDENTITY + tuple(axes) + RUN_COLUMNS


def chunk_table(plan: Plan, index: int, rows: Sequence[Mapping[str, Any]], axis_types: Mapping[str, pa.DataType]) -> pa.Table:
    """One chunk's rows (runner output) with the plan's identity and axis columns in front."""
    specs = plan.chunk(index)
    if not isinstance(rows, Sequence) or len(rows) != len(specs):
        n = len(rows) if isinstance(rows, Sequence) else type(rows).__name__
        raise RunnerOutputError(f"runner returned {n} rows for {len(specs)} episodes (chunk {index})")
    fixed = fixed_columns(plan.axes)
    metric_names: dict[str, None] = {}
    for spec, row in zip(specs, rows):
        if not isinstance(row, Mapping) or "status" not in row:
            raise RunnerOutputError(f"runner row for episode {spec.episode_id} is not a mapping with a 'status': {row!r:.200}")
        for key in ("episode_id", "controller", "seed"):
            if key in row and _py(row[key]) != getattr(spec, key):
                raise RunnerOutputError(
                    f"runner row {key}={row[key]!r} does not match episode {spec.episode_id} ({key}={getattr(spec, key)!r}); rows must come back in spec order"
                )
        for key in row:
            if key not in fixed:
                metric_names.setdefault(key)
    cfg = plan.config
    columns: dict[str, pa.Array] = {
        "study": pa.array([cfg.study] * len(specs), pa.string()),
        "episode_id": pa.array([s.episode_id for s in specs], pa.int64()),
        "controller": pa.array([s.controller for s in specs], pa.string()),
        "seed": pa.array([s.seed for s in specs], pa.int64()),
    }
    for axis in plan.axes:
        columns[axis] = pa.array([_py(s.point[axis]) for s in specs], axis_types[axis])
    # the numerics path (jax|cpu): under backend=ray its inner backend, so ray and jax rows are equal
    columns["backend"] = pa.array([cfg.numerics_backend] * len(specs), pa.string())
    columns["status"] = pa.array([str(r["status"]) for r in rows], pa.string())
    columns["t_fail_s"] = pa.array(
        [math.nan if r.get("t_fail_s") is None else float(_py(r["t_fail_s"])) for r in rows], pa.float64()
    )
    for name in metric_names:
        columns[name] = _array([r.get(name) for r in rows])
    return pa.table(columns)


def axis_types(plan: Plan) -> dict[str, pa.DataType]:
    """One Arrow type per axis from all its values, so every part agrees."""
    return {a: _array([p[a] for p in plan.points]).type for a in plan.axes}


# --------------------------------------------------------------------------- reading


def _part_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if PART_RE.match(p.name))


def read_metadata(path: str | Path) -> dict[str, Any]:
    """mcengine metadata of one part: {'config': dict, 'config_hash': str, 'provenance': dict}."""
    meta = pq.read_schema(path).metadata or {}
    out: dict[str, Any] = {}
    if META_CONFIG in meta:
        out["config"] = json.loads(meta[META_CONFIG])
    if META_HASH in meta:
        out["config_hash"] = meta[META_HASH].decode()
    if META_PROVENANCE in meta:
        out["provenance"] = json.loads(meta[META_PROVENANCE])
    return out


def _read_parts(files: Sequence[Path]) -> pd.DataFrame:
    schemas = [pq.read_schema(f) for f in files]
    schema = pa.unify_schemas([s.remove_metadata() for s in schemas], promote_options="permissive")
    table = ds.dataset([str(f) for f in files], format="parquet", schema=schema).to_table()
    df = table.to_pandas()
    return df.sort_values("episode_id", kind="stable").reset_index(drop=True)


def read_results(directory: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """All rows of a results directory (sorted by episode_id) and the first part's metadata."""
    d = Path(directory)
    if not d.is_dir():
        raise ResultsDirError(f"{d}: no such results directory")
    files = _part_files(d)
    if not files:
        raise ResultsDirError(f"{d}: no part-*.parquet files (is it an mcengine results directory?)")
    return _read_parts(files), read_metadata(files[0])


# --------------------------------------------------------------------------- the store


class SweepStore:
    """Output directory of one sweep. The constructor only reads; writing starts in :meth:`start`."""

    def __init__(self, out_dir: str | Path, plan: Plan, force: bool = False):
        self.dir = Path(out_dir)
        self.plan = plan
        self.force = force
        self.config_hash = provenance.config_hash(plan.config)
        self.axis_types = axis_types(plan)
        self.manifest: dict[str, Any] | None = None
        self.done: set[int] = set()
        self._bad_parts: list[Path] = []
        self._clear = False
        self._dir_fd: int | None = None
        self._ref_schema: pa.Schema | None = None
        try:
            self._check()
        except BaseException:
            self.close()
            raise

    # -- checks (no writes) --------------------------------------------------

    def _fail(self, why: str, fix: str = "use another --out DIR, or --force to delete its results") -> None:
        if self.force:
            self._clear = True
        else:
            raise ResultsDirError(f"{self.dir}: {why}; {fix}")

    def _check(self) -> None:
        if not self.dir.exists():
            return
        if not self.dir.is_dir():
            raise ResultsDirError(f"{self.dir} exists and is not a directory")
        self._lock()
        names = [p.name for p in self.dir.iterdir()]
        foreign = [n for n in names if not (PART_RE.match(n) or n == MANIFEST_NAME or n.startswith((".", "_")))]
        if foreign:
            raise ResultsDirError(
                f"{self.dir} holds files that are not part of an mcengine results dataset ({', '.join(sorted(foreign)[:5])}); "
                "pandas.read_parquet(DIR) would try to read them. Use an empty or new --out DIR"
            )
        parts = [n for n in names if PART_RE.match(n)]
        mpath = self.dir / MANIFEST_NAME
        if not mpath.exists():
            if parts:
                self._fail(f"holds {len(parts)} part files but no {MANIFEST_NAME}")
            return
        try:
            manifest = json.loads(mpath.read_text())
            stored_hash, stored_chunk = manifest["config_hash"], int(manifest["chunk_size"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            self._fail(f"{MANIFEST_NAME} is unreadable ({err})")
            return
        if stored_hash != self.config_hash:
            self._fail(
                f"holds results of a different config (study {manifest.get('study')!r}, hash {stored_hash[:12]}, "
                f"this config {self.config_hash[:12]})"
            )
            return
        if int(manifest.get("total_episodes", -1)) != self.plan.n_episodes:
            self._fail(f"{MANIFEST_NAME} says {manifest.get('total_episodes')} episodes, this config plans {self.plan.n_episodes}")
            return
        self.manifest = manifest
        if stored_chunk != self.plan.chunk_size:
            stored_plan = self.plan.rechunk(stored_chunk)
            done = self._verify_parts(stored_plan, record=False)
            if len(done) == stored_plan.n_chunks:  # complete: just read it back
                self.plan = stored_plan
            else:
                self.manifest = None
                self._fail(
                    f"holds a partial sweep ({len(done)}/{stored_plan.n_chunks} chunks) written with chunk_size={stored_chunk}, "
                    f"not {self.plan.chunk_size}",
                    f"rerun with chunk_size={stored_chunk} to resume it, or --force to start over",
                )
                return
        self.done = self._verify_parts(self.plan, record=True)

    def _verify_parts(self, plan: Plan, record: bool) -> set[int]:
        done: set[int] = set()
        for i in range(plan.n_chunks):
            path = self.dir / part_name(i)
            if not path.exists():
                continue
            if self._part_ok(path, plan.chunk_range(i)):
                done.add(i)
            elif record:
                self._bad_parts.append(path)
        if record:  # parts past the plan's end cannot be ours
            extra = {self.dir / n for n in os.listdir(self.dir) if PART_RE.match(n)} - {
                self.dir / part_name(i) for i in range(plan.n_chunks)
            }
            self._bad_parts += sorted(extra)
        return done

    def _part_ok(self, path: Path, ids: range) -> bool:
        try:
            pf = pq.ParquetFile(path)
            meta = pf.schema_arrow.metadata or {}
            if meta.get(META_HASH, b"").decode() != self.config_hash or pf.metadata.num_rows != len(ids):
                return False
            got = pf.read(columns=["episode_id"]).column("episode_id").to_pylist()
        except Exception:  # noqa: BLE001 - any unreadable part is simply recomputed
            return False
        return got == list(ids)

    # -- state ---------------------------------------------------------------

    @property
    def pending(self) -> list[int]:
        return [i for i in range(self.plan.n_chunks) if i not in self.done]

    @property
    def done_episodes(self) -> int:
        return sum(len(self.plan.chunk_range(i)) for i in self.done)

    @property
    def complete(self) -> bool:
        return len(self.done) == self.plan.n_chunks

    @property
    def resuming(self) -> bool:
        return bool(self.done) and not self._clear

    # -- writes --------------------------------------------------------------

    def _lock(self) -> None:
        if self._dir_fd is not None:
            return
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ResultsDirError(f"{self.dir}: another mcengine sweep is writing to it right now") from None
        except OSError:  # filesystem without flock support: go on unlocked
            pass
        self._dir_fd = fd

    def close(self) -> None:
        if self._dir_fd is not None:
            os.close(self._dir_fd)
            self._dir_fd = None

    def __enter__(self) -> "SweepStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def start(self) -> None:
        """Make the directory ready: --force clearing, stale temp files, bad parts, manifest repair.

        A directory that does not exist yet is only created by the first :meth:`write_chunk`,
        so a sweep that fails before finishing one chunk writes nothing.
        """
        if not self.dir.exists():
            return
        for p in list(self.dir.iterdir()):
            ours = PART_RE.match(p.name) or p.name == MANIFEST_NAME
            if p.name.startswith(TMP_PREFIX) or (self._clear and ours):
                p.unlink(missing_ok=True)
        if self._clear:
            self.done, self.manifest, self._bad_parts = set(), None, []
            return
        for p in self._bad_parts:
            p.unlink(missing_ok=True)
        self._bad_parts = []
        if self.manifest is not None and sorted(self.done) != self.manifest.get("completed_chunks"):
            self._write_manifest()

    def _new_manifest(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "study": self.plan.config.study,
            "config_hash": self.config_hash,
            "config": json.loads(provenance.config_json(self.plan.config)),
            "total_episodes": self.plan.n_episodes,
            "chunk_size": self.plan.chunk_size,
            "n_chunks": self.plan.n_chunks,
            "completed_chunks": [],
            "complete": False,
            "created_at": provenance.now(),
        }

    def _atomic_write(self, name: str, write) -> None:
        tmp = self.dir / f"{TMP_PREFIX}{name}.{os.getpid()}"
        try:
            with open(tmp, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.dir / name)
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(self._dir_fd)

    def _write_manifest(self, extra: Mapping[str, Any] | None = None) -> None:
        m = self.manifest if self.manifest is not None else self._new_manifest()
        m.update(extra or {})
        m["completed_chunks"] = sorted(self.done)
        m["complete"] = self.complete
        m["updated_at"] = provenance.now()
        self.manifest = m
        text = json.dumps(m, indent=1, allow_nan=True).encode()
        self._atomic_write(MANIFEST_NAME, lambda f: f.write(text))

    def write_chunk(self, index: int, rows: Sequence[Mapping[str, Any]], prov: Mapping[str, Any]) -> None:
        """Write chunk ``index`` (its runner rows) as one part file, then record it in the manifest."""
        table = self._conform(chunk_table(self.plan, index, rows, self.axis_types))
        r = self.plan.chunk_range(index)
        meta = {
            META_CONFIG: provenance.config_json(self.plan.config).encode(),
            META_HASH: self.config_hash.encode(),
            META_PROVENANCE: json.dumps(
                {**prov, "chunk": index, "episode_ids": [r.start, r.stop - 1], "written_at": provenance.now()},
                allow_nan=True,
            ).encode(),
        }
        table = table.replace_schema_metadata(meta)
        if not self.dir.exists():
            self.dir.mkdir(parents=True)
        self._lock()
        if self.manifest is None:
            self._write_manifest({"git_commit": prov.get("git_commit"), "mcengine_version": prov.get("mcengine_version")})
        self._atomic_write(part_name(index), lambda f: pq.write_table(table, f))
        self.done.add(index)
        self._write_manifest({"columns": table.schema.names})

    def _conform(self, table: pa.Table) -> pa.Table:
        """Match the columns (order, and types where castable) of the parts already written.

        A runner that leaves out a metric in one chunk gets a null column, so every part
        has the first part's schema and ``pandas.read_parquet(DIR)`` (which takes the
        schema of one file) sees every column. New columns are appended; :func:`read_results`
        unifies schemas across parts.
        """
        if not self.done:
            return table
        if self._ref_schema is None:
            self._ref_schema = pq.read_schema(self.dir / part_name(min(self.done))).remove_metadata()
        columns, fields = [], []
        for f in self._ref_schema:
            col = table.column(f.name) if f.name in table.column_names else pa.nulls(len(table), f.type)
            if col.type != f.type:
                try:
                    col = col.cast(f.type)
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                    f = f.with_type(col.type)
            columns.append(col)
            fields.append(f)
        for name in table.column_names:
            if name not in self._ref_schema.names:
                columns.append(table.column(name))
                fields.append(table.schema.field(name))
        return pa.Table.from_arrays(columns, schema=pa.schema(fields))

    def read(self) -> pd.DataFrame:
        """Every row of this sweep, sorted by episode_id."""
        return _read_parts([self.dir / part_name(i) for i in sorted(self.done)])
