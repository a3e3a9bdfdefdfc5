"""Stacking and slicing pytrees outside ``jit`` without compiling.

Each ``jnp`` operation run eagerly compiles an XLA program of its own (10-40 ms each on
this project's CPU, too small for the persistent cache to keep); a warm ``piwan track``
ran 46 of them, stacking its scenario and slicing one seed's parameters and its one
episode out of a batch. On concrete arrays these helpers do the same on the host with
numpy and hand back device arrays (``jax.device_put``: ``jnp.asarray`` of a numpy array
compiles a staging program of its own); under a trace they are the ``jnp`` operations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _concrete(leaves) -> bool:
    """Plain arrays numpy can hold (not tracers, not typed PRNG keys)."""
    return not any(
        isinstance(a, jax.core.Tracer)
        or jax.dtypes.issubdtype(jnp.result_type(a), jax.dtypes.prng_key)
        for a in leaves
    )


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
