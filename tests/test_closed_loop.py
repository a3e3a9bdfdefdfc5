"""Closed loops: Nom-MPC on the plant, batching, recompilation and gradients."""

import numpy as np
import pytest
from conftest import LONG_S, SHORT_S

import piwan_jax as pw
from piwan_jax.control import controllers, mpc_controller, types
from piwan_jax.control import flatness as flatness_lib
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop import scenarios as scenarios_lib


@pytest.mark.usefixtures("mjx_plant")
def test_nom_mpc_tracks_all_seven_in_still_air_and_wind_pushes_it_off(mjx_plant):
    names = pw.trajectories.names()
    trajs = [pw.trajectories.get(n) for n in names]
    winds = [pw.wind.still()] * len(names) + [pw.wind.constant(5.0, 0.0)] * len(names)
    # 10 s of each (half the episode, every shape already flown through): CI budget.
    result = cl.track_many("nom", trajs + trajs, winds, plant=mjx_plant, seconds=10.0)
    rmse = np.asarray(result.rmse)
    still, windy = rmse[: len(names)], rmse[len(names) :]
    # Still air: what is left is the rotor and parasitic drag the nominal model omits.
    assert np.all(still < 0.15), dict(zip(names, still.round(3), strict=True))
    assert np.all(windy > 2.0 * still)  # the paper's Nom-MPC row: wind pushes it off
    m = mpc_controller.default_mpc(mjx_plant)
    u = np.asarray(result.inputs)
    assert np.all(u >= np.asarray(m.bounds.lower)) and np.all(u <= np.asarray(m.bounds.upper))
    assert int(np.asarray(result.fallbacks).sum()) == 0


@pytest.mark.slow  # seven 20 s episodes on a plant of its own (11 s): a diagnosis, not a golden
def test_nom_mpc_meets_five_cm_in_still_air_without_the_unmodelled_drag():
    """Nom-MPC tracks all seven within 5 cm in still air once the plant's drag is removed:
    motor lag, the inner rate loop and the MPC's own approximation leave 0.4-1.7 cm (MJX,
    20 s), so the 10-14 cm with the plant's drag are the drag the nominal model omits. The
    twin stands in for MJX here (they agree to 2e-7 m; see test_plant)."""
    import dataclasses

    params = dataclasses.replace(pw.model.vehicle.QuadParams(), rotor_drag=0.0, cda=(0.0, 0.0, 0.0))
    plant = pw.plant.make("jax", params)
    names = pw.trajectories.names()
    result = cl.track_many(
        "nom", [pw.trajectories.get(n) for n in names], [pw.wind.still()] * len(names), plant=plant
    )
    rmse = np.asarray(result.rmse)
    assert np.all(rmse <= 0.05), dict(zip(names, rmse.round(4), strict=True))
    assert int(np.asarray(result.fallbacks).sum()) == 0


def test_vmapped_closed_loops_equal_individual_runs(twin_plant):
    trajs = [pw.trajectories.get("circle"), pw.trajectories.get("lemniscate_e")]
    winds = [pw.wind.dryden((3.0, -1.0, 0.0), 0.8, seed=3), pw.wind.constant(0.0, 4.0)]
    batch = cl.track_many(
        "nom", trajs, winds, plant=twin_plant, mass_scales=[1.0, 1.2], seconds=LONG_S
    )
    for i, (traj, wind, mass) in enumerate(zip(trajs, winds, [1.0, 1.2], strict=True)):
        one = cl.track("nom", traj, wind, plant=twin_plant, mass_scale=mass, seconds=LONG_S)
        np.testing.assert_allclose(batch.states[i], one.states, atol=1e-5)
        np.testing.assert_allclose(batch.rmse[i], one.rmse, rtol=1e-5)


def test_second_call_with_new_data_does_not_recompile(twin_plant, traced_episodes):
    kw = dict(plant=twin_plant, seconds=SHORT_S)
    cl.track("nom", pw.trajectories.get("circle"), pw.wind.constant(1.0, 0.0), **kw)
    size = pw.loop.episode._episode_typed_jit._cache_size()
    cl.track(
        "nom",
        pw.trajectories.get("spiral"),
        pw.wind.dryden((2.0, 1.0, 0.0), 0.5, 7),
        mass_scale=1.1,
        drag_scale=0.8,
        mpc=mpc_controller.default_mpc(twin_plant),
        **kw,
    )
    assert pw.loop.episode._episode_typed_jit._cache_size() == size


# The closed-loop gradient against finite differences (MPC weights, Λ, window weights)
# lives in test_tuning.py.


