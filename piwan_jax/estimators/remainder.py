"""``pi-wan-physics``'s learned remainder: what ``physics-dob``'s drag law leaves, learned as
a function of the state, so that the MPC evaluates it at every state it predicts.

The prior is ``physics-dob``'s: the ``basic`` law at identified coefficients (held fixed
here). On each training row the remainder has two parts:

* the **acceleration** the law leaves: the acceleration residual (``accel`` minus the nominal
  model's mean ``v'`` over the step, as ``piwan_jax.estimators.identify`` fits) minus the law
  at the row's state, input and its episode's constant wind (fitted at the fixed coefficients:
  the wind a log was flown in is not known), in the body frame;
* the **rate offset**: the mean body rate over the step (from the attitudes at its two
  ends) minus the one the actuator model (``dynamics.ActuatedDynamics``: the rotors' lag behind
  the rate loop, which is physics) gives for the recorded commands. No drag law carries it:
  it is what the aerodynamic moments (the rotors' drag at the hub height, translational
  lift per rotor, under ``full``) leave against the vehicle's rate loop, and every other
  prediction model here, the oracle's too, lacks it.

A small MLP ``g`` maps the body-frame airspeed at the wind (3 features; the airspeed is taken
at the filter's wind, as the law's is, so ``aero_filter``'s Jacobians see the remainder too)
to both. The MPC (``mpc_controller.PhysicsDynamics``) adds the acceleration to the law and
the rate offset to the rates it integrates, at every RK4 stage of every predicted state.
``RemainderConfig.inputs`` adds the rotor-speed ratio and the commanded rates as features;
measured on the training cells, the MPC then optimises through a learned input sensitivity
that is the actuators' lag, not aerodynamics, and tracks worse (docs/results.md).

Trained with the physics-informed loss of ``piwan_jax.learn.train`` transposed to the remainder:
``L = L_SL + λ L_PI``, ``L_SL`` the mean squared error against the remainder on training
rows, ``L_PI`` the mean square of ``g`` itself on *PI samples* drawn uniformly in the
training envelope (the features' box on the training rows), redrawn on device every K
steps inside the jitted step: where the data says nothing, the physics prior stands.

**The bound** (``RemainderConfig.bound``): ``"clip"`` clips the features to the training
envelope and each output to the largest ``|g|`` the trained model gives on the training
rows, so at any state the learned term is no larger than it ever was on the training data
(and constant in the direction that leaves the envelope); ``"none"`` leaves the network as
trained (for measuring what the bound is worth).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from piwan_jax.base import io as io_lib
from piwan_jax.estimators import aero_filter, identify
from piwan_jax.model import dynamics, nominal
from piwan_jax.model.vehicle import QuadParams

FORMAT = 1
FILE = "remainder.json"
FEATURES = ("air_x", "air_y", "air_z", "speed_ratio", "rate_x", "rate_y", "rate_z")
AIRSPEED = 3  # the first three: what the model reads unless ``RemainderConfig.inputs``
BOUNDS = ("clip", "none")


@dataclasses.dataclass(frozen=True)
class RemainderConfig:
    """Static training configuration (stored in the model's file)."""

    hidden: tuple[int, ...] = (32, 32)
    # read the rotor-speed ratio and the commanded rates too (7 features, not 3): the MPC
    # then optimises through the learned input sensitivity (measured: docs/results.md)
    inputs: bool = False
    # learn the body-rate offset too: the measured rate (from consecutive attitudes) minus
    # the rate the actuator model (``dynamics.ActuatedDynamics``: the rotors' lag and the rate
    # loop, the vehicle's nominal gains) applies for the commands: what the aerodynamic
    # moments leave against the rate loop, with the lag, which is physics, taken out
    rates: bool = True
    epochs: int = 30
    steps_per_epoch: int = 200
    batch_size: int = 512
    learning_rate: float = 3e-3
    final_lr_fraction: float = 0.05  # cosine decay to this fraction of the peak
    warmup_steps: int = 100
    lam: float = 0.1  # λ, weight of L_PI
    pi_batch: int = 256  # PI samples per step
    pi_pool: int = 4096  # PI samples in the pool
    pi_every: int = 50  # K: steps between pool redraws
    bound: str = "clip"
    val_fraction: float = 0.2  # of the episodes
    split_seed: int = 0
    seed: int = 0
    wind_steps: int = 10  # Gauss-Newton steps on each episode's wind

    def __post_init__(self):
        if self.bound not in BOUNDS:
            raise ValueError(f"bound must be one of {', '.join(BOUNDS)}, got {self.bound!r}")
        ints = ("epochs", "steps_per_epoch", "batch_size", "pi_batch", "pi_pool", "pi_every")
        bad = [k for k in ints if int(getattr(self, k)) != getattr(self, k) or getattr(self, k) < 1]
        if bad or not self.hidden or any(int(w) != w or w < 1 for w in self.hidden):
            raise ValueError(f"{bad or 'hidden'} must be positive integers")
        if not (self.learning_rate > 0 and self.lam >= 0 and 0 < self.val_fraction < 1):
            raise ValueError("learning_rate > 0, lam >= 0 and val_fraction in (0, 1) are needed")

    def describe(self) -> dict:
        out = dataclasses.asdict(self)
        out["hidden"] = list(self.hidden)
        return out


class _Net(nn.Module):
    """Normalised features ``(F,)`` -> the normalised body-frame remainder ``(O,)`` (the
    acceleration, then the rate offset where it is learned); tanh, so that the filter's and
    the MPC's Jacobians of it are smooth."""

    hidden: tuple[int, ...]
    outputs: int = 3

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        for width in self.hidden:
            z = jnp.tanh(nn.Dense(width)(z))
        return nn.Dense(self.outputs)(z)


def features(x: jax.Array, u: jax.Array, wind: jax.Array, inputs: bool = False) -> jax.Array:
    """``(3,)``: the body-frame airspeed at ``wind``; ``inputs``: ``(7,)``, the rotor-speed
    ratio and the commanded rates after it."""
    v_air = nominal.rotate_inv(x[nominal.QUAT], x[nominal.VEL] - wind)
    if not inputs:
        return v_air
    return jnp.concatenate([v_air, aero_filter.speed_ratio(u)[None], u[1:4]])


@struct.dataclass
class Remainder:
    """A trained remainder: its parameters, normalisation, envelope and bound."""

    params: Any  # the MLP's parameters
    feature_mean: jax.Array  # (F,) F = 3 features, 7 with ``inputs``
    feature_std: jax.Array  # (F,)
    lo: jax.Array  # (F,) the training envelope: the features' least ...
    hi: jax.Array  # (F,) ... and largest values on the training rows
    # (O,) m/s^2 (and rad/s): the body-frame remainder's spread on the training rows;
    # O = 3 outputs, 6 with the rate offset
    out_std: jax.Array
    limit: jax.Array  # (O,) the largest |g| per output on the training rows
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(32, 32))
    bound: str = struct.field(pytree_node=False, default="clip")
    inputs: bool = struct.field(pytree_node=False, default=False)

    @property
    def rates(self) -> bool:
        """True when the model learned the body-rate offset too."""
        return self.out_std.shape[0] == 6

    def body(self, f: jax.Array) -> jax.Array:
        """``(O,)``: the body-frame remainder at features ``f (F,)`` (bounded): the
        acceleration (m/s^2), then the rate offset (rad/s) where it is learned."""
        dtype = f.dtype
        cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
        if self.bound == "clip":
            f = jnp.clip(f, cast(self.lo), cast(self.hi))
        z = (f - cast(self.feature_mean)) / cast(self.feature_std)
        params = jax.tree.map(cast, self.params)
        y = _Net(self.hidden, self.out_std.shape[0]).apply(params, z) * cast(self.out_std)
        if self.bound == "clip":
            y = jnp.clip(y, -cast(self.limit), cast(self.limit))
        return y

    def accel(self, x: jax.Array, u: jax.Array, wind: jax.Array) -> jax.Array:
        """``(3,)`` m/s^2, world frame: the remainder at state ``x``, input ``u`` in
        ``wind`` (what ``aero_filter.accel`` and the MPC add to the drag law)."""
        y = self.body(features(x, u, wind, self.inputs))
        return nominal.rotate(x[nominal.QUAT], y[:3])

    def evaluate(self, x: jax.Array, u: jax.Array, wind: jax.Array):
        """``(acceleration (3,) world frame, rate offset (3,) body frame)`` from one
        evaluation of the network (the rate offset zeros where it is not learned)."""
        y = self.body(features(x, u, wind, self.inputs))
        rate = y[3:] if self.rates else jnp.zeros(3, x.dtype)
        return nominal.rotate(x[nominal.QUAT], y[:3]), rate


