"""Python's cyclic garbage collector paused around a set-up's host work.

Preparing a batch builds many small short-lived objects per episode (validated sections,
NumPy scalars, pytrees); each thousand of them can start a collection, and a full one walks
every object the process holds (JAX's and MuJoCo's included). In a gradient step's seven
set-ups of 1 000 points that walking was about half the host time (2-core CPU, 2026-12-25).
:func:`paused` turns the collector off for the duration of the work and back on after it
(if it was on), so the set-up's cycles, if any, are collected by the next collection
instead of during it; nothing is freed later than one set-up.
"""

from __future__ import annotations

import functools
import gc
import threading

_lock = threading.Lock()
_depth = 0
_was_enabled = False


class _Paused:
    def __enter__(self):
        global _depth, _was_enabled
        with _lock:
            if _depth == 0:
                _was_enabled = gc.isenabled()
                gc.disable()
            _depth += 1

    def __exit__(self, *exc):
        global _depth
        with _lock:
            _depth -= 1
            if _depth == 0 and _was_enabled:
                gc.enable()
        return False


def paused():
    """A context in which the cyclic collector does not run (re-entrant, thread-safe: the
    collector is on again when the outermost context of every thread has ended)."""
    return _Paused()


def while_paused(fn):
    """``fn`` run inside :func:`paused`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with paused():
            return fn(*args, **kwargs)

    return wrapper
