"""Single-shooting model predictive control in JAX: a box-constrained Gauss-Newton iLQR.

Notation (``H`` the horizon, ``n = 10`` states, ``m = 4`` inputs):

* ``dynamics(x, u, p) -> x'`` is the prediction model, one MPC step long
  (``piwan_jax.model.dynamics`` holds the nominal, per-stage and actuated ones); ``p`` is any pytree
  the caller threads through ``update`` (the learned disturbance estimate for PI-WAN-MPC,
  ``None`` for Nom-MPC); a model with ``staged = True`` (``HorizonDynamics``) is handed a
  ``p`` with a leading horizon axis and reads its own row at each stage. It is pluggable:
  any JAX function of that signature works; one that
  also has a method ``jacobians(x, u, p) -> (d x'/d x (10, 10), d x'/d u (10, 4))`` is
  linearised by it, any other by ``jax.jacfwd``; one that declares ``jacobian_pattern`` (a
  ``linalg.BlockPattern``: the identity, ``dt I`` and zero blocks of its state Jacobian) has
  the Riccati pass skip those blocks. A model with ``batch_minor = True`` also
  takes a trailing batch axis on every argument (``x (10, B)``, ``u (4, B)``, ``p``'s leaves);
  any other is mapped over it.
* The cost is the paper's eq. 4, ``R`` on the deviation from the flatness reference input:
  ``J = sum_{k<H} e_k' Q e_k + (u_k - u_ref_k)' R (u_k - u_ref_k) + e_H' Q_f e_H`` with
  ``e_k = x_k - x_ref_k``, subject to ``lower <= u_k <= upper``.
* One solver iteration linearises the dynamics along the current rollout (the nominal model's
  exact Jacobians written out, ``nominal.step_jacobians``, or ``jacfwd``; vmapped over the
  horizon), runs a Riccati backward pass in a ``lax.scan`` whose input bounds enter as
  an active set (inputs at a bound that the gradient pushes further out are held there), and a
  forward pass that applies the feedback law with the inputs clamped, tried for a few static
  step lengths at once. The best of them is kept only if it lowers the cost, so the cost never
  rises over iterations.

Warm start: ``update`` shifts the previous solution one step, so in closed loop one iteration
per control step reaches the cost of a fully converged solver (see ``experiments/bench_mpc.py``).
Everything is a pure function of pytrees with a static iteration count: it jits, vmaps over
batches of problems, and ``jax.grad`` flows through the iterations.

Two layouts of a batch. ``jax.vmap(update)`` over batch-major arrays ``(B, H, 4)`` is what any
JAX user would write; XLA:CPU then vectorises each 10 x 10 product of the Riccati pass along
its 10-wide minor axis. The same functions also take the batch as a trailing axis
(``(H, 4, B)``, "batch-minor"): every operation is then element-wise across the batch, which
is the vector lanes. ``update_batch`` lays a batch-major batch out that way, solves, and lays
the result back; it is plain JAX, so reverse-mode gradients flow through it as through the
vmapped solver (``tuning`` relies on it), and the two agree to float32 rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, linalg, pytrees
from piwan_jax.model import nominal
from piwan_jax.model.dynamics import ActuatedDynamics, Dynamics, nominal_dynamics

# Paper: Q = diag(10, 10, 10, 5, 5, 5, 5, 1, 1, 1), R = diag(0.1, 0.2, 0.2, 0.2).
PAPER_Q = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0, 5.0, 1.0, 1.0, 1.0)
PAPER_R = (0.1, 0.2, 0.2, 0.2)


@struct.dataclass
class Weights:
    """Diagonal cost weights (traced: new weights never recompile, and ``grad`` reaches them)."""

    q: jax.Array  # (10,) stage state weight
    r: jax.Array  # (4,) weight on u - u_ref
    qf: jax.Array  # (10,) terminal state weight

    @classmethod
    def paper(cls) -> Weights:
        """The paper's weights, with the terminal weight equal to the stage weight."""
        q = pytrees.array(PAPER_Q)
        return cls(q=q, r=pytrees.array(PAPER_R), qf=q)

    @classmethod
    def scaled(cls, q_scale, r_scale) -> Weights:
        """The paper's weights times ``q_scale`` ``(10,)`` (stage and terminal) and
        ``r_scale`` ``(4,)``: how tuned weights are stored (``tuning.LoopParams``,
        ``controllers.resolve`` reads them from ``weights.json``)."""
        scales = [pytrees.concrete(v) for v in (q_scale, r_scale)]
        if all(v is not None for v in scales):  # on the host: no compiled product
            q = pytrees.array(np.asarray(PAPER_Q) * scales[0])
            return cls(q=q, r=pytrees.array(np.asarray(PAPER_R) * scales[1]), qf=q)
        paper = cls.paper()
        q = paper.q * q_scale
        return cls(q=q, r=paper.r * r_scale, qf=q)


