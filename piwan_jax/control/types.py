"""The closed loop's interface types: a leaf that every stage of the loop imports.

Everything a controller, a sensing profile and the episode exchange is defined here, and
nothing here imports the simulator or any stage of the loop (as MJX's ``types`` module is
imported by every stage and imports none of them):

* ``Reference``: what a controller previews at one control step;
* ``Observation``: what it is told (``truth`` only for a controller that asks for the
  plant's privileged data by name, ``extra_fields``, as brax's rollouts do);
* ``ControlInfo``: what it reports per step;
* ``Controller``: the protocol, two required methods and documented optional members;
* ``Onboard``: the onboard settings a sensing profile *describes* (an actuation delay, a
  solve period, an estimator refresh period) and a controller applies to itself;
* ``Hooks`` and the default ``TrueObservation`` / ``DirectActuation``: the step's three
  extension points.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from piwan_jax.base import defaults, pytrees
from piwan_jax.model import vehicle
from piwan_jax.model.vehicle import Actuators, Truth


@struct.dataclass
class Reference:
    """The reference a controller previews at one control step (point 0 is now)."""

    states: jax.Array  # (P, 10) flatness reference states, spaced by the controller's preview_dt
    inputs: jax.Array  # (P, 4) flatness reference inputs
    accel: jax.Array  # (P, 3) m/s^2, the trajectory's acceleration (for aware references)
    jerk: jax.Array  # (P, 3) m/s^3, its jerk


def reference_points(trajectory, times) -> Reference:
    """The flatness reference and the trajectory's acceleration and jerk at ``times (P,)``."""

    def one(t):
        x, u, accel, jerk = trajectory.flat(t)
        return Reference(states=x, inputs=u, accel=accel, jerk=jerk)

    return jax.vmap(one)(times)


@struct.dataclass
class Observation:
    """What the controller is told at the start of a control step."""

    x: jax.Array  # (10,) state [p, q, v] (estimated under a sensing profile)
    accel: jax.Array  # (3,) m/s^2, measured mean acceleration of the step just flown (0 first)
    truth: Truth | None = None  # filled only for a controller whose extra_fields ask for it
    actuators: Actuators | None = None  # likewise (``"actuators"``)
    # What the autopilot publishes, at the IMU's rate (the newest sample of the step): the
    # bias-corrected gyro (PX4's vehicle_angular_velocity; the sensing profile's noise and
    # bias wander) and the rate loop's integrator (rate_ctrl_status). None where the source
    # has none (a log that did not record them).
    rates: jax.Array | None = None  # (3,) rad/s, body frame
    rate_integral: jax.Array | None = None  # (3,) rad/s^2, the rate loop's integrator


@struct.dataclass
class ControlInfo:
    """What a controller reports per step, for the record."""

    disturbance: jax.Array  # (3,) m/s^2 acceleration the MPC added to f_nom (0 for others)
    fallback: jax.Array  # () int, 1 when this step's solve was non-finite and replaced
    # (3,) rad/s^2, the moment on the body a moment observer estimates (0 without one)
    moment: jax.Array | None = None

    @classmethod
    def none(cls, dtype) -> ControlInfo:
        """The report of a controller with no disturbance model and no solver."""
        return cls(
            disturbance=jnp.zeros(3, dtype), fallback=jnp.zeros((), jnp.int32),
            moment=jnp.zeros(3, dtype),
        )  # fmt: skip


def delay_split(delay: int, substeps: int) -> tuple[int, int]:
    """An actuation delay of ``delay`` physics steps as ``(m, r)``: ``m`` whole control
    periods of ``substeps`` physics steps, and ``r`` physics steps more."""
    return divmod(int(delay), int(substeps))


@dataclasses.dataclass(frozen=True)
class Onboard:
    """Onboard settings, as a sensing profile describes them (``sensing.onboard``) and a
    controller applies them to itself (``Controller.with_onboard``). Static (hashable)."""

    control_dt: float = defaults.CONTROL_DT  # s
    physics_dt: float = defaults.CONTROL_DT / 10  # s
    delay: int = 0  # physics steps from a command to the plant
    solve_every: int = 1  # control periods between MPC solves
    estimator_every: int | None = None  # control steps between estimator refreshes (None: keep)

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))

    @property
    def split(self) -> tuple[int, int]:
        """The delay in whole control periods and physics steps (``delay_split``)."""
        return delay_split(self.delay, self.substeps)

    @property
    def lead(self) -> float:
        """Seconds between an observation and the instant its command lands."""
        return self.delay * self.physics_dt

    @property
    def trivial(self) -> bool:
        """True when nothing here changes a controller: no delay, every period solved, the
        estimator's own refresh period."""
        return self.delay == 0 and self.solve_every == 1 and self.estimator_every is None


