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
  ``a_meas - f_nom`` of the past steps, averaged over the same window;
* ``"physics"`` (``physics-dob``): the ``basic`` drag law with its wind, a bias and its
  coefficients estimated online (``aero_filter``), which the MPC evaluates at every predicted
  state (``mpc_controller.PhysicsDynamics``), and the same observer on what that law leaves,
  ``a_meas - f_nom - h``. With no drag law (``h = 0``) it is ``"dob"``.

The estimator is streaming: each control step evaluates the model once, on the window that
ends at the newest step, and pushes the residual into a ring buffer of ``N_T`` entries, so
the average costs one model call per step instead of ``N_T``.

Beyond the paper (a model estimator, both optional and combinable):

* **along the horizon** (``horizon_points``): the model is also evaluated at a few points
  ``j`` of the MPC's horizon, on the window that continues the history with the warm
  start's predicted states and inputs up to ``j``; its residual ``r_j`` is interpolated
  linearly to every stage, so the MPC predicts with ``f_nom + Λ (r_k + c)``
  (``along_horizon``, ``dynamics.HorizonDynamics``). The TCN's receptive field exceeds its
  window, so rolling the window forward costs one evaluation per point;
* **online adaptation** from what the vehicle measures, on the model's own one-step error
  ``e = a_meas - f_nom - r`` of the step just flown (``r`` its residual there):
  ``"lowpass"``: ``c`` a first-order low-pass of ``e`` (``bandwidth`` rad/s), added to every
  residual; ``"rls"``: recursive least squares with exponential forgetting (Neural-Fly's
  adapted last layer, reduced to the basis ``basis``) of ``e = Φ θ``, ``Φ`` the columns of
  ``"bias"`` (the identity: an offset), ``"model"`` (``diag(r)``: a gain on the learned
  residual) and ``"thrust"`` (the thrust acceleration ``T z_B``: a payload scales the
  thrust); the thrust coefficient enters the MPC's model as a thrust gain, not an offset.
  Both run at every control step; what they hand the MPC is refreshed every ``every``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, pytrees
from piwan_jax.estimators import aero_filter
from piwan_jax.model import dynamics, nominal
from piwan_jax.model import networks as models

KINDS = ("none", "model", "dob", "physics")
ADAPTATIONS = ("none", "lowpass", "rls")
BASIS = ("bias", "model", "thrust")
# RLS coefficients stay within these (a diverging regressor must not fly the vehicle away)
THETA_LIMIT = {"bias": 10.0, "model": 1.0, "thrust": 0.5}


@struct.dataclass
class Adaptation:
    """Traced parameters of the online adaptation (so ``tuning`` learns them)."""

    log_bandwidth: jax.Array  # () log rad/s of the low-pass on the model's error
    logit_forgetting: jax.Array  # () logit of the RLS forgetting factor λ
    log_prior: jax.Array  # () log of the RLS initial covariance (per coefficient)

    @classmethod
    def of(cls, bandwidth: float = 2.0, forgetting: float = 0.99, prior: float = 1.0):
        if not bandwidth > 0 or not 0 < forgetting < 1 or not prior > 0:
            raise ValueError(
                "adaptation needs bandwidth > 0 rad/s, forgetting in (0, 1) and prior > 0, "
                f"got {bandwidth!r}, {forgetting!r}, {prior!r}"
            )
        f = float(forgetting)
        return cls(
            log_bandwidth=jnp.asarray(np.log(bandwidth), jnp.float32),
            logit_forgetting=jnp.asarray(np.log(f / (1.0 - f)), jnp.float32),
            log_prior=jnp.asarray(np.log(prior), jnp.float32),
        )

    def describe(self) -> dict:
        return {
            "bandwidth": float(np.exp(self.log_bandwidth)),
            "forgetting": float(1.0 / (1.0 + np.exp(-float(self.logit_forgetting)))),
            "prior": float(np.exp(self.log_prior)),
        }


