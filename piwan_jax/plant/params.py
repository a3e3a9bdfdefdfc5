"""Physical parameters of the simulated quadrotor (static configuration, hashable)."""

from __future__ import annotations

import dataclasses
import math

from piwan_jax import defaults
from piwan_jax.nominal import GRAVITY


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
        return self
