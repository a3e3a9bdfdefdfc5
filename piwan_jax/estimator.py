"""The disturbance estimator of PI-WAN-MPC (paper eqs. 9-11) and its no-learning baseline.

``f_w = mean over the last N_T steps of (f_model - f_nom)`` on ``v'``; the MPC then predicts
with ``f_nom + Λ f_w``, ``f_w`` held over the horizon (``Λ`` a diagonal gain ``(3,)``). The
estimate can be refreshed every ``every`` control steps only (the paper: MPC at 15 Hz,
estimator at 5 Hz), held in between.

Kinds:

* ``"none"``: Nom-MPC, ``f_w = 0``;
* ``"model"``: a learned model (TCN or MLP) reads the history window ``(T, 11)`` of
  ``[q, v, u]`` and predicts ``v'``; its residual against the nominal model is averaged;
* ``"dob"``: a disturbance observer without learning: the *measured* acceleration residual
  ``a_meas - f_nom`` of the past steps, averaged over the same window.

The estimator is streaming: each control step evaluates the model once, on the window that
ends at the newest step, and pushes the residual into a ring buffer of ``N_T`` entries, so
the average costs one model call per step instead of ``N_T``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import models, nominal

KINDS = ("none", "model", "dob")


@struct.dataclass
class Estimator:
    """A disturbance estimator: static structure, traced parameters and gain."""

    gain: jax.Array  # (3,) Λ
    params: Any = None  # the model's parameters (kind "model")
    norm: models.Normalizer | None = None
    # (N_T,) log-weights of the window average, newest last; None: the paper's plain mean.
    # Traced, so piwan_jax.tuning can learn them through the closed loop.
    log_weights: jax.Array | None = None
    kind: str = struct.field(pytree_node=False, default="none")
    spec: models.ModelSpec | None = struct.field(pytree_node=False, default=None)
    n_t: int = struct.field(pytree_node=False, default=10)  # N_T, steps averaged
    every: int = struct.field(pytree_node=False, default=1)  # refresh period, control steps

    @property
    def window(self) -> int:
        return self.spec.window if self.spec is not None else 1


@struct.dataclass
class EstimatorState:
    """What the estimator carries between control steps."""

    history: jax.Array  # (T, 11) [q, v, u] of the last T steps, oldest first
    residuals: jax.Array  # (N_T, 3) ring buffer of f_model - f_nom (or a_meas - f_nom)
    filled: jax.Array  # () int, valid entries in the ring buffer
    estimate: jax.Array  # (3,) f_w, held between refreshes
    step: jax.Array  # () int


def make(
    kind: str = "none", *, model=None, seed: int = 0, gain=1.0, n_t: int = 10, every: int = 1
) -> Estimator:
    """An estimator; ``model`` is a ``checkpoint.TrainedModel`` (its training seed ``seed``)
    for kind ``"model"``."""
    if kind not in KINDS:
        raise ValueError(f"unknown estimator kind {kind!r}: choose one of {', '.join(KINDS)}")
    if int(n_t) != n_t or n_t < 1 or int(every) != every or every < 1:
        raise ValueError(f"n_t and every must be positive integers, got {n_t!r}, {every!r}")
    if not isinstance(gain, jax.core.Tracer):  # a traced gain is being learned: no check
        arr = np.asarray(gain, dtype=float)
        if arr.shape not in ((), (3,)) or not np.all(np.isfinite(arr)):
            raise ValueError(f"gain Λ must be a finite number or 3 numbers (x, y, z), got {gain!r}")
    gain = jnp.broadcast_to(jnp.asarray(gain, dtype=jnp.float32), (3,))
    if kind == "model":
        if model is None:
            raise ValueError("kind 'model' needs a trained model (piwan_jax.checkpoint)")
        if not 0 <= seed < model.seeds:
            raise ValueError(f"seed must be in [0, {model.seeds}), got {seed}")
        return Estimator(
            gain=gain,
            params=model.seed_params(seed),
            norm=model.norm,
            kind=kind,
            spec=model.spec,
            n_t=int(n_t),
            every=int(every),
        )
    return Estimator(gain=gain, kind=kind, n_t=int(n_t), every=int(every))


def init(est: Estimator, x0: jax.Array, u0: jax.Array) -> EstimatorState:
    """Start as if the vehicle had been holding ``(x0, u0)``: a steady history."""
    row = models.features(x0, u0)
    return EstimatorState(
        history=jnp.tile(row[None], (est.window, 1)),
        residuals=jnp.zeros((est.n_t, 3), x0.dtype),
        filled=jnp.zeros((), jnp.int32),
        estimate=jnp.zeros(3, x0.dtype),
        step=jnp.zeros((), jnp.int32),
    )


def disturbance(est: Estimator, state: EstimatorState) -> jax.Array:
    """``Λ f_w`` ``(3,)``: the acceleration correction the MPC adds to ``f_nom``."""
    return est.gain * state.estimate


def observe(est: Estimator, state: EstimatorState, x, u, accel_meas) -> EstimatorState:
    """Record the step just flown: state ``x`` and input ``u`` at its start, and the measured
    mean acceleration over it; refresh ``f_w`` every ``every`` steps."""
    history = jnp.concatenate([state.history[1:], models.features(x, u)[None]])
    f_nom = nominal.accel(x, u)
    if est.kind == "model":
        f_model = models.predict(est.spec, est.params, est.norm, history)
        residual = f_model - f_nom
    elif est.kind == "dob":
        residual = accel_meas - f_nom
    else:
        residual = jnp.zeros(3, x.dtype)
    residuals = jnp.concatenate([state.residuals[1:], residual[None]])
    filled = jnp.minimum(state.filled + 1, est.n_t)
    valid = (jnp.arange(est.n_t) >= est.n_t - filled).astype(x.dtype)
    weights = valid if est.log_weights is None else valid * jnp.exp(est.log_weights)
    mean = jnp.sum(residuals * weights[:, None], axis=0) / jnp.maximum(weights.sum(), 1e-12)
    step = state.step + 1
    refresh = (step % est.every) == 0
    return EstimatorState(
        history=history,
        residuals=residuals,
        filled=filled,
        estimate=jnp.where(refresh, mean, state.estimate),
        step=step,
    )
