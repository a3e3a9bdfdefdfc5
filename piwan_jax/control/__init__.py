"""Control: the loop's interface types and the controllers, with no simulator in them.

* ``types``: a leaf of the loop's interface (``Reference``, ``Observation``, ``Hooks``, the
  ``Controller`` protocol);
* ``mpc``: the shooting MPC (a box-constrained Gauss-Newton iLQR);
* ``flatness``: the flatness + PD baseline;
* ``mpc_controller``: the MPC controller (Nom-, learned, observer-, physics- and oracle MPC);
* ``registry``: controller names and model directories -> disturbance estimators.
"""

from piwan_jax.control import flatness, mpc, mpc_controller, registry, types

__all__ = ["flatness", "mpc", "mpc_controller", "registry", "types"]
