"""Every physical, scenario, sensor and controller parameter, with the paper's defaults.

This is the one defaults module (SPEC §7): a YAML config only states what differs
from here. Models are frozen and reject unknown keys, so a typo is an error, not a
silently ignored setting. Units are in the field names where they are not SI;
the numerical code converts once, in :func:`mcengine.plant.mjcf` /
:mod:`mcengine.control`, never in the kernels.
"""

from __future__ import annotations

import math
import os
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

GRAVITY = 9.81  # m/s^2, MuJoCo's default |g| is 9.81
SENSOR_BUFFER_TICKS = 128  # the sensor's ring buffer; > the largest latency allowed (100 ms at 1 kHz)


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class PlantParams(_Frozen):
    """SPEC §1. Ratios scale the *true* plant; controllers keep nominal values."""

    dof: Literal[1, 3] = 1
    tip_mass_kg: float = Field(1e-3, gt=0)
    mass_ratio: float = Field(1.0, gt=0, description="true tip mass / nominal")
    tissue_mass_kg: float = Field(0.5, gt=0)
    servo_kp: float = Field(8000.0, gt=0, description="tissue servo stiffness, N/m")
    servo_kv: float = Field(120.0, ge=0, description="tissue servo damping, N s/m")
    phantom: Literal["stiff", "soft"] = Field("stiff", description="'soft' = realism preset servo (3000 N/m, 78 N s/m)")
    contact: Literal["default", "stiff_contact"] = Field(
        "default", description="'default': d=0.9, 11.4 N/m; 'stiff_contact': d=0.01, 16 N/m"
    )
    k_env_ratio: float = Field(1.0, gt=0, description="contact stiffness multiplier")
    contact_damping_ratio: float = Field(
        1.0, ge=0, description="contact damping as a fraction of critical for the in-contact tip"
    )
    tip: Literal["capsule", "probe_box"] = "capsule"
    friction: float = Field(0.3, ge=0, description="sliding friction coefficient (3-DOF)")
    timestep_s: float = Field(1e-3, gt=0)

    @property
    def k_env_nominal(self) -> float:
        """Static contact stiffness of the preset, N/m (before k_env_ratio)."""
        return 11.4 if self.contact == "default" else 16.0

    @property
    def contact_d(self) -> float:
        """MuJoCo solimp impedance (d0 = dwidth) of the preset."""
        return 0.9 if self.contact == "default" else 0.01

    @property
    def servo_gains(self) -> tuple[float, float]:
        return (3000.0, 78.0) if self.phantom == "soft" else (self.servo_kp, self.servo_kv)


class SurfaceParams(_Frozen):
    """SPEC §2 surface motion. Amplitudes in µm, frequencies in Hz, phases in rad."""

    kind: Literal["harmonic", "recorded"] = Field(
        "harmonic",
        description="'harmonic' = the cardiac/respiratory lines below; 'recorded' = "
        "surface.trace replaces them (a0, broadband and ectopic still add)",
    )
    trace: str | None = Field(
        None,
        validate_default=True,
        description="recorded kind: CSV or Parquet with time_s (s) and "
        "z_um (µm) [, x_um, y_um], periodically extended (mcengine/scenario/recorded.py)",
    )
    a0_um: float = 0.0
    f_c_hz: float = Field(1.2, gt=0, description="cardiac frequency the controller assumes")
    detune: float = Field(0.0, gt=-1, description="true f_c = (1 + detune) * f_c_hz")
    a_c_um: float = Field(200.0, ge=0)
    a_2c_um: float = Field(60.0, ge=0)
    f_r_hz: float = Field(0.25, gt=0)
    a_r_um: float = Field(300.0, ge=0)
    phase_c: float = 0.0
    phase_2c: float = 0.0
    phase_r: float = 0.0
    slip_x_um: float = Field(150.0, ge=0, description="lateral cardiac slip amplitude, x (3-DOF)")
    slip_y_um: float = Field(100.0, ge=0, description="lateral cardiac slip amplitude, y (3-DOF)")
    slip_phase: float = Field(math.pi / 3, description="phase of the (in-phase) x/y slip")
    broadband_um: float = Field(0.0, ge=0, description="RMS of band-limited coloured motion")
    broadband_band_hz: tuple[float, float] = (0.5, 6.0)
    ectopic: bool = False
    ectopic_um: float = Field(150.0, ge=0)
    ectopic_width_s: float = Field(0.25, gt=0)
    drift: bool = False
    drift_to_hz: float = Field(1.6, gt=0)
    drift_window_s: tuple[float, float] = (2.0, 5.0)

    @field_validator("trace")
    @classmethod
    def _trace_given(cls, v: str | None, info) -> str | None:
        """A trace with ``kind: recorded`` and only then. Its file is not read here (building
        Params touches no file): :func:`mcengine.config.load.validate_config` checks it once
        where a config is loaded, and the scenario reads it where the surface is built."""
        kind = info.data.get("kind")
        if kind == "recorded" and v is None:
            raise ValueError(
                "surface.kind is 'recorded': give surface.trace, a CSV or Parquet file with columns time_s and z_um"
            )
        if v is not None:
            if kind != "recorded":
                raise ValueError("a trace is only read with surface.kind: recorded")
            # Absolute, so the resolved config names one file wherever it is read back (a
            # manifest, another working directory). A relative path here is relative to the
            # working directory; mcengine.config.load resolves the ones written in a config
            # file against the file's directory before they get here.
            v = os.path.abspath(v)
        return v

    @field_validator("broadband_band_hz", "drift_window_s")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (0 <= v[0] < v[1]):
            raise ValueError("must be two increasing non-negative numbers")
        return v


