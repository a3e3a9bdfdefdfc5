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
  lift per rotor, under ``full``) leave against the vehicle's rate loop. The oracle's model
  carries those moments (``mpc_controller.OracleMomentDynamics``, through the actuator
  model), and ``estimators.moment`` estimates them online, learning-free, from the gyro and
  the rate loop's integrator; the remainder was learned without that estimate under it.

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

import functools
import json
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from piwan_jax.base import io as io_lib
from piwan_jax.base import linalg
from piwan_jax.estimators import aero_filter
from piwan_jax.model import dynamics, nominal
from piwan_jax.model.vehicle import QuadParams

FORMAT = 1
FILE = "remainder.json"
FEATURES = ("air_x", "air_y", "air_z", "speed_ratio", "rate_x", "rate_y", "rate_z")
AIRSPEED = 3  # the first three: what the model reads unless ``RemainderConfig.inputs``
BOUNDS = ("clip", "none")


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
class HeldRemainder:
    """The remainder at a predicted step's start, held over the step (``PhysicsDynamics``),
    and, where asked, its Jacobians by that state and the input."""

    accel: jax.Array  # (3,) m/s^2, world frame
    rate: jax.Array  # (3,) rad/s, body frame (zeros where the rate offset is not learned)
    d_accel: jax.Array | None = None  # (3, 14) by [x (10), u (4)]
    d_rate: jax.Array | None = None  # (3, 14)


def _param(a: jax.Array, axes: int, like: jax.Array) -> jax.Array:
    """A parameter with ``axes`` axes of its own, and the trailing batch axes of ``like``
    (``(*own, *batch)`` once batch-minor, or none: then unit axes are added)."""
    nb = like.ndim - 1
    a = jnp.asarray(a, like.dtype)
    return a if a.ndim == axes + nb else linalg.lanes(a, nb)


def _layers(params) -> list[dict]:
    """The MLP's Dense layers in order (flax names them ``Dense_0``, ``Dense_1``, ...)."""
    layers = params["params"]
    return [layers[k] for k in sorted(layers, key=lambda k: int(k.rsplit("_", 1)[1]))]


def held(model: Remainder, x, u, wind, jacobians: bool = False) -> HeldRemainder:
    """The remainder at state ``x``, input ``u`` in ``wind``, batch-minor too (``x (10,
    *batch)``; the model's arrays with or without those trailing axes), its network written
    as broadcast products so that it fuses across the lanes; with ``jacobians`` also its
    Jacobians (the network's by one forward-mode pass over its features, written out: tanh
    layers and the bound's clips)."""
    f = features(x, u, wind, model.inputs)  # (F, *batch)
    n_f = f.shape[0]
    clip = model.bound == "clip"
    std = _param(model.feature_std, 1, f)
    tangent = None
    if clip:
        lo, hi = _param(model.lo, 1, f), _param(model.hi, 1, f)
        inside = ((f > lo) & (f < hi)).astype(f.dtype)
        f = jnp.clip(f, lo, hi)
    z = (f - _param(model.feature_mean, 1, f)) / std
    if jacobians:
        scale = (inside / std) if clip else 1.0 / std
        tangent = jnp.eye(n_f, dtype=f.dtype).reshape((n_f, n_f) + (1,) * (f.ndim - 1))
        tangent = tangent * scale[:, None]  # (F, F, *batch): d z / d f
    layers = _layers(model.params)
    for j, layer in enumerate(layers):
        kernel, bias = layer["kernel"], _param(layer["bias"], 1, z)
        if kernel.ndim == 2:  # one model for every lane: a product the CPU's BLAS takes
            kernel = jnp.asarray(kernel, z.dtype)
            z = jnp.tensordot(kernel, z, axes=(0, 0)) + bias
            if jacobians:
                tangent = jnp.tensordot(kernel, tangent, axes=(0, 0))
        else:  # a model per lane (batch-minor parameters)
            kernel = _param(kernel, 2, z)
            z = jnp.sum(kernel * z[:, None], axis=0) + bias
            if jacobians:
                tangent = jnp.sum(kernel[:, :, None] * tangent[:, None], axis=0)
        if j < len(layers) - 1:
            z = jnp.tanh(z)
            if jacobians:
                tangent = tangent * (1.0 - z**2)[:, None]
    out_std = _param(model.out_std, 1, z)
    y = z * out_std
    if jacobians:
        tangent = tangent * out_std[:, None]
    if clip:
        limit = _param(model.limit, 1, z)
        if jacobians:
            tangent = tangent * (jnp.abs(y) < limit).astype(y.dtype)[:, None]
        y = jnp.clip(y, -limit, limit)
    q = x[nominal.QUAT]
    accel = nominal.rotate(q, y[:3])
    rate = y[3:] if model.rates else jnp.zeros_like(y[:3])
    if not jacobians:
        return HeldRemainder(accel=accel, rate=rate)
    d_f = _feature_jacobian(x, u, wind, model.inputs)  # (F, 14)
    d_y = linalg.small_matmul(tangent, d_f)  # (O, 14)
    rot = nominal.quat_to_rot(q)
    d_accel = linalg.small_matmul(rot, d_y[:3])
    d_accel = d_accel + jnp.concatenate(
        [
            jnp.zeros_like(d_accel[:, :3]),
            nominal.rotate_jacobian(q, y[:3]),
            jnp.zeros_like(d_accel[:, 7:]),
        ],
        axis=1,
    )
    d_rate = d_y[3:] if model.rates else jnp.zeros_like(d_accel)
    return HeldRemainder(accel=accel, rate=rate, d_accel=d_accel, d_rate=d_rate)


def _feature_jacobian(x, u, wind, inputs: bool) -> jax.Array:
    """``d features / d [x, u]`` ``(F, 14)``."""
    q = x[nominal.QUAT]
    rot_t = jnp.swapaxes(nominal.quat_to_rot(q), 0, 1)
    d_q = nominal.rotate_inv_jacobian(q, x[nominal.VEL] - wind)
    zeros = jnp.zeros((3, 3) + x.shape[1:], x.dtype)
    air = jnp.concatenate([zeros, d_q, rot_t, jnp.zeros_like(d_q)], axis=1)  # (3, 14)
    if not inputs:
        return air
    ratio = aero_filter.speed_ratio(u)
    d_ratio = jnp.where(u[0] > 0.0, 0.5 / (nominal.GRAVITY * ratio), 0.0)
    row = jnp.zeros_like(air[:1]).at[0, 10].set(d_ratio)
    rates = jnp.zeros_like(air).at[0, 11].set(1.0).at[1, 12].set(1.0).at[2, 13].set(1.0)
    return jnp.concatenate([air, row, rates])


def applied_rates(controls: jax.Array, dt: float, vehicle: QuadParams | None = None):
    """``(E, N, 3)`` rad/s: the mean body rate over each step that the actuator model
    (``dynamics.ActuatedDynamics``, ``vehicle``'s lag and rate loop) gives for the
    recorded commands ``controls (E, N, 4)``, from actuators settled on the first command."""
    vehicle = QuadParams() if vehicle is None else vehicle
    model = dynamics.for_vehicle(None, vehicle)
    return _applied(model, controls, float(dt))


@functools.partial(jax.jit, static_argnums=(0, 2))
def _applied(model, controls, dt: float):
    def episode(u_seq):
        a0 = model.steady(u_seq[0])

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
        prior = aero_filter.Coefficients.from_record(record["prior"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"cannot read the remainder model in {path}: {err}") from err
    if model.bound not in BOUNDS:
        raise ValueError(f"bound must be one of {', '.join(BOUNDS)}, got {model.bound!r}")
    return model, prior, record
