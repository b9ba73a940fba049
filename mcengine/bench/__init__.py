"""Benchmarks behind ``mcengine bench``: rollout throughput, sampling-design cost, QP
timing and the Ray driver's ceiling."""
