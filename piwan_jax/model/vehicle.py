"""The vehicle: the quadrotor's physical parameters (static configuration, hashable), and
what a privileged controller may be told of it (the disturbance the plant holds, ``Truth``,
and what its actuators apply, ``Actuators``). The plant simulates these parameters; the MPC,
the actuator model and the estimators read the same ones, without importing the simulator."""

from __future__ import annotations

import dataclasses
import math

import jax
from flax import struct

from piwan_jax.base import defaults
from piwan_jax.model.nominal import GRAVITY

AERO = ("basic", "full")  # the plant's aerodynamic laws (``QuadParams.aero``)
_HUMMINGBIRD_LIFT = 3.39e-3  # N/(m/s)^2, RotorPy's k_h of the AscTec Hummingbird
_HUMMINGBIRD_RADIUS = 0.10  # m, its rotor radius


@dataclasses.dataclass(frozen=True)
class QuadParams:
    """A 0.98 kg X-configuration quadrotor with thrust-to-weight 4.5 (the paper's platform).

    Inertia, arm length, motor lag and drag are those of a typical 250-330 mm research frame.
    The drag coefficients are sized so that at 5 m/s airspeed in hover the nominal model's
    error in ``v'`` is about 1.8 m/s^2 (measured by ``tests/test_plant.py`` and reported in
    the README): large enough to matter, small enough that Nom-MPC still flies.
    """

    mass: float = 0.98  # kg
    inertia: tuple[float, float, float] = (0.0055, 0.0055, 0.0095)  # kg m^2, body principal
    arm: float = 0.11  # m, rotor offset along body x and y (X configuration)
    thrust_to_weight: float = defaults.THRUST_TO_WEIGHT
    motor_tau: float = 0.03  # s, first-order rotor thrust lag
    yaw_coeff: float = 0.0135  # m, reaction torque per newton of rotor thrust
    rate_gain: tuple[float, float, float] = (20.0, 20.0, 8.0)  # 1/s, inner body-rate loop
    # Rotor drag: F = -mass * rotor_drag * mean_i sqrt(f_i / f_hover) * (v_air in the rotor plane).
    rotor_drag: float = 0.3  # 1/s at hover rotor speed
    # Parasitic drag: F = -0.5 rho CdA |v_air| v_air per body axis.
    cda: tuple[float, float, float] = (0.015, 0.015, 0.03)  # m^2
    air_density: float = 1.225  # kg/m^3
    # The aerodynamic law (``physics``): "basic" (rotor and parasitic drag, the shipped
    # models' plant) or "full" (adds the terms below, per rotor at its own airspeed).
    aero: str = "basic"
    # ``full`` only, each scaled from RotorPy's AscTec Hummingbird (0.5 kg, 0.10 m rotors;
    # rotorpy/vehicles/hummingbird_params.py, commit 9b760b8) to this vehicle as noted:
    rotor_radius: float = 0.0762  # m, 6 in propellers (a 0.98 kg, 250-330 mm frame)
    # induced inflow: the rotors' axial drag over their planar drag, k_z / k_d = 2.32e-4 /
    # 1.19e-4 (Hummingbird); a dimensionless ratio, so it carries over unscaled
    inflow_ratio: float = 1.95
    # m, the rotor plane above the centre of mass: the moment arm of the rotors' drag force,
    # which is the blade-flapping moment's lumped form (Mahony, Kumar, Corke, IEEE RAM 2012,
    # sec. "blade flapping": the flapping force acts at the rotor hub); RotorPy's shipped
    # vehicles set their explicit k_flap to 0
    hub_height: float = 0.02
    physics_dt: float = defaults.PHYSICS_DT  # s (500 Hz)
    substeps: int = defaults.SUBSTEPS  # physics steps per control step

    @property
    def control_dt(self) -> float:
        """Control period in s (0.02 s, 50 Hz, by default)."""
        return self.physics_dt * self.substeps

    @property
    def rotor_max(self) -> float:
        """Saturation thrust of one rotor in N."""
        return self.thrust_to_weight * self.mass * GRAVITY / 4.0

    @property
    def rotor_hover(self) -> float:
        """Thrust of one rotor in hover in N."""
        return self.mass * GRAVITY / 4.0

    @property
    def thrust_max(self) -> float:
        """Largest mass-normalised collective thrust the rotors deliver, m/s^2."""
        return 4.0 * self.rotor_max / self.mass

    @property
    def lift_coeff(self) -> float:
        """Translational lift of one rotor in N/(m/s)^2 of planar airspeed (``full``): the
        Hummingbird's k_h = 3.39e-3 times the disk-area ratio (rotor_radius / 0.10 m)^2
        (momentum theory: the lift a rotor gains in forward flight grows with its disk)."""
        return _HUMMINGBIRD_LIFT * (self.rotor_radius / _HUMMINGBIRD_RADIUS) ** 2

    @property
    def rotor_positions(self) -> tuple[tuple[float, float], ...]:
        """Rotor (x, y) in the body frame: front-right, back-right, back-left, front-left."""
        a = self.arm
        return ((a, -a), (-a, -a), (-a, a), (a, a))

    @property
    def rotor_spin(self) -> tuple[float, ...]:
        """Sign of each rotor's reaction torque about body z (alternating, so yaw balances)."""
        return (-1.0, 1.0, -1.0, 1.0)

    def validate(self) -> QuadParams:
        """Raise ``ValueError`` on parameters that make no physical sense."""
        positive = {
            "mass": self.mass,
            "arm": self.arm,
            "motor_tau": self.motor_tau,
            "physics_dt": self.physics_dt,
            "air_density": self.air_density,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"QuadParams.{name} must be positive, got {value}")
        if self.thrust_to_weight <= 1.0:
            raise ValueError("QuadParams.thrust_to_weight must exceed 1 or it cannot hover")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"QuadParams.substeps must be a positive integer, got {self.substeps}")
        if any(i <= 0 for i in self.inertia):
            raise ValueError(f"QuadParams.inertia must be positive, got {self.inertia}")
        if self.rotor_drag < 0 or any(c < 0 for c in self.cda):
            raise ValueError("QuadParams drag coefficients must be non-negative")
        if self.aero not in AERO:
            raise ValueError(f"unknown aerodynamics {self.aero!r}: choose one of {AERO}")
        full = {"rotor_radius": self.rotor_radius, "inflow_ratio": self.inflow_ratio,
                "hub_height": self.hub_height}  # fmt: skip
        for name, value in full.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"QuadParams.{name} must be non-negative, got {value}")
        return self


@struct.dataclass
class Truth:
    """The plant's own disturbance parameters now: what only a privileged controller (the
    ``oracle``) is told."""

    wind: jax.Array  # (3,) m/s, the wind the plant holds over the coming step
    mass_scale: jax.Array  # ()
    drag_scale: jax.Array  # ()


@struct.dataclass
class Actuators:
    """What the plant's actuators apply now: privileged too (no sensor on the vehicle
    measures the rotor thrusts; the oracle's actuator model starts from them)."""

    thrust: jax.Array  # () m/s^2, the rotors' collective thrust over the nominal mass
    rates: jax.Array  # (3,) rad/s, the body rates the rate loop has reached
    rate_accel: jax.Array  # (3,) rad/s^2, their rate of change under the rotors' torque


# The privileged data a controller may ask for by name (its ``extra_fields``).
PRIVILEGED = ("truth", "actuators")