@struct.dataclass
class Bounds:
    """Box on the input ``u = [T, wx, wy, wz]``."""

    lower: jax.Array  # (4,)
    upper: jax.Array  # (4,)

    @classmethod
    def box(cls, thrust_max: float, rate_max=6.0, thrust_min: float = 0.0) -> Bounds:
        """Thrust in ``[thrust_min, thrust_max]`` m/s^2, each body rate within ``±rate_max``."""
        values = [pytrees.concrete(v) for v in (thrust_max, rate_max, thrust_min)]
        if all(v is not None for v in values):
            rate = np.broadcast_to(values[1], (3,))
            low = np.concatenate([[float(thrust_min)], -rate])
            high = np.concatenate([[float(thrust_max)], rate])
            return cls(lower=pytrees.array(low), upper=pytrees.array(high))
        rate = jnp.broadcast_to(jnp.asarray(rate_max, dtype=float), (3,))
        return cls(
            lower=jnp.concatenate([jnp.array([thrust_min], dtype=float), -rate]),
            upper=jnp.concatenate([jnp.array([thrust_max], dtype=float), rate]),
        )


@struct.dataclass
class MPC:
    """A tracking problem and its solver settings.

    Static fields fix the graph (changing them recompiles); ``weights``, ``bounds`` and
    ``regularization`` are traced.
    """

    weights: Weights
    bounds: Bounds
    regularization: jax.Array  # () Levenberg term added to the input Hessian
    dynamics: Dynamics = struct.field(pytree_node=False)
    horizon: int = struct.field(pytree_node=False, default=20)
    dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)
    iterations: int = struct.field(pytree_node=False, default=1)
    step_lengths: tuple[float, ...] = struct.field(pytree_node=False, default=(1.0, 0.5, 0.25))


@struct.dataclass
class MPCState:
    """What persists between control steps: the last solution, for the warm start."""

    inputs: jax.Array  # (H, 4) last solution, u_0 first
    states: jax.Array  # (H + 1, 10) its predicted states
    cost: jax.Array  # () its cost
    fallbacks: jax.Array  # () int, solves whose result was non-finite and was replaced


def is_actuated(mpc: MPC) -> bool:
    """True when the MPC's model carries the actuator states (``ActuatedDynamics``)."""
    return isinstance(mpc.dynamics, ActuatedDynamics)


def is_staged(mpc: MPC) -> bool:
    """True when the MPC's model reads its ``p`` per stage (a leading horizon axis)."""
    return bool(getattr(mpc.dynamics, "staged", False))


