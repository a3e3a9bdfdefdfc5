"""The shipped controllers' disturbance estimators, built from what ``controllers.resolve``
read: pure functions of a ``registry.Request`` (the resolved ``ControllerSpec``, the training
seed and the estimator's knobs), no file touched here."""

from __future__ import annotations

from piwan_jax.base import defaults
from piwan_jax.estimators import aero_filter
from piwan_jax.estimators import disturbance as disturbance_lib


def none(req) -> disturbance_lib.Estimator:
    """``nom`` and the oracle: the oracle's knowledge is in its prediction model."""
    return disturbance_lib.make("none", n_t=req.n_t, every=req.every)


def observer(req) -> disturbance_lib.Estimator:
    """DOB-MPC's observer, its window chosen with the rest (a grid on the training
    trajectories: ``dob.json``)."""
    tuned = req.spec.tuned
    n_t = int(tuned.get("n_t", req.n_t))
    est = disturbance_lib.make("dob", gain=req.gain, n_t=n_t, every=req.every)
    return with_tuned(est, tuned)


def learned(req) -> disturbance_lib.Estimator:
    """A trained variant or a model directory: PI-WAN's ``f_w`` from its network."""
    return disturbance_lib.make(
        "model", model=req.spec.model, seed=req.seed, gain=req.gain, n_t=req.n_t, every=req.every
    )


def along_horizon(req, adaptive: bool = False) -> disturbance_lib.Estimator:
    """PI-WAN's model with its residual along the horizon (``adaptive``: and online
    adaptation), with its tuned parameters (``adaptation.json``)."""
    settings = dict(horizon_points=defaults.HORIZON_POINTS, horizon_gain=defaults.HORIZON_GAIN)
    n_t = req.n_t
    if adaptive:
        settings.update(adaptation="lowpass", adapt={"bandwidth": defaults.ADAPT_BANDWIDTH})
        n_t = defaults.ADAPTIVE_N_T
    est = disturbance_lib.make(
        "model", model=req.spec.model, seed=req.seed, gain=req.gain, n_t=n_t, every=req.every,
        **settings,
    )  # fmt: skip
    return with_tuned(est, req.spec.tuned)


def adaptive(req) -> disturbance_lib.Estimator:
    return along_horizon(req, adaptive=True)


def physics(req) -> disturbance_lib.Estimator:
    """``physics-dob`` (and ``pi-wan-physics``, with its learned remainder): the drag law's
    filter at the identified coefficients, with the filter settings resolved for the
    sensing profile (``spec.physics``)."""
    read = req.spec.physics
    tuned = read.tuned
    est = disturbance_lib.make(
        "physics", gain=req.gain, n_t=read.window, every=req.every,
        physics=aero_filter.make(read.prior, dict(tuned.get("filter", {})),
                                 remainder=read.remainder),
    )  # fmt: skip
    return with_tuned(est, {k: v for k, v in tuned.items() if k not in ("filter", "n_t")})


def with_tuned(est: disturbance_lib.Estimator, tuned: dict) -> disturbance_lib.Estimator:
    """``est`` with the traced parameters a tuning run learned (``tuning.describe``'s keys:
    ``gain``, ``window_weights``, ``horizon_gain``, ``bandwidth``)."""
    if not tuned:
        return est
    import jax.numpy as jnp
    import numpy as np

    out = est
    if "gain" in tuned:
        out = out.replace(gain=jnp.asarray(tuned["gain"], jnp.float32).reshape(3))
    if "window_weights" in tuned:
        w = np.asarray(tuned["window_weights"], dtype=float)
        if w.shape != (est.n_t,) or not np.all(w > 0):
            raise ValueError(f"tuned window_weights must be {est.n_t} positive numbers, got {w}")
        out = out.replace(log_weights=jnp.asarray(np.log(w), jnp.float32))
    if "horizon_gain" in tuned and est.horizon_points:
        out = out.replace(horizon_gain=jnp.asarray(tuned["horizon_gain"], jnp.float32).reshape(3))
    if "bandwidth" in tuned and est.adaptation != "none":
        adapt = est.adapt.replace(
            log_bandwidth=jnp.asarray(np.log(float(tuned["bandwidth"])), jnp.float32)
        )
        out = out.replace(adapt=adapt)
    return out