@struct.dataclass
class Estimator:
    """A disturbance estimator: static structure, traced parameters and gain."""

    gain: jax.Array  # (3,) Λ
    params: Any = None  # the model's parameters (kind "model")
    norm: models.Normalizer | None = None
    # (N_T,) log-weights of the window average, newest last; None: the paper's plain mean.
    # Traced, so piwan_jax.learn.tuning can learn them through the closed loop.
    log_weights: jax.Array | None = None
    adapt: Adaptation | None = None  # None: no online adaptation
    # (3,) β: the horizon disturbance is the estimate of now plus β times the model's
    # change along the horizon, ``f_w + β (r_k - r_0)`` (traced: ``tuning`` learns it)
    horizon_gain: jax.Array | None = None
    physics: aero_filter.AeroFilter | None = None  # kind "physics": the drag law's filter
    kind: str = struct.field(pytree_node=False, default="none")
    spec: models.ModelSpec | None = struct.field(pytree_node=False, default=None)
    n_t: int = struct.field(pytree_node=False, default=10)  # N_T, steps averaged
    every: int = struct.field(pytree_node=False, default=1)  # refresh period, control steps
    # Horizon stages at which the model is evaluated (interpolated in between); (): the
    # paper's estimate held over the horizon.
    horizon_points: tuple[int, ...] = struct.field(pytree_node=False, default=())
    adaptation: str = struct.field(pytree_node=False, default="none")
    basis: tuple[str, ...] = struct.field(pytree_node=False, default=("bias", "thrust"))
    # The rows the model reads along the horizon: "reference" (the trajectory's flatness
    # states and inputs: feed-forward) or "warm" (the warm start's plan: the model's
    # sensitivity to the inputs then feeds back through the MPC)
    horizon_source: str = struct.field(pytree_node=False, default="reference")
    dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)  # control period, s

    @property
    def window(self) -> int:
        return self.spec.window if self.spec is not None else 1

    @property
    def staged(self) -> bool:
        """True when the MPC needs ``along_horizon`` (a ``dynamics.HorizonDynamics`` model)."""
        return bool(self.horizon_points) or (self.adaptation == "rls" and "thrust" in self.basis)

    @property
    def n_theta(self) -> int:
        return sum(3 if b in ("bias", "model") else 1 for b in self.basis)


@struct.dataclass
class EstimatorState:
    """What the estimator carries between control steps."""

    history: jax.Array  # (T, 11) [q, v, u] of the last T steps, oldest first
    residuals: jax.Array  # (N_T, 3) ring buffer of f_model - f_nom (or a_meas - f_nom)
    estimate: jax.Array  # (3,) f_w, held between refreshes
    step: jax.Array  # () int, steps observed (the ring buffer holds min(step, N_T))
    correction: jax.Array  # (3,) low-pass of the model's error (adaptation "lowpass")
    theta: jax.Array  # (n_theta,) RLS coefficients (adaptation "rls")
    cov: jax.Array  # (n_theta, n_theta) their covariance
    # what the adaptation hands the MPC, held between refreshes like ``estimate``
    held_correction: jax.Array  # (3,)
    held_theta: jax.Array  # (n_theta,)
    # kind "physics": the filter's estimate after the step just observed (not held: the
    # drag law it parametrises is evaluated at every predicted state)
    physics: aero_filter.FilterState | None = None