def make(
    dynamics: Dynamics | None = None,
    *,
    horizon: int = 20,
    dt: float = defaults.CONTROL_DT,
    iterations: int = 1,
    weights: Weights | None = None,
    bounds: Bounds | None = None,
    thrust_max: float = defaults.THRUST_MAX,
    rate_max: float = 6.0,
    regularization: float = 1e-6,
    step_lengths: tuple[float, ...] = (1.0, 0.5, 0.25),
) -> MPC:
    """Build an MPC; ``dynamics`` defaults to the nominal model at step ``dt``."""
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    if not dt > 0:
        raise ValueError(f"dt must be a positive step in seconds, got {dt!r}")
    if not step_lengths or not all(0 < a <= 1 for a in step_lengths):
        raise ValueError(f"step_lengths must be values in (0, 1], got {step_lengths!r}")
    if not thrust_max > 0 or not rate_max > 0:
        raise ValueError(
            f"thrust_max and rate_max must be positive, got {thrust_max!r}, {rate_max!r}"
        )
    if not regularization >= 0:
        raise ValueError(f"regularization must be >= 0, got {regularization!r}")
    return MPC(
        weights=Weights.paper() if weights is None else weights,
        bounds=Bounds.box(thrust_max, rate_max) if bounds is None else bounds,
        regularization=pytrees.array(regularization, dtype=float),
        dynamics=nominal_dynamics(dt) if dynamics is None else dynamics,
        horizon=int(horizon),
        dt=float(dt),
        iterations=int(iterations),
        step_lengths=tuple(float(a) for a in step_lengths),
    )


_lanes = linalg.lanes


def _unroll(nb: int) -> bool:
    """Whether a rollout is unrolled over the horizon: batch-minor, its steps are wide
    element-wise work that XLA fuses across stages once the loop is gone (2-3x on the
    forward trials at H = 20, B = 256); for one problem (and under vmap) the unrolled graph
    ran slower (0.23 against 0.165 ms per solve). The Riccati pass always stays a loop."""
    return nb > 0


def _per_problem(v: jax.Array, like: jax.Array) -> jax.Array:
    """A per-problem value ``v`` (``()`` or ``(*batch,)``) with unit axes in front to match
    ``like``'s rank (its batch axes trail)."""
    return jnp.reshape(v, (1,) * (like.ndim - v.ndim) + v.shape)


def _lane_axes(tree):
    """``vmap``'s axes of a batch-minor argument: the last of every leaf, none of a
    ``pytrees.Shared`` subtree's."""
    shared = lambda a: isinstance(a, pytrees.Shared)  # noqa: E731
    return jax.tree.map(lambda a: None if shared(a) else -1, tree, is_leaf=shared)


def _over_lanes(f, nb: int):
    """``f`` of one problem mapped over ``nb`` trailing batch axes of every argument."""
    if nb == 0:
        return f

    def mapped(*args):
        axes = tuple(_lane_axes(a) for a in args)
        g = f
        for _ in range(nb):
            g = jax.vmap(g, in_axes=axes, out_axes=-1)
        return g(*args)

    return mapped


def _model(mpc: MPC, nb: int):
    """The prediction model for arrays with ``nb`` trailing batch axes: the model itself
    when it takes them (``batch_minor = True``: the nominal and horizon models), else the
    model mapped over those axes."""
    dyn = mpc.dynamics
    return dyn if getattr(dyn, "batch_minor", False) else _over_lanes(dyn, nb)


def rollout(mpc: MPC, x0: jax.Array, inputs: jax.Array, p=None) -> jax.Array:
    """Predicted states ``(H + 1, 10)`` of ``inputs`` ``(H, 4)`` from ``x0`` (batch-minor:
    ``(H + 1, 10, B)`` of ``(H, 4, B)`` from ``(10, B)``)."""

    staged = is_staged(mpc)
    model = _model(mpc, x0.ndim - 1)

    def body(x, stage_in):
        u, pk = stage_in
        x_next = model(x, u, pk if staged else p)
        return x_next, x_next

    _, xs = jax.lax.scan(body, x0, (inputs, p if staged else None), unroll=_unroll(x0.ndim - 1))
    return jnp.concatenate([x0[None], xs])


def cost(mpc: MPC, states, inputs, x_ref, u_ref) -> jax.Array:
    """The tracking cost ``()`` of a predicted trajectory (see the module notation); ``(B,)``
    for a batch-minor batch."""
    w = mpc.weights
    nb = inputs.ndim - 2
    q, qf = _state_weights(w, states.shape[1])
    e = states - x_ref
    du = inputs - u_ref
    stage = jnp.sum(e[:-1] ** 2 * _lanes(q, nb, 1), axis=(0, 1))
    stage = stage + jnp.sum(du**2 * _lanes(w.r, nb, 1), axis=(0, 1))
    return stage + jnp.sum(e[-1] ** 2 * _lanes(qf, nb), axis=0)


