"""Stacking and slicing pytrees outside ``jit`` without compiling.

Each ``jnp`` operation run eagerly compiles an XLA program of its own (10-40 ms each on
this project's CPU, too small for the persistent cache to keep); a warm ``piwan track``
ran 46 of them, stacking its scenario and slicing one seed's parameters and its one
episode out of a batch. On concrete arrays these helpers do the same on the host with
numpy and hand back device arrays (``jax.device_put``: ``jnp.asarray`` of a numpy array
compiles a staging program of its own); under a trace they are the ``jnp`` operations.

``map_batch`` is ``jax.vmap`` for the closed loop's batches, which traces a batch of one
without the batching interpreter.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def _concrete(leaves) -> bool:
    """Plain arrays numpy can hold (not tracers, not typed PRNG keys)."""
    return not any(
        isinstance(a, jax.core.Tracer)
        or jax.dtypes.issubdtype(jnp.result_type(a), jax.dtypes.prng_key)
        for a in leaves
    )


def concrete(value, dtype=float) -> np.ndarray | None:
    """``value`` as a numpy array when it is concrete, ``None`` when it is traced (its values
    are unknown until the graph runs): validators check what they can and let a tracer
    through. Anything numpy cannot convert raises as ``np.asarray`` does."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=dtype)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def stack(trees):
    """The trees stacked leaf by leaf along a new leading axis (``jnp.stack``'s result)."""

    def one(*leaves):
        if _concrete(leaves):
            return jax.device_put(np.stack([np.asarray(a) for a in leaves]))
        return jnp.stack(leaves)

    return jax.tree.map(one, *trees)


def index(tree, i: int):
    """Every leaf's row ``i`` of its leading axis (``a[i]``)."""

    def one(a):
        if _concrete([a]):
            return jax.device_put(np.asarray(a)[i])
        return a[i]

    return jax.tree.map(one, tree)


def array(value, dtype=None, shape=None) -> jax.Array:
    """``jnp.asarray(value, dtype)`` (broadcast to ``shape`` when given) built on the host when
    ``value`` is concrete (numbers, lists, numpy arrays): the dtype canonicalised as JAX would
    (float64 to float32 unless x64 is on) and put on the device without compiling a
    conversion; a traced value goes through ``jnp``."""
    if isinstance(value, jax.core.Tracer) or (
        isinstance(value, jax.Array) and not _concrete([value])
    ):
        a = jnp.asarray(value, dtype)
        return a if shape is None else jnp.broadcast_to(a, shape)
    a = np.asarray(value, dtype=dtype)
    if shape is not None:
        a = np.broadcast_to(a, shape)
    return jax.device_put(a.astype(jax.dtypes.canonicalize_dtype(a.dtype), copy=False))


def prng_key(seed: int) -> jax.Array:
    """``jax.random.PRNGKey(seed)`` without compiling its seeding program when JAX's default
    generator is threefry (a raw key is the seed's high and low 32-bit words)."""
    if jax.config.jax_default_prng_impl != "threefry2x32":
        return jax.random.PRNGKey(seed)
    seed = int(seed) % 2**64
    high = seed >> 32 if jax.config.jax_enable_x64 else 0  # a 32-bit seed without x64
    return jax.device_put(np.array([high, seed & 0xFFFFFFFF], dtype=np.uint32))


def map_batch(f, in_axes=0):
    """``jax.vmap(f, in_axes)`` over a leading batch axis, except that a batch of one calls
    ``f`` on its one element and puts the axis back: the same values without the batching
    interpreter, which traces every ``lax.scan`` inside ``f`` twice (once as written, once
    batched); for a closed-loop step that is about half of an episode's trace time."""
    vmapped = jax.vmap(f, in_axes=in_axes)

    @functools.wraps(f)  # keeps f's name on the jitted graph (compile logs, profiles)
    def mapped(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        if any(ax not in (0, None) for ax in axes):  # a batch on another axis: vmap's own
            return vmapped(*args)
        sizes = {
            jnp.shape(leaf)[0]
            for arg, ax in zip(args, axes, strict=True)
            if ax is not None
            for leaf in jax.tree.leaves(arg)
        }
        if sizes != {1}:
            return vmapped(*args)
        one = [
            a if ax is None else jax.tree.map(lambda v: v[0], a)
            for a, ax in zip(args, axes, strict=True)
        ]
        return jax.tree.map(lambda v: jnp.expand_dims(v, 0), f(*one))

    return mapped


@struct.dataclass
class Shared:
    """A subtree every problem of a batch shares (a learned model's parameters): the
    batch-minor solver (``control.mpc.update_batch``) leaves it without a batch axis, so
    that it is read once, not copied per lane."""

    tree: Any


def unshared(tree):
    """``tree``, or the subtree a ``Shared`` wraps."""
    return tree.tree if isinstance(tree, Shared) else tree


def map_unshared(f, tree):
    """``jax.tree.map(f, tree)`` that leaves every ``Shared`` subtree as it is."""
    is_shared = lambda a: isinstance(a, Shared)  # noqa: E731
    return jax.tree.map(lambda a: a if is_shared(a) else f(a), tree, is_leaf=is_shared)