@struct.dataclass
class _Carry:
    """The training loop's carry (one epoch is a ``lax.scan`` of steps)."""

    params: Any
    opt_state: Any
    best: Any  # the parameters of the best validation loss so far
    best_val: jax.Array  # ()
    step: jax.Array  # () int


def training_rows(
    dataset, prior: aero_filter.Coefficients, *, wind_steps: int = 10, inputs: bool = False,
    rates: bool = True, control_dt: float | None = None,
):  # fmt: skip
    """``(features (E, N - 1, F), remainder (E, N - 1, O) body frame, winds (E, 3) m/s)``
    of a dataset under the law at ``prior``: the acceleration the law leaves (m/s^2) and,
    with ``rates``, the mean body rate over each step (from the attitudes at its two ends)
    minus the actuator model's for the recorded commands (``applied_rates``; rad/s). The
    last row of each episode has no next attitude and is dropped."""
    states, controls, targets = identify.residual_targets(dataset)
    winds = identify.episode_winds(states, controls, targets, prior, steps=wind_steps)
    dt = float(dataset.control_dt if control_dt is None else control_dt)
    applied = applied_rates(controls, dt) if rates else controls[..., 1:4]
    feats, body = _rows(states, controls, targets, winds, prior, applied, inputs, rates, dt)
    return feats, body, winds