def _state_weights(w: Weights, n: int) -> tuple[jax.Array, jax.Array]:
    """``(q, qf)`` for ``n`` states: the weights of ``[p, q, v]``, zero for the states a model
    adds after them (``ActuatedDynamics``' actuators, free in the cost)."""
    pad = n - w.q.shape[0]
    if pad <= 0:
        return w.q, w.qf
    zeros = jnp.zeros(pad, w.q.dtype)
    return jnp.concatenate([w.q, zeros]), jnp.concatenate([w.qf, zeros.astype(w.qf.dtype)])


_mm = linalg.small_matmul
_mv = linalg.small_matvec
_spd_solve = linalg.spd_solve


def _t(a: jax.Array) -> jax.Array:
    """The transpose of the matrix axes (the leading two; a batch trails)."""
    return jnp.swapaxes(a, 0, 1)


@struct.dataclass
class _Backward:
    """Carry of the Riccati recursion: the value function's gradient and Hessian."""

    vx: jax.Array  # (10,) (batch-minor: (10, B))
    vxx: jax.Array  # (10, 10) (batch-minor: (10, 10, B))


def _box(mpc: MPC, nb: int, dtype):
    return (
        _lanes(mpc.bounds.lower.astype(dtype), nb),
        _lanes(mpc.bounds.upper.astype(dtype), nb),
    )


def _weighted_sum(rows: list[jax.Array], weights: np.ndarray) -> jax.Array:
    """``sum_i weights[i] rows[i]`` over the weights that are not zero (to 1e-12 of the
    largest): a constant matrix's zeros cost nothing."""
    scale = max(float(np.abs(weights).max()), 1e-300)
    terms = [r * float(w) for r, w in zip(rows, weights, strict=True) if abs(w) > 1e-12 * scale]
    return sum(terms[1:], terms[0]) if terms else jnp.zeros_like(rows[0])


def _const_matmul(x: jax.Array, c: np.ndarray) -> jax.Array:
    """``x @ c``, ``x`` ``(r, k, *batch)``, ``c`` a constant ``(k, m)`` (numpy), column by
    column over ``c``'s nonzero entries (an actuator matrix is mostly zeros: each axis's
    loop is on its own)."""
    cols = [x[:, i] for i in range(c.shape[0])]
    return jnp.stack([_weighted_sum(cols, c[:, j]) for j in range(c.shape[1])], axis=1)


def _const_tmatmul(c: np.ndarray, y: jax.Array) -> jax.Array:
    """``c' @ y``, ``c`` a constant ``(k, m)``, ``y`` ``(k, ...)`` (a vector or a matrix)."""
    rows = [y[i] for i in range(c.shape[0])]
    return jnp.stack([_weighted_sum(rows, c[:, j]) for j in range(c.shape[1])])


class _Products:
    """The Riccati pass's products with the Jacobians ``a`` (of the state) and ``b`` (of the
    input): ``a' v``, ``a' Y``, ``X a``, ``b' v``, ``b' Y``, ``X b``; over the arrays, with the
    known blocks of a ``linalg.BlockPattern`` skipped."""

    def __init__(self, pattern: linalg.BlockPattern):
        self.pattern = pattern

    def at(self, a, y):
        return linalg.pattern_tmatmul(a, y, self.pattern)

    def times_a(self, x, a):
        return linalg.pattern_matmul(x, a, self.pattern)

    def bt(self, b, y):
        return (_mv if y.ndim == b.ndim - 1 else _mm)(_t(b), y)

    def times_b(self, x, b):
        return _mm(x, b)


