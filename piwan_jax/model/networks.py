"""The learned dynamics models: the dilated causal TCN of PI-WAN and the MLP baseline.

Both map a history window of ``[q, v, u]`` (11 features, oldest first, shape ``(T, 11)``) to
the linear acceleration ``v'`` ``(3,)`` in the world frame; the MLP reads only the last row
(the current ``[q, v, u]``), the TCN the whole window. Position never enters: the
dynamics do not depend on where the vehicle is.

Input and output normalisation is part of the model: ``Normalizer`` is fitted on the training
set and stored with the parameters, so ``predict(spec, params, norm, window)`` takes and returns
physical units. Models are Flax ``linen`` modules, so parameters are a plain pytree and
``jax.vmap`` over seeds trains several models at once.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import pytrees

FEATURES = 11  # [q(4), v(3), u(4)]
OUTPUTS = 3  # v'


def _taps(positions, dilation: int, kernel: int) -> tuple[int, ...]:
    """The input positions a causal convolution reads to give ``positions`` (negative ones
    are the zero padding)."""
    return tuple(sorted({p - j * dilation for p in positions for j in range(kernel)}))


def _rows(x: jax.Array, have: tuple[int, ...], want: tuple[int, ...]) -> jax.Array:
    """The rows of ``x`` (``(len(have), C)``, the values at positions ``have``) at positions
    ``want`` (increasing; zero before 0): a zero block, then one strided slice where the
    wanted positions are evenly spaced (always, for dilations that divide each other), a
    static gather otherwise."""
    neg = sum(1 for p in want if p < 0)
    pos = [have.index(p) for p in want[neg:]]
    parts = [jnp.zeros((neg, x.shape[-1]), x.dtype)] if neg else []
    if pos:
        step = pos[1] - pos[0] if len(pos) > 1 else 1
        if step > 0 and pos == list(range(pos[0], pos[0] + step * len(pos), step)):
            parts.append(x[pos[0] : pos[-1] + 1 : step])
        else:
            parts.append(x[jnp.asarray(pos)])
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


class CausalConv(nn.Module):
    """A dilated causal 1-D convolution, ``y[t] = sum_j W_j x[t - j d]`` (zero before t = 0).

    Written as shifted copies of the input concatenated along features and one ``Dense``: on
    CPU that is one large matrix product per layer, several times faster than XLA's
    dilated convolution at these sizes (measured in training samples/s). ``have`` lists the
    positions ``x``'s rows hold (default: all ``0..T-1``), ``want`` the output positions to
    compute (default: ``have``); only those rows are computed."""

    features: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, x: jax.Array, have=None, want=None) -> jax.Array:  # (T, C) -> (T, f)
        have = tuple(range(x.shape[0])) if have is None else have
        want = have if want is None else want
        taps = [
            _rows(x, have, tuple(p - j * self.dilation for p in want)) for j in range(self.kernel)
        ]
        return nn.Dense(self.features)(jnp.concatenate(taps, axis=-1))


class CausalBlock(nn.Module):
    """Two dilated causal convolutions with a residual connection (WaveNet / Bai et al.);
    ``have``/``mid``/``want``: the positions of its input rows, of the first convolution's
    outputs and of its own outputs (all of them by default)."""

    channels: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, h: jax.Array, have=None, mid=None, want=None) -> jax.Array:
        have = tuple(range(h.shape[0])) if have is None else have
        mid = have if mid is None else mid
        want = mid if want is None else want
        y = nn.gelu(CausalConv(self.channels, self.kernel, self.dilation)(h, have, mid))
        y = CausalConv(self.channels, self.kernel, self.dilation)(y, mid, want)
        skip = _rows(h, have, want)
        skip = skip if h.shape[-1] == self.channels else nn.Dense(self.channels)(skip)
        return nn.gelu(y + skip)


class TCN(nn.Module):
    """Dilated causal TCN, then an MLP head on the last step's features.

    Only the last step's features reach the head, so each layer computes only the positions
    that the last output depends on (``plan``): for T = 20 and dilations (1, 2, 4, 8), 57 of
    the 160 convolution rows, the same function and parameters as the full sequence."""

    channels: int = 32
    kernel: int = 3
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    head: tuple[int, ...] = (64,)
    # False: every layer computes every position (the textbook form; same outputs, same
    # parameters; experiments/bench_train.py measures both)
    pruned: bool = True

    def plan(self, t: int) -> list[tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]]:
        """Per block: the positions of its input rows, of its first convolution's outputs
        and of its outputs, for a window of ``t`` steps (read backwards from ``t - 1``)."""
        if not self.pruned:
            every = tuple(range(t))
            return [(every, every, every)] * len(self.dilations)
        blocks, want = [], (t - 1,)
        for d in reversed(self.dilations):
            mid = tuple(p for p in _taps(want, d, self.kernel) if p >= 0)
            have = tuple(p for p in _taps(mid, d, self.kernel) if p >= 0)
            blocks.append((have, mid, want))
            want = have
        blocks.reverse()
        # the window holds every position: the first block reads from all of them
        blocks[0] = (tuple(range(t)),) + blocks[0][1:]
        return blocks

    @nn.compact
    def __call__(self, window: jax.Array) -> jax.Array:  # (T, 11) -> (3,)
        h = window
        for d, (have, mid, want) in zip(self.dilations, self.plan(window.shape[0]), strict=True):
            h = CausalBlock(self.channels, self.kernel, d)(h, have, mid, want)
        z = h[-1]  # the last step (the only row left when pruned)
        for width in self.head:
            z = nn.gelu(nn.Dense(width)(z))
        return nn.Dense(OUTPUTS)(z)


class MLP(nn.Module):
    """The current ``[q, v, u]`` only (the last row of the window)."""

    hidden: tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, window: jax.Array) -> jax.Array:  # (T, 11) -> (3,)
        z = window[-1]
        for width in self.hidden:
            z = nn.gelu(nn.Dense(width)(z))
        return nn.Dense(OUTPUTS)(z)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Static description of a model: its kind and sizes (hashable, JSON-serialisable)."""

    kind: str = "tcn"  # "tcn" or "mlp"
    window: int = 20  # T, history length in control steps
    channels: int = 32
    kernel: int = 3
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    head: tuple[int, ...] = (64,)
    hidden: tuple[int, ...] = (64, 64)

    def __post_init__(self):
        if self.kind not in ("tcn", "mlp"):
            raise ValueError(f"model kind must be 'tcn' or 'mlp', got {self.kind!r}")
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"window must be a positive integer, got {self.window!r}")
        object.__setattr__(self, "dilations", tuple(int(d) for d in self.dilations))
        object.__setattr__(self, "head", tuple(int(d) for d in self.head))
        object.__setattr__(self, "hidden", tuple(int(d) for d in self.hidden))

    def module(self) -> nn.Module:
        if self.kind == "tcn":
            return TCN(self.channels, self.kernel, self.dilations, self.head)
        return MLP(self.hidden)

    @property
    def receptive_field(self) -> int:
        """Steps of history the TCN can see: ``1 + 2 (k - 1) sum(dilations)``."""
        if self.kind == "mlp":
            return 1
        return 1 + 2 * (self.kernel - 1) * sum(self.dilations)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelSpec:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@struct.dataclass