def applied_rates(controls: jax.Array, dt: float, vehicle: QuadParams | None = None):
    """``(E, N, 3)`` rad/s: the mean body rate over each step that the actuator model
    (``dynamics.ActuatedDynamics``, ``vehicle``'s lag and rate-loop gains) gives for the
    recorded commands ``controls (E, N, 4)``, from actuators settled on the first command."""
    vehicle = QuadParams() if vehicle is None else vehicle
    model = dynamics.ActuatedDynamics(
        inner=None, motor_tau=vehicle.motor_tau, rate_gain=tuple(vehicle.rate_gain),
        loop_dt=vehicle.physics_dt,
    )  # fmt: skip
    return _applied(model, controls, float(dt))


@functools.partial(jax.jit, static_argnums=(0, 2))
def _applied(model, controls, dt: float):
    def episode(u_seq):
        a0 = jnp.concatenate([u_seq[0], jnp.zeros(3, u_seq.dtype)])

        def body(a, u):
            a_next, applied = model.lag(a, u, dt)
            return a_next, applied[1:4]

        return jax.lax.scan(body, a0, u_seq)[1]

    return jax.vmap(episode)(controls)


def step_rates(q0: jax.Array, q1: jax.Array, dt: float) -> jax.Array:
    """``(3,)`` rad/s: the mean body rate that turns attitude ``q0`` into ``q1`` in ``dt``
    (``q' = q ⊗ (0, ω) / 2``, as ``nominal.xdot``)."""
    dq = nominal.quat_mul(nominal.quat_conj(q0), q1)
    dq = jnp.where(dq[0] < 0, -dq, dq)  # the short way round
    half = jnp.arctan2(jnp.linalg.norm(dq[1:]), dq[0])
    scale = jnp.where(half > 1e-6, half / jnp.maximum(jnp.sin(half), 1e-12), 1.0)
    return 2.0 * scale * dq[1:] / dt