class _ActuatedProducts(_Products):
    """``_Products`` of a model flown through linear actuators
    (``dynamics.ActuatedDynamics.structure``): ``a`` is ``(J_x, J_u)``, the inner model's
    Jacobians, and ``b`` is ``J_u``, with ``A = [[J_x, J_u Cm], [0, Ad]]`` and
    ``B = [[J_u Dm], [Bd]]``, ``Ad``, ``Bd``, ``Cm``, ``Dm`` constant. The actuators' columns
    of ``A`` are ``J_u`` times a constant (rank 4) and their rows the constant ``Ad``, mostly
    zeros, so no product touches a dense ``(n, n)`` Jacobian: exact, the same sums in
    another order."""

    def __init__(self, pattern, structure, n_inner: int):
        super().__init__(pattern)
        self.ad, self.bd, self.cm, self.dm = structure
        self.n = n_inner

    def at(self, a, y):
        jx, ju = a
        top = linalg.pattern_tmatmul(jx, y[: self.n], self.pattern)
        tail = _const_tmatmul(self.cm, super().bt(ju, y[: self.n]))
        return jnp.concatenate([top, tail + _const_tmatmul(self.ad, y[self.n :])])

    def times_a(self, x, a):
        jx, ju = a
        left = linalg.pattern_matmul(x[:, : self.n], jx, self.pattern)
        right = _const_matmul(_mm(x[:, : self.n], ju), self.cm)
        return jnp.concatenate([left, right + _const_matmul(x[:, self.n :], self.ad)], axis=1)

    def bt(self, b, y):
        return _const_tmatmul(self.dm, super().bt(b, y[: self.n])) + _const_tmatmul(
            self.bd, y[self.n :]
        )

    def times_b(self, x, b):
        return _const_matmul(_mm(x[:, : self.n], b), self.dm) + _const_matmul(
            x[:, self.n :], self.bd
        )


def _structure(mpc: MPC, nb: int):
    """The actuators' constant matrices where the Riccati pass uses them: batch-minor (for
    one problem the dense 17 x 17 products, a few fused loops, ran faster than the
    unrolled sparse ones: 0.196 against 0.200 ms per solve under the P loop)."""
    dyn = mpc.dynamics
    if nb == 0 or not isinstance(dyn, ActuatedDynamics):
        return None
    return dyn.structure


def _products(mpc: MPC, n: int, nb: int) -> _Products:
    dyn = mpc.dynamics
    structure = _structure(mpc, nb)
    if structure is not None:
        inner = getattr(dyn.inner, "jacobian_pattern", None)
        return _ActuatedProducts(inner or linalg.dense_pattern(nominal.STATE_DIM), structure,
                                 nominal.STATE_DIM)  # fmt: skip
    pattern = getattr(dyn, "jacobian_pattern", None) or linalg.dense_pattern(n)
    return _Products(pattern)


def _riccati(mpc: MPC, states, inputs, x_ref, u_ref, jac_x, jac_u):
    """Feed-forward ``k (H, 4)`` and feedback ``K (H, 4, 10)`` of one Gauss-Newton step
    (``jac_x``, ``jac_u`` as ``_jacobians`` gives them)."""
    w = mpc.weights
    dtype = inputs.dtype
    nb = inputs.ndim - 2
    lo, hi = _box(mpc, nb, dtype)
    m = inputs.shape[1]
    eye = _lanes(jnp.eye(m, dtype=dtype), nb)
    mu = mpc.regularization.astype(dtype)
    wq, wqf = _state_weights(w, states.shape[1])
    q2, r2 = _lanes(2.0 * wq, nb), _lanes(2.0 * w.r, nb)
    q_hess = _lanes(jnp.diag(2.0 * wq), nb)
    r_hess = _lanes(jnp.diag(2.0 * w.r) + mu * jnp.eye(m, dtype=dtype), nb)

    ops = _products(mpc, states.shape[1], nb)

    def body(carry: _Backward, stage):
        x, u, xr, ur, a, b = stage
        qx = q2 * (x - xr) + ops.at(a, carry.vx)
        qu = r2 * (u - ur) + ops.bt(b, carry.vx)
        vxx_b = ops.times_b(carry.vxx, b)
        qxx = q_hess + ops.at(a, ops.times_a(carry.vxx, a))
        quu = r_hess + ops.bt(b, vxx_b)
        qux = ops.times_a(_t(vxx_b), a)  # B' V A, V symmetric
        # Active set of the box: an input at a bound whose gradient points out stays there.
        held = ((u <= lo) & (qu > 0)) | ((u >= hi) & (qu < 0))
        free = (~held).astype(u.dtype)
        quu_free = quu * free[:, None] * free[None, :] + eye * (1.0 - free)[None, :]
        rhs = jnp.concatenate([(qu * free)[:, None], qux * free[:, None]], axis=1)
        sol = -_spd_solve(quu_free, rhs)
        k, gain = sol[:, 0], sol[:, 1:]
        # The value function's update reduces to these because the step is the exact
        # minimiser on the free inputs (and zero on the held ones): K' Quu k = -Qux' k and
        # K' Quu K = -K' Qux there, so those terms of the general form cancel.
        vx = qx + _mv(_t(gain), qu)
        vxx = qxx + _mm(_t(qux), gain)
        return _Backward(vx=vx, vxx=0.5 * (vxx + _t(vxx))), (k, gain)

    e_h = states[-1] - x_ref[-1]
    vxx_h = jnp.broadcast_to(_lanes(jnp.diag(2.0 * wqf), nb), (e_h.shape[0],) + e_h.shape)
    terminal = _Backward(vx=_lanes(2.0 * wqf, nb) * e_h, vxx=vxx_h.astype(states.dtype))
    stages = (states[:-1], inputs, x_ref[:-1], u_ref, jac_x, jac_u)
    _, (k, gain) = jax.lax.scan(body, terminal, stages, reverse=True)
    return k, gain


