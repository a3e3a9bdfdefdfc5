"""Products and solves of tiny matrices written so that XLA fuses them.

On CPU a ``dot`` or a LAPACK call on a 10 x 10 or 4 x 4 operand is a separate kernel whose
call overhead exceeds its arithmetic; a broadcast multiply and sum fuses with its neighbours
(measured: about 3x faster over the MPC's Riccati recursion).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def lanes(v: jax.Array, nb: int, lead: int = 0) -> jax.Array:
    """``v`` with ``lead`` unit axes in front and one per trailing batch axis (``nb``), so a
    constant or parameter broadcasts over batch-minor arrays explicitly (no rank promotion);
    unchanged for one problem (``nb = lead = 0``)."""
    return jnp.reshape(v, (1,) * lead + jnp.shape(v) + (1,) * nb)


def small_matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` ``(n, k) x (k, m)`` as a broadcast multiply and sum."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def small_matvec(a: jax.Array, v: jax.Array) -> jax.Array:
    """``a @ v`` ``(n, k) x (k,)`` as a broadcast multiply and sum."""
    return jnp.sum(a * v[None, :], axis=1)


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``a x = b`` for a small symmetric positive definite ``a`` ``(m, m)`` by an
    unrolled Cholesky factorisation; ``b`` is ``(m, r)``. Element-wise ops only, so it fuses
    (LAPACK's custom call costs more than the arithmetic at m = 4). Trailing batch axes
    (``a (m, m, *batch)``, ``b (m, r, *batch)``) solve side by side, batch-minor."""
    m = a.shape[0]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        d = jnp.sqrt(a[j, j] - sum(low[j][k] ** 2 for k in range(j)))
        low[j][j] = d
        for i in range(j + 1, m):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / d
    # each factor entry against a row of b (r, *batch): a unit axis in front, no rank promotion
    low = [[None if e is None else e[None] for e in row] for row in low]
    y = []
    for i in range(m):
        y.append((b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return jnp.stack(x)