def make(
    kind: str = "none",
    *,
    model=None,
    seed: int = 0,
    gain=1.0,
    n_t: int = 10,
    every: int = 1,
    horizon_points=(),
    adaptation: str = "none",
    basis=("bias", "thrust"),
    adapt: Adaptation | dict | None = None,
    horizon_gain=1.0,
    horizon_source: str = "reference",
    dt: float = defaults.CONTROL_DT,
    physics: aero_filter.AeroFilter | None = None,
) -> Estimator:
    """An estimator; ``model`` is a ``checkpoint.TrainedModel`` (its training seed ``seed``)
    for kind ``"model"``; ``horizon_points``, ``adaptation``, ``basis`` and ``adapt`` (an
    ``Adaptation`` or the keywords of ``Adaptation.of``) as in the module's notes;
    ``physics`` the ``aero_filter.AeroFilter`` of kind ``"physics"``."""
    if kind not in KINDS:
        raise ValueError(f"unknown estimator kind {kind!r}: choose one of {', '.join(KINDS)}")
    if int(n_t) != n_t or n_t < 1 or int(every) != every or every < 1:
        raise ValueError(f"n_t and every must be positive integers, got {n_t!r}, {every!r}")
    if adaptation not in ADAPTATIONS:
        raise ValueError(
            f"unknown adaptation {adaptation!r}: choose one of {', '.join(ADAPTATIONS)}"
        )
    basis = tuple(basis)
    if not basis or any(b not in BASIS for b in basis) or len(set(basis)) != len(basis):
        raise ValueError(f"basis must be distinct names of {', '.join(BASIS)}, got {basis!r}")
    points = tuple(int(j) for j in horizon_points)
    if any(j < 0 for j in points) or list(points) != sorted(set(points)) or len(points) == 1:
        raise ValueError(
            "horizon_points must be at least two increasing stages >= 0 (e.g. 0,6,12,19), "
            f"got {horizon_points!r}"
        )
    if horizon_source not in ("reference", "warm"):
        raise ValueError(f"horizon_source must be 'reference' or 'warm', got {horizon_source!r}")
    if (points or adaptation != "none") and kind != "model":
        raise ValueError("horizon_points and adaptation need a learned model (kind 'model')")
    if isinstance(adapt, dict):
        adapt = Adaptation.of(**adapt)
    if adaptation != "none" and adapt is None:
        adapt = Adaptation.of()
    beta = None
    if points:
        beta = jnp.broadcast_to(jnp.asarray(horizon_gain, jnp.float32), (3,))
    extra = dict(
        horizon_points=points, adaptation=adaptation, basis=basis, adapt=adapt, dt=float(dt),
        horizon_gain=beta, horizon_source=horizon_source,
    )  # fmt: skip
    arr = pytrees.concrete(gain)  # None: a traced gain is being learned, no check
    if arr is not None:
        if arr.shape not in ((), (3,)) or not np.all(np.isfinite(arr)):
            raise ValueError(f"gain Λ must be a finite number or 3 numbers (x, y, z), got {gain!r}")
    gain = pytrees.array(gain, np.float32, shape=(3,))
    if kind == "model":
        if model is None:
            raise ValueError("kind 'model' needs a trained model (piwan_jax.model.checkpoint)")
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
            **extra,
        )
    if (kind == "physics") != (physics is not None):
        raise ValueError("kind 'physics' needs an aero_filter.AeroFilter, and only it takes one")
    if physics is not None and abs(physics.dt - float(dt)) > 1e-12:
        raise ValueError(f"the filter's period {physics.dt} s differs from the estimator's {dt} s")
    return Estimator(
        gain=gain, kind=kind, n_t=int(n_t), every=int(every), dt=float(dt), physics=physics
    )


def init(est: Estimator, x0: jax.Array, u0: jax.Array) -> EstimatorState:
    """Start as if the vehicle had been holding ``(x0, u0)``: a steady history."""
    row = models.features(x0, u0)
    return EstimatorState(
        history=jnp.tile(row[None], (est.window, 1)),
        residuals=jnp.zeros((est.n_t, 3), x0.dtype),
        estimate=jnp.zeros(3, x0.dtype),
        step=jnp.zeros((), jnp.int32),
        correction=jnp.zeros(3, x0.dtype),
        theta=jnp.zeros(est.n_theta, x0.dtype),
        cov=_prior(est, x0.dtype),
        held_correction=jnp.zeros(3, x0.dtype),
        held_theta=jnp.zeros(est.n_theta, x0.dtype),
        physics=None if est.physics is None else aero_filter.init(est.physics, x0.dtype),
    )


def _prior(est: Estimator, dtype) -> jax.Array:
    scale = 1.0 if est.adapt is None else jnp.exp(est.adapt.log_prior).astype(dtype)
    return scale * jnp.eye(est.n_theta, dtype=dtype)