def _forward(mpc: MPC, x0, states, inputs, k, gain, alpha, p):
    """Closed-loop rollout of the feedback law with step length ``alpha``, inputs clamped."""

    staged = is_staged(mpc)
    nb = x0.ndim - 1
    model = _model(mpc, nb)
    lo, hi = _box(mpc, nb, inputs.dtype)

    def body(x, stage_in):
        x_bar, u_bar, k_t, gain_t, pk = stage_in
        u = u_bar + alpha * k_t + _mv(gain_t, x - x_bar)
        u = jnp.clip(u, lo, hi)
        x_next = model(x, u, pk if staged else p)
        return x_next, (x_next, u)

    stages = (states[:-1], inputs, k, gain, p if staged else None)
    _, (xs, us) = jax.lax.scan(body, x0, stages, unroll=_unroll(nb))
    return jnp.concatenate([x0[None], xs]), us


def linearize(mpc: MPC, states: jax.Array, inputs: jax.Array, p=None):
    """Jacobians ``(H, 10, 10)`` and ``(H, 10, 4)`` of the model along ``states[k]``,
    ``inputs[k]``: the model's own ``jacobians`` where it has one, else ``jax.jacfwd``
    (batch-minor: ``(H, 10, 10, B)``, ``(H, 10, 4, B)``)."""
    dyn = mpc.dynamics
    own = getattr(dyn, "jacobians", None)
    staged = is_staged(mpc)
    if own is None or not getattr(dyn, "batch_minor", False):
        # jacfwd, and a model of one problem, see one problem: map them over the lanes
        if own is None:
            own = jax.jacfwd(lambda x, u, pk: dyn(x, u, pk), argnums=(0, 1))
        own = _over_lanes(own, states.ndim - 2)
    if staged:
        return jax.vmap(own)(states, inputs, p)
    return jax.vmap(lambda x, u: own(x, u, p))(states, inputs)


@struct.dataclass
class _Iterate:
    """Carry of the solver loop: the current trajectory and its cost."""

    states: jax.Array  # (H + 1, 10) (batch-minor: (H + 1, 10, B))
    inputs: jax.Array  # (H, 4) (batch-minor: (H, 4, B))
    cost: jax.Array  # () (batch-minor: (B,))


def _pick(index: jax.Array, options: jax.Array) -> jax.Array:
    """``options[index]`` per problem, ``options`` ``(A, ...)``: a chain of selects rather
    than a gather, so that a batch-minor batch picks lane by lane (and a non-finite option
    that is not picked never reaches the result)."""
    out = options[0]
    for j in range(1, options.shape[0]):
        out = jnp.where(_per_problem(index == j, out), options[j], out)
    return out


