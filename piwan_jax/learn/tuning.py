"""Learning through the closed loop: tune Λ, the MPC weights and the estimator's window
weights by gradient descent on the closed-loop tracking error.

The loss differentiates through everything that happens in an episode: the plant's physics
substeps (the pure-JAX twin, or MJX), the history buffer and the learned model, the
estimator's window average, the MPC's Gauss-Newton iteration and its warm start, all in one
``lax.scan``. What made the gradients usable:

* **truncated horizons**: each loss episode is a short window (``window_seconds``) started on
  the reference at a random time of a training trajectory, so gradients never run through
  more than a few hundred control steps, where they stay informative instead of exploding
  with the loop's sensitivity to its own past;
* **a burn-in** (``burn_in_seconds``) that is flown but not scored, so the estimator's
  steady start-up history does not dominate;
* **log-parametrised weights** relative to the paper's (scales stay positive, steps are
  relative) and clipping of the update (``clip``) by its global norm;
* a small pull towards the defaults (``decay``) so unscored directions do not drift.

``LoopParams`` is a pytree; ``apply`` turns it into the MPC and estimator the closed loop
flies, so a tuned controller is flown with ``closed_loop.track(..., mpc=, estimator=)``.
The loss episodes build their controller with ``mpc_controller.assemble`` and wire
their sensing with ``sensing.with_sensing``, as every other flight does.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from piwan_jax.base import defaults as defaults_lib
from piwan_jax.base import graphs, io
from piwan_jax.control import config, controllers, layout, registry, types
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control import mpc_controller as mpc_controller_lib
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.loop import closed_loop
from piwan_jax.loop import episode as episode_lib
from piwan_jax.loop import scenarios as scenarios_lib
from piwan_jax.model import trajectories
from piwan_jax.sim import plant as plant_lib
from piwan_jax.sim import sensing as sensing_lib

# Winds of the training grid (as collected) and a held-out set none of which is on it.
TUNE_WINDS = defaults_lib.TRAIN_WINDS
HELDOUT_WINDS = defaults_lib.TEST_WINDS
LOG_SCALE_LIMIT = 7.0  # weights stay within e^-7 .. e^7 of the paper's (a searched R to 1/300)


@struct.dataclass
class LoopParams:
    """What is learned (all traced)."""

    log_q: jax.Array  # (10,) log scale on the paper's Q (stage and terminal)
    log_r: jax.Array  # (4,) log scale on the paper's R
    gain: jax.Array  # (3,) Λ
    log_window: jax.Array  # (N_T,) log-weights of the estimator's window average
    # the estimator's horizon and adaptation parameters (None where it has none)
    horizon_gain: jax.Array | None = None  # (3,) β
    adapt: disturbance_lib.Adaptation | None = None
    # physics-dob's filter noises (``aero_filter.FilterSettings``; None for the others)
    physics: Any = None


def hand_set(est: disturbance_lib.Estimator) -> LoopParams:
    """The hand-set controller: paper weights, the estimator's Λ, its window weights (a
    plain mean when it has none), β and adaptation."""
    log_window = jnp.zeros(est.n_t) if est.log_weights is None else est.log_weights
    return LoopParams(
        log_q=jnp.zeros(10),
        log_r=jnp.zeros(4),
        gain=jnp.asarray(est.gain, jnp.float32),
        log_window=jnp.asarray(log_window, jnp.float32),
        horizon_gain=est.horizon_gain,
        adapt=est.adapt,
        physics=None if est.physics is None else est.physics.settings,
    )


def with_weights(params: LoopParams, q_scale, r_scale) -> LoopParams:
    """``params`` flying the weights ``q_scale`` ``(10,)`` and ``r_scale`` ``(4,)`` on the
    paper's (as ``describe`` writes them)."""
    return params.replace(
        log_q=jnp.log(jnp.asarray(q_scale, jnp.float32)),
        log_r=jnp.log(jnp.asarray(r_scale, jnp.float32)),
    )


