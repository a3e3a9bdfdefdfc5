"""One episode: any controller on any plant, one batched step scanned over control steps.

``episode(plant, controller, scenarios, steps=N)`` is one ``lax.scan`` over time of a
*batched* step: the observation, the controller, the actuation and the plant are each
mapped over the batch inside the step (a single episode is a batch of one, flown unmapped:
``pytrees.map_batch``); a controller that brings a ``step_batch`` is called on the whole
batch instead (where a batch-minor solver plugs in). The step sees the controller only
through ``types.Controller`` and the plant only through ``plant.init`` /
``plant.step`` / ``plant.privileged``: there is no branch on the controller's kind or the
plant's backend here.

A sensing profile is wired into a loop by ``sim.sensing.with_sensing`` (its hooks, and its
onboard settings applied by the controller to itself), before the episode is built.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from piwan_jax.base import pytrees
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control.types import (
    DEFAULT_HOOKS,
    ControlInfo,
    Hooks,
    Observation,
    Reference,
    batched_step,
    controller_traits,
    reference_points,
)
from piwan_jax.loop.scenarios import Scenario, start_state
from piwan_jax.model import nominal
from piwan_jax.sim import plant as plant_lib


@struct.dataclass
class FlightResult:
    """Episodes: what flew, what was asked, and how far apart they were (a batch adds a
    leading axis to every field)."""

    times: jax.Array  # (N,) s since t0, at the start of each control step
    positions: jax.Array  # (N, 3) m, true position at the start of each step
    references: jax.Array  # (N, 3) m
    states: jax.Array  # (N, 10) true state at the start of each step
    inputs: jax.Array  # (N, 4) u = [T, w] as the plant received it
    accel: jax.Array  # (N, 3) m/s^2, true mean acceleration of each step (the label)
    wind: jax.Array  # (N, 3) m/s
    rmse: jax.Array  # () m, position RMSE over the episode
    max_error: jax.Array  # () m, largest position error
    cost: jax.Array  # () sum of e'Qe + du'R du over the episode, the flying MPC's Q and R
    fallbacks: jax.Array  # () int, control steps whose MPC solve was non-finite and replaced
    # (N, 3) m/s^2: the acceleration the MPC added to f_nom, correction + Λ f_w (0 for nom)
    disturbance: jax.Array
    # What the controller was told (the true values under ``ideal`` sensing):
    observed_states: jax.Array  # (N, 10) the state estimate at the start of each step
    observed_accel: jax.Array  # (N, 3) m/s^2, the acceleration estimate of the step before
    # (N, 3) rad/s^2: the moment on the body the controller's moment observer estimated (0
    # for one without)
    moment: jax.Array
    # the ``controllers.ControllerSpec`` a named controller was resolved to (``track`` and
    # ``track_many`` set it; ``spec.record()`` says what it read); None from ``run``
    spec: Any = struct.field(pytree_node=False, default=None)


@struct.dataclass
class _Record:
    """One step of one episode, as recorded."""

    x: jax.Array  # (10,)
    x_ref: jax.Array  # (10,)
    u_ref: jax.Array  # (4,)
    u: jax.Array  # (4,) as applied
    accel: jax.Array  # (3,)
    wind: jax.Array  # (3,)
    disturbance: jax.Array  # (3,)
    moment: jax.Array  # (3,)
    fallback: jax.Array  # ()
    x_obs: jax.Array  # (10,)
    accel_obs: jax.Array  # (3,)


@struct.dataclass
class LoopState:
    """The carry of the episode scan; every leaf has a leading batch axis ``(B, ...)``."""

    plant: plant_lib.PlantState
    last: plant_lib.StepOutput  # the step just flown (zeros before the first)
    controller: Any
    observation: Any
    actuation: Any


@struct.dataclass
class _Decision:
    """What the first half of a step decided, handed to the actuation and the plant."""

    u: jax.Array  # (4,) the command
    controller: Any  # the controller's new state
    info: ControlInfo
    observation: Observation  # what the controller was told
    observation_carry: Any  # the observation hook's new carry


def _stride(preview_dt: float, dt: float) -> int | None:
    """Control periods between preview points when it is a whole number, else ``None``."""
    ratio = preview_dt / dt
    stride = int(round(ratio))
    return stride if stride >= 1 and abs(ratio - stride) <= 1e-9 else None


def reference_table(trajectory, t0, *, horizon: int, stride: int, dt: float, steps: int):
    """The ``Reference`` on the episode's grid (``steps + stride H`` points), evaluated once
    before the scan: flatness needs the trajectory's third derivative, and evaluating
    ``H + 1`` points at every step cost about a tenth of a batched Nom-MPC step."""
    return reference_points(trajectory, t0 + dt * jnp.arange(steps + stride * horizon))


def reference_at(trajectory, t0, table, k, *, horizon: int, stride, dt, preview_dt):
    """The ``Reference`` of control step ``k``: a slice of ``table`` when the preview step is
    a whole number of control periods (``stride``), else evaluated at its own times."""
    if stride is None:
        return reference_points(trajectory, t0 + k * dt + preview_dt * jnp.arange(horizon + 1))
    span = stride * horizon + 1
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, k, span)[::stride], table)


def _zero_output(plant: plant_lib.Plant, ps, hooks: Hooks) -> plant_lib.StepOutput:
    """A ``StepOutput`` of zeros shaped like the plant's (the 'last step' before the first).
    Built field by field: tracing a whole plant step for its shape (``eval_shape``) cost
    about 2 s of every MJX episode's first trace; only the sample hook's output is traced."""
    samples = None
    if hooks.sample is not None:
        sub = plant_lib.Substep(
            qpos=ps.qpos, qvel=ps.qvel, accel=jnp.zeros(3, ps.qvel.dtype),
            dt=jnp.asarray(plant.params.physics_dt, ps.qvel.dtype),
        )  # fmt: skip
        shape = jax.eval_shape(hooks.sample, sub)
        n = plant.samples_per_step
        samples = jax.tree.map(lambda s: jnp.zeros((n, *s.shape), s.dtype), shape)
    vel_dtype = ps.qvel.dtype
    return plant_lib.StepOutput(
        x=plant_lib.state_of(ps),
        accel=jnp.zeros(3, vel_dtype),
        wind=jnp.zeros(3, vel_dtype),
        rotor=ps.rotor,
        samples=samples,
    )


# Over 80 lines, one of three: the step is one closure over the episode's static settings,
# and cutting it would thread a dozen of them through every piece of the scan body.
def episode(
    plant: plant_lib.Plant,
    controller,
    scenarios: Scenario,
    *,
    steps: int,
    hooks: Hooks = DEFAULT_HOOKS,
) -> FlightResult:
    """Fly a batch of ``scenarios`` (leading axis ``B``) for ``steps`` control steps with
    ``controller`` (a ``types.Controller``): one ``lax.scan`` over time of a step
    mapped over the batch. Pure (jit, grad and shard it from outside); the result has a
    leading batch axis ``(B, ...)``."""
    dt = plant.params.control_dt
    traits = controller_traits(controller, dt)
    stride = _stride(traits.preview_dt, dt)
    ref_kw = dict(horizon=traits.horizon, stride=stride, dt=dt)
    batch = jax.tree.leaves(scenarios.t0)[0].shape[0]
    # A controller whose commands land ``lead`` seconds late previews the reference from
    # then on; the record still compares the vehicle with the reference of its own instant.
    lead = traits.lead

    def table_of(sc: Scenario):
        if stride is None:
            return None
        return reference_table(sc.trajectory, sc.t0 + lead, steps=steps, **ref_kw)

    def reference(sc, table, k):
        return reference_at(
            sc.trajectory, sc.t0 + lead, table, k, preview_dt=traits.preview_dt, **ref_kw
        )

    def init_one(sc: Scenario, table) -> LoopState:
        x0 = start_state(sc)
        ps = plant_lib.init(plant, x0, sc.wind)
        ref0 = reference(sc, table, 0)
        k_obs, _ = jax.random.split(sc.key)
        return LoopState(
            plant=ps,
            last=_zero_output(plant, ps, hooks),
            controller=controller.init(x0, ref0),
            observation=hooks.observation.init(x0, k_obs),
            actuation=hooks.actuation.init(ref0.inputs[0]),
        )

    def sense(ls: LoopState, sc: Scenario, table, k):
        key = jax.random.fold_in(sc.key, k)
        obs, obs_carry = hooks.observation(ls.observation, ls.plant, ls.last, key)
        if traits.extra_fields:  # the plant's privileged data, asked for by name
            extra = plant_lib.privileged(
                traits.extra_fields,
                ls.plant,
                sc.wind,
                sc.mass_scale,
                sc.drag_scale,
                params=plant.params,
            )
            obs = obs.replace(**extra)
        return obs, obs_carry, reference(sc, table, k)

    def actuate(ls: LoopState, sc: Scenario, ref: Reference, d: _Decision, k):
        u_plant, act = hooks.actuation(ls.actuation, d.u)
        ps, out = plant_lib.step(
            plant, ls.plant, u_plant, sc.wind, sc.mass_scale, sc.drag_scale, sample=hooks.sample
        )
        if lead == 0:
            x_ref, u_ref = ref.states[0], ref.inputs[0]
        else:
            x_ref, u_ref = sc.trajectory.reference(sc.t0 + k * dt)
        record = _Record(
            x=plant_lib.state_of(ls.plant),
            x_ref=x_ref,
            u_ref=u_ref,
            u=u_plant if u_plant.ndim == 1 else jnp.mean(u_plant, axis=0),
            accel=out.accel,
            wind=out.wind,
            disturbance=d.info.disturbance,
            moment=jnp.zeros_like(d.info.disturbance) if d.info.moment is None else d.info.moment,
            fallback=d.info.fallback,
            x_obs=d.observation.x,
            accel_obs=d.observation.accel,
        )
        new = LoopState(
            plant=ps, last=out, controller=d.controller, observation=d.observation_carry,
            actuation=act,
        )  # fmt: skip
        return new, record

    control = batched_step(controller)
    sense_all = pytrees.map_batch(sense, in_axes=(0, 0, 0, None))
    actuate_all = pytrees.map_batch(actuate, in_axes=(0, 0, 0, 0, None))
    tables = pytrees.map_batch(table_of)(scenarios)
    carry = pytrees.map_batch(init_one)(scenarios, tables)

    def body(carry: LoopState, k):
        obs, obs_carry, ref = sense_all(carry, scenarios, tables, k)
        u, ctrl, info = control(carry.controller, obs, ref)
        decided = _Decision(
            u=u, controller=ctrl, info=info, observation=obs, observation_carry=obs_carry
        )
        return actuate_all(carry, scenarios, ref, decided, k)

    _, records = jax.lax.scan(body, carry, jnp.arange(steps))
    records = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), records)  # (B, N, ...)
    weights_of = getattr(controller, "cost_weights", None)
    weights = mpc_lib.Weights.paper() if weights_of is None else weights_of()
    times = jnp.broadcast_to(dt * jnp.arange(steps), (batch, steps))
    return pytrees.map_batch(lambda r, t: _result(r, t, weights))(records, times)


def _result(r: _Record, times, weights: mpc_lib.Weights) -> FlightResult:
    err = jnp.linalg.norm(r.x[:, nominal.POS] - r.x_ref[:, nominal.POS], axis=-1)
    cost = jnp.sum((r.x - r.x_ref) ** 2 * weights.q[None]) + jnp.sum(
        (r.u - r.u_ref) ** 2 * weights.r[None]
    )
    return FlightResult(
        times=times,
        positions=r.x[:, nominal.POS],
        references=r.x_ref[:, nominal.POS],
        states=r.x,
        inputs=r.u,
        accel=r.accel,
        wind=r.wind,
        rmse=jnp.sqrt(jnp.mean(err**2)),
        max_error=err.max(),
        cost=cost,
        fallbacks=jnp.sum(r.fallback),
        disturbance=r.disturbance,
        moment=r.moment,
        observed_states=r.x_obs,
        observed_accel=r.accel_obs,
    )


# --- the jitted routes ------------------------------------------------------------------------


def _typed_episode(plant, controller, scenarios, *, steps, hooks, controller_type):
    # ``controller_type`` only keys the compiled graph: a flax subclass (say, one that adds a
    # ``step_batch``) flattens to a tree equal to its base class's, so without the type the
    # two would share one traced episode.
    del controller_type
    return episode(plant, controller, scenarios, steps=steps, hooks=hooks)


_episode_typed_jit = jax.jit(_typed_episode, static_argnames=("steps", "hooks", "controller_type"))


def episode_jit(plant, controller, scenarios, *, steps: int, hooks: Hooks = DEFAULT_HOOKS):
    """``episode`` jitted, one compiled graph per controller type, step count and hooks."""
    return _episode_typed_jit(
        plant, controller, scenarios, steps=steps, hooks=hooks, controller_type=type(controller)
    )


@functools.lru_cache(maxsize=32)
def episode_fn(steps: int, hooks: Hooks, controller_type):
    """The episode with its static settings bound, as ``graphs.call`` exports it."""
    del controller_type  # a key only (see ``_typed_episode``)
    return jax.jit(functools.partial(episode, steps=steps, hooks=hooks))