def _regressor(est: Estimator, residual: jax.Array, thrust_accel: jax.Array) -> jax.Array:
    """``Φ`` ``(3, n_theta)`` at a model residual ``r (3,)`` and thrust acceleration ``T z_B``."""
    cols = []
    for b in est.basis:
        if b == "bias":
            cols.append(jnp.eye(3, dtype=residual.dtype))
        elif b == "model":
            cols.append(jnp.diag(residual))
        else:
            cols.append(thrust_accel[:, None])
    return jnp.concatenate(cols, axis=1)


def _theta_limit(est: Estimator, dtype) -> jax.Array:
    return jnp.concatenate(
        [jnp.full(3 if b != "thrust" else 1, THETA_LIMIT[b], dtype) for b in est.basis]
    )


def _split_theta(est: Estimator, theta: jax.Array):
    """``(offset (3,), model gain (3,), thrust gain ())`` from the RLS coefficients."""
    offset = jnp.zeros(3, theta.dtype)
    model_gain = jnp.zeros(3, theta.dtype)
    thrust = jnp.zeros((), theta.dtype)
    i = 0
    for b in est.basis:
        if b == "bias":
            offset = theta[i : i + 3]
            i += 3
        elif b == "model":
            model_gain = theta[i : i + 3]
            i += 3
        else:
            thrust = theta[i]
            i += 1
    return offset, model_gain, thrust


def _corrected(est: Estimator, state: EstimatorState, base: jax.Array):
    """``(acceleration (..., 3), thrust gain ())`` that the adaptation makes of a model
    residual ``base (..., 3)`` (before ``Λ``)."""
    full = lambda a: jnp.broadcast_to(a, base.shape)  # noqa: E731
    if est.adaptation == "lowpass":
        return base + full(state.held_correction), jnp.zeros((), base.dtype)
    if est.adaptation == "rls":
        offset, model_gain, thrust = _split_theta(est, state.held_theta)
        return base * (1.0 + full(model_gain)) + full(offset), thrust
    return base, jnp.zeros((), base.dtype)


def disturbance(est: Estimator, state: EstimatorState) -> jax.Array:
    """``Λ f_w`` ``(3,)``: the acceleration correction the MPC adds to ``f_nom`` (held over
    the horizon; with adaptation, the corrected estimate)."""
    return est.gain * _corrected(est, state, state.estimate)[0]


def thrust_gain(est: Estimator, state: EstimatorState) -> jax.Array:
    """``()``: the adapted thrust gain ``g`` (the MPC's thrust is ``(1 + g) T``)."""
    return _corrected(est, state, state.estimate)[1]


def _interp_stages(points, values: jax.Array, horizon: int) -> jax.Array:
    """``values (P, 3)`` at stages ``points`` linearly interpolated to ``(horizon, 3)``,
    held beyond the last point."""
    grid = jnp.arange(horizon, dtype=values.dtype)
    at = jnp.asarray(points, values.dtype)
    return jax.vmap(lambda col: jnp.interp(grid, at, col), in_axes=1, out_axes=1)(values)


def _stages(est: Estimator, horizon: int) -> list[int]:
    """The horizon points inside a horizon of ``horizon`` stages (the last ones clipped)."""
    return [min(j, horizon - 1) for j in est.horizon_points]


def horizon_residual(est: Estimator, state: EstimatorState, states, inputs) -> jax.Array:
    """The model's residual ``f_model - f_nom`` at the horizon points ``(P, 3)``, each on
    the window that continues the history with the predicted ``states (H + 1, 10)`` and
    ``inputs (H, 4)`` up to that stage (point ``j`` reads rows ``0..j``)."""
    t = est.window
    rows = models.features(states[:-1], inputs)  # (H, 11)
    points = _stages(est, inputs.shape[0])
    windows = []
    for j in points:
        if j + 1 >= t:
            windows.append(rows[j + 1 - t : j + 1])
        else:
            windows.append(jnp.concatenate([state.history[j + 1 :], rows[: j + 1]]))
    windows = jnp.stack(windows)  # (P, T, 11)
    f_model = jax.vmap(lambda w: models.predict(est.spec, est.params, est.norm, w))(windows)
    idx = jnp.asarray(points)
    f_nom = jax.vmap(nominal.accel)(states[idx], inputs[idx])
    return f_model - f_nom


