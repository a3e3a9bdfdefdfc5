"""Training: ``make_train(cfg) -> (init, epoch, train)``, with the physics-informed loss.

``L = L_SL + λ L_PI`` (paper eqs. 6-8). ``L_SL`` is the mean squared error of the predicted
``v'`` against the plant's true acceleration on history windows of the dataset; ``L_PI`` the
mean squared error against the nominal model's ``v'`` on *PI samples*: short state-input
sequences rolled out through the nominal model from a random state under random inputs, whose
target is the nominal ``v'`` at the last step. Both are measured in the normalised output
units, so λ weighs comparable terms.

Variants (the paper's four):

=========  =====  ====  =====================================================
variant    model  λ     PI samples
=========  =====  ====  =====================================================
``tcn``    TCN    0     none
``pi-mlp`` MLP    λ     redrawn on device every K steps (as PI-WAN)
``pi-tcn`` TCN    λ     one pool drawn before training (Saviolo et al. 2022)
``pi-wan`` TCN    λ     the pool redrawn on device every K steps, inside the jitted step
=========  =====  ====  =====================================================

Everything runs on device: data windows are gathered from the episode arrays by index, PI
samples are drawn with ``jax.random`` inside the step, an epoch is one ``lax.scan`` of steps
followed by a validation pass that keeps the best parameters. ``train(key, data)`` is pure,
so ``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, data)`` trains several seeds at once
(``data = prepare(cfg, dataset)``). PI samples are rolled out at the dataset's own control
period (``Dataset.control_dt``), so a model trained on 100 Hz logs learns a 100 Hz
``v'``-history relation in both terms of the loss. ``fit`` is the host driver
with checkpoints (orbax), resume and a progress bar. A step whose loss or gradient is not
finite is skipped and counted (``TrainState.skipped``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from piwan_jax.base import defaults, graphs, hosts, pytrees, sharding
from piwan_jax.base import io as io_lib
from piwan_jax.learn import dataset as data_lib
from piwan_jax.model import checkpoint, nominal
from piwan_jax.model import networks as models

VARIANTS = defaults.VARIANTS


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration (hashable; stored in every checkpoint's sidecar)."""

    variant: str = "pi-wan"
    window: int = 20  # T
    channels: int = 32
    epochs: int = 30
    steps_per_epoch: int = 200
    batch_size: int = 256
    learning_rate: float = 3e-3
    final_lr_fraction: float = 0.05  # cosine decay to this fraction of the peak
    warmup_steps: int = 100
    lam: float = 0.1  # λ, weight of L_PI
    pi_batch: int = 128  # PI samples per step
    pi_pool: int = 2048  # PI samples in the pool
    pi_every: int = 50  # K: steps between pool redraws (pi-wan, pi-mlp)
    pi_speed: float = 6.0  # m/s, largest speed of a PI sample's start state
    pi_tilt: float = 0.5  # rad, largest tilt of a PI sample's start attitude
    pi_rate: float = 1.5  # rad/s, largest body rate of a PI sample's inputs
    pi_thrust: tuple[float, float] = (0.6, 1.6)  # thrust range of PI inputs, in g
    val_fraction: float = 0.2
    val_windows: int = 4096  # validation windows (a fixed subsample) per epoch
    max_skipped: int = 100  # stop when more steps than this had a non-finite loss
    split_seed: int = 0

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(
                f"unknown variant {self.variant!r}: choose one of {', '.join(VARIANTS)}"
            )
        for name in ("window", "epochs", "steps_per_epoch", "batch_size", "pi_pool"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.pi_batch > self.pi_pool:
            raise ValueError("pi_batch must not exceed pi_pool")
        if not self.learning_rate > 0 or not self.lam >= 0:
            raise ValueError("learning_rate must be > 0 and lam >= 0")

    @property
    def spec(self) -> models.ModelSpec:
        kind = "mlp" if self.variant == "pi-mlp" else "tcn"
        return models.ModelSpec(kind=kind, window=self.window, channels=self.channels)

    @property
    def uses_pi(self) -> bool:
        return self.variant != "tcn" and self.lam > 0

    @property
    def redraws(self) -> bool:
        return self.variant in ("pi-wan", "pi-mlp")

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@struct.dataclass
class PIPool:
    """Physics-informed samples: nominal-model histories and their nominal ``v'``."""

    windows: jax.Array  # (P, T, 11)
    targets: jax.Array  # (P, 3)


@struct.dataclass
class TrainState:
    """Everything a training run carries from step to step (and checkpoints)."""

    params: dict
    opt_state: optax.OptState
    step: jax.Array  # () int
    key: jax.Array  # (2,) uint32
    pool: PIPool
    pool_draws: jax.Array  # () int, how many times the PI pool was drawn
    best_params: dict
    best_val: jax.Array  # () validation RMSE of best_params, m/s^2
    skipped: jax.Array  # () int, steps skipped for a non-finite loss or gradient


@struct.dataclass
class Metrics:
    """Per-epoch metrics (namespaced in logs as train/..., eval/...)."""

    loss: jax.Array  # () mean total loss over the epoch
    loss_sl: jax.Array  # ()
    loss_pi: jax.Array  # ()
    val_rmse: jax.Array  # () m/s^2, v' RMSE on validation windows
    skipped: jax.Array  # ()


def draw_pi_samples(key, n: int, cfg: TrainConfig, dt: float = defaults.CONTROL_DT) -> PIPool:
    """``n`` PI samples: a random start state (tilt up to ``pi_tilt``, speed up to
    ``pi_speed``, any yaw), random inputs each step (thrust within ``pi_thrust`` g, rates
    within ``±pi_rate``), rolled out ``T`` steps of ``dt`` through the nominal RK4 model."""
    t = cfg.window
    k_axis, k_tilt, k_yaw, k_vel, k_thrust, k_rate = jax.random.split(key, 6)
    axis_angle = jax.random.uniform(k_axis, (n,), maxval=2 * jnp.pi)
    tilt = cfg.pi_tilt * jnp.sqrt(jax.random.uniform(k_tilt, (n,)))
    yaw = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
    q_tilt = jnp.stack(
        [
            jnp.cos(tilt / 2),
            jnp.sin(tilt / 2) * jnp.cos(axis_angle),
            jnp.sin(tilt / 2) * jnp.sin(axis_angle),
            jnp.zeros(n),
        ],
        axis=-1,
    )
    q_yaw = jnp.stack([jnp.cos(yaw / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(yaw / 2)], axis=-1)
    q = jax.vmap(nominal.quat_mul)(q_yaw, q_tilt)
    direction = jax.random.normal(k_vel, (n, 3))
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    speed = cfg.pi_speed * jax.random.uniform(jax.random.fold_in(k_vel, 1), (n, 1))
    x0 = jnp.concatenate([jnp.zeros((n, 3)), q, direction * speed], axis=-1)
    g = nominal.GRAVITY
    thrust = jax.random.uniform(
        k_thrust, (n, t, 1), minval=cfg.pi_thrust[0] * g, maxval=cfg.pi_thrust[1] * g
    )
    rates = jax.random.uniform(k_rate, (n, t, 3), minval=-cfg.pi_rate, maxval=cfg.pi_rate)
    u = jnp.concatenate([thrust, rates], axis=-1)

    def roll(x0, us):
        def body(x, u):
            return nominal.step(x, u, dt), x

        _, xs = jax.lax.scan(body, x0, us)
        return xs

    xs = jax.vmap(roll)(x0, u)  # (n, T, 10), the state at the start of each step
    windows = models.features(xs, u)
    targets = jax.vmap(nominal.accel)(xs[:, -1], u[:, -1])
    return PIPool(windows=windows, targets=targets)


def pi_loss(pred_normalized: jax.Array, targets: jax.Array, norm: models.Normalizer):
    """``L_PI`` ``()``: squared error of the model's normalised outputs ``(P, 3)`` against the
    nominal ``v'`` targets ``(P, 3)``, in units of the targets' own spread. PI samples reach
    accelerations far outside the flight data; measured in the data's units they would swamp
    ``L_SL`` whatever λ is. Zero exactly when the model outputs the nominal ``v'``."""
    scale = jax.lax.stop_gradient(jnp.maximum(targets.std(0), 1e-3)) / norm.y_std
    target = (targets - norm.y_mean[None]) / norm.y_std[None]
    return jnp.mean(((pred_normalized - target) / scale[None]) ** 2)


def schedule(learning_rate: float, warmup_steps: int, total_steps: int, final_fraction: float):
    """The learning rate of every training here: a linear warm-up over ``warmup_steps`` (at
    most a tenth of the run), then a cosine decay to ``final_fraction`` of the peak."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=learning_rate,
        warmup_steps=min(warmup_steps, max(1, total_steps // 10)),
        decay_steps=max(total_steps, 2),
        end_value=learning_rate * final_fraction,
    )


def keep_best(params, val: jax.Array, best_params, best_val: jax.Array):
    """``(best_params, best_val)`` after an epoch that validated at ``val``: the epoch's
    parameters where they did better (a non-finite ``val`` never does)."""
    better = val < best_val
    best = jax.tree.map(lambda a, b: jnp.where(better, a, b), params, best_params)
    return best, jnp.where(better, val, best_val)


@struct.dataclass
class TrainData:
    """Device arrays a run reads (arguments, not constants baked into the graph)."""

    feats: jax.Array  # (E, N, 11) training episodes
    accel: jax.Array  # (E, N, 3)
    val_windows: jax.Array  # (V, T, 11)
    val_labels: jax.Array  # (V, 3)
    norm: models.Normalizer


def prepare(cfg: TrainConfig, dataset: data_lib.Dataset) -> TrainData:
    """Split by episode, fit the normaliser on the training windows, subsample validation."""
    train_set, val_set = data_lib.split(dataset, cfg.val_fraction, cfg.split_seed)
    if train_set.steps < cfg.window:
        raise ValueError(f"episodes of {train_set.steps} steps are shorter than T={cfg.window}")
    wins, labels, _, _ = data_lib.all_windows(train_set, cfg.window, truth=False)
    norm = models.Normalizer.fit(wins, labels)
    if val_set is None:  # a single episode: validate on the training windows
        val_wins, val_labels = wins, labels
    else:
        val_wins, val_labels, _, _ = data_lib.all_windows(val_set, cfg.window, truth=False)
    if val_wins.shape[0] > cfg.val_windows:
        idx = np.random.default_rng(cfg.split_seed).choice(
            val_wins.shape[0], cfg.val_windows, replace=False
        )
        idx = jnp.asarray(np.sort(idx))
        val_wins, val_labels = val_wins[idx], val_labels[idx]
    return TrainData(
        feats=train_set.features(),
        accel=train_set.accel,
        val_windows=val_wins,
        val_labels=val_labels,
        norm=norm,
    )


def _losses(cfg: TrainConfig, params, windows, labels, pi: PIPool, norm):
    """``(L_SL + λ L_PI, (L_SL, L_PI))`` on a batch of windows and of PI samples."""
    spec = cfg.spec
    pred = jax.vmap(lambda w: models.predict_normalized(spec, params, norm, w))(windows)
    target = (labels - norm.y_mean[None]) / norm.y_std[None]
    loss_sl = jnp.mean((pred - target) ** 2)
    if not cfg.uses_pi:
        return loss_sl, (loss_sl, jnp.zeros(()))
    pred_pi = jax.vmap(lambda w: models.predict_normalized(spec, params, norm, w))(pi.windows)
    loss_pi = pi_loss(pred_pi, pi.targets, norm)
    return loss_sl + cfg.lam * loss_pi, (loss_sl, loss_pi)


def _pool(cfg: TrainConfig, state: TrainState, key, dt: float):
    """``(pool, draws)``: the PI samples of this step. PI-WAN redraws a fresh pool every
    ``pi_every`` steps, here on device; the other variants keep the one drawn at ``init``."""
    if not (cfg.uses_pi and cfg.redraws):
        return state.pool, state.pool_draws
    redraw = (state.step % cfg.pi_every == 0) & (state.step > 0)
    pool = jax.lax.cond(
        redraw, lambda: draw_pi_samples(key, cfg.pi_pool, cfg, dt), lambda: state.pool
    )
    return pool, state.pool_draws + redraw.astype(jnp.int32)


def _batch(cfg: TrainConfig, data: TrainData, pool: PIPool, keys, mesh):
    """``(windows, labels, PI samples)`` of one step, each split over ``mesh``."""
    k_ep, k_st, k_pi = keys
    e, n = data.feats.shape[0], data.feats.shape[1]
    ep = jax.random.randint(k_ep, (cfg.batch_size,), 0, e)
    st = jax.random.randint(k_st, (cfg.batch_size,), cfg.window - 1, n)
    windows = jax.vmap(lambda a, b: data_lib.window_at(data.feats, a, b, cfg.window))(ep, st)
    windows = sharding.constrain_leading(windows, mesh)
    labels = sharding.constrain_leading(data.accel[ep, st], mesh)
    pick = jax.random.randint(k_pi, (cfg.pi_batch,), 0, cfg.pi_pool)
    pi = PIPool(
        windows=sharding.constrain_leading(pool.windows[pick], mesh),
        targets=sharding.constrain_leading(pool.targets[pick], mesh),
    )
    return windows, labels, pi


def _finite_update(optimizer, state: TrainState, grads, loss):
    """``(params, opt_state, finite)``: the optimiser's step, or the state unchanged where the
    loss or a gradient is not finite (the step is then counted as skipped)."""
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
    )
    grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    params = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new_params, state.params)
    opt_state = jax.tree.map(lambda a, b: jnp.where(finite, a, b), opt_state, state.opt_state)
    return params, opt_state, finite


def _validate(spec, params, data: TrainData) -> jax.Array:
    """The validation RMSE (m/s^2) of ``v'`` over the held-out windows."""
    pred = jax.vmap(lambda w: models.predict(spec, params, data.norm, w))(data.val_windows)
    return jnp.sqrt(jnp.mean(jnp.sum((pred - data.val_labels) ** 2, axis=-1)))


def make_train(cfg: TrainConfig, mesh=None, *, dt: float = defaults.CONTROL_DT):
    """``(init, epoch, train)``: ``init(key, data) -> TrainState``, ``epoch(state, data) ->
    (state, Metrics)`` (one ``lax.scan`` over ``steps_per_epoch`` steps, then validation),
    and ``train(key, data) -> (state, Metrics of every epoch)``, pure end to end. ``dt`` is
    the period of the data's rows, at which the PI samples are rolled out.

    With a ``mesh`` (``piwan_jax.base.sharding.batch_mesh``) each step's batch of windows and PI
    samples is split across its devices: data-parallel training, the gradient of the mean
    loss averaged across devices by XLA."""
    spec = cfg.spec
    optimizer = optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.adam(
            schedule(cfg.learning_rate, cfg.warmup_steps, cfg.total_steps, cfg.final_lr_fraction)
        ),
    )

    def init(key, data: TrainData) -> TrainState:
        k_params, k_pool, k_run = jax.random.split(key, 3)
        params = models.init(spec, k_params)
        pool = draw_pi_samples(k_pool, cfg.pi_pool, cfg, dt)
        return TrainState(
            params=params,
            opt_state=optimizer.init(params),
            step=jnp.zeros((), jnp.int32),
            key=k_run,
            pool=pool,
            pool_draws=jnp.ones((), jnp.int32),
            best_params=params,
            best_val=jnp.asarray(jnp.inf, jnp.float32),
            skipped=jnp.zeros((), jnp.int32),
        )

    def train_step(state: TrainState, data: TrainData):
        key, k_ep, k_st, k_pi, k_draw = jax.random.split(state.key, 5)
        pool, draws = _pool(cfg, state, k_draw, dt)
        windows, labels, pi = _batch(cfg, data, pool, (k_ep, k_st, k_pi), mesh)
        (loss, (loss_sl, loss_pi)), grads = jax.value_and_grad(_losses, argnums=1, has_aux=True)(
            cfg, state.params, windows, labels, pi, data.norm
        )
        params, opt_state, finite = _finite_update(optimizer, state, grads, loss)
        state = state.replace(
            params=params,
            opt_state=opt_state,
            step=state.step + 1,
            key=key,
            pool=pool,
            pool_draws=draws,
            skipped=state.skipped + (~finite).astype(jnp.int32),
        )
        zero = jnp.zeros(())
        return state, (
            jnp.where(finite, loss, zero),
            jnp.where(finite, loss_sl, zero),
            jnp.where(finite, loss_pi, zero),
        )

    def epoch(state: TrainState, data: TrainData):
        state, (loss, loss_sl, loss_pi) = jax.lax.scan(
            lambda s, _: train_step(s, data), state, None, length=cfg.steps_per_epoch
        )
        val = _validate(spec, state.params, data)
        best_params, best_val = keep_best(state.params, val, state.best_params, state.best_val)
        state = state.replace(best_params=best_params, best_val=best_val)
        metrics = Metrics(
            loss=loss.mean(),
            loss_sl=loss_sl.mean(),
            loss_pi=loss_pi.mean(),
            val_rmse=val,
            skipped=state.skipped,
        )
        return state, metrics

    def train(key, data: TrainData):
        state = init(key, data)
        return jax.lax.scan(lambda s, _: epoch(s, data), state, None, length=cfg.epochs)

    return init, epoch, train


# --- the host driver: seeds in parallel, checkpoints, resume ---------------------------------


def _manager(directory: Path):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager(directory.resolve(), options=options)


def _resume(workdir, state: TrainState):
    """``(manager, state, history, first epoch)``: the checkpoints of ``workdir`` (``None``:
    none kept) and the latest epoch saved there, or ``state`` from epoch 0."""
    if workdir is None:
        return None, state, [], 0
    import orbax.checkpoint as ocp

    workdir = Path(workdir)
    manager = _manager(workdir / "state")
    # Every process must resume from the same epoch (or all collectives would diverge):
    # process 0's reading of the directory decides.
    latest = hosts.from_main(manager.latest_step())
    if latest is None:
        return manager, state, [], 0
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    state = manager.restore(latest, args=ocp.args.StandardRestore(abstract))
    log_path = workdir / "history.json"
    history = json.loads(log_path.read_text())[:latest] if log_path.is_file() else []
    return manager, state, history, latest


def _epoch_row(cfg: TrainConfig, e: int, metrics: Metrics) -> dict:
    """The history row of epoch ``e`` (0-based), each value a list over seeds."""
    return {
        "epoch": e + 1,
        "train/loss": np.asarray(metrics.loss).tolist(),
        "train/loss_sl": np.asarray(metrics.loss_sl).tolist(),
        "train/loss_pi": np.asarray(metrics.loss_pi).tolist(),
        "eval/val_rmse": np.asarray(metrics.val_rmse).tolist(),
        "train/skipped": np.asarray(metrics.skipped).tolist(),
    }


def _check_skipped(cfg: TrainConfig, row: dict) -> None:
    """A ``FloatingPointError`` once more steps were skipped than ``cfg.max_skipped``."""
    if int(np.max(row["train/skipped"])) > cfg.max_skipped:
        raise FloatingPointError(
            f"training {cfg.variant} skipped {max(row['train/skipped'])} steps with a "
            f"non-finite loss or gradient (limit {cfg.max_skipped}): lower the learning "
            "rate or check the dataset for NaN"
        )


def fit(
    cfg: TrainConfig,
    dataset: data_lib.Dataset,
    *,
    seeds=(0,),
    workdir=None,
    progress: bool = True,
    log=None,
    devices=None,
):
    """Train ``cfg`` on ``dataset`` for every seed at once (``vmap`` over keys).

    On several devices (``devices``, default all) each step's batch is split across them
    (``make_train``'s mesh); on one device the graph is the single-device one.

    With ``workdir`` the state is checkpointed (orbax) after every epoch and a rerun resumes
    from the latest epoch, ending bit-identical to an uninterrupted run. Returns
    ``(state, history, norm)``: the final ``TrainState`` with a leading seed axis, the
    per-epoch metrics as a list of dicts (each value a list over seeds), and the normaliser
    fitted on the training windows.
    """
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("seeds must name at least one seed")
    data = prepare(cfg, dataset)
    mesh = sharding.batch_mesh(devices)
    init, epoch, _ = make_train(cfg, mesh if mesh.size > 1 else None, dt=float(dataset.control_dt))
    # Raw uint32 keys (not typed keys): the state stays a pytree of plain arrays for orbax.
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    # one seed trains unmapped: the batching interpreter would trace the epoch's scan twice
    init_v = jax.jit(pytrees.map_batch(init, in_axes=(0, None)))
    epoch_v = jax.jit(pytrees.map_batch(epoch, in_axes=(0, None)))
    # On one device through stored graphs where enabled (the piwan command, the suite): a
    # rerun reads the traced epoch back instead of tracing it again (seconds of Python).
    static = (cfg, float(dataset.control_dt))

    def stored(name, fn, *args):
        return fn(*args) if mesh.size > 1 else graphs.call(name, fn, args, static=static)

    state = stored("train-init", init_v, keys, data)
    manager, state, history, start_epoch = _resume(workdir, state)
    bar = io_lib.progress_bar(cfg.epochs, f"train {cfg.variant}", progress, unit="epoch")
    bar.update(start_epoch)
    for e in range(start_epoch, cfg.epochs):
        state, metrics = stored("train-epoch", epoch_v, state, data)
        row = _epoch_row(cfg, e, metrics)
        history.append(row)
        if log is not None:
            log(row)
        _check_skipped(cfg, row)
        if manager is not None:
            import orbax.checkpoint as ocp

            manager.save(e + 1, args=ocp.args.StandardSave(state))
            manager.wait_until_finished()
            io_lib.write_text(Path(workdir) / "history.json", json.dumps(history))
            hosts.barrier(f"piwan_jax.train.fit:epoch:{e + 1}")  # every process sees both
        bar.update(1)
    bar.close()
    if manager is not None:
        manager.close()
    return state, history, data.norm


def save_model(directory, cfg: TrainConfig, params, norm, meta: dict):
    """Write a trained variant (see ``piwan_jax.model.checkpoint.save_model``)."""
    sidecar = dict(meta, config=cfg.to_dict(), variant=cfg.variant)
    return checkpoint.save_model(directory, cfg.spec, params, norm, sidecar)