@functools.partial(jax.jit, static_argnums=(6, 7, 8))
def _rows(states, controls, targets, winds, prior, applied, inputs: bool, rates: bool, dt: float):
    filt = aero_filter.make(prior)

    def one(x, x_next, u, t, w, rate):
        mean = jnp.zeros(aero_filter.STATE_DIM, x.dtype).at[aero_filter.WIND].set(w)
        left = nominal.rotate_inv(x[nominal.QUAT], t - aero_filter.accel(filt, mean, x, u))
        if rates:
            turned = step_rates(x[nominal.QUAT], x_next[nominal.QUAT], dt) - rate
            left = jnp.concatenate([left, turned])
        return features(x, u, w, inputs), left

    per_episode = jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0))
    return jax.vmap(per_episode)(
        states[:, :-1], states[:, 1:], controls[:, :-1], targets[:, :-1], winds,
        applied[:, :-1],
    )  # fmt: skip


def _train(cfg: RemainderConfig, key, f_train, t_train, f_val, t_val, box):
    """The best parameters by validation loss and the per-epoch ``(sl, pi, val)`` losses,
    all in normalised units (features ``(n, F)``, F 3 or 7 with ``inputs``; targets
    ``(n, O)``, O 6 with ``rates``, else 3)."""
    net = _Net(cfg.hidden, 6 if cfg.rates else 3)
    total = cfg.epochs * cfg.steps_per_epoch
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, cfg.learning_rate, min(cfg.warmup_steps, total - 1), total,
        cfg.learning_rate * cfg.final_lr_fraction,
    )  # fmt: skip
    opt = optax.adam(schedule)
    k_init, k_batch, k_pi = jax.random.split(key, 3)
    n_features = len(FEATURES) if cfg.inputs else AIRSPEED
    params = net.init(k_init, jnp.zeros(n_features, jnp.float32))
    lo, hi = box

    def losses(p, fb, tb, fpi):
        sl = jnp.mean((net.apply(p, fb) - tb) ** 2)
        return sl + cfg.lam * jnp.mean(net.apply(p, fpi) ** 2), sl

    def step(carry: _Carry, _):
        k = jax.random.fold_in(k_batch, carry.step)
        idx = jax.random.randint(k, (cfg.batch_size,), 0, f_train.shape[0])
        # the pool is a function of the block of K steps: redrawn every K, never carried
        pool_key = jax.random.fold_in(k_pi, carry.step // cfg.pi_every)
        unit = jax.random.uniform(pool_key, (cfg.pi_pool, n_features))
        pool = lo[None] + unit * (hi - lo)[None]
        pick = jax.random.randint(jax.random.fold_in(k, 1), (cfg.pi_batch,), 0, cfg.pi_pool)
        (loss, sl), grads = jax.value_and_grad(losses, has_aux=True)(
            carry.params, f_train[idx], t_train[idx], pool[pick]
        )
        updates, opt_state = opt.update(grads, carry.opt_state, carry.params)
        new = carry.replace(
            params=optax.apply_updates(carry.params, updates), opt_state=opt_state,
            step=carry.step + 1,
        )  # fmt: skip
        return new, jnp.stack([sl, loss - sl])

    def epoch(carry: _Carry, _):
        carry, parts = jax.lax.scan(step, carry, None, length=cfg.steps_per_epoch)
        val = jnp.mean((net.apply(carry.params, f_val) - t_val) ** 2)
        better = val < carry.best_val
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), carry.params, carry.best)
        carry = carry.replace(best=best, best_val=jnp.minimum(val, carry.best_val))
        return carry, jnp.concatenate([jnp.mean(parts, axis=0), val[None]])

    start = _Carry(
        params=params, opt_state=opt.init(params), best=params,
        best_val=jnp.asarray(jnp.inf, jnp.float32), step=jnp.zeros((), jnp.int32),
    )  # fmt: skip
    final, history = jax.lax.scan(epoch, start, None, length=cfg.epochs)
    return final.best, history


_train_jit = jax.jit(_train, static_argnums=0)


def split(dataset, cfg: RemainderConfig):
    """``(training, validation)`` episodes, by ``dataset.split``'s rule (a seeded
    permutation, ``val_fraction`` of the episodes held out, at least one). Written again
    here because ``dataset`` sits layers above this module; ``tests/test_physics_dob.py``
    holds the two to the same episodes."""
    e = dataset.num_episodes
    order = np.random.default_rng(cfg.split_seed).permutation(e)
    n_val = max(1, int(round(cfg.val_fraction * e)))
    return dataset.select(np.sort(order[n_val:])), dataset.select(np.sort(order[:n_val]))


