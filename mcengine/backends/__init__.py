"""Executors that run a sweep's chunks somewhere other than this process.

``ray_backend``: ``backend: ray``, chunks on long-lived Ray actors (imported only when
that backend is chosen; Ray is the optional ``[ray]`` extra). ``ray_bench``: its
per-chunk overheads, measured on a local Ray instance.
"""
