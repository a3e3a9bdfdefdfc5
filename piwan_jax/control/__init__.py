"""Control: the loop's interface types and the controllers, with no simulator in them.

* ``types``: a leaf of the loop's interface (``Reference``, ``Observation``, ``Hooks``, the
  ``Controller`` protocol);
* ``mpc``: the shooting MPC (a box-constrained Gauss-Newton iLQR);
* ``flatness``: the flatness + PD baseline;
* ``mpc_controller``: the MPC controller (Nom-, learned, observer-, physics- and oracle MPC);
* ``registry``: the controller names, one entry each;
* ``layout``: where a named controller's model lives (the one lookup rule);
* ``settings_files``: the tuned settings files of a checkpoint root;
* ``config``: ``ControllerSettings``, how a controller is asked for;
* ``builders``: the shipped controllers' estimators, from what was resolved;
* ``controllers``: a name resolved once to a ``ControllerSpec``, then built.
"""

from piwan_jax.control import (
    builders,
    config,
    controllers,
    flatness,
    layout,
    mpc,
    mpc_controller,
    registry,
    settings_files,
    types,
)

__all__ = [
    "builders",
    "config",
    "controllers",
    "flatness",
    "layout",
    "mpc",
    "mpc_controller",
    "registry",
    "settings_files",
    "types",
]
