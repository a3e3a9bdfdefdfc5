import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.model import dynamics, nominal


def test_hover_is_an_equilibrium():
    x = nominal.hover_state((1.0, -2.0, 3.0))
    u = nominal.hover_input()
    np.testing.assert_allclose(nominal.xdot(x, u), np.zeros(10), atol=1e-6)
    x_next = jax.jit(nominal.step, static_argnums=2)(x, u, 0.02)
    np.testing.assert_allclose(x_next, x, atol=1e-6)


def test_thrust_points_along_body_z():
    # 90 degrees about x: body z points along world -y.
    q = jnp.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
    x = jnp.concatenate([jnp.zeros(3), q, jnp.zeros(3)])
    acc = nominal.accel(x, jnp.array([5.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(acc, [0.0, -5.0, -9.81], atol=1e-5)


def test_quaternion_utilities_agree():
    key = jax.random.PRNGKey(0)
    q = nominal.quat_normalize(jax.random.normal(key, (4,)))
    q = q * jnp.sign(q[0])
    np.testing.assert_allclose(nominal.rot_to_quat(nominal.quat_to_rot(q)), q, atol=1e-5)
    r = nominal.quat_to_rot(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
    v = jnp.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(nominal.rotate_inv(q, nominal.rotate(q, v)), v, atol=1e-5)
    # Hamilton product: q ⊗ q* is the identity.
    np.testing.assert_allclose(
        nominal.quat_mul(q, nominal.quat_conj(q)), [1.0, 0.0, 0.0, 0.0], atol=1e-6
    )


def test_unit_quaternion_preserved():
    key = jax.random.PRNGKey(1)
    us = jnp.concatenate(
        [9.81 + jax.random.normal(key, (500, 1)), 2.0 * jax.random.normal(key, (500, 3))], axis=1
    )

    def body(x, u):
        x = nominal.step(x, u, 0.02)
        return x, jnp.linalg.norm(x[nominal.QUAT])

    _, norms = jax.lax.scan(body, nominal.hover_state(), us)
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)


def test_rk4_is_fourth_order():
    with jax.enable_x64(True):
        q0 = nominal.quat_normalize(jnp.array([0.9, 0.2, -0.3, 0.1]))
        x0 = jnp.concatenate([jnp.array([0.0, 1.0, 2.0]), q0, jnp.array([1.0, -0.5, 0.3])])
        u = jnp.array([13.0, 1.2, -0.8, 2.0])  # rotating and accelerating

        def solve(n):
            dt = 1.0 / n
            return jax.lax.fori_loop(0, n, lambda _, x: nominal.step(x, u, dt), x0)

        exact = solve(4096)
        errors = [float(jnp.abs(solve(n) - exact).max()) for n in (8, 16, 32, 64)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7), (errors, orders)
    assert np.all(orders < 4.4), (errors, orders)


def test_public_contract_names():
    assert pw.nominal.xdot(nominal.hover_state(), nominal.hover_input()).shape == (10,)
    assert pw.nominal.step(nominal.hover_state(), nominal.hover_input(), 0.02).shape == (10,)


@pytest.mark.slow  # Jacobians against jacfwd (15 s cold); slow tier: the 6 minutes
def test_analytic_step_jacobians_equal_autodiff():
    """``step_jacobians`` (written out, what the MPC linearises with) equals ``jax.jacfwd`` of
    ``step`` to float64 round-off, at tilted, spinning, fast states and several step lengths,
    and the MPC's disturbance-shifted model has the same Jacobians."""

    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.PRNGKey(3), 8)
        for i, key in enumerate(keys):
            kx, ku, kp = jax.random.split(key, 3)
            x = 2.0 * jax.random.normal(kx, (10,), jnp.float64)
            x = x.at[3:7].set(nominal.quat_normalize(x[3:7]))
            u = jnp.array([9.81, 0.0, 0.0, 0.0]) + 3.0 * jax.random.normal(ku, (4,), jnp.float64)
            dt = (0.02, 0.05, 0.1, 0.01)[i % 4]
            auto = jax.jacfwd(lambda x, u, dt=dt: nominal.step(x, u, dt), argnums=(0, 1))(x, u)
            mine = jax.jit(nominal.step_jacobians, static_argnums=2)(x, u, dt)
            for a, b in zip(auto, mine, strict=True):
                np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
            model = dynamics.nominal_dynamics(dt)
            p = jax.random.normal(kp, (3,), jnp.float64)
            shifted = jax.jacfwd(lambda x, u, p=p, m=model: m(x, u, p), argnums=(0, 1))(x, u)
            for a, b in zip(shifted, model.jacobians(x, u, p), strict=True):
                np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)


def test_step_jacobian_has_its_declared_block_pattern():
    """What the MPC's Riccati pass skips (``jacobian_pattern``: identity, ``dt I`` and zero
    blocks) is what ``step_jacobians`` returns there, at random tilted, spinning states, and
    the pattern's products equal dense ones on a matrix of that pattern."""
    from piwan_jax.base import linalg

    dt = 0.05
    sizes, blocks = nominal.jacobian_pattern(dt)
    cuts = np.cumsum((0,) + sizes)
    rng = np.random.default_rng(5)
    x = rng.normal(size=(10, 16)).astype(np.float32)
    x[3:7] /= np.linalg.norm(x[3:7], axis=0)
    u = (np.array([9.81, 0, 0, 0])[:, None] + 3 * rng.normal(size=(4, 16))).astype(np.float32)
    jac_x, _ = jax.jit(nominal.step_jacobians, static_argnums=2)(x, u, dt)
    jac_x = np.asarray(jac_x)
    dense = 0
    for i in range(3):
        for j in range(3):
            block = jac_x[cuts[i] : cuts[i + 1], cuts[j] : cuts[j + 1]]
            if blocks[i][j] is None:
                dense += 1
                assert np.abs(block).max() > 1e-3  # a dense block is not secretly constant
            else:
                want = (blocks[i][j] * np.eye(*block.shape[:2]))[..., None].astype(np.float32)
                np.testing.assert_array_equal(block, np.broadcast_to(want, block.shape))
    assert dense == 3
    pattern = (sizes, blocks)
    a = jac_x[..., 0]
    y = rng.normal(size=(10, 10)).astype(np.float32)
    v = rng.normal(size=(10,)).astype(np.float32)
    xr = rng.normal(size=(4, 10)).astype(np.float32)
    np.testing.assert_allclose(linalg.pattern_matmul(xr, a, pattern), xr @ a, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(linalg.pattern_tmatmul(a, y, pattern), a.T @ y, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(linalg.pattern_tmatmul(a, v, pattern), a.T @ v, rtol=1e-5, atol=1e-5)