class Controller(Protocol):
    """A controller of the closed loop: a pytree with two methods, like an optax
    ``GradientTransformation``'s ``(init, update)``::

        init(x0 (10,), reference: Reference) -> state
        step(state, observation: Observation, reference: Reference)
            -> (u (4,), state, ControlInfo)

    Optional members, read by ``controller_traits`` (the default in brackets):

    * ``horizon: int`` reference points previewed beyond now [0];
    * ``preview_dt: float`` s between preview points [the plant's control period];
    * ``lead: float`` s between the observation and the instant the command lands (a
      controller that compensates an actuation delay previews the reference that much
      later) [0.0];
    * ``extra_fields: tuple[str, ...]`` the plant's privileged data it asks for by name
      (``plant.PRIVILEGED``; ``"truth"`` fills ``Observation.truth``) [()];
    * ``step_batch(states, observations, references)``: its own step over a batch-major
      batch (e.g. a solver laid out batch-minor) [``jax.vmap(step)``];
    * ``cost_weights() -> mpc.Weights``: the Q and R that ``FlightResult.cost`` scores
      [the paper's];
    * ``with_onboard(onboard: Onboard) -> controller``: itself with a sensing profile's
      onboard settings applied [a controller without it flies only profiles with none].
    """

    def init(self, x0: jax.Array, reference: Reference) -> Any: ...

    def step(
        self, state: Any, observation: Observation, reference: Reference
    ) -> tuple[jax.Array, Any, ControlInfo]: ...


@dataclasses.dataclass(frozen=True)
class ControllerTraits:
    """A controller's optional members with their defaults filled in (static)."""

    horizon: int
    preview_dt: float
    lead: float
    extra_fields: tuple[str, ...]


def controller_traits(controller, control_dt: float) -> ControllerTraits:
    """The optional members of ``controller`` (see ``Controller``), defaults filled in; a
    ``ValueError`` for a privileged field the plant does not provide."""
    extra = tuple(getattr(controller, "extra_fields", ()))
    unknown = [name for name in extra if name not in vehicle.PRIVILEGED]
    if unknown:
        raise ValueError(
            f"controller asks for unknown privileged fields {unknown}: the plant provides "
            f"{', '.join(vehicle.PRIVILEGED)}"
        )
    return ControllerTraits(
        horizon=int(getattr(controller, "horizon", 0)),
        preview_dt=float(getattr(controller, "preview_dt", control_dt)),
        lead=float(getattr(controller, "lead", 0.0)),
        extra_fields=extra,
    )


def batched_step(controller):
    """``step_batch`` where the controller brings one, else its ``step`` mapped over the batch."""
    return getattr(controller, "step_batch", None) or pytrees.map_batch(controller.step)


def with_onboard(controller, onboard: Onboard | None):
    """``controller`` with ``onboard`` applied (itself for ``None``), or a ``ValueError``
    when the controller cannot apply onboard settings."""
    if onboard is None:
        return controller
    apply = getattr(controller, "with_onboard", None)
    if apply is None and onboard.trivial:
        return controller
    if apply is None:
        raise ValueError(
            f"{type(controller).__name__} has no with_onboard(): fly it under a sensing profile "
            "without onboard settings (no actuation delay, mpc_every 1, no estimator period)"
        )
    return apply(onboard)


# --- the step's hooks -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrueObservation:
    """The paper's setting: the controller reads the plant's true state, and the observer
    the true mean acceleration of the step just flown."""

    def init(self, x0: jax.Array, key: jax.Array):
        return ()

    def __call__(self, carry, ps, last, key):
        # ps: the plant's PlantState, last: its StepOutput (``piwan_jax.sim.plant``)
        obs = Observation(
            x=ps.x, accel=last.accel, rates=ps.qvel[3:], rate_integral=ps.rate_state.integral
        )
        return obs, carry


@dataclasses.dataclass(frozen=True)
class DirectActuation:
    """Commands reach the plant in the step they are computed."""

    def init(self, u0: jax.Array):
        return ()

    def __call__(self, carry, u: jax.Array):
        return u, carry


@dataclasses.dataclass(frozen=True)
class Hooks:
    """The three extension points of the step (static: they are part of the graph).

    * ``observation.init(x0, key) -> carry`` and ``observation(carry, plant_state,
      last_output, key) -> (Observation, carry)``: where the controller's view is formed
      (sensors, a state estimator, measurement latency);
    * ``actuation.init(u0) -> carry`` and ``actuation(carry, u) -> (u_plant, carry)``: where
      commands travel to the plant (an actuation delay);
    * ``sample(plant.Substep) -> pytree`` or ``None``: what the plant reports per physics
      substep (what an IMU samples), handed to the next observation in
      ``last_output.samples``.
    """

    observation: Any = TrueObservation()
    actuation: Any = DirectActuation()
    sample: Any = None


DEFAULT_HOOKS = Hooks()  # the paper's setting: the true state, commands applied at once
