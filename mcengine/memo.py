"""Set-up values kept for the very objects they were computed from.

A derivative's shifted set-ups (:func:`mcengine.studies.derivatives.tangent`) prepare again
a group whose points differ from the base's in one section only: the other sections are
the base's own instances (:func:`mcengine.config.paths.with_param` keeps them). Params are
frozen, so what a function computes from those instances is what it computed before.
:class:`ByIdentity` keeps it, keyed by the arguments' identities (plain numbers and strings
by value), without hashing or comparing the models field by field, which is what made
such a set-up cost as much as the first one. A kept value is shared: it must be
immutable (read-only arrays, tuples, frozen models).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

_BY_VALUE = (int, float, str, bool, type(None))


def _key(args: tuple) -> tuple:
    return tuple((type(a), a) if type(a) in _BY_VALUE else (None, id(a)) for a in args)


class ByIdentity:
    """``fn(*args)`` kept for the ``maxsize`` most recent argument tuples, looked up by
    identity. The arguments are held with the value, so no id is reused while it is kept."""

    def __init__(self, fn: Callable[..., Any], maxsize: int):
        self._fn, self._maxsize = fn, maxsize
        self._kept: OrderedDict[tuple, tuple[tuple, Any]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def __call__(self, *args):
        key = _key(args)
        with self._lock:
            hit = self._kept.get(key)
            if hit is not None:
                self._kept.move_to_end(key)
                self.hits += 1
                return hit[1]
        value = self._fn(*args)
        with self._lock:
            self.misses += 1
            self._kept[key] = (args, value)
            self._kept.move_to_end(key)
            while len(self._kept) > self._maxsize:
                self._kept.popitem(last=False)
        return value

    def cache_clear(self) -> None:
        with self._lock:
            self._kept.clear()
            self.hits = self.misses = 0


class Bounded(OrderedDict):
    """A dict that keeps its ``maxsize`` most recently set or read entries (for
    :func:`mcengine.config.paths.with_param`'s ``kept`` sections, which hold their bases)."""

    def __init__(self, maxsize: int):
        super().__init__()
        self.maxsize = maxsize
        self._lock = threading.Lock()

    def get(self, key, default=None):
        with self._lock:
            if key not in self:
                return default
            self.move_to_end(key)
            return super().__getitem__(key)

    def __setitem__(self, key, value):
        with self._lock:
            super().__setitem__(key, value)
            self.move_to_end(key)
            while len(self) > self.maxsize:
                self.popitem(last=False)
