"""The quadrotor as an MJCF model, generated from :class:`QuadParams`.

One free body with explicit inertia at its origin; four rotors as site-transmission actuators
whose gear carries both thrust (along site z) and reaction torque (about site z), with
``filterexact`` dynamics (the first-order motor lag, integrated exactly) and ``ctrlrange``
(saturation). Contacts, constraints and Euler damping are disabled: the vehicle flies in free
air, and MJX then skips the constraint solver entirely.
"""

from __future__ import annotations

from piwan_jax.model.nominal import GRAVITY
from piwan_jax.model.vehicle import QuadParams

ROOT_BODY = "quad"


def to_xml(params: QuadParams) -> str:
    """MJCF text of the quadrotor described by ``params``."""
    p = params
    ixx, iyy, izz = p.inertia
    sites = []
    motors = []
    for i, ((x, y), spin) in enumerate(zip(p.rotor_positions, p.rotor_spin, strict=True)):
        sites.append(
            f'      <site name="rotor{i}" pos="{x} {y} 0" type="cylinder" size="0.06 0.005"/>'
        )
        motors.append(
            f'    <general name="motor{i}" site="rotor{i}" '
            f'gear="0 0 1 0 0 {spin * p.yaw_coeff}" dyntype="filterexact" '
            f'dynprm="{p.motor_tau}" ctrllimited="true" ctrlrange="0 {p.rotor_max}"/>'
        )
    sites_xml = "\n".join(sites)
    motors_xml = "\n".join(motors)
    return f"""<mujoco model="piwan_quadrotor">
  <option timestep="{p.physics_dt}" integrator="Euler" gravity="0 0 {-GRAVITY}">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
    <body name="{ROOT_BODY}" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{p.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom type="box" size="0.06 0.06 0.02" contype="0" conaffinity="0" mass="0"/>
{sites_xml}
    </body>
  </worldbody>
  <actuator>
{motors_xml}
  </actuator>
</mujoco>
"""
