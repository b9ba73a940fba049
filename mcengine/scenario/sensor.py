"""Surface sensor (SPEC §2): true latency, sample-and-hold rate, seeded Gaussian noise.

The sensor looks at the *actual* tissue surface (the servoed body, not the
prescribed waveform) through a ring buffer: at tick k it reports the surface of
tick ``k - latency_steps`` plus noise, refreshed every ``period_steps`` ticks and
held in between. Pure functions; the buffer has a fixed size so that episodes
with different latencies batch together.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcengine.params import SENSOR_BUFFER_TICKS as BUFFER


class SensorConsts(NamedTuple):
    latency_steps: jnp.ndarray  # int
    period_steps: jnp.ndarray  # int
    noise_std: jnp.ndarray  # m


class SensorState(NamedTuple):
    buf: jnp.ndarray  # (n_ax, BUFFER) true surface history
    y_hold: jnp.ndarray  # (n_ax,) last reported sample


def sensor_init(s0, history=None) -> SensorState:
    """The sensor at t = 0. ``history``: (n_ax, BUFFER) surface of ticks -BUFFER..-1 in
    ring order (slot i holds tick i - BUFFER; ``sensor.prehistory: true_motion``);
    None holds ``s0`` in every slot (``hold``)."""
    buf = jnp.repeat(s0[:, None], BUFFER, axis=1) if history is None else history
    return SensorState(buf, s0 + 0.0)


def fresh(period_steps, k):
    """True on the ticks where the sensor reports a fresh sample."""
    return (k % period_steps) == 0


def sensor_step(sc: SensorConsts, st: SensorState, s_true, k, noise):
    """Record the true surface at tick k; return (state, reading, fresh-sample flag)."""
    buf = st.buf.at[:, k % BUFFER].set(s_true)
    delayed = buf[:, (k - sc.latency_steps) % BUFFER]
    # For k < latency the slot still holds the pre-history (d(0) held, or the true motion).
    new = fresh(sc.period_steps, k)
    y = jnp.where(new, delayed + sc.noise_std * noise, st.y_hold)
    return SensorState(buf, y), y, new


def noise(key: jax.Array, k, n_ax: int):
    """Standard normal draws of tick k: a pure function of (stream key, k)."""
    return jax.random.normal(jax.random.fold_in(key, k), (n_ax,))
