import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.model import nominal, trajectories

NAMES = trajectories.names()


def test_seven_names_five_trained_two_unseen():
    assert NAMES == (
        "circle",
        "ellipse",
        "lemniscate",
        "lemniscate_t",
        "spiral",
        "warped_ellipse",
        "lemniscate_e",
    )
    assert trajectories.TRAINING + trajectories.UNSEEN == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_derivatives_match_finite_differences(name):
    with jax.enable_x64(True):
        traj = trajectories.get(name)
        h = 1e-4
        for t in (0.7, 2.5, 6.3, 13.1):
            for f, df in (
                (traj.position, traj.velocity),
                (traj.velocity, traj.acceleration),
                (traj.acceleration, traj.jerk),
            ):
                fd = (f(t + h) - f(t - h)) / (2 * h)
                np.testing.assert_allclose(df(t), fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_starts_at_rest_in_hover(name):
    traj = trajectories.get(name)
    for f in (traj.velocity, traj.acceleration, traj.jerk):
        np.testing.assert_allclose(f(0.0), np.zeros(3), atol=1e-7)
    x_ref, u_ref = traj.reference(0.0)
    np.testing.assert_allclose(x_ref[nominal.QUAT], [1, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(u_ref, nominal.hover_input(), atol=1e-6)
    assert traj.duration == 20.0


@functools.partial(jax.jit, static_argnames=("dt", "seconds", "midpoint"))
def _open_loop_errors(traj, t0, dt, seconds, midpoint):
    n = int(round(seconds / dt))
    times = t0 + dt * jnp.arange(n + 1)
    x_refs, u_refs = traj.references(times)
    if midpoint:
        _, u_refs = traj.references(times + 0.5 * dt)

    def body(x, u):
        x = nominal.step(x, u, dt)
        return x, x

    _, xs = jax.lax.scan(body, x_refs[0], u_refs[:-1])
    return jnp.linalg.norm(xs[:, :3] - x_refs[1:, :3], axis=-1).max()


def _open_loop_error(traj, t0, dt, seconds, midpoint):
    # Jitted with the name stripped: eager dispatch of the reference's ops dominated the time.
    traj = trajectories.anonymous(traj)
    return float(_open_loop_errors(traj, t0, dt=dt, seconds=seconds, midpoint=midpoint))


@pytest.mark.parametrize("name", NAMES)
def test_flatness_reference_flies_the_nominal_model(name):
    traj = trajectories.get(name)
    # The bar: inputs sampled at the 50 Hz nodes, open loop from the start, 1 s.
    assert _open_loop_error(traj, 0.0, 0.02, 1.0, midpoint=False) < 0.01
    # Mid-flight, zero-order hold of u at the nodes costs O(dt) (up to 3 cm on the fast
    # figure-eights); inputs at the interval midpoints show the reference itself is exact.
    assert _open_loop_error(traj, 8.0, 0.02, 1.0, midpoint=True) < 1e-3


def test_flatness_error_is_only_discretisation():
    with jax.enable_x64(True):
        traj = trajectories.get("lemniscate")
        coarse = _open_loop_error(traj, 8.0, 0.02, 1.0, midpoint=True)
        fine = _open_loop_error(traj, 8.0, 0.01, 1.0, midpoint=True)
    assert 3.5 < coarse / fine < 4.5  # second order: the reference satisfies the model


def test_peak_speeds_like_the_papers():
    speeds = {n: trajectories.describe(n)["peak_speed"] for n in NAMES}
    assert all(1.0 <= s <= 4.0 for s in speeds.values()), speeds


def test_named_trajectories_vmap():
    stacked = trajectories.stack([trajectories.get(n) for n in NAMES])
    x_refs, _ = jax.jit(jax.vmap(lambda tr: tr.reference(5.0)))(stacked)
    for i, n in enumerate(NAMES):
        np.testing.assert_allclose(x_refs[i], trajectories.get(n).reference(5.0)[0], atol=1e-6)


def test_custom_position_function():
    traj = pw.trajectories.custom(lambda t: jnp.stack([t**3, jnp.sin(t), 2.0 + 0 * t]), 5.0)
    np.testing.assert_allclose(traj.velocity(2.0), [12.0, np.cos(2.0), 0.0], rtol=1e-5)
    np.testing.assert_allclose(traj.jerk(2.0), [6.0, -np.cos(2.0), 0.0], rtol=1e-5, atol=1e-6)
    assert traj.duration == 5.0
    x_ref, u_ref = traj.reference(1.0)
    assert x_ref.shape == (10,) and u_ref.shape == (4,)


def test_custom_rejects_bad_functions():
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        pw.trajectories.custom(lambda t: jnp.zeros(2))
    with pytest.raises(ValueError, match="callable"):
        pw.trajectories.custom("circle")
    with pytest.raises(ValueError, match="positive"):
        pw.trajectories.custom(lambda t: jnp.zeros(3), duration=-1.0)
    with pytest.raises(ValueError, match="unknown trajectory"):
        pw.trajectories.get("square")


def test_resolve_module_function(tmp_path, monkeypatch):
    (tmp_path / "mytraj.py").write_text(
        "import jax.numpy as jnp\n"
        "def line(t):\n    return jnp.stack([0.5 * t, 0.0 * t, 1.0 + 0.0 * t])\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    traj = trajectories.resolve("mytraj:line")
    np.testing.assert_allclose(traj.velocity(1.0), [0.5, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="cannot import"):
        trajectories.resolve("no_such_module_xyz:line")
    with pytest.raises(ValueError, match="no function"):
        trajectories.resolve("mytraj:nothing")


def test_resolve_calls_a_zero_argument_factory(tmp_path, monkeypatch):
    """``module:function`` may name a factory that returns a trajectory (a named one, or a
    custom one with its own duration); one that returns something else is refused."""
    (tmp_path / "myfactories.py").write_text(
        "import jax.numpy as jnp\n"
        "import piwan_jax as pw\n"
        "def slow_line():\n"
        "    return pw.trajectories.custom(\n"
        "        lambda t: jnp.stack([0.2 * t, 0.0 * t, 1.0 + 0.0 * t]), duration=7.0)\n"
        "def named():\n    return pw.trajectories.get('spiral')\n"
        "def wrong():\n    return 42\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    traj = trajectories.resolve("myfactories:slow_line")
    assert traj.duration == 7.0
    np.testing.assert_allclose(traj.velocity(1.0), [0.2, 0.0, 0.0], atol=1e-6)
    assert trajectories.resolve("myfactories:named").name == "spiral"
    with pytest.raises(ValueError, match="must return a trajectory"):
        trajectories.resolve("myfactories:wrong")


def test_closed_form_derivatives_equal_the_jvp_chain():
    """``Harmonic``'s closed-form derivatives (and the reference built on them) equal those of
    the generic ``jvp`` chain through its own position function, on and after the ramp."""
    times = jnp.linspace(-0.5, 8.0, 171)
    with jax.enable_x64(True):
        for name in ("lemniscate", "spiral"):  # sine and cosine terms, the drift
            closed = trajectories.get(name)
            generic = trajectories.custom(closed.position)
            for fn in ("derivatives", "flat"):
                want = jax.vmap(getattr(generic, fn))(times)
                got = jax.vmap(getattr(closed, fn))(times)
                for g, w in zip(got, want, strict=True):
                    np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-10)