def test_track_rejects_bad_arguments(twin_plant):
    traj = pw.trajectories.get("circle")
    with pytest.raises(ValueError, match="unknown controller"):
        cl.track("pid", traj, plant=twin_plant)
    with pytest.raises(ValueError, match="correction"):
        cl.track("nom", traj, plant=twin_plant, correction=[1.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="trajectories and winds"):
        cl.track_many("nom", [traj], [], plant=twin_plant)


@pytest.mark.parametrize("mpc_dt", [0.02, 0.04, 0.05])
def test_the_episodes_reference_equals_the_horizon_reference(mpc_dt):
    """The episode's precomputed reference table (MPC step a multiple of the control
    period) and its per-step fallback (0.05 s over 0.02 s), as the episode slices them, both
    give the trajectory's own reference at each horizon point."""
    import jax
    import jax.numpy as jnp

    from piwan_jax.loop import episode as episode_lib

    traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate_t"))
    h, dt, t0, steps = 8, 0.02, 1.5, 40
    stride = episode_lib._stride(mpc_dt, dt)
    assert (stride is None) == (mpc_dt == 0.05)
    kw = dict(horizon=h, stride=stride, dt=dt)
    table = None
    if stride is not None:
        table = episode_lib.reference_table(traj, t0, steps=steps, **kw)

    @jax.jit
    def at(k):
        ref = episode_lib.reference_at(traj, t0, table, k, preview_dt=mpc_dt, **kw)
        return ref.states, ref.inputs

    for k in (0, 7, 39):
        x_ref, u_ref = at(jnp.asarray(k))
        times = t0 + dt * k + mpc_dt * jnp.arange(h + 1)
        want_x, want_u = jax.vmap(traj.reference)(times)
        assert x_ref.shape == (9, 10) and u_ref.shape == (9, 4)
        np.testing.assert_allclose(x_ref, want_x, atol=2e-5)
        np.testing.assert_allclose(u_ref, want_u, atol=2e-4)


def test_a_scenario_starts_late_and_off_its_reference(twin_plant):
    """``t0`` starts the episode on the reference at that time; ``x0_offset`` starts it off
    the reference by exactly the offset (position), and the MPC pulls it back."""
    traj = pw.trajectories.get("lemniscate")
    offset = np.zeros(10)
    offset[:3] = (0.3, -0.2, 0.1)
    result = cl.track("nom", traj, plant=twin_plant, t0=4.0, x0_offset=offset, seconds=LONG_S)
    x_ref0 = np.asarray(traj.reference(4.0)[0])
    np.testing.assert_allclose(result.references[0], x_ref0[:3], atol=1e-6)
    np.testing.assert_allclose(result.positions[0] - x_ref0[:3], offset[:3], atol=1e-6)
    on_ref = cl.track("nom", traj, plant=twin_plant, t0=4.0, seconds=LONG_S)
    gap = np.linalg.norm(np.asarray(result.positions - on_ref.positions), axis=1)
    assert gap[0] == pytest.approx(np.linalg.norm(offset[:3]), rel=1e-5)
    assert gap[-1] < 0.5 * gap[0]  # the MPC flies the offset out
    with pytest.raises(ValueError, match="t0 must be"):
        cl.track("nom", traj, plant=twin_plant, t0=25.0)
    with pytest.raises(ValueError, match="x0_offset"):
        cl.track("nom", traj, plant=twin_plant, x0_offset=[0.1, 0.2])
    # a batch takes one offset per episode
    both = cl.track_many(
        "nom", [traj, traj], [None, None], plant=twin_plant, seconds=0.2,
        x0_offsets=[offset, np.zeros(10)],
    )  # fmt: skip
    ref = np.asarray(both.references[:, 0])
    np.testing.assert_allclose(both.positions[:, 0] - ref, [offset[:3], np.zeros(3)], atol=1e-6)
    with pytest.raises(ValueError, match="one offset per episode"):
        cl.track_many("nom", [traj], [None], plant=twin_plant, x0_offsets=[offset, offset])


def test_cost_uses_the_weights_of_the_mpc_that_flew(twin_plant):
    """``FlightResult.cost`` sums e'Qe + du'R du with the flying MPC's own Q and R."""
    import jax

    traj = pw.trajectories.get("circle")
    paper = pw.control.mpc.Weights.paper()
    heavy = pw.control.mpc.Weights(q=3.0 * paper.q, r=0.5 * paper.r, qf=3.0 * paper.q)
    m = mpc_controller.default_mpc(twin_plant, weights=heavy)
    result = cl.track("nom", traj, (3.0, 0.0), plant=twin_plant, mpc=m, seconds=LONG_S)
    x_ref, u_ref = jax.vmap(traj.reference)(result.times)
    e = np.asarray(result.states) - np.asarray(x_ref)
    du = np.asarray(result.inputs) - np.asarray(u_ref)
    want = np.sum(e**2 * np.asarray(heavy.q)) + np.sum(du**2 * np.asarray(heavy.r))
    assert float(result.cost) == pytest.approx(want, rel=1e-4)
    with_paper = np.sum(e**2 * np.asarray(paper.q)) + np.sum(du**2 * np.asarray(paper.r))
    assert abs(float(result.cost) - with_paper) > 0.1 * with_paper


@pytest.mark.slow  # four hooked loops of 1.5 s, four graphs: the slow tier
def test_hooks_form_the_observation_delay_the_commands_and_sample_substeps(twin_plant):
    """The step's three hooks: a per-substep sample (its mean acceleration over the control
    step equals the step's label), an actuation path (a one-step delay shifts the applied
    inputs by one step) and an observation (a biased position estimate moves the vehicle
    by the bias)."""
    import dataclasses

    import jax.numpy as jnp

    traj = pw.trajectories.get("spiral")
    ctrl = controllers.mpc_controller("nom", twin_plant)
    sc = [scenarios_lib.scenario(traj, (4.0, 1.0))]
    ideal = cl.run(twin_plant, ctrl, sc, seconds=1.5)

    @dataclasses.dataclass(frozen=True)
    class OneStepDelay:
        def init(self, u0):
            return u0

        def __call__(self, carry, u):
            return carry, u

    delayed = cl.run(twin_plant, ctrl, sc, seconds=1.5, hooks=types.Hooks(actuation=OneStepDelay()))
    assert not np.allclose(delayed.inputs, ideal.inputs)
    # The plant received the command of the step before (the first: the reference input).
    flatness = jnp.asarray(traj.reference(0.0)[1])
    np.testing.assert_allclose(delayed.inputs[0, 0], flatness, atol=1e-6)

    @dataclasses.dataclass(frozen=True)
    class Biased:
        bias: tuple = (0.0, 0.2, 0.0)

        def init(self, x0, key):
            return ()

        def __call__(self, carry, ps, last, key):
            x = pw.plant.state_of(ps).at[:3].add(jnp.asarray(self.bias))
            return types.Observation(x=x, accel=last.accel), carry

    biased = cl.run(twin_plant, ctrl, sc, seconds=1.5, hooks=types.Hooks(observation=Biased()))
    shift = np.asarray(biased.positions[0, -10:] - ideal.positions[0, -10:])
    assert -0.25 < np.mean(shift[:, 1]) < -0.12  # on its way to -0.2 after 1.5 s
    np.testing.assert_allclose(np.mean(shift[:, [0, 2]], axis=0), 0.0, atol=0.02)

    @dataclasses.dataclass(frozen=True)
    class FromSamples:
        """The observer's acceleration as the mean of the substep samples."""

        def init(self, x0, key):
            return ()

        def __call__(self, carry, ps, last, key):
            return types.Observation(x=pw.plant.state_of(ps), accel=last.samples.mean(0)), carry

    dob = controllers.mpc_controller("dob", twin_plant)
    hooks = types.Hooks(observation=FromSamples(), sample=lambda sub: sub.accel)
    from_samples = cl.run(twin_plant, dob, sc, seconds=1.5, hooks=hooks)
    plain = cl.run(twin_plant, dob, sc, seconds=1.5)
    np.testing.assert_allclose(from_samples.disturbance, plain.disturbance, atol=2e-3)
    np.testing.assert_allclose(from_samples.positions, plain.positions, atol=1e-4)
    assert float(np.abs(plain.disturbance).max()) > 0.5  # the observer did estimate the drag


def test_the_nominal_backend_is_the_nominal_model(twin_plant):
    """``plant.make("nominal")`` steps exactly by ``nominal.step`` at the control period and
    labels the step with its mean acceleration ``Δv / dt``."""
    import jax.numpy as jnp

    plant = pw.plant.make("nominal")
    x0 = pw.nominal.hover_state((0.0, 0.0, 1.0))
    u = jnp.array([11.0, 0.3, -0.2, 0.1])
    ps = pw.plant.init(plant, x0, pw.wind.constant(5.0, 0.0))
    ps, out = pw.plant.step(plant, ps, u, pw.wind.constant(5.0, 0.0))
    want = pw.nominal.step(x0, u, plant.params.control_dt)
    np.testing.assert_allclose(out.x, want, atol=1e-6)
    np.testing.assert_allclose(out.accel, (want[7:] - x0[7:]) / plant.params.control_dt, atol=1e-4)


def test_a_controller_can_bring_its_own_batched_step(twin_plant):
    """``episode`` calls ``step_batch`` on the whole batch when a controller has one (the
    place for a batch-minor solver); one that maps its own step equals the default."""
    import jax
    from flax import struct

    called = []

    @struct.dataclass
    class Batched(mpc_controller.MPCController):
        def step_batch(self, states, observations, references):
            called.append(jax.tree.leaves(observations)[0].shape[0])
            return jax.vmap(self.step)(states, observations, references)

    base = controllers.mpc_controller("dob", twin_plant)
    mine = Batched(**{f: getattr(base, f) for f in base.__dataclass_fields__})
    scenarios = [
        scenarios_lib.scenario("circle", (4.0, 0.0)),
        scenarios_lib.scenario("spiral", (0.0, 3.0)),
    ]
    plain = cl.run(twin_plant, base, scenarios, seconds=SHORT_S)
    batched = cl.run(twin_plant, mine, scenarios, seconds=SHORT_S)
    assert called == [2]  # traced once, on the whole batch
    np.testing.assert_allclose(batched.positions, plain.positions, atol=1e-6)


@pytest.mark.slow  # 18 s; test_mpc's batch-minor solver test holds it in the default tier
def test_the_batch_minor_step_flies_the_vmapped_one(twin_plant):
    """``MPCController.step_batch`` solves batch-minor from ``batch_minor_from`` episodes on
    (here: always); the episodes equal the vmapped solver's."""
    base = controllers.mpc_controller("dob", twin_plant)
    scenarios = [
        scenarios_lib.scenario("circle", (4.0, 0.0)),
        scenarios_lib.scenario("spiral", (0.0, 3.0), mass_scale=1.2),
        scenarios_lib.scenario(
            "lemniscate", (6.0, -2.0), x0_offset=[0.3, 0, 0, 0, 0, 0, 0, 0, 0, 0]
        ),
    ]
    vmapped = cl.run(twin_plant, base.replace(batch_minor_from=10**9), scenarios, seconds=0.4)
    minor = cl.run(twin_plant, base.replace(batch_minor_from=1), scenarios, seconds=0.4)
    np.testing.assert_allclose(minor.positions, vmapped.positions, atol=2e-5)
    np.testing.assert_allclose(minor.inputs, vmapped.inputs, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(minor.disturbance, vmapped.disturbance, atol=1e-4)


def test_a_controller_with_only_init_and_step_flies(twin_plant):
    """The ``Controller`` protocol's two required methods are all the episode needs: the
    horizon, preview step, lead, privileged fields and cost weights take their defaults,
    and the step is mapped over the batch. A hover-thrust controller falls short of the
    flatness baseline's tracking but flies, and is recorded as commanded."""
    import jax.numpy as jnp
    from flax import struct

    @struct.dataclass
    class Hover:  # a pytree (no fields): the controller is an argument of the jitted episode
        def init(self, x0, reference):
            return jnp.zeros((), x0.dtype)

        def step(self, state, obs, reference):
            u = reference.inputs[0]  # the flatness feed-forward, no feedback
            return u, state + 1, pw.control.types.ControlInfo.none(u.dtype)

    sc = [scenarios_lib.scenario("circle", (1.0, 0.0)), scenarios_lib.scenario("spiral")]
    res = cl.run(twin_plant, Hover(), sc, seconds=SHORT_S)
    flat = cl.run(twin_plant, flatness_lib.flatness_controller(twin_plant), sc, seconds=SHORT_S)
    assert res.states.shape == flat.states.shape == (2, 25, 10)
    assert np.all(np.isfinite(np.asarray(res.states)))
    traits = pw.control.types.controller_traits(Hover(), 0.02)
    assert (traits.horizon, traits.preview_dt, traits.lead, traits.extra_fields) == (
        0,
        0.02,
        0.0,
        (),
    )
    # Without with_onboard it flies only profiles with no onboard settings.
    cl.run(twin_plant, Hover(), sc[:1], seconds=0.1, sensing="mocap")  # 0 delay: it flies
    with pytest.raises(ValueError, match="has no with_onboard"):
        cl.run(twin_plant, Hover(), sc[:1], seconds=0.1, sensing="onboard")
    # The flatness baseline says in one line that it does not compensate a delay.
    with pytest.raises(ValueError, match="does not compensate an actuation delay"):
        cl.run(twin_plant, flatness_lib.flatness_controller(twin_plant), sc[:1], sensing="onboard")