def along_horizon(est: Estimator, state: EstimatorState, states, inputs):
    """What the MPC predicts with at each stage: ``dynamics.HorizonInput`` with ``offsets
    (H, 3)`` (``Λ`` times the corrected residual) and ``thrust_gain (H,)``, from the warm
    start's ``states (H + 1, 10)`` and ``inputs (H, 4)``."""

    h = inputs.shape[0]
    if est.horizon_points:
        r = _interp_stages(_stages(est, h), horizon_residual(est, state, states, inputs), h)
        beta = est.horizon_gain.astype(r.dtype)
        base = state.estimate[None] + beta[None] * (r - r[:1])
    else:
        base = jnp.tile(state.estimate[None], (h, 1))
    acc, gain = _corrected(est, state, base)
    return dynamics.HorizonInput(
        offsets=est.gain[None] * acc, thrust_gain=jnp.broadcast_to(gain, (h,))
    )


def _adapt(est: Estimator, state: EstimatorState, x, u, accel_meas, flown):
    """One step of the adaptation on the model's error over the step just flown."""
    f_nom = nominal.accel(x, u)
    error = accel_meas - f_nom - flown  # (3,)
    correction, theta, cov = state.correction, state.theta, state.cov
    if est.adaptation == "lowpass":
        alpha = 1.0 - jnp.exp(-jnp.exp(est.adapt.log_bandwidth) * est.dt).astype(x.dtype)
        correction = correction + alpha * (error - correction)
    elif est.adaptation == "rls":
        lam = jax.nn.sigmoid(est.adapt.logit_forgetting).astype(x.dtype)
        phi = _regressor(est, flown, f_nom - nominal.gravity().astype(x.dtype))
        s = lam * jnp.eye(3, dtype=x.dtype) + phi @ cov @ phi.T
        gain = jnp.linalg.solve(s, phi @ cov).T  # (n_theta, 3) = P Φ' S^-1
        theta = theta + gain @ (error - phi @ theta)
        limit = _theta_limit(est, x.dtype)
        theta = jnp.clip(theta, -limit, limit)
        cov = (cov - gain @ phi @ cov) / lam
        cov = 0.5 * (cov + cov.T)
        # Forgetting winds the covariance up where the regressor is not excited: never
        # above the prior's trace.
        ceiling = jnp.trace(_prior(est, x.dtype))
        cov = cov * jnp.minimum(1.0, ceiling / jnp.maximum(jnp.trace(cov), 1e-12))
    return correction, theta, cov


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
    elif est.kind == "physics":
        filt = aero_filter.update(est.physics, state.physics, x, u, accel_meas)
        residual = accel_meas - f_nom - aero_filter.accel(est.physics, filt.mean, x, u)
    else:
        residual = jnp.zeros(3, x.dtype)
    residuals = jnp.concatenate([state.residuals[1:], residual[None]])
    filled = jnp.minimum(state.step + 1, est.n_t)  # valid entries in the ring buffer
    valid = (jnp.arange(est.n_t) >= est.n_t - filled).astype(x.dtype)
    weights = valid if est.log_weights is None else valid * jnp.exp(est.log_weights)
    mean = jnp.sum(residuals * weights[:, None], axis=0) / jnp.maximum(weights.sum(), 1e-12)
    if est.adaptation != "none":
        correction, theta, cov = _adapt(est, state, x, u, accel_meas, residual)
    else:
        correction, theta, cov = state.correction, state.theta, state.cov
    step = state.step + 1
    refresh = (step % est.every) == 0
    return EstimatorState(
        history=history,
        residuals=residuals,
        estimate=jnp.where(refresh, mean, state.estimate),
        step=step,
        correction=correction,
        theta=theta,
        cov=cov,
        held_correction=jnp.where(refresh, correction, state.held_correction),
        held_theta=jnp.where(refresh, theta, state.held_theta),
        physics=filt if est.kind == "physics" else state.physics,
    )


