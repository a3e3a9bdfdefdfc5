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

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

FEATURES = 11  # [q(4), v(3), u(4)]
OUTPUTS = 3  # v'


class CausalConv(nn.Module):
    """A dilated causal 1-D convolution, ``y[t] = sum_j W_j x[t - j d]`` (zero before t = 0).

    Written as shifted copies of the input concatenated along features and one ``Dense``: on
    CPU that is one large matrix product per layer, several times faster than XLA's
    dilated convolution at these sizes (measured in training samples/s)."""

    features: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (T, C) -> (T, features)
        t = x.shape[0]
        taps = []
        for j in range(self.kernel):
            shift = j * self.dilation
            if shift >= t:
                taps.append(jnp.zeros_like(x))
            else:
                taps.append(
                    jnp.concatenate([jnp.zeros((shift, x.shape[1]), x.dtype), x[: t - shift]])
                )
        return nn.Dense(self.features)(jnp.concatenate(taps, axis=-1))


class CausalBlock(nn.Module):
    """Two dilated causal convolutions with a residual connection (WaveNet / Bai et al.)."""

    channels: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:  # (T, C) -> (T, channels)
        y = nn.gelu(CausalConv(self.channels, self.kernel, self.dilation)(h))
        y = CausalConv(self.channels, self.kernel, self.dilation)(y)
        skip = h if h.shape[-1] == self.channels else nn.Dense(self.channels)(h)
        return nn.gelu(y + skip)


class TCN(nn.Module):
    """Dilated causal TCN, then an MLP head on the last step's features."""

    channels: int = 32
    kernel: int = 3
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    head: tuple[int, ...] = (64,)

    @nn.compact
    def __call__(self, window: jax.Array) -> jax.Array:  # (T, 11) -> (3,)
        h = window
        for d in self.dilations:
            h = CausalBlock(self.channels, self.kernel, d)(h)
        z = h[-1]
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
            x_mean=jnp.zeros(FEATURES),
            x_std=jnp.ones(FEATURES),
            y_mean=jnp.zeros(OUTPUTS),
            y_std=jnp.ones(OUTPUTS),
        )


def init(spec: ModelSpec, key: jax.Array):
    """Fresh parameters of ``spec``."""
    return spec.module().init(key, jnp.zeros((spec.window, FEATURES)))


def predict_normalized(spec: ModelSpec, params, norm: Normalizer, window: jax.Array):
    """The network's output in normalised units ``(3,)`` for one window ``(T, 11)``."""
    x = (window - norm.x_mean[None]) / norm.x_std[None]
    return spec.module().apply(params, x)


def predict(spec: ModelSpec, params, norm: Normalizer, window: jax.Array) -> jax.Array:
    """Predicted ``v'`` ``(3,)`` m/s^2 for one window ``(T, 11)`` in physical units."""
    return predict_normalized(spec, params, norm, window) * norm.y_std + norm.y_mean


def features(states: jax.Array, inputs: jax.Array) -> jax.Array:
    """Network features ``[q, v, u]`` ``(..., 11)`` from states ``(..., 10)`` and inputs."""
    return jnp.concatenate([states[..., 3:10], inputs], axis=-1)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