class Normalizer:
    """Affine normalisation of the inputs and outputs, fitted on the training set."""

    x_mean: jax.Array  # (11,)
    x_std: jax.Array  # (11,)
    y_mean: jax.Array  # (3,)
    y_std: jax.Array  # (3,)

    @classmethod
    def fit(cls, windows: jax.Array, labels: jax.Array) -> Normalizer:
        """From training windows ``(M, T, 11)`` and labels ``(M, 3)``."""
        flat = windows.reshape(-1, windows.shape[-1])
        floor = 1e-3  # constant features (e.g. a yaw rate that never moves) stay finite
        return cls(
            x_mean=flat.mean(0),
            x_std=jnp.maximum(flat.std(0), floor),
            y_mean=labels.mean(0),
            y_std=jnp.maximum(labels.std(0), floor),
        )

    @classmethod
    def identity(cls) -> Normalizer:
        return cls(
            x_mean=pytrees.array(np.zeros(FEATURES)),
            x_std=pytrees.array(np.ones(FEATURES)),
            y_mean=pytrees.array(np.zeros(OUTPUTS)),
            y_std=pytrees.array(np.ones(OUTPUTS)),
        )


# The three entry points are jitted (``spec`` static): called eagerly (a fresh model, a
# prediction over a batch of windows under ``vmap``) each layer's operations would otherwise
# compile one by one (about 100 XLA programs per model size); inside a traced graph they
# inline, and a repeated call with equal shapes reuses its traced form.
@functools.partial(jax.jit, static_argnums=0)
def init(spec: ModelSpec, key: jax.Array):
    """Fresh parameters of ``spec``."""
    return spec.module().init(key, jnp.zeros((spec.window, FEATURES)))


@functools.partial(jax.jit, static_argnums=0)
def predict_normalized(spec: ModelSpec, params, norm: Normalizer, window: jax.Array):
    """The network's output in normalised units ``(3,)`` for one window ``(T, 11)``."""
    x = (window - norm.x_mean[None]) / norm.x_std[None]
    return spec.module().apply(params, x)


@functools.partial(jax.jit, static_argnums=0)
def predict(spec: ModelSpec, params, norm: Normalizer, window: jax.Array) -> jax.Array:
    """Predicted ``v'`` ``(3,)`` m/s^2 for one window ``(T, 11)`` in physical units."""
    return predict_normalized(spec, params, norm, window) * norm.y_std + norm.y_mean


def features(states: jax.Array, inputs: jax.Array) -> jax.Array:
    """Network features ``[q, v, u]`` ``(..., 11)`` from states ``(..., 10)`` and inputs."""
    return jnp.concatenate([states[..., 3:10], inputs], axis=-1)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