class SensorParams(_Frozen):
    """SPEC §2 sensing: true latency, sample rate and noise of the surface sensor."""

    noise_um: float = Field(5.0, ge=0, description="surface sensor noise σ per axis")
    latency_ms: float = Field(15.0, ge=0, le=100, description="true sensing latency")
    rate_hz: float = Field(1000.0, gt=0, le=1000, description="surface sample-and-hold rate")
    tip_noise_um: float = Field(0.0, ge=0, description="tip encoder noise σ")
    force_noise_mN: float = Field(
        0.02, ge=0, description="force-sensor noise σ of the contact-force reading (force_soft_sensed)"
    )
    prehistory: Literal["hold", "true_motion"] = Field(
        "hold",
        description="start-up: 'hold' = the sensor's buffer holds d(0) before t = 0 and the "
        "tissue starts at rest; 'true_motion' = the buffer holds the surface's motion before t = 0 "
        "and the tissue starts with its velocity d'(0)",
    )


class ControllerParams(_Frozen):
    """SPEC §3. Everything a controller assumes (nominal model, tuning, limits)."""

    latency_ms: float = Field(15.0, ge=0, le=100, description="latency the controller assumes")
    horizon: int = Field(25, ge=2, le=200)
    q_p: float = Field(5e8, gt=0)
    q_v: float = Field(1e5, ge=0)
    r: float = Field(1.0, gt=0)
    u_max_N: float = Field(0.05, gt=0)
    v_max_mm_s: float = Field(2.0, gt=0)
    observer_gain: tuple[float, float, float] = (0.6, 12.0, 400.0)
    kf_q_um: float = Field(0.1, ge=0, description="exosystem KF process noise σ per step (axial)")
    kf_q_lat_um: float = Field(1.0, ge=0, description="exosystem KF process noise σ per step (lateral)")
    kf_r_um: float | None = Field(
        5.0,
        gt=0,
        description="KF measurement σ the controller is designed for (nominal sensor); "
        "None = the sensor's true noise_um. Fixed by default, so a noise sweep degrades the "
        "sensor under an unchanged controller, as in the mismatch studies",
    )
    kf_p0_um: float = Field(300.0, gt=0, description="initial KF state σ")
    k_m: float = Field(10.0, gt=0, description="impedance stiffness K_m, N/m (baselines)")
    vel_filter_hz: float = Field(10.0, gt=0, description="impedance baseline velocity filter cutoff")
    tracker_f0_hz: float | None = Field(
        None,
        ge=0.5,
        le=3.0,
        description="preview_adaptive: the rate tracker's initial estimate, Hz (within its "
        "plausible 0.5-3 Hz); None = the assumed surface.f_c_hz",
    )
    f_max_mN: float = Field(math.inf, gt=0, description="force cap (force studies); inf = none")
    force_sensor: bool = Field(
        False,
        description="force_hard/force_soft: correct the force row's bound by the sensed-minus-"
        "predicted contact force gap (realism study)",
    )
    v_shear_mm_s: float = Field(0.8, gt=0)
    facet_backoff: float = Field(0.70, gt=0, le=1)
    rho_s: float = Field(1e8, gt=0, description="soft shear slack weight (SI)")
    rho_f: float = Field(5e7, gt=0, description="soft force slack weight (force_soft), SI")
    fallback_decay: float = Field(0.98, ge=0, lt=1, description="per-step decay of a held command")
    solver: Literal["osqp", "admm", "unconstrained"] | None = Field(
        None, description="None = osqp on backend=cpu, admm on backend=jax"
    )
    admm_iters: int = Field(50, ge=1, le=10000)
    admm_rho: float = Field(0.03, gt=0)
    admm_fail_res: float = Field(
        1e-4,
        gt=0,
        description="ADMM primal residual above which a solve counts as infeasible "
        "(after iterating on up to 4 x admm_iters while above it)",
    )
    qp_shortcut: bool = Field(
        True,
        description="batched ADMM: take the unconstrained minimiser -H^-1 q wherever it is "
        "feasible on every row (then it is the exact QP optimum); ADMM only for the rest",
    )
    qp_active_set_rounds: int = Field(
        6,
        ge=0,
        le=25,
        description="with qp_shortcut: guesses of the active rows (solved exactly, "
        "accepted only where the KKT conditions hold) before ADMM; 0 = straight to ADMM",
    )
    admm_buffer: float = Field(
        0.25,
        gt=0,
        le=1,
        description="with qp_shortcut: the ADMM buffer as a fraction of the batch "
        "(of each device's shard when sharded; more constrained episodes take further passes; "
        "1 = one full pass)",
    )
    qp_kernel: Literal["jnp", "pallas"] = Field(
        "jnp",
        description="batched ADMM: what runs its fixed iterations: 'jnp' (XLA operations, the reference) "
        "or 'pallas' (one Pallas kernel per pass; Triton on a GPU, elsewhere interpret mode, "
        "an emulator for tests)",
    )
    osqp_eps: float = Field(1e-7, gt=0)

    # `f_max_mN` may legitimately be +inf (SPEC §3): allow inf on this field only.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=True)

    @field_validator("*", mode="after")
    @classmethod
    def _finite(cls, v, info):
        if info.field_name != "f_max_mN" and isinstance(v, float) and not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    @field_validator("f_max_mN", mode="after")
    @classmethod
    def _not_nan(cls, v: float) -> float:
        if math.isnan(v):
            raise ValueError("must be a number (inf allowed), not NaN")
        return v


