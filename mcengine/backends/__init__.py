"""Executors that run a sweep's chunks somewhere other than this process.

``ray_backend``: ``backend: ray``, chunks on long-lived Ray actors (imported only when
that backend is chosen; Ray is the optional ``[ray]`` extra). Its per-chunk overheads
are measured by :mod:`mcengine.bench.ray_driver`.
"""


class SweepError(RuntimeError):
    """A runtime failure of a sweep (CLI exit 1); completed chunks stay on disk."""
