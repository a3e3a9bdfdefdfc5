"""What the controller sees: sensors, a state estimator, latencies and onboard rates.

A **sensing profile** (``Sensing``, static and hashable) is a named set of parameters:

* motion capture (or GNSS/VIO outdoors): position and attitude samples at their own rate,
  white noise, a latency;
* an IMU sampled at the physics rate (500 Hz): accelerometer (specific force, body frame) and
  gyroscope, each with a white-noise density, a turn-on bias and a bias that wanders as a
  first-order Gauss-Markov process (PX4's simulated ADIS16448), plus broadband vibration on
  the accelerometer;
* the **state estimator** that turns them into the controller's view, in
  ``piwan_jax.sim.state_estimator`` (its hook, ``SensedObservation``);
* an actuation delay (commands reach the plant late) and onboard rates: the MPC re-solved
  every ``mpc_every`` control periods and every disturbance estimator refreshed every
  ``estimator_period`` seconds. This module only *describes* them (``onboard`` returns a
  ``types.Onboard``); each controller applies them to itself (``with_onboard``: the
  MPC predicts over the delay through the commands still in the pipe).

Profiles (``PROFILES``), every figure with its source:

* ``ideal``: the paper's simulation, the true state and the true mean acceleration, no delay.
  Bit-identical to the loop without this module.
* ``mocap``: a motion-capture lab, the paper's real setup.
  - Position sigma 1 mm per axis, attitude 0.3 degrees per axis, 100 Hz: Vicon-class dynamic
    errors are under 2 mm and about 0.3 degrees at 100-200 Hz (Merriaux et al., "A Study of
    Vicon System Positioning Performance", Sensors 17(7) 2017).
  - Latency 20 ms from the cameras to the controller: Qualisys measures 6-7 ms for the camera
    system alone; Crazyswarm reports 8-26 ms end to end (Preiss et al., ICRA 2017).
  - IMU: PX4's simulated ADIS16448 (PX4 sitl_gazebo ``gazebo_imu_plugin.h``, from RotorS):
    accelerometer 4.0e-3 m/s^2/sqrt(Hz), bias random walk 6.0e-3 m/s^3/sqrt(Hz), bias
    correlation time 300 s, turn-on bias sigma 0.196 m/s^2 (20 mg); gyroscope 3.39e-4
    rad/s/sqrt(Hz) (2 x 35 deg/h/sqrt(Hz)), bias random walk 3.88e-5 rad/s^2/sqrt(Hz)
    (2 x 4 deg/h/sqrt(h)... as the plugin writes it), correlation time 1000 s, turn-on bias
    0.5 deg/s.
  - Vibration: 1.0 m/s^2 rms per axis, white at the IMU rate (rotor harmonics at 100-300 Hz
    alias into broadband at 500 Hz). ArduPilot's vibration guide calls levels below 30 m/s^2
    acceptable for position hold; 1 m/s^2 is a well-isolated flight controller of a
    lab vehicle, and it dominates the ADIS white noise (4e-3 sqrt(250) = 0.06 m/s^2).
* ``onboard``: ``mocap`` plus the paper's onboard computer: MPC every 3 control periods
  (0.06 s, 16.7 Hz, the whole number of 20 ms periods nearest the paper's 15 Hz), every
  disturbance estimator refreshed at 5 Hz (0.2 s), a 10 ms serial link to the flight
  controller.
* ``outdoor``: GNSS-RTK / VIO-class pose: position sigma 2 cm per axis at 20 Hz (u-blox
  ZED-F9P datasheet: RTK 0.01 m + 1 ppm CEP, navigation rate up to 20 Hz), attitude 1 degree
  (VIO-class), 50 ms latency ("tens of milliseconds"); the same IMU.

The estimator's errors under ``mocap`` on the training trajectories in training winds (the
bounds ``tests/test_sensing.py`` holds it to; RMS over an episode, per axis): position
under 2 mm, velocity under 3 cm/s, the acceleration estimate of a control step under
0.5 m/s^2 (the vibration averaged over 10 samples is 0.32 m/s^2). Finite differences of the
mocap positions at 100 Hz would give sqrt(2) 1 mm / 10 ms = 0.14 m/s of velocity noise alone.

Rates and latencies in seconds become whole numbers of physics steps (rounded; ``describe``
says where a value was rounded). Everything here is pure JAX with a keyed PRNG: the noise of
one episode comes from its ``Scenario.key``, so sensing seeds ``vmap`` like winds.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from piwan_jax.base import defaults
from piwan_jax.control.types import (
    DirectActuation,
    Hooks,
    Onboard,
    TrueObservation,
    delay_split,
    with_onboard,
)
from piwan_jax.sim.state_estimator import (
    Sampler,
    SensedObservation,
)

PROFILE_NAMES = defaults.SENSING_PROFILES
DEFAULT_PROFILE = defaults.DEFAULT_SENSING


@dataclasses.dataclass(frozen=True)
class Sensing:
    """A sensing profile: static (part of the compiled graph), hashable, validated."""

    profile: str = "ideal"
    # Pose source (motion capture, or GNSS/VIO outdoors). rate 0: the true state (ideal).
    mocap_rate: float = 0.0  # Hz
    pos_sigma: float = 0.0  # m, white noise per axis
    att_sigma: float = 0.0  # rad, white rotation noise per axis
    mocap_latency: float = 0.0  # s, sample to estimator
    # IMU (sampled at the physics rate).
    accel_noise: float = 0.0  # m/s^2/sqrt(Hz), white-noise density
    accel_bias_rw: float = 0.0  # m/s^3/sqrt(Hz), bias random walk
    accel_bias_tau: float = 300.0  # s, bias correlation time
    accel_turn_on: float = 0.0  # m/s^2, turn-on bias sigma
    gyro_noise: float = 0.0  # rad/s/sqrt(Hz)
    gyro_bias_rw: float = 0.0  # rad/s^2/sqrt(Hz)
    gyro_bias_tau: float = 1000.0  # s
    gyro_turn_on: float = 0.0  # rad/s
    vibration: float = 0.0  # m/s^2 rms per axis, white at the IMU rate
    # Acceleration estimate: first-order low-pass at this cutoff (Hz) on the world-frame
    # acceleration from the IMU; 0 means no filter (the plain mean over the control step).
    accel_cutoff: float = 0.0
    # Commands and rates.
    actuation_delay: float = 0.0  # s, command to plant
    mpc_every: int = 1  # control periods between MPC solves
    estimator_period: float = 0.0  # s between disturbance-estimator refreshes (0: each step)

    @property
    def is_ideal(self) -> bool:
        """True when nothing differs from the paper's simulation: the true state, no delay,
        the MPC and the estimator at every control step."""
        return (
            self.mocap_rate == 0.0
            and self.actuation_delay == 0.0
            and self.mpc_every == 1
            and self.estimator_period == 0.0
        )

    def steps(self, physics_dt: float) -> dict:
        """Rates and latencies as whole numbers of physics steps."""
        return {
            "mocap_period": max(1, round(1.0 / (self.mocap_rate * physics_dt)))
            if self.mocap_rate > 0
            else 0,
            "mocap_latency": round(self.mocap_latency / physics_dt),
            "actuation_delay": round(self.actuation_delay / physics_dt),
        }

    def estimator_every(self, control_dt: float) -> int | None:
        """Control steps between estimator refreshes, ``None`` when the profile leaves it."""
        if self.estimator_period <= 0:
            return None
        return max(1, round(self.estimator_period / control_dt))


_MOCAP = dict(
    mocap_rate=100.0,
    pos_sigma=0.001,
    att_sigma=math.radians(0.3),
    mocap_latency=0.02,
    accel_noise=4.0e-3,
    accel_bias_rw=6.0e-3,
    accel_bias_tau=300.0,
    accel_turn_on=0.196,
    gyro_noise=2.0 * 35.0 / 3600.0 / 180.0 * math.pi,
    gyro_bias_rw=2.0 * 4.0 / 3600.0 / 180.0 * math.pi,
    gyro_bias_tau=1000.0,
    gyro_turn_on=math.radians(0.5),
    vibration=1.0,
    # Chosen on the training trajectories and winds only: `python experiments/tune_sensing.py`
    # (DOB-MPC, twin plant, 10 s, sensing seeds 0-1): mean RMSE 0.0504 m unfiltered, 0.0493
    # at 5 Hz, 0.0487 at 10 Hz (best), 0.0494 at 20 Hz, 0.0499 at 40 Hz.
    accel_cutoff=10.0,
)

PROFILES: dict[str, Sensing] = {
    "ideal": Sensing(profile="ideal"),
    "mocap": Sensing(profile="mocap", **_MOCAP),
    "onboard": Sensing(
        profile="onboard", **_MOCAP, actuation_delay=0.01, mpc_every=3, estimator_period=0.2
    ),
    "outdoor": Sensing(
        profile="outdoor",
        **{
            **_MOCAP,
            "mocap_rate": 20.0,
            "pos_sigma": 0.02,
            "att_sigma": math.radians(1.0),
            "mocap_latency": 0.05,
        },
    ),
}

_FIELDS = {f.name: f for f in dataclasses.fields(Sensing) if f.name != "profile"}
_LIMITS = {  # accepted ranges: generous, but no negative noise or a one-minute latency
    "mocap_rate": (0.0, 1000.0),
    "pos_sigma": (0.0, 1.0),
    "att_sigma": (0.0, 0.5),
    "mocap_latency": (0.0, 0.5),
    "accel_noise": (0.0, 1.0),
    "accel_bias_rw": (0.0, 1.0),
    "accel_bias_tau": (1.0, 1e6),
    "accel_turn_on": (0.0, 5.0),
    "gyro_noise": (0.0, 1.0),
    "gyro_bias_rw": (0.0, 1.0),
    "gyro_bias_tau": (1.0, 1e6),
    "gyro_turn_on": (0.0, 1.0),
    "vibration": (0.0, 20.0),
    "accel_cutoff": (0.0, 250.0),
    "actuation_delay": (0.0, 0.5),
    "mpc_every": (1, 50),
    "estimator_period": (0.0, 10.0),
}


def parse_overrides(text: str | None) -> dict:
    """``"k=v,k=v"`` as a dict of floats (``mpc_every`` an int); ``ValueError`` naming the
    keys otherwise."""
    if text is None or not str(text).strip():
        return {}
    out = {}
    for item in str(text).split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in _FIELDS:
            raise ValueError(
                f"bad sensing override {item.strip()!r}: write K=V with K one of "
                f"{', '.join(_FIELDS)}"
            )
        try:
            out[key] = float(value)
        except ValueError:
            raise ValueError(f"sensing override {key} needs a number, got {value!r}") from None
    return out


def resolve(sensing: Any = DEFAULT_PROFILE, overrides: dict | str | None = None) -> Sensing:
    """A validated ``Sensing`` from a profile name or a ``Sensing``, with ``overrides``
    (a dict or ``"k=v,..."``) of single parameters applied."""
    if sensing is None:
        sensing = DEFAULT_PROFILE
    if isinstance(sensing, dict):  # {"profile": name, **parameters}, e.g. a JSON record
        sensing = dict(sensing)
        name = sensing.pop("profile", DEFAULT_PROFILE)
        extra = {k: v for k, v in sensing.items() if k in _FIELDS}
        extra.update(parse_overrides(overrides) if isinstance(overrides, str) else overrides or {})
        return resolve(name, extra)
    if isinstance(sensing, Sensing):
        base = sensing
    elif isinstance(sensing, str) and sensing in PROFILES:
        base = PROFILES[sensing]
    else:
        raise ValueError(
            f"unknown sensing profile {sensing!r}: choose one of {', '.join(PROFILE_NAMES)}"
        )
    if isinstance(overrides, str) or overrides is None:
        overrides = parse_overrides(overrides)
    values = {}
    for key, value in dict(overrides).items():
        if key not in _FIELDS:
            raise ValueError(f"unknown sensing parameter {key!r}: choose from {', '.join(_FIELDS)}")
        lo, hi = _LIMITS[key]
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"sensing parameter {key} needs a number, got {value!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"sensing parameter {key} must be in [{lo}, {hi}], got {value!r}")
        if key == "mpc_every":
            if v != int(v):
                raise ValueError(f"sensing parameter mpc_every must be a whole number, got {value}")
            v = int(v)
        values[key] = v
    out = dataclasses.replace(base, **values) if values else base
    noisy = (out.pos_sigma, out.att_sigma, out.accel_noise, out.gyro_noise, out.vibration)
    if out.mocap_rate == 0.0 and any(v > 0 for v in noisy):
        raise ValueError(
            "sensor noise needs a pose source: set mocap_rate > 0 (Hz) or start from a profile "
            "that has one (mocap, onboard, outdoor)"
        )
    return out


def overrides_of(sensing: Sensing) -> str:
    """``"k=v,..."`` of the parameters where ``sensing`` differs from its named profile
    (``resolve(sensing.profile, overrides_of(sensing)) == sensing``)."""
    base = PROFILES[sensing.profile]
    return ",".join(
        f"{k}={getattr(sensing, k)!r}" for k in _FIELDS if getattr(sensing, k) != getattr(base, k)
    )


def describe(sensing: Sensing, physics_dt: float, control_dt: float) -> dict:
    """Every parameter of ``sensing``, its rates in physics steps, and a note for each value
    that was rounded to a whole number of steps (for JSON outputs)."""
    out = {"profile": sensing.profile}
    out.update({k: getattr(sensing, k) for k in _FIELDS})
    steps = sensing.steps(physics_dt)
    out["physics_steps"] = steps
    every = sensing.estimator_every(control_dt)
    out["estimator_every"] = every
    notes = []
    for key, seconds in (
        ("mocap_latency", sensing.mocap_latency),
        ("actuation_delay", sensing.actuation_delay),
    ):
        used = steps[key] * physics_dt
        if abs(used - seconds) > 1e-9:
            notes.append(f"{key} {seconds:g} s rounded to {steps[key]} physics steps ({used:g} s)")
    if sensing.mocap_rate > 0:
        used = 1.0 / (steps["mocap_period"] * physics_dt)
        if abs(used - sensing.mocap_rate) > 1e-6:
            notes.append(f"mocap_rate {sensing.mocap_rate:g} Hz rounded to {used:g} Hz")
    if every is not None and abs(every * control_dt - sensing.estimator_period) > 1e-9:
        notes.append(
            f"estimator_period {sensing.estimator_period:g} s rounded to {every} control steps"
        )
    out["rounding"] = notes
    return out


@dataclasses.dataclass(frozen=True)
class DelayedActuation:
    """Commands reach the plant ``delay`` physics steps late: whole control periods through a
    pipe, the remainder inside the step (the plant then gets one input per substep)."""

    delay: int  # physics steps
    substeps: int

    @property
    def split(self) -> tuple[int, int]:
        return delay_split(self.delay, self.substeps)

    def init(self, u0: jax.Array):
        m, r = self.split
        # The commands in flight, oldest first: m whole periods, one more when the
        # remainder splits a step between two of them.
        return jnp.tile(u0[None], (m + (1 if r else 0), 1))

    def __call__(self, pipe, u):
        m, r = self.split
        pipe = jnp.concatenate([pipe, u[None]])
        if r == 0:
            return pipe[0], pipe[1:]
        older, newer = pipe[0], pipe[1]
        early = (jnp.arange(self.substeps) < r)[:, None]
        per_substep = jnp.where(early, older[None], newer[None])
        return per_substep, pipe[1:]


def hooks(sensing: Sensing, plant_params, samples_per_step: int | None = None) -> Hooks:
    """The loop's ``Hooks`` for a profile (the default hooks for ``ideal``) on a plant of
    ``plant_params`` that samples ``samples_per_step`` substeps per control step (its
    ``Plant.samples_per_step``; the physics substeps when not given). A profile whose
    sensors sample the physics substeps, or whose delay splits a control period, needs a
    plant that has them: a ``ValueError`` on the nominal plant."""
    if sensing.is_ideal:
        return Hooks()
    steps = sensing.steps(plant_params.physics_dt)
    substeps = plant_params.substeps
    if samples_per_step is not None and samples_per_step != substeps:
        split = delay_split(steps["actuation_delay"], substeps)[1]
        if sensing.mocap_rate > 0 or split:
            raise ValueError(
                f"sensing profile {sensing.profile!r} samples sensors or delays commands "
                f"within a control period, and this plant has {samples_per_step} sample per "
                "step: fly it on the mjx or jax plant (the nominal plant flies only ideal sensing)"
            )
    observation = (
        SensedObservation(sensing, plant_params.physics_dt, substeps)
        if sensing.mocap_rate > 0
        else TrueObservation()
    )
    actuation = (
        DelayedActuation(steps["actuation_delay"], substeps)
        if steps["actuation_delay"] > 0
        else DirectActuation()
    )
    sample = Sampler() if sensing.mocap_rate > 0 else None
    return Hooks(observation=observation, actuation=actuation, sample=sample)


def onboard(sensing: Sensing, plant_params) -> Onboard | None:
    """The onboard settings the profile describes, for a controller to apply to itself
    (``Controller.with_onboard``): the actuation delay in physics steps, the solve period,
    the estimator's refresh period; ``None`` under ``ideal``, where there are none."""
    if sensing.is_ideal:
        return None
    return Onboard(
        control_dt=plant_params.control_dt,
        physics_dt=plant_params.physics_dt,
        delay=sensing.steps(plant_params.physics_dt)["actuation_delay"],
        solve_every=int(sensing.mpc_every),
        estimator_every=sensing.estimator_every(plant_params.control_dt),
    )


def with_sensing(plant, controller, sensing) -> tuple[Any, Hooks]:
    """``(controller, hooks)`` for flying ``controller`` on ``plant`` under ``sensing`` (a
    profile name, a ``sensing.Sensing`` or a dict of its parameters): the profile's hooks,
    and its onboard settings applied by the controller to itself (``with_onboard``). The
    one place the two are wired together (``closed_loop.run`` and ``tuning`` use it);
    ``plant`` is a ``sim.plant.Plant``."""
    profile = resolve(sensing)
    wired = hooks(profile, plant.params, plant.samples_per_step)
    return with_onboard(controller, onboard(profile, plant.params)), wired