def law_accel(est: Estimator, state: EstimatorState, x, u) -> jax.Array:
    """``(3,)``: what kind ``"physics"``'s drag law (and bias) adds to ``f_nom`` at ``(x, u)``
    at the filter's estimate; zeros for the other kinds."""
    if est.kind != "physics":
        return jnp.zeros(3, x.dtype)
    return aero_filter.accel(est.physics, state.physics.mean, x, u)


def refreshed(est: Estimator, state: EstimatorState) -> jax.Array:
    """``()`` bool: the estimate was refreshed at the step just observed."""
    return (state.step % est.every) == 0


def one_step_predictions(est: Estimator, states, inputs, accel_meas) -> jax.Array:
    """What the estimator hands the MPC for each step of a recorded flight, as a prediction
    of ``v'`` ``(N, 3)``: at step ``k``, ``f_nom`` (thrust scaled by the adapted gain) plus
    the disturbance of stage 0, from the steps ``0..k-1`` only (``states (N, 10)``,
    ``inputs (N, 4)``, measured ``accel_meas (N, 3)``); as in the closed loop, where step
    ``k``'s own measurement arrives after its command."""

    def body(st, row):
        x, u, a = row
        g = thrust_gain(est, st)
        pred = nominal.accel(x, u.at[0].multiply(1.0 + g)) + disturbance(est, st)
        pred = pred + law_accel(est, st, x, u)
        return observe(est, st, x, u, a), pred

    _, preds = jax.lax.scan(body, init(est, states[0], inputs[0]), (states, inputs, accel_meas))
    return preds


def states_before(est: Estimator, states, inputs, accel_meas) -> EstimatorState:
    """The estimator's state before each step of a recorded flight is observed, stacked
    ``(N, ...)``: row ``k`` has seen the steps ``0..k-1`` (``states (N, 10)``, ``inputs
    (N, 4)``, measured ``accel_meas (N, 3)``), what ``one_step_predictions`` predicts from."""

    def body(st, row):
        x, u, a = row
        return observe(est, st, x, u, a), st

    _, before = jax.lax.scan(body, init(est, states[0], inputs[0]), (states, inputs, accel_meas))
    return before


def lookahead(est: Estimator, state: EstimatorState, now, ahead, model_input=None) -> jax.Array:
    """``v'`` ``(3,)`` predicted for a step later in the flight from what is known now: the
    estimator's ``state``, the state and input of now ``now = (x, u)`` and the stand-in for
    the MPC's prediction ``ahead = (x, u)``, the state and input the step starts from.

    What cannot look ahead holds its disturbance of now (the observer, a model's window);
    the drag law (``physics``) is evaluated at the stand-in, and a model along the horizon
    (``horizon_points``) at a window of the history continued by the stand-in's row alone, as
    ``along_horizon`` hands the MPC (its change from now, times ``horizon_gain``).
    ``model_input``: the input the estimator's model reads at the stand-in (default
    ``ahead``'s; the input of now holds it). ``ahead = now`` gives ``one_step_predictions``."""
    (x_now, u_now), (x_ahead, u_ahead) = now, ahead
    u_model = u_ahead if model_input is None else model_input
    g = thrust_gain(est, state)
    pred = nominal.accel(x_ahead, u_ahead.at[0].multiply(1.0 + g))
    if est.horizon_points:

        def residual(x, u):
            window = jnp.concatenate([state.history[1:], models.features(x, u)[None]])
            return models.predict(est.spec, est.params, est.norm, window) - nominal.accel(x, u)

        beta = est.horizon_gain.astype(x_now.dtype)
        change = residual(x_ahead, u_model) - residual(x_now, u_now)
        base = state.estimate + beta * change
        pred = pred + est.gain * _corrected(est, state, base)[0]
    else:
        pred = pred + disturbance(est, state)
    return pred + law_accel(est, state, x_ahead, u_model)
