"""The simulator: the truth the learned models never see inside.

* ``plant``: the quadrotor under MuJoCo MJX (``"mjx"``), its pure-JAX twin (``"jax"``) and
  the nominal model (``"nominal"``): motors, the body-rate loop, the aerodynamics;
* ``mjcf``: the vehicle's MJCF;
* ``sensing``: the sensing profiles and the hooks that apply them to a loop;
* ``state_estimator``: what a vehicle estimates of its state from its sensors.
"""

from piwan_jax.sim import mjcf, plant, sensing, state_estimator

__all__ = ["mjcf", "plant", "sensing", "state_estimator"]
