"""The disturbance estimator and the learned / DOB controllers in the closed loop."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S

import piwan_jax as pw
from piwan_jax.control import controllers
from piwan_jax.estimators import disturbance
from piwan_jax.loop import closed_loop as cl
from piwan_jax.model import nominal


def test_window_average_and_refresh_period():
    est = disturbance.make("dob", n_t=4, every=3, gain=[1.0, 0.5, 0.0])
    x, u = nominal.hover_state((0, 0, 1)), nominal.hover_input()
    state = disturbance.init(est, x, u)
    f_nom = nominal.accel(x, u)
    estimates = []
    for k in range(1, 10):
        state = disturbance.observe(est, state, x, u, f_nom + jnp.array([k, 2.0 * k, 1.0]))
        estimates.append(np.asarray(state.estimate))
    # Refreshed at steps 3, 6, 9 with the mean of the last (up to) 4 residuals; held between.
    np.testing.assert_allclose(estimates[2], [2.0, 4.0, 1.0], rtol=1e-6)  # mean of 1, 2, 3
    np.testing.assert_allclose(estimates[3], estimates[2])
    np.testing.assert_allclose(estimates[5], [4.5, 9.0, 1.0], rtol=1e-6)  # mean of 3..6
    np.testing.assert_allclose(estimates[8], [7.5, 15.0, 1.0], rtol=1e-6)  # mean of 6..9
    np.testing.assert_allclose(disturbance.disturbance(est, state), [7.5, 7.5, 0.0], rtol=1e-6)


def test_bad_estimator_settings_are_refused():
    with pytest.raises(ValueError, match="kind"):
        disturbance.make("kalman")
    with pytest.raises(ValueError, match="positive"):
        disturbance.make("dob", n_t=0)
    with pytest.raises(ValueError, match="trained model"):
        disturbance.make("model")
    with pytest.raises(ValueError, match="unknown controller"):
        controllers.make_estimator("no-such-controller")


def test_dob_cancels_a_steady_wind(twin_plant):
    traj = pw.trajectories.get("lemniscate_e")
    wind = pw.wind.constant(5.0, 0.0)
    # the suite's long shape: within a second the wind has pushed Nom-MPC off by 0.15 m
    nom = cl.track("nom", traj, wind, plant=twin_plant, seconds=LONG_S)
    dob = cl.track("dob", traj, wind, plant=twin_plant, seconds=LONG_S)
    assert float(dob.rmse) < 0.5 * float(nom.rmse)
    assert float(jnp.abs(nom.disturbance).max()) == 0.0
    # The estimate is the drag the wind adds: it pushes along +x, about 1-3 m/s^2.
    late = np.asarray(dob.disturbance[-25:]).mean(axis=0)
    assert 0.5 < late[0] < 4.0


def test_a_trained_model_directory_is_a_controller(tmp_path, twin_plant):
    from conftest import fresh_model

    from piwan_jax.learn import train

    tc = train.TrainConfig(variant="tcn", window=8, channels=8)
    params, norm = fresh_model(tc)
    path = train.save_model(tmp_path / "mine", tc, params, norm, {"seeds": 1})
    result = cl.track(
        str(path),
        pw.trajectories.get("circle"),
        pw.wind.constant(3.0, 0.0),
        plant=twin_plant,
        seconds=LONG_S,
    )
    assert np.isfinite(float(result.rmse))
    assert float(jnp.abs(result.disturbance).max()) > 0.0  # the model's residual is used