def _jacobians(mpc: MPC, states: jax.Array, inputs: jax.Array, p=None):
    """What the Riccati pass reads: ``linearize``'s Jacobians, or for a model flown through
    linear actuators whose structure it may use (``_ActuatedProducts``) the inner model's,
    ``((J_x (H, 10, 10), J_u (H, 10, 4)), J_u)``."""
    dyn = mpc.dynamics
    if _structure(mpc, states.ndim - 2) is None:
        return linearize(mpc, states, inputs, p)
    own = dyn.inner_jacobians
    if not dyn.batch_minor:
        own = _over_lanes(own, states.ndim - 2)
    if is_staged(mpc):
        jx, ju = jax.vmap(own)(states, inputs, p)
    else:
        jx, ju = jax.vmap(lambda x, u: own(x, u, p))(states, inputs)
    return (jx, ju), ju


def _iteration(mpc: MPC, it: _Iterate, x_ref, u_ref, p) -> _Iterate:
    jac_x, jac_u = _jacobians(mpc, it.states[:-1], it.inputs, p)
    k, gain = _riccati(mpc, it.states, it.inputs, x_ref, u_ref, jac_x, jac_u)
    x0 = it.states[0]
    alphas = jnp.asarray(mpc.step_lengths, dtype=it.inputs.dtype)

    def trial(alpha):
        xs, us = _forward(mpc, x0, it.states, it.inputs, k, gain, alpha, p)
        return xs, us, cost(mpc, xs, us, x_ref, u_ref)

    xs, us, costs = jax.vmap(trial)(alphas)
    best = jnp.argmin(jnp.where(jnp.isfinite(costs), costs, jnp.inf), axis=0)
    best_cost = _pick(best, costs)
    better = best_cost < it.cost
    return _Iterate(
        states=jnp.where(_per_problem(better, it.states), _pick(best, xs), it.states),
        inputs=jnp.where(_per_problem(better, it.inputs), _pick(best, us), it.inputs),
        cost=jnp.where(better, best_cost, it.cost),
    )


def clamp(mpc: MPC, inputs: jax.Array) -> jax.Array:
    """``inputs`` ``(H, 4)`` (batch-minor: ``(H, 4, *batch)``) clipped into the box."""
    nb = inputs.ndim - 2
    lo, hi = _box(mpc, nb, inputs.dtype)
    return jnp.clip(inputs, lo[None], hi[None])


def solve(mpc: MPC, x0, x_ref, u_ref, inputs, p=None) -> MPCState:
    """Improve ``inputs`` ``(H, 4)`` for the problem from ``x0`` ``(10,)`` tracking
    ``x_ref`` ``(H + 1, 10)`` and ``u_ref`` ``(H, 4)`` with ``mpc.iterations`` iterations.

    Batch-minor: every array takes a trailing batch axis (``x0 (10, B)``, ``inputs (H, 4, B)``,
    each leaf of ``p`` too) and the problems are solved side by side in the vector lanes;
    ``update_batch`` lays a batch-major batch out that way."""
    inputs = clamp(mpc, inputs)
    states = rollout(mpc, x0, inputs, p)
    it = _Iterate(states=states, inputs=inputs, cost=cost(mpc, states, inputs, x_ref, u_ref))

    def body(it, _):
        return _iteration(mpc, it, x_ref, u_ref, p), None

    it, _ = jax.lax.scan(body, it, None, length=mpc.iterations)
    return MPCState(
        inputs=it.inputs,
        states=it.states,
        cost=it.cost,
        fallbacks=jnp.zeros(it.cost.shape, jnp.int32),
    )


def init(mpc: MPC, x0, u_ref=None, p=None) -> MPCState:
    """A first warm start: the reference inputs ``(H, 4)`` (hover when omitted), rolled out."""
    if u_ref is None:
        u_ref = jnp.tile(nominal.hover_input().astype(x0.dtype), (mpc.horizon, 1))
    inputs = clamp(mpc, u_ref)
    states = rollout(mpc, x0, inputs, p)
    batch = x0.shape[1:]
    return MPCState(
        inputs=inputs,
        states=states,
        cost=jnp.full(batch, jnp.inf, dtype=x0.dtype),
        fallbacks=jnp.zeros(batch, jnp.int32),
    )


