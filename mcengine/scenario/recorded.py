"""Recorded surface motion (``surface.kind: recorded``): read, check and resample a trace.

A trace is a CSV or Parquet table with columns ``time_s`` (seconds, strictly
increasing) and ``z_um`` (axial displacement, µm), optionally ``x_um`` and ``y_um``
(lateral, µm; both or neither). It is **periodically extended** with period
``T = t[-1] - t[0] + dt``, dt the median sample interval (the last sample joins the
first by linear interpolation, as if the recording were one period of a loop), and
**resampled** once, at configuration time, to ``N = round(T / Ts)`` equally spaced
points (spacing ``T / N``, within half a tick of the control period ``Ts``; the period
itself is kept exact). Episode time 0 is the trace's first sample. Inside jit the
surface is a linear interpolation of that table at ``t mod T``
(:func:`mcengine.scenario.surface.surface`).

This module is I/O at the edge: :func:`load_trace` raises ``ValueError`` with a
message the config layer reports under ``surface.trace`` (exit 2, before compute).
:func:`trace_sha256` is the file's content hash, part of the config hash.
"""

from __future__ import annotations

import hashlib
import io
import os
from functools import lru_cache

import numpy as np

COLUMNS = ("time_s", "z_um")
LATERAL = ("x_um", "y_um")
MIN_DT_S, MAX_DT_S = 1e-5, 0.1  # sample interval: 10 Hz .. 100 kHz
MAX_UM = 1e4  # |displacement| above 10 mm is not cortical motion in µm
MIN_PTP_UM = 1e-2  # a trace whose motion is under 10 nm peak to peak was likely given in m or mm


def _read_bytes(path: str) -> bytes:
    if not os.path.isfile(path):
        raise ValueError(f"{path!r}: no such file")
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise ValueError(f"{path!r}: could not be read: {e.strerror or e}") from None


def _read(path: str, data: bytes):
    """The table parsed from ``data``, the bytes read once from ``path`` (so the table
    and its :func:`trace_sha256` describe the same contents)."""
    import pandas as pd

    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".parquet":
            return pd.read_parquet(io.BytesIO(data))
        if ext == ".csv":
            return pd.read_csv(io.BytesIO(data), comment="#")
    except Exception as e:  # unreadable: say why, don't crash the config check
        raise ValueError(f"{path!r}: could not be read as {ext[1:]}: {e}") from None
    raise ValueError(f"{path!r}: give a .csv or .parquet file")


def _check(path: str, df) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{path!r}: missing column(s) {', '.join(missing)}; need time_s (s) and z_um (µm), "
            f"optionally x_um and y_um (found {', '.join(map(str, df.columns))})"
        )
    lat = [c for c in LATERAL if c in df.columns]
    if len(lat) == 1:
        raise ValueError(f"{path!r}: give both lateral columns x_um and y_um or neither (found only {lat[0]})")
    cols = list(COLUMNS) + lat
    try:
        a = df[cols].to_numpy(dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{path!r}: columns {', '.join(cols)} must be numbers") from None
    if a.shape[0] < 2:
        raise ValueError(f"{path!r}: at least 2 samples are needed, found {a.shape[0]}")
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{path!r}: non-finite value in column {cols[c]} at row {r} (NaN/inf not allowed)")
    t = a[:, 0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        r = int(np.argmax(dt <= 0))
        raise ValueError(f"{path!r}: time_s must be strictly increasing (row {r + 1}: {t[r + 1]:g} after {t[r]:g})")
    med = float(np.median(dt))
    if not MIN_DT_S <= med <= MAX_DT_S:
        hint = " (is time in ms? give seconds)" if med > MAX_DT_S else ""
        raise ValueError(f"{path!r}: median sample interval {med:g} s is outside [{MIN_DT_S:g}, {MAX_DT_S:g}] s{hint}")
    disp = a[:, 1:]
    if np.max(np.abs(disp)) > MAX_UM:
        raise ValueError(
            f"{path!r}: |displacement| up to {np.max(np.abs(disp)):g} µm exceeds {MAX_UM:g} µm "
            "(displacements must be in µm)"
        )
    if np.ptp(disp[:, 0]) < MIN_PTP_UM:
        raise ValueError(
            f"{path!r}: z_um moves only {np.ptp(disp[:, 0]):g} µm peak to peak "
            "(displacements must be in µm, not m or mm)"
        )
    return t, disp[:, 0], (disp[:, 1:].T if lat else None)


@lru_cache(maxsize=64)
def _load(path: str, mtime_ns: int, size: int):
    """``(checked columns, sha256 hex)`` of the file as it is at (mtime, size)."""
    data = _read_bytes(path)
    return _check(path, _read(path, data)), hashlib.sha256(data).hexdigest()


def _cached(path: str):
    try:
        st = os.stat(path)
    except OSError:
        raise ValueError(f"{path!r}: no such file") from None
    return _load(path, st.st_mtime_ns, st.st_size)


def load_trace(path: str):
    """``(t, z_um, xy_um | None)`` of a checked trace; ``ValueError`` with the reason otherwise."""
    return _cached(path)[0]


def trace_sha256(path: str) -> str:
    """sha256 (hex) of the trace file's bytes: the trace's identity in the config hash
    (:func:`mcengine.results.provenance.config_hash`), so an edited trace is another
    config. Computed from the same read as :func:`load_trace`'s table, and checked like
    it (``ValueError`` for a missing or invalid file)."""
    return _cached(path)[1]


def period_s(t: np.ndarray) -> float:
    return float(t[-1] - t[0] + np.median(np.diff(t)))


def resampled(path: str, Ts: float) -> tuple[np.ndarray, float]:
    """The trace on its periodic grid: ``(table (3, N) in m (z, x, y), period T in s)``; the
    table read-only, one per file as it is and period (the points of a sweep share it)."""
    load_trace(path)  # checked, or the ValueError
    st = os.stat(path)
    return _resampled(path, st.st_mtime_ns, st.st_size, Ts)


@lru_cache(maxsize=16)
def _resampled(path: str, mtime_ns: int, size: int, Ts: float) -> tuple[np.ndarray, float]:
    t, z, xy = _load(path, mtime_ns, size)[0]
    T = period_s(t)
    n = max(2, int(round(T / Ts)))
    tj = np.arange(n) * (T / n)
    rel = t - t[0]
    rows = [z] + (list(xy) if xy is not None else [])
    table = np.zeros((3, n))
    for i, v in enumerate(rows):
        table[i] = np.interp(tj, rel, v, period=T)
    table = table * 1e-6
    table.flags.writeable = False
    return table, T


def table_len(path: str, Ts: float) -> int:
    """N, the resampled table's length (it sets the compiled layout)."""
    t, _, _ = load_trace(path)
    return max(2, int(round(period_s(t) / Ts)))
