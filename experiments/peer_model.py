"""The nominal quadrotor model in CasADi, for the MPC peers of ``bench_mpc.py``.

Imports only CasADi (no JAX), because ``acados_peer.py`` runs it in acados' own virtual
environment. It is the same model as ``piwan_jax.model.nominal.step``: RK4 over one step with the
quaternion renormalised after it; ``bench_mpc.py`` checks the two agree to float precision
before it times anything.
"""

from __future__ import annotations


def xdot(x, u, gravity: float):
    """Continuous dynamics of the state ``[p, q (w, x, y, z), v]`` under ``[T, wx, wy, wz]``."""
    import casadi as ca

    w, qx, qy, qz = x[3], x[4], x[5], x[6]
    wx, wy, wz = u[1], u[2], u[3]
    qdot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        w * wx + qy * wz - qz * wy,
        w * wy - qx * wz + qz * wx,
        w * wz + qx * wy - qy * wx,
    )
    body_z = ca.vertcat(2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx**2 + qy**2))
    acc = u[0] * body_z - ca.vertcat(0, 0, gravity)
    return ca.vertcat(x[7:10], qdot, acc)


def step_expression(x, u, dt: float, gravity: float):
    """The discrete step ``x_next`` as a CasADi expression of the symbols ``x``, ``u``."""
    import casadi as ca

    k1 = xdot(x, u, gravity)
    k2 = xdot(x + 0.5 * dt * k1, u, gravity)
    k3 = xdot(x + 0.5 * dt * k2, u, gravity)
    k4 = xdot(x + dt * k3, u, gravity)
    xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.vertcat(xn[0:3], xn[3:7] / ca.norm_2(xn[3:7]), xn[7:10])


def closed_loop_cost(states, inputs, x_ref, u_ref, q, r) -> float:
    """The benchmark's score of a flown loop: ``sum_k e_k' Q e_k + du_k' R du_k`` over the
    ``len(inputs)`` steps flown (numpy only, so both environments score alike)."""
    import numpy as np

    n = len(inputs)
    e = np.asarray(states) - np.asarray(x_ref)[:n]
    du = np.asarray(inputs) - np.asarray(u_ref)[:n]
    return float(np.sum(e**2 * np.asarray(q)) + np.sum(du**2 * np.asarray(r)))


def step_function(dt: float, gravity: float):
    """``F(x, u) -> x_next`` as a CasADi Function."""
    import casadi as ca

    x, u = ca.SX.sym("x", 10), ca.SX.sym("u", 4)
    return ca.Function("F", [x, u], [step_expression(x, u, dt, gravity)])
