"""Training ``pi-wan-physics``' remainder (``piwan_jax.estimators.remainder`` is the model):
the rows of a dataset under the drag law at fixed coefficients, a small MLP trained on them
with the physics-informed loss on samples redrawn on device, and its report.

The training shares ``learn.train``'s pieces: the warm-up-cosine schedule (``schedule``) and
the best-epoch rule (``keep_best``); the episodes are split by ``learn.dataset.split``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from piwan_jax.estimators import aero_filter, identify
from piwan_jax.estimators.remainder import (
    AIRSPEED,
    BOUNDS,
    FEATURES,
    Remainder,
    _Net,
    applied_rates,
    features,
    step_rates,
)
from piwan_jax.learn import dataset as data_lib
from piwan_jax.learn import train
from piwan_jax.model import nominal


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
    opt = optax.adam(
        train.schedule(cfg.learning_rate, cfg.warmup_steps, total, cfg.final_lr_fraction)
    )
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
        best, best_val = train.keep_best(carry.params, val, carry.best, carry.best_val)
        carry = carry.replace(best=best, best_val=best_val)
        return carry, jnp.concatenate([jnp.mean(parts, axis=0), val[None]])

    start = _Carry(
        params=params, opt_state=opt.init(params), best=params,
        best_val=jnp.asarray(jnp.inf, jnp.float32), step=jnp.zeros((), jnp.int32),
    )  # fmt: skip
    final, history = jax.lax.scan(epoch, start, None, length=cfg.epochs)
    return final.best, history


_train_jit = jax.jit(_train, static_argnums=0)


def split(dataset, cfg: RemainderConfig):
    """``(training, validation)`` episodes by ``dataset.split`` at the config's fraction and
    seed (at least one held out)."""
    return data_lib.split(dataset, cfg.val_fraction, cfg.split_seed)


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


# --- the remainder's design, chosen on held-out training flights ----------------------------

# What the remainder reads: the airspeed alone, or with the rotor-speed ratio sqrt(T / g)
# (the commanded thrust's one-to-one proxy) and the rates a log measures
DESIGNS = {"airspeed": {"inputs": False}, "airspeed+inputs": {"inputs": True}}


def _held_out_scores(model: Remainder, rows, steps: int) -> dict:
    """Sums of squares on one held-out flight's ``rows`` (``training_rows``' features and
    remainder) of what the law leaves and what the law and ``model`` leave: one step, and
    ``steps`` ahead with the error of now held (what the filter's bias does)."""
    feats, left, _ = rows
    n_out = 3
    pred = jax.vmap(jax.vmap(model.body))(feats)[..., :n_out]
    left = left[..., :n_out]
    out = {}
    for name, err in (("law", left), ("remainder", left - pred)):
        ahead = err[:, steps:] - err[:, :-steps]
        out[name] = {
            "one_step": float(jnp.sum(err**2)), "ahead": float(jnp.sum(ahead**2)),
            # per row (the norm of the vector error), as the horizon table pools
            "n_one_step": int(err[..., 0].size), "n_ahead": int(ahead[..., 0].size),
        }  # fmt: skip
    return out


def choose_design(dataset, prior, cfg: RemainderConfig | None = None, *, designs=None,
                  horizon_s: float = 0.4) -> tuple[str, dict]:  # fmt: skip
    """The design of ``designs`` (``DESIGNS`` by default) whose remainder predicts best on
    flights it was not trained on: each flight of ``dataset`` (its episodes' names) held
    out in turn, the remainder trained on the others (``fit``, its own validation split
    among them), and scored on the held-out flight by what the law and the remainder leave
    ``horizon_s`` ahead with the error of now held (the filter's bias holds it; pooled over
    every held-out flight's rows; its episodes' winds fitted at the prior, as in training: the
    nuisance the filter estimates online). Returns ``(name, record)``; the record has each design's
    per-flight and pooled RMSE (m/s^2, the acceleration), one step and ahead, and the law's
    alone beside them."""
    cfg = RemainderConfig() if cfg is None else cfg
    designs = DESIGNS if designs is None else designs
    names = list(dataset.names)
    flights = list(dict.fromkeys(names))
    if len(flights) < 3:
        raise ValueError(
            f"choosing the design leaves one flight out of the training ones: it needs three "
            f"or more flights (episode names), got {len(flights)}"
        )
    steps = int(round(float(horizon_s) / float(dataset.control_dt)))
    if steps < 1 or steps >= dataset.steps:
        raise ValueError(f"horizon_s={horizon_s} must be at least one row and under an episode")
    record = {"horizon_s": float(horizon_s), "steps": steps, "flights": flights, "designs": {}}
    for design, overrides in designs.items():
        d_cfg = dataclasses.replace(cfg, **overrides)
        per_flight, totals = {}, {}
        for flight in flights:
            held = [i for i, n in enumerate(names) if n == flight]
            rest = [i for i, n in enumerate(names) if n != flight]
            model, _ = fit(dataset.select(rest), prior, d_cfg)
            kw = dict(wind_steps=d_cfg.wind_steps, inputs=d_cfg.inputs, rates=d_cfg.rates)
            scores = _held_out_scores(
                model, training_rows(dataset.select(held), prior, **kw), steps
            )
            per_flight[flight] = _rmse(scores)
            for who, s in scores.items():
                acc = totals.setdefault(who, dict.fromkeys(s, 0))
                for k, v in s.items():
                    acc[k] += v
        record["designs"][design] = {
            "config": overrides, "by_flight": per_flight, "pooled": _rmse(totals),
        }  # fmt: skip
    chosen = min(
        record["designs"], key=lambda d: record["designs"][d]["pooled"]["remainder"]["ahead"]
    )
    record["chosen"] = chosen
    record["criterion"] = (
        f"the least pooled RMSE {horizon_s:g} s ahead (error of now held) over the held-out "
        "training flights, leave one flight out"
    )
    return chosen, record


def _rmse(scores: dict) -> dict:
    return {
        who: {
            "one_step": float(np.sqrt(s["one_step"] / s["n_one_step"])),
            "ahead": float(np.sqrt(s["ahead"] / s["n_ahead"])),
        }
        for who, s in scores.items()
    }


def design_markdown(design: dict) -> str:
    """``choose_design``'s record as a table: per design, the pooled RMSE on the held-out
    training flights one step and ``horizon_s`` ahead, the law alone first."""
    h = f"{design['horizon_s']:g} s ahead"
    lines = [f"| design | one step | {h} | chosen |", "| --- | --- | --- | --- |"]
    law = next(iter(design["designs"].values()))["pooled"]["law"]
    lines.append(f"| the law alone | {law['one_step']:.3f} | {law['ahead']:.3f} | |")
    for name, d in design["designs"].items():
        r = d["pooled"]["remainder"]
        mark = "yes" if name == design["chosen"] else ""
        lines.append(f"| {name} | {r['one_step']:.3f} | {r['ahead']:.3f} | {mark} |")
    return "\n".join(lines)
