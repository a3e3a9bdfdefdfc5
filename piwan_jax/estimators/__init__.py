"""Disturbance estimators: what the MPC is told about the force its nominal model misses.

* ``disturbance``: the observer (``dob``), PI-WAN's ``f_w`` from a learned model, and their
  variants along the horizon and adaptive (``Estimator``, ``make``);
* ``aero_filter``: ``physics-dob``'s online filter (the wind and a bias under the drag law);
* ``identify``: the drag law's coefficients fitted to a dataset;
* ``remainder``: ``pi-wan-physics``' learned term on top of the law;
* ``moment``: the moment on the body, from the gyro and the rate loop's integrator (the rate
  loop's disturbance, held in the actuator model's rate dynamics).

They read the model side only (the vehicle's parameters, the drag laws, the networks).
"""

from piwan_jax.estimators import aero_filter, disturbance, identify, moment, remainder

__all__ = ["aero_filter", "disturbance", "identify", "moment", "remainder"]