def shift(inputs: jax.Array, steps: float = 1.0) -> jax.Array:
    """The warm start ``(H, m)`` for a solve ``steps`` MPC steps later: the solution read
    ``steps`` further on (linear interpolation, so a control period shorter than the MPC
    step works too), the last row held past the end. ``steps=1`` drops ``u_0``. Works on
    any ``(K, ...)`` sequence, the predicted states ``(H + 1, 10)`` too."""
    if steps == 1.0:
        return jnp.concatenate([inputs[1:], inputs[-1:]])
    h = inputs.shape[0]
    pos = jnp.clip(jnp.arange(h) + steps, 0.0, h - 1.0)
    lo = jnp.floor(pos).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, h - 1)
    frac = (pos - lo).reshape((h,) + (1,) * (inputs.ndim - 1))
    return (1.0 - frac) * inputs[lo] + frac * inputs[hi]


def update(mpc: MPC, state: MPCState, x, x_ref, u_ref, p=None, *, steps: float = 1.0):
    """One control step: ``(u (4,), new_state)``.

    ``state`` holds the previous solution; it is shifted by ``steps`` MPC steps (the time
    since that solve over ``mpc.dt``: 1 when the MPC runs at its own step, 0 to reuse it as
    it is) to warm-start this one. A non-finite solution is replaced by the warm start itself
    (and counted in ``fallbacks``), so one bad step never poisons the loop; the state then
    holds the shifted inputs and the shifted predicted states of the last good solution, and
    a cost of ``inf`` (unknown: the next solve recomputes it from its own rollout).
    """
    warm = shift(state.inputs, steps)
    new = solve(mpc, x, x_ref, u_ref, warm, p)
    ok = jnp.all(jnp.isfinite(new.inputs), axis=(0, 1)) & jnp.isfinite(new.cost)
    finite = _per_problem(jnp.all(jnp.isfinite(warm), axis=(0, 1)), warm)
    safe_warm = jnp.where(finite, warm, u_ref)
    inputs = jnp.where(_per_problem(ok, warm), new.inputs, clamp(mpc, safe_warm))
    new = new.replace(
        inputs=inputs,
        states=jnp.where(_per_problem(ok, new.states), new.states, shift(state.states, steps)),
        cost=jnp.where(ok, new.cost, jnp.asarray(jnp.inf, new.cost.dtype)),
        fallbacks=state.fallbacks + (~ok).astype(jnp.int32),
    )
    return inputs[0], new


def to_minor(tree):
    """Every leaf's leading (batch) axis moved last: batch-major to batch-minor (a
    ``pytrees.Shared`` subtree, which has no batch axis, left as it is)."""
    return pytrees.map_unshared(lambda a: jnp.moveaxis(a, 0, -1), tree)


def to_major(tree):
    """Every leaf's last (batch) axis moved first: batch-minor to batch-major (a
    ``pytrees.Shared`` subtree left as it is)."""
    return pytrees.map_unshared(lambda a: jnp.moveaxis(a, -1, 0), tree)


def update_batch(mpc: MPC, state: MPCState, x, x_ref, u_ref, p=None, *, steps: float = 1.0):
    """``jax.vmap(update)`` over a batch-major batch (``x (B, 10)``, ``x_ref (B, H + 1, 10)``,
    ``u_ref (B, H, 4)``, ``state`` and ``p`` with a leading ``B``; a ``pytrees.Shared``
    subtree of ``p`` without it, shared by every problem), solved batch-minor:
    ``(u (B, 4), new_state)``, equal to the vmapped solver to float32 rounding and faster
    from a few dozen problems on (``mpc_controller.MPCController.batch_minor_from``)."""
    u, new = update(
        mpc, to_minor(state), to_minor(x), to_minor(x_ref), to_minor(u_ref), to_minor(p),
        steps=steps,
    )  # fmt: skip
    return to_major(u), to_major(new)