class TaskParams(_Frozen):
    """SPEC §2 task profile; lengths in mm, times in s."""

    start_gap_mm: float = 2.0
    hover_gap_mm: float = 0.5
    depth_mm: float = Field(-0.3, description="final gap (negative = penetration)")
    approach_s: tuple[float, float] = (0.0, 1.0)
    ramp_s: tuple[float, float] = Field((2.0, 2.5), validate_default=True)  # checked against approach_s
    free_window_s: tuple[float, float] = (1.0, 2.0)
    contact_window_s: tuple[float, float] = (3.0, 8.0)
    hover_only: bool = Field(False, description="drift study: hover to the end, no penetration")
    drift_window_s: tuple[float, float] = Field((5.5, 8.0), description="drifted window of the drift study")
    shear_budget_mm_s: float = Field(
        0.80,
        gt=0,
        description="lateral shear budget of the violation metric (the controllers' "
        "own v_shear_mm_s is a tuning, not the metric)",
    )

    @field_validator("approach_s", "ramp_s", "free_window_s", "contact_window_s", "drift_window_s")
    @classmethod
    def _increasing(cls, v: tuple[float, float]) -> tuple[float, float]:
        # A zero-length blend divides by zero: the reference would be NaN.
        if not (0 <= v[0] < v[1]):
            raise ValueError("must be two increasing non-negative numbers (start < end)")
        return v

    @field_validator("ramp_s")
    @classmethod
    def _ramp_after_approach(cls, v: tuple[float, float], info) -> tuple[float, float]:
        a = info.data.get("approach_s")  # absent when approach_s itself is invalid
        if a is not None and a[1] > v[0]:
            raise ValueError(
                f"the ramp must start no earlier than the approach ends (task.approach_s ends at {a[1]:g} s)"
            )
        return v


class Params(_Frozen):
    """Everything one episode needs besides the controller name and the seed."""

    plant: PlantParams = PlantParams()
    surface: SurfaceParams = SurfaceParams()
    sensor: SensorParams = SensorParams()
    controller: ControllerParams = ControllerParams()
    task: TaskParams = TaskParams()
    duration_s: float = Field(8.0, gt=0, le=600)
    dtype: Literal["float64", "float32"] = Field(
        "float64", description="arithmetic of the batched (jax) path; the cpu reference is float64 only"
    )

    @model_validator(mode="after")
    def _ticks(self) -> Params:
        """Latencies and the sample period must be whole ticks that the sensor's ring
        buffer can hold (``sensor.latency_ms``, ``controller.latency_ms``, ``sensor.rate_hz``)."""
        Ts_ms = self.plant.timestep_s * 1e3
        period_ms = 1000.0 / self.sensor.rate_hz
        for name, given, ms in (
            ("sensor.latency_ms", f"{self.sensor.latency_ms:g} ms", self.sensor.latency_ms),
            ("controller.latency_ms", f"{self.controller.latency_ms:g} ms", self.controller.latency_ms),
            ("sensor.rate_hz", f"{self.sensor.rate_hz:g} Hz (a sample period of {period_ms:g} ms)", period_ms),
        ):
            ticks = ms / Ts_ms
            if abs(ticks - round(ticks)) > 1e-9:
                raise ValueError(f"{name}: {given} is not a whole number of {Ts_ms:g} ms ticks (plant.timestep_s)")
        if round(self.sensor.latency_ms / Ts_ms) >= SENSOR_BUFFER_TICKS:
            raise ValueError(f"sensor.latency_ms: at most {SENSOR_BUFFER_TICKS - 1} ticks of latency are supported")
        # The rollout runs round(duration_s / timestep_s) ticks (mcengine.rollout.tick.n_steps):
        # zero ticks would be an episode that measures nothing yet reports `ok`.
        if round(self.duration_s / self.plant.timestep_s) < 1:
            raise ValueError(
                f"duration_s: {self.duration_s:g} s is shorter than one {Ts_ms:g} ms tick "
                "(plant.timestep_s), so the episode would have no steps"
            )
        return self
