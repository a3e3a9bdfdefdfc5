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


# A static block pattern of a square matrix: the sizes of its row (= column) blocks and, per
# block, ``None`` where the block is dense (read from the array) or a number ``c`` where the
# block is ``c I`` whatever the array holds there (0 for a zero block). A model declares it
# for its state Jacobian so that products with it skip the blocks known at trace time.
BlockPattern = tuple[tuple[int, ...], tuple[tuple[float | None, ...], ...]]


def dense_pattern(n: int) -> BlockPattern:
    """The pattern of an ``(n, n)`` matrix with no known structure: one dense block."""
    return (n,), ((None,),)


def _cuts(sizes: tuple[int, ...]) -> list[slice]:
    edges = [0]
    for s in sizes:
        edges.append(edges[-1] + s)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _known_terms(y: jax.Array, cuts, column, axis: int):
    """``sum_k c_k y[block k]`` over a column of known blocks ``c_k I`` (``None`` if empty)."""
    terms = []
    for ck, c in zip(cuts, column, strict=True):
        if c != 0.0:
            part = jax.lax.slice_in_dim(y, ck.start, ck.stop, axis=axis)
            terms.append(part if c == 1.0 else c * part)
    return sum(terms) if terms else None


def pattern_matmul(x: jax.Array, a: jax.Array, pattern: BlockPattern) -> jax.Array:
    """``x @ a`` ``(r, n) x (n, n)`` for an ``a`` of that block ``pattern``: a column block
    with any dense block is one product with the array's columns, one of known blocks only
    is a sum of ``x``'s scaled columns (no product)."""
    sizes, blocks = pattern
    cuts = _cuts(sizes)
    columns = []
    for j, cj in enumerate(cuts):
        column = [blocks[k][j] for k in range(len(cuts))]
        if any(c is None for c in column):
            columns.append(small_matmul(x, a[:, cj]))
        else:
            known = _known_terms(x, cuts, column, axis=1)
            columns.append(jnp.zeros_like(x[:, cj]) if known is None else known)
    return columns[0] if len(columns) == 1 else jnp.concatenate(columns, axis=1)


def pattern_tmatmul(a: jax.Array, y: jax.Array, pattern: BlockPattern) -> jax.Array:
    """``a' @ y`` ``(n, n)' x (n, c)`` (``y`` ``(n,)`` too) for an ``a`` of that block
    ``pattern`` (see ``pattern_matmul``)."""
    sizes, blocks = pattern
    cuts = _cuts(sizes)
    vector = y.ndim == a.ndim - 1
    rows = []
    for j, cj in enumerate(cuts):
        column = [blocks[k][j] for k in range(len(cuts))]
        if any(c is None for c in column):
            at = jnp.swapaxes(a[:, cj], 0, 1)
            rows.append(small_matvec(at, y) if vector else small_matmul(at, y))
        else:
            known = _known_terms(y, cuts, column, axis=0)
            rows.append(jnp.zeros_like(y[cj]) if known is None else known)
    return rows[0] if len(rows) == 1 else jnp.concatenate(rows, axis=0)
