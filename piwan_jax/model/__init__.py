"""The model side: what the vehicle and its world are, with no simulator in it.

* ``nominal``: the paper's eq. 1 and RK4 (also the PI loss's and the MPC's model);
* ``vehicle``: the quadrotor's parameters (mass, inertia, thrust bound, periods, drag
  coefficients) and what a privileged controller may be told (``Truth``, ``Actuators``);
* ``physics``: the aerodynamic laws (``basic`` and ``full``) as functions of airspeed;
* ``dynamics``: the MPC's prediction models (nominal, per stage along the horizon, through
  the actuators);
* ``trajectories`` and ``wind``: the references flown and the wind flown in;
* ``networks``: the TCN and the MLP (a model knows nothing of how it is used), and
  ``checkpoint``: their files.

The plant simulates these laws and parameters; the controllers and the estimators read the
same ones from here.
"""

from piwan_jax.model import (
    checkpoint,
    dynamics,
    networks,
    nominal,
    physics,
    trajectories,
    vehicle,
    wind,
)

__all__ = [
    "checkpoint",
    "dynamics",
    "networks",
    "nominal",
    "physics",
    "trajectories",
    "vehicle",
    "wind",
]