def apply(params: LoopParams, mpc: mpc_lib.MPC, est: disturbance_lib.Estimator):
    """The ``(mpc, estimator)`` that ``params`` describe."""
    log_q = jnp.clip(params.log_q, -LOG_SCALE_LIMIT, LOG_SCALE_LIMIT)
    log_r = jnp.clip(params.log_r, -LOG_SCALE_LIMIT, LOG_SCALE_LIMIT)
    weights = mpc_lib.Weights.scaled(jnp.exp(log_q), jnp.exp(log_r))
    est = est.replace(
        gain=params.gain,
        log_weights=params.log_window,
        horizon_gain=params.horizon_gain,
        adapt=params.adapt,
    )
    if params.physics is not None:
        est = est.replace(physics=est.physics.replace(settings=params.physics))
    return mpc.replace(weights=weights), est


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Static settings of ``tune``."""

    steps: int = 40  # gradient steps
    batch: int = 8  # episodes per step
    window_seconds: float = 3.0  # truncated horizon of each loss episode
    burn_in_seconds: float = 0.5  # flown, not scored
    learning_rate: float = 0.05
    clip: float = 1.0  # global norm of each gradient
    decay: float = 1e-3  # pull towards the defaults, per squared log-scale
    learn_weights: bool = True
    learn_gain: bool = True
    learn_window: bool = False
    # β, the adaptation's parameters and physics-dob's filter noises, where the estimator
    # has them
    learn_adapt: bool = False
    trajectories: tuple[str, ...] = trajectories.TRAINING
    winds: tuple[tuple[float, float], ...] = TUNE_WINDS
    seed: int = 0
    reference: str = defaults_lib.DEFAULT_REFERENCE  # the MPC's reference ("aware", "paper")
    # Sensing profile of the loss episodes (piwan_jax.sim.sensing); each window draws its own
    # noise seed from ``seed``.
    sensing: str = defaults_lib.DEFAULT_SENSING
    sensing_set: str = ""
    # the MPC predicts through the actuators (``dynamics.ActuatedDynamics``) in the loss
    # episodes: the weights are tuned for the model they fly with
    actuator_model: bool = False

    def __post_init__(self):
        if self.steps < 0 or self.batch < 1:
            raise ValueError(f"steps must be >= 0 and batch >= 1, got {self.steps}, {self.batch}")
        if not 0 <= self.burn_in_seconds < self.window_seconds:
            raise ValueError("burn_in_seconds must be in [0, window_seconds)")
        if not self.learning_rate > 0 or not self.clip > 0 or not self.decay >= 0:
            raise ValueError("learning_rate and clip must be > 0, decay >= 0")
        if not (self.learn_weights or self.learn_gain or self.learn_window or self.learn_adapt):
            raise ValueError(
                "nothing to learn: set learn_weights, learn_gain, learn_window or learn_adapt"
            )
        for name in self.trajectories:
            trajectories.get(name)
        mpc_controller_lib.check_reference(self.reference)
        self.profile()

    def profile(self):
        return sensing_lib.resolve(self.sensing, self.sensing_set)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class _Step:
    """The part of ``TuneConfig`` the compiled update depends on (so that changing the
    number of steps, the seed or the trajectory list reuses the graph)."""

    learning_rate: float
    clip: float
    decay: float
    learn_weights: bool
    learn_gain: bool
    learn_window: bool
    reference: str
    sensing: Any  # a sensing.Sensing (hashable)
    learn_adapt: bool = False
    name: str = "nom"  # the controller tuned (the oracle's prediction model differs)
    actuator_model: bool = False

    @classmethod
    def of(cls, cfg: TuneConfig, name: str = "nom") -> _Step:
        return cls(
            cfg.learning_rate,
            cfg.clip,
            cfg.decay,
            cfg.learn_weights,
            cfg.learn_gain,
            cfg.learn_window,
            cfg.reference,
            cfg.profile(),
            cfg.learn_adapt,
            name,
            cfg.actuator_model,
        )


def _mask(params: LoopParams, cfg) -> LoopParams:
    """1 where a field is learned, 0 where it is held at its default."""
    on = lambda flag, a: jnp.full_like(a, 1.0 if flag else 0.0)  # noqa: E731
    return LoopParams(
        log_q=on(cfg.learn_weights, params.log_q),
        log_r=on(cfg.learn_weights, params.log_r),
        gain=on(cfg.learn_gain, params.gain),
        log_window=on(cfg.learn_window, params.log_window),
        horizon_gain=jax.tree.map(lambda a: on(cfg.learn_adapt, a), params.horizon_gain),
        adapt=jax.tree.map(lambda a: on(cfg.learn_adapt, a), params.adapt),
        physics=jax.tree.map(lambda a: on(cfg.learn_adapt, a), params.physics),
    )


def controller(
    params,
    plant,
    mpc,
    est,
    reference: str = defaults_lib.DEFAULT_REFERENCE,
    name: str = "nom",
    actuator_model: bool = False,
) -> mpc_controller_lib.MPCController:
    """The MPC controller ``name`` (its prediction model: the oracle's holds the plant's law;
    through the actuators with ``actuator_model``) that ``params`` describe, for
    ``episode.episode``; built by the one constructor."""
    m, e = apply(params, mpc, est)
    return mpc_controller_lib.assemble(
        m, e, registry.term_of(name), plant, reference=reference, actuator_model=actuator_model
    )


def batch_loss(
    params,
    plant,
    mpc,
    est,
    scenarios: scenarios_lib.Scenario,
    *,
    steps,
    burn_in,
    reference: str = defaults_lib.DEFAULT_REFERENCE,
    sensing=None,
    name: str = "nom",
    actuator_model: bool = False,
):
    """Mean squared position error (m^2) over a batch of closed-loop windows (``scenarios``
    with a leading batch axis), the first ``burn_in`` steps of each flown but not scored;
    ``sensing`` a ``sensing.Sensing`` (``None``: ideal), its noise from each scenario's key;
    ``name`` the controller whose prediction model flies (only ``"oracle"`` differs);
    ``actuator_model``: it predicts through the actuators."""
    ctrl = controller(params, plant, mpc, est, reference, name, actuator_model)
    hooks = types.Hooks()
    if sensing is not None:
        ctrl, hooks = sensing_lib.with_sensing(plant, ctrl, sensing)
    result = episode_lib.episode(plant, ctrl, scenarios, steps=steps, hooks=hooks)
    err = result.positions[:, burn_in:] - result.references[:, burn_in:]
    return jnp.mean(jnp.sum(err**2, axis=-1))


def episode_loss(
    params,
    plant,
    mpc,
    est,
    trajectory,
    wind,
    t0,
    *,
    steps: int,
    burn_in: int,
    reference: str = defaults_lib.DEFAULT_REFERENCE,
    sensing=None,
    sensing_seed: int = 0,
    name: str = "nom",
):
    """``batch_loss`` of one window of ``trajectory`` in ``wind`` started at ``t0``."""
    sc = scenarios_lib.scenario(trajectory, wind, t0=t0, seed=sensing_seed)
    batch = jax.tree.map(lambda a: a[None], sc)
    return batch_loss(
        params, plant, mpc, est, batch, steps=steps, burn_in=burn_in, reference=reference,
        sensing=sensing, name=name,
    )  # fmt: skip


def _regularised(params, defaults_, cfg, *args, **kw):
    loss = batch_loss(params, *args, **kw)
    drift = jax.tree.map(lambda a, b: jnp.sum((a - b) ** 2), params, defaults_)
    return loss + cfg.decay * sum(jax.tree.leaves(drift)), loss


def _optimizer(cfg):
    return optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adam(cfg.learning_rate))


@functools.partial(jax.jit, static_argnames=("cfg", "steps", "burn_in"))
def _update(params, opt_state, start, plant, mpc, est, batch, *, cfg, steps, burn_in):
    """One clipped Adam step (``cfg`` a ``_Step``); fields not learned keep zero gradient,
    non-finite entries of a gradient are dropped rather than poisoning the optimiser."""
    (_, loss), grads = jax.value_and_grad(_regularised, has_aux=True)(
        params, start, cfg, plant, mpc, est, batch, steps=steps, burn_in=burn_in,
        reference=cfg.reference, sensing=None if cfg.sensing.is_ideal else cfg.sensing,
        name=cfg.name, actuator_model=cfg.actuator_model,
    )  # fmt: skip
    mask = _mask(start, cfg)
    grads = jax.tree.map(lambda g, m: jnp.where(jnp.isfinite(g), g, 0.0) * m, grads, mask)
    updates, opt_state = _optimizer(cfg).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, optax.tree.norm(grads)


def _draw_batch(rng: np.random.Generator, cfg: TuneConfig, duration: float):
    """A batch of loss windows: training trajectories and winds, random start times."""
    names = rng.choice(len(cfg.trajectories), cfg.batch)
    winds = rng.choice(len(cfg.winds), cfg.batch)
    t0 = rng.uniform(0.0, duration - cfg.window_seconds, cfg.batch)
    seeds = rng.integers(0, 2**31 - 1, cfg.batch)
    return scenarios_lib.stack_scenarios(
        scenarios_lib.scenario(cfg.trajectories[i], cfg.winds[j], t0=float(t), seed=int(s))
        for i, j, t, s in zip(names, winds, t0, seeds, strict=True)
    )


def tune(
    controller: str = "pi-wan",
    cfg: TuneConfig | None = None,
    *,
    plant: plant_lib.Plant | None = None,
    mpc: mpc_lib.MPC | None = None,
    estimator: disturbance_lib.Estimator | None = None,
    progress: bool = True,
    log=None,
    start: LoopParams | None = None,
):
    """Gradient descent (Adam, clipped) on the closed-loop tracking error of ``controller``
    over windows of the training trajectories in the training winds, from ``start`` (the
    hand-set loop by default; e.g. ``with_weights(hand_set(est), q, r)`` at a searched grid
    point, ``learn.weight_search``), with a small pull back towards it.

    Returns ``(params, history)``: the learned ``LoopParams`` and one dict per step with the
    batch loss (m^2) and the gradient norm. The batches are drawn on the host from ``seed``
    (a fixed sequence, so the same seed gives the same result)."""
    cfg = TuneConfig() if cfg is None else cfg
    plant = plant or plant_lib.make("jax")
    mpc = mpc_controller_lib.default_mpc(plant) if mpc is None else mpc
    if estimator is None:  # the estimator ``track`` flies under this profile and plant
        est = controllers.make_estimator(
            controller, profile=cfg.profile().profile, **layout.plant_keys(plant.params)
        )
    else:
        est = estimator
    dt = plant.params.control_dt
    steps = int(round(cfg.window_seconds / dt))
    burn_in = int(round(cfg.burn_in_seconds / dt))
    start = hand_set(est) if start is None else start
    rng = np.random.default_rng(cfg.seed)
    duration = min(trajectories.get(n).duration for n in cfg.trajectories)
    step_cfg = _Step.of(cfg, controller)
    params, opt_state = start, _optimizer(step_cfg).init(start)
    history = []
    bar = io.progress_bar(cfg.steps, "tune", progress, unit="step")
    # Through a stored graph where enabled (the piwan command, the suite): a rerun reads the
    # traced gradient step back instead of tracing it again (~20 s of Python on 2 cores).
    update = functools.partial(_update, cfg=step_cfg, steps=steps, burn_in=burn_in)
    static = (step_cfg, steps, burn_in)
    for k in range(cfg.steps):
        batch = _draw_batch(rng, cfg, duration)
        args = (params, opt_state, start, plant, mpc, est, batch)
        params, opt_state, loss, gnorm = graphs.call("tune-update", update, args, static=static)
        row = {"step": k + 1, "loss_m2": float(loss), "grad_norm": float(gnorm)}
        history.append(row)
        if log is not None:
            log(row)
        bar.update(1)
    bar.close()
    return params, history


def flown_rmse(
    controller: str,
    params: LoopParams | None,
    cells,
    *,
    plant=None,
    mpc=None,
    estimator=None,
    seconds=None,
    reference: str = defaults_lib.DEFAULT_REFERENCE,
    sensing=defaults_lib.DEFAULT_SENSING,
    sensing_seeds=None,
    actuator_model: bool = False,
) -> np.ndarray:
    """Tracking RMSE (m) of full episodes, one per ``(trajectory name, (vx, vy))`` of
    ``cells``, flown with ``params`` (``None``: the hand-set defaults), in one batch
    (``actuator_model``: the MPC predicts through the actuators)."""
    plant = plant or plant_lib.make("jax")
    mpc = mpc_controller_lib.default_mpc(plant) if mpc is None else mpc
    if estimator is None:  # the estimator ``track`` flies under this profile and plant
        profile = sensing_lib.resolve(sensing).profile
        est = controllers.make_estimator(
            controller, profile=profile, **layout.plant_keys(plant.params)
        )
    else:
        est = estimator
    # The defaults go through ``apply`` too: the same pytree structure, one compiled graph.
    mpc, est = apply(hand_set(est) if params is None else params, mpc, est)
    result = closed_loop.track_many(
        controller,
        [n for n, _ in cells],
        [w for _, w in cells],
        plant=plant,
        mpc=mpc,
        seconds=seconds,
        estimator=est,
        reference=reference,
        sensing=sensing,
        sensing_seeds=sensing_seeds,
        actuator_model=config.spelled(actuator_model),
    )
    return np.asarray(result.rmse)


def describe(params: LoopParams) -> dict:
    """JSON-ready values of the learned parameters (scales, not logs)."""
    limit = LOG_SCALE_LIMIT
    window = np.exp(np.asarray(params.log_window))
    out = {
        "q_scale": np.exp(np.clip(np.asarray(params.log_q), -limit, limit)).round(4).tolist(),
        "r_scale": np.exp(np.clip(np.asarray(params.log_r), -limit, limit)).round(4).tolist(),
        "gain": np.asarray(params.gain).round(4).tolist(),
        "window_weights": (window / window.sum()).round(4).tolist(),
    }
    if params.horizon_gain is not None:
        out["horizon_gain"] = np.asarray(params.horizon_gain).round(4).tolist()
    if params.adapt is not None:
        out.update({k: round(v, 6) for k, v in params.adapt.describe().items()})
    if params.physics is not None:
        out["filter"] = {k: round(v, 6) for k, v in params.physics.describe().items()}
    return out
