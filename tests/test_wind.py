import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.model import wind


def test_constant_is_constant():
    w = pw.wind.constant(5.0, -3.0, 0.5)
    vs = wind.sample(w, 0.02, 300)
    np.testing.assert_allclose(vs, np.tile([5.0, -3.0, 0.5], (300, 1)), atol=1e-6)


def test_sinusoid():
    w = pw.wind.sinusoid(mean=(2.0, 0.0, 0.0), amplitude=(1.0, 0.5, 0.0), frequency=0.5)
    vs = wind.sample(w, 0.1, 40)
    t = 0.1 * np.arange(40)
    np.testing.assert_allclose(vs[:, 0], 2.0 + np.sin(np.pi * t), atol=1e-5)
    np.testing.assert_allclose(vs[:, 1], 0.5 * np.sin(np.pi * t), atol=1e-5)


def test_dryden_statistics_match_parameters():
    # Short length scales give many independent samples in a long run.
    sigma = np.array([1.5, 0.8, 0.5])
    w = pw.wind.dryden(mean=(4.0, -1.0, 0.0), sigma=sigma, seed=7, length=(4.0, 4.0, 2.0))
    vs = np.asarray(jax.jit(wind.sample, static_argnums=(1, 2))(w, 0.02, 200_000))
    np.testing.assert_allclose(vs.mean(axis=0), [4.0, -1.0, 0.0], atol=0.06)
    np.testing.assert_allclose(vs.std(axis=0), sigma, rtol=0.04)


def test_same_seed_same_gusts_other_seed_different():
    a = wind.sample(pw.wind.dryden((3.0, 0.0, 0.0), 1.0, seed=1), 0.02, 200)
    b = wind.sample(pw.wind.dryden((3.0, 0.0, 0.0), 1.0, seed=1), 0.02, 200)
    c = wind.sample(pw.wind.dryden((3.0, 0.0, 0.0), 1.0, seed=2), 0.02, 200)
    np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(a - c).mean()) > 0.1


def test_mixed_winds_vmap_like_separate_runs():
    winds = [
        pw.wind.constant(5.0, 0.0),
        pw.wind.sinusoid(amplitude=(1.0, 1.0, 0.0)),
        pw.wind.dryden((2.0, 1.0, 0.0), sigma=0.7, seed=3),
    ]
    batched = jax.vmap(lambda w: wind.sample(w, 0.02, 50))(pw.wind.stack(winds))
    for i, w in enumerate(winds):
        np.testing.assert_allclose(batched[i], wind.sample(w, 0.02, 50), atol=1e-5)


def test_bad_wind_arguments():
    with pytest.raises(ValueError, match="within"):
        pw.wind.constant(100.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        pw.wind.constant(float("nan"), 0.0)
    with pytest.raises(ValueError, match="sigma"):
        pw.wind.dryden(sigma=-1.0)
    with pytest.raises(ValueError, match="seed"):
        pw.wind.dryden(sigma=1.0, seed=-3)