def fit(dataset, prior: aero_filter.Coefficients, cfg: RemainderConfig | None = None):
    """Train the remainder of ``dataset`` under the law at ``prior``; returns
    ``(Remainder, report dict)``. Episodes are split into training and validation ones by
    ``cfg.split_seed``; the envelope, normalisation and bound come from the training ones."""
    cfg = RemainderConfig() if cfg is None else cfg
    if dataset.num_episodes < 2:
        raise ValueError("the remainder needs at least two episodes (one is held out)")
    train_set, val_set = split(dataset, cfg)
    kw = dict(wind_steps=cfg.wind_steps, inputs=cfg.inputs, rates=cfg.rates)
    f_tr, t_tr, _ = training_rows(train_set, prior, **kw)
    f_va, t_va, _ = training_rows(val_set, prior, **kw)
    f_tr, t_tr = f_tr.reshape(-1, f_tr.shape[-1]), t_tr.reshape(-1, t_tr.shape[-1])
    f_va, t_va = f_va.reshape(-1, f_va.shape[-1]), t_va.reshape(-1, t_va.shape[-1])
    mean, std = jnp.mean(f_tr, axis=0), jnp.std(f_tr, axis=0) + 1e-6
    out_std = jnp.std(t_tr, axis=0) + 1e-6
    lo, hi = jnp.min(f_tr, axis=0), jnp.max(f_tr, axis=0)
    norm_f = lambda f: (jnp.clip(f, lo[None], hi[None]) - mean[None]) / std[None]  # noqa: E731
    key = jax.random.PRNGKey(cfg.seed)
    params, history = _train_jit(
        cfg, key, norm_f(f_tr), t_tr / out_std[None], norm_f(f_va), t_va / out_std[None],
        (norm_f(lo[None])[0], norm_f(hi[None])[0]),
    )  # fmt: skip
    unbounded = Remainder(
        params=params, feature_mean=mean, feature_std=std, lo=lo, hi=hi, out_std=out_std,
        limit=jnp.full(out_std.shape, jnp.inf), hidden=tuple(cfg.hidden), bound="none",
        inputs=cfg.inputs,
    )  # fmt: skip
    on_train = jax.vmap(unbounded.body)(f_tr)
    limit = jnp.max(jnp.abs(on_train), axis=0)
    model = unbounded.replace(limit=limit, bound=cfg.bound)
    pred_va = jax.vmap(model.body)(f_va)
    pred_tr = jax.vmap(model.body)(f_tr)
    rms = lambda a: float(jnp.sqrt(jnp.mean(a**2)))  # noqa: E731
    report = {
        "config": cfg.describe(),
        "episodes": {"train": train_set.num_episodes, "val": val_set.num_episodes},
        "rows": int(f_tr.shape[0]),
        # per component, m/s^2 (the acceleration) and rad/s (the rate offset): what the law
        # leaves, and what the law plus g leaves
        "train_rmse_law": rms(t_tr[:, :3]),
        "train_rmse_with_remainder": rms(pred_tr[:, :3] - t_tr[:, :3]),
        "val_rmse_law": rms(t_va[:, :3]),
        "val_rmse_with_remainder": rms(pred_va[:, :3] - t_va[:, :3]),
        "val_rmse_law_per_output": [rms(t_va[:, i]) for i in range(t_va.shape[1])],
        "val_rmse_with_remainder_per_output": [
            rms(pred_va[:, i] - t_va[:, i]) for i in range(t_va.shape[1])
        ],
        "history": {  # per epoch, normalised units
            "sl": np.asarray(history[:, 0]).round(6).tolist(),
            "pi": np.asarray(history[:, 1]).round(6).tolist(),
            "val": np.asarray(history[:, 2]).round(6).tolist(),
        },
        "limit": [float(v) for v in limit],
        "envelope": {"lo": [float(v) for v in lo], "hi": [float(v) for v in hi]},
        "largest_airspeed": float(jnp.max(jnp.linalg.norm(f_tr[:, :3], axis=1))),
    }
    return model, report


def beyond_envelope(model: Remainder, speed: float, multiples=(1.0, 2.0, 3.0), n: int = 256):
    """What the bound does out there: ``{multiple: {"clip": (O,), "none": (O,)}}``, the
    largest ``|g|`` per output over ``n`` airspeed directions at ``multiple x speed`` m/s
    (the other features at the envelope's middle), bounded and unbounded."""
    d = np.random.default_rng(0).standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mid = 0.5 * (np.asarray(model.lo) + np.asarray(model.hi))
    out = {}
    for k in multiples:
        feats = np.tile(mid, (n, 1))
        feats[:, :AIRSPEED] = k * speed * d
        f = jnp.asarray(feats, jnp.float32)
        out[f"{k:g}"] = {
            bound: np.abs(np.asarray(jax.vmap(model.replace(bound=bound).body)(f)))
            .max(axis=0)
            .round(4)
            .tolist()
            for bound in BOUNDS
        }
    return out


def describe(model: Remainder) -> dict:
    """JSON-ready parameters, normalisation and bound."""
    arrays = lambda a: np.asarray(a, dtype=float).tolist()  # noqa: E731
    return {
        "hidden": list(model.hidden),
        "bound": model.bound,
        "inputs": model.inputs,
        "features": list(FEATURES if model.inputs else FEATURES[:AIRSPEED]),
        "feature_mean": arrays(model.feature_mean),
        "feature_std": arrays(model.feature_std),
        "lo": arrays(model.lo),
        "hi": arrays(model.hi),
        "out_std": arrays(model.out_std),
        "limit": arrays(model.limit),
        "params": jax.tree.map(arrays, serialization.to_state_dict(model.params)),
    }


def save(directory, model: Remainder, prior: aero_filter.Coefficients, meta: dict) -> Path:
    """Write ``directory/remainder.json`` atomically: the model, the prior it was trained
    against and ``meta`` (the command, the dataset, the training report)."""
    record = {"format": FORMAT, "prior": prior.describe(), "model": describe(model), **meta}
    path = Path(directory) / FILE
    io_lib.write_text(str(path), json.dumps(record, indent=1, sort_keys=True) + "\n")
    return path


def load(directory, bound: str | None = None):
    """``(Remainder, prior Coefficients, record dict)`` from a directory ``save`` wrote;
    ``bound`` overrides the stored one (``"none"``: the network unbounded)."""
    path = Path(directory) / FILE
    if not path.is_file():
        raise ValueError(
            f"no {FILE} in {directory}: train one with `piwan train --variant pi-wan-physics "
            "--data DATASET --out DIR`"
        )
    try:
        record = json.loads(path.read_text())
        m = record["model"]
        f32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.float32))  # noqa: E731
        inputs = bool(m.get("inputs", True))
        template = _Net(tuple(m["hidden"]), len(m["out_std"])).init(
            jax.random.PRNGKey(0), jnp.zeros(len(FEATURES) if inputs else AIRSPEED, jnp.float32)
        )
        params = serialization.from_state_dict(
            template, jax.tree.map(f32, m["params"], is_leaf=lambda a: isinstance(a, list))
        )
        model = Remainder(
            params=params, feature_mean=f32(m["feature_mean"]), feature_std=f32(m["feature_std"]),
            lo=f32(m["lo"]), hi=f32(m["hi"]), out_std=f32(m["out_std"]), limit=f32(m["limit"]),
            hidden=tuple(int(w) for w in m["hidden"]), bound=bound or m["bound"], inputs=inputs,
        )  # fmt: skip
        prior = aero_filter.Coefficients.of(record["prior"]["rotor_drag"], record["prior"]["cda"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"cannot read the remainder model in {path}: {err}") from err
    if model.bound not in BOUNDS:
        raise ValueError(f"bound must be one of {', '.join(BOUNDS)}, got {model.bound!r}")
    return model, prior, record
