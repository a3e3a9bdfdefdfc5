"""physics-dob: the drag law along the horizon, its identification, its filter, and the
observer it contains."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHORT_S, stored_jit
from jax.flatten_util import ravel_pytree

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.base.notices import Notice
from piwan_jax.control import controllers, mpc_controller
from piwan_jax.estimators import aero_filter, identify
from piwan_jax.estimators import remainder as remainder_lib
from piwan_jax.evaluation import prediction
from piwan_jax.learn import collect, train_remainder, tuning
from piwan_jax.learn import dataset as data_lib
from piwan_jax.loop import closed_loop, scenarios
from piwan_jax.model import nominal, physics

PARAMS = pw.model.vehicle.QuadParams()
HOVER = jnp.zeros(10).at[3].set(1.0)  # at the origin, level, at rest
HOVER_U = jnp.array([pw.nominal.GRAVITY, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def grid_data():
    """Nom-MPC on the twin in winds of the training grid (the shapes of test_learning's
    dataset: 8 episodes of 3 s, one batch)."""
    cfg = collect.CollectConfig(
        wind_x=(2.0, 6.0), wind_y=(-3.0, 3.0), trajectories=("circle", "spiral"),
        seconds=3.0, backend="jax", chunk=8,
    )  # fmt: skip
    return collect.collect(cfg, progress=False)


@pytest.fixture(scope="module")
def full_grid_data():
    """The same flights on the twin under the ``full`` law (what pi-wan-physics learns), on
    the P rate loop: its steady rate offsets are the strong signal the remainder's training
    and its bound are tested on (the PID rejects them: tests/test_rate_loop.py)."""
    cfg = collect.CollectConfig(
        wind_x=(2.0, 6.0), wind_y=(-3.0, 3.0), trajectories=("circle", "spiral"),
        seconds=3.0, backend="jax", chunk=8, aero="full", rate_loop="p",
    )  # fmt: skip
    return collect.collect(cfg, progress=False)


def _plant_input(wind, offset=(0.0, 0.0, 0.0)) -> mpc_controller.PhysicsInput:
    return mpc_controller.PhysicsInput(
        wind=jnp.asarray(wind, jnp.float32),
        rotor_coeff=jnp.asarray(PARAMS.mass * PARAMS.rotor_drag, jnp.float32),
        cda=jnp.asarray(PARAMS.cda, jnp.float32),
        offset=jnp.asarray(offset, jnp.float32),
    )


def test_the_law_along_the_horizon_is_the_plants_basic_law_at_those_states():
    """With the plant's coefficients and wind, the model's residual at any state is the
    plant's basic law there (rotors at the commanded thrust), and a rollout over the horizon
    equals the oracle's, which holds the plant's own law."""
    rng = np.random.default_rng(0)
    wind = jnp.array([4.0, -2.0, 0.5])
    model = mpc_controller.PhysicsDynamics(0.02, PARAMS.mass, PARAMS.air_density)
    for _ in range(5):
        q = rng.standard_normal(4)
        x = np.concatenate([rng.standard_normal(3), q / np.linalg.norm(q),
                            3.0 * rng.standard_normal(3)])  # fmt: skip
        x = jnp.asarray(x, jnp.float32)
        u = jnp.array([rng.uniform(5.0, 15.0), *rng.standard_normal(3)], jnp.float32)
        rotor = jnp.full(4, PARAMS.mass * u[0] / 4.0)
        truth = physics.aero_force(PARAMS, x[3:7], x[7:], wind, rotor, 1.0) / PARAMS.mass
        np.testing.assert_allclose(model.residual(x, u, _plant_input(wind)), truth, rtol=2e-3,
                                   atol=1e-5)  # fmt: skip
    mpc = mpc_controller.default_mpc(pw.plant.make("jax"), horizon=10)
    x0 = HOVER.at[7:].set(jnp.array([3.0, -1.0, 0.2]))
    inputs = jnp.tile(HOVER_U, (10, 1)).at[:, 1].set(0.3)
    truth = pw.model.vehicle.Truth(wind=wind, mass_scale=jnp.ones(()), drag_scale=jnp.ones(()))
    oracle = mpc.replace(dynamics=mpc_controller.OracleDynamics(mpc.dt, PARAMS))
    ours = mpc.replace(dynamics=model)
    np.testing.assert_allclose(
        pw.control.mpc.rollout(ours, x0, inputs, _plant_input(wind)),
        pw.control.mpc.rollout(oracle, x0, inputs, mpc_controller.OracleInput(truth, jnp.zeros(3))),
        rtol=1e-4, atol=1e-5,
    )  # fmt: skip


@pytest.mark.parametrize("guess", [0.5, 2.0])
def test_identification_recovers_the_plants_coefficients_within_5_percent(grid_data, guess):
    """From a guess half or twice the plant's coefficients, in unknown winds; the
    structure's further terms, which the ``basic`` plant does not have, are held at their
    prior by the held-out test, and the fit is then the two drags' alone, exactly."""
    start = aero_filter.Coefficients.of(guess * PARAMS.rotor_drag, guess * np.array(PARAMS.cda))
    found = identify.identify(grid_data, start=start)
    assert set(found.terms) == set(aero_filter.TERMS)
    for name, test in found.terms.items():
        assert not test["kept"] and test["heldout_gain"] < identify.TERM_GAIN, (name, test)
        assert abs(test["fitted"]) < 0.5 * aero_filter.TERM_SCALE[aero_filter.TERMS.index(name)]
    assert found.coefficients.terms is None
    drags = identify.identify(grid_data, start=start, terms=())
    assert drags.coefficients.describe() == found.coefficients.describe()
    got = found.coefficients.describe()
    np.testing.assert_allclose(got["rotor_drag"], PARAMS.rotor_drag, rtol=0.05)
    np.testing.assert_allclose(got["cda"], PARAMS.cda, rtol=0.05)
    # the nuisance winds come out too, and the law explains the residual
    flown = np.asarray(grid_data.episode_wind)[:, :2]
    np.testing.assert_allclose(np.asarray(found.winds)[:, :2], flown, atol=0.3)
    assert float(found.rmse_after) < 0.05 * float(found.rmse_before)


def test_identify_command_writes_beside_the_models_and_keeps_the_tuned_settings(
    grid_data, tmp_path, capsys
):
    path = data_lib.save(grid_data, tmp_path / "mine.npz")
    identify.write(tmp_path / identify.FILE, profile="mocap", entry={"params": {"n_t": 3}})
    assert cli.main(["identify", "--data", str(path), "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    record = json.loads((tmp_path / identify.FILE).read_text())
    assert record["profiles"]["mocap"] == {"params": {"n_t": 3}}  # kept
    assert record["identified"]["dataset_sha256"] == data_lib.digest(grid_data)
    assert record["identified"]["rotor_drag"] == pytest.approx(out["rotor_drag"])
    est = controllers.make_estimator("physics-dob", models_dir=tmp_path, profile="mocap")
    assert est.kind == "physics" and est.n_t == 3
    np.testing.assert_allclose(float(est.physics.prior.rotor_drag), out["rotor_drag"], rtol=1e-6)
    # a dataset that is not there: one line, exit 2
    assert cli.main(["identify", "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="non-negative"):
        aero_filter.Coefficients.of(-0.1, (0.01, 0.01, 0.01))
    with pytest.raises(ValueError, match="unknown structure terms"):
        aero_filter.Coefficients.of(0.1, (0.01, 0.01, 0.01), {"flapping": 0.1})
    with pytest.raises(SystemExit) as stop:
        cli.main(["identify", "--data", str(path), "--terms", "tilt"])
    assert stop.value.code == 2 and "unknown terms" in capsys.readouterr().err


def test_the_structures_terms_act_along_body_z_and_round_trip_through_the_record():
    """Each further term's acceleration at a tilted state: along the body's z axis, with the
    size its formula gives; zero terms are the drags alone; ``describe`` and
    ``from_record`` (what physics-dob.json holds) round-trip them."""
    rng = np.random.default_rng(3)
    q = rng.standard_normal(4)
    x = jnp.asarray(np.concatenate([np.zeros(3), q / np.linalg.norm(q), [4.0, -2.0, 1.5]]),
                    jnp.float32)  # fmt: skip
    u = jnp.array([12.0, 0.1, -0.2, 0.0], jnp.float32)
    wind = jnp.array([1.0, 0.5, 0.0], jnp.float32)
    v_air = np.asarray(pw.nominal.rotate_inv(x[3:7], x[7:] - wind))
    s = np.sqrt(12.0 / pw.nominal.GRAVITY)
    expected = {
        "thrust_gain": 12.0 - pw.nominal.GRAVITY,
        "inflow": -s * v_air[2],
        "lift": v_air[0] ** 2 + v_air[1] ** 2,
    }
    z_body = np.asarray(pw.nominal.rotate(x[3:7], jnp.array([0.0, 0.0, 1.0])))
    args = (x, u, wind, 0.3, jnp.asarray(PARAMS.cda), PARAMS.mass, PARAMS.air_density)
    drags = aero_filter.drag_accel(*args)
    np.testing.assert_array_equal(aero_filter.drag_accel(*args, jnp.zeros(3)), drags)
    for i, name in enumerate(aero_filter.TERMS):
        terms = jnp.zeros(3).at[i].set(0.5)
        got = np.asarray(aero_filter.drag_accel(*args, terms) - drags)
        np.testing.assert_allclose(got, 0.5 * expected[name] * z_body, rtol=1e-4, atol=1e-5)
    coeffs = aero_filter.Coefficients.of(0.2, (0.01, 0.02, 0.03), {"lift": 0.01})
    back = aero_filter.Coefficients.from_record(coeffs.describe())
    assert back.describe() == coeffs.describe() and back.describe()["terms"] == {
        "lift": pytest.approx(0.01)
    }
    assert (
        aero_filter.Coefficients.from_record({"rotor_drag": 0.2, "cda": [0.01] * 3}).terms is None
    )


@pytest.mark.slow  # the full-law flights are the slow tier's fixture
def test_identification_recovers_the_full_laws_inflow_and_lift_and_holds_the_thrust_gain(
    full_grid_data,
):
    """On flights of the ``full`` plant the held-out test keeps inflow and translational
    lift (both in its law) and holds the thrust gain (its thrust map is exact) at zero; the
    two come out near ``full``'s own values (``rotor_drag * inflow_ratio`` and ``4 lift_coeff
    / mass``; what they miss trades with the parasitic area along z and the rotors' spin),
    and the structure leaves a fraction of what the drags alone leave."""
    found = identify.identify(full_grid_data)
    kept = {k for k, t in found.terms.items() if t["kept"]}
    assert kept == {"inflow", "lift"}, found.terms
    got = found.coefficients.describe()["terms"]
    np.testing.assert_allclose(got["inflow"], PARAMS.rotor_drag * PARAMS.inflow_ratio, rtol=0.2)
    np.testing.assert_allclose(got["lift"], 4 * PARAMS.lift_coeff / PARAMS.mass, rtol=0.4)
    rotor_drag = found.coefficients.describe()["rotor_drag"]
    np.testing.assert_allclose(rotor_drag, PARAMS.rotor_drag, rtol=0.05)
    drags = identify.identify(full_grid_data, terms=())
    assert float(found.rmse_after) < 0.3 * float(drags.rmse_after)


@pytest.mark.slow  # sixteen short trainings
def test_the_remainders_design_is_chosen_leaving_one_training_flight_out(
    full_grid_data, tmp_path, capsys
):
    """``piwan train --variant pi-wan-physics --choose-design``: each design trained with
    one flight held out at a time and scored on it; the chosen design is the one the record
    scores best, the final model reads what it chose, and the law's own scores (the same
    rows, no remainder) are the same under every design."""
    names = tuple(f"flight:{i // 2}" for i in range(full_grid_data.num_episodes))
    path = data_lib.save(full_grid_data.replace(names=names), tmp_path / "flights.npz")
    prior = aero_filter.Coefficients.of_plant(PARAMS)
    identify.write(tmp_path / identify.FILE, identified=prior.describe())
    args = ["train", "--variant", "pi-wan-physics", "--data", str(path), "--out",
            str(tmp_path / "pi-wan-physics"), "--prior", str(tmp_path / identify.FILE),
            "--choose-design", "--epochs", "2", "--steps-per-epoch", "20", "--json"]  # fmt: skip
    assert cli.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    record = json.loads((tmp_path / "pi-wan-physics" / remainder_lib.FILE).read_text())
    design = record["design"]
    assert set(design["designs"]) == set(train_remainder.DESIGNS)
    assert design["flights"] == sorted(set(names)) and design["steps"] == 20
    pooled = {k: v["pooled"]["remainder"]["ahead"] for k, v in design["designs"].items()}
    assert design["chosen"] == min(pooled, key=pooled.get) == out["design"]["chosen"]
    laws = [v["pooled"]["law"] for v in design["designs"].values()]
    assert laws[0] == pytest.approx(laws[1], rel=1e-6)
    for v in design["designs"].values():
        assert set(v["by_flight"]) == set(names)
    model, _, _ = remainder_lib.load(tmp_path / "pi-wan-physics")
    assert model.inputs == train_remainder.DESIGNS[design["chosen"]]["inputs"]
    with pytest.raises(ValueError, match="three or more flights"):
        train_remainder.choose_design(full_grid_data.select([0, 1]), prior)


# --- pi-wan-physics: the learned remainder on top of the law -------------------------------


def _directions(n: int, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _largest_at(model, speed: float, n: int = 64):
    """``(n, 3)``: the body-frame remainder at airspeeds of ``speed`` in ``n`` directions,
    the other features at the envelope's middle."""
    mid = 0.5 * (np.asarray(model.lo) + np.asarray(model.hi))
    feats = np.tile(mid, (n, 1))
    feats[:, :3] = speed * _directions(n)
    return np.asarray(jax.vmap(model.body)(jnp.asarray(feats, jnp.float32)))


@pytest.mark.slow  # training to convergence: the slow tier
def test_pi_wan_physics_trains_and_its_output_stays_inside_what_it_learned(
    full_grid_data, tmp_path, capsys
):
    """``piwan train --variant pi-wan-physics`` learns what the law leaves on the training
    rows; at three times the training envelope's largest airspeed its output is no larger
    than its largest on the training data, per axis (and the shipped models' alike)."""
    path = data_lib.save(full_grid_data, tmp_path / "mine.npz")
    out_dir = tmp_path / "root" / "pi-wan-physics"
    argv = ["train", "--variant", "pi-wan-physics", "--data", str(path), "--out", str(out_dir),
            "--epochs", "4", "--steps-per-epoch", "50", "--json"]  # fmt: skip
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    model, prior, record = remainder_lib.load(out_dir)
    # the prior is the shipped (basic) law: on held-out episodes of the full plant the model
    # takes a fifth off the acceleration it leaves and half off the roll and pitch rate
    # offsets (the rotors' moments against the rate loop)
    law = np.asarray(record["report"]["val_rmse_law_per_output"])
    left = np.asarray(record["report"]["val_rmse_with_remainder_per_output"])
    assert out["val_rmse_with_remainder"] < 0.8 * out["val_rmse_law"]
    assert np.all(left[3:5] < 0.5 * law[3:5]), (law, left)
    assert record["dataset_sha256"] == data_lib.digest(full_grid_data)
    train_set, _ = data_lib.split(full_grid_data, 0.2, 0)  # the rule remainder.fit splits by
    ours, _ = train_remainder.split(full_grid_data, train_remainder.RemainderConfig())
    np.testing.assert_array_equal(ours.episode_wind, train_set.episode_wind)
    feats, _, _ = train_remainder.training_rows(train_set, prior)
    feats = feats.reshape(-1, feats.shape[-1])
    on_train = np.abs(np.asarray(jax.vmap(model.body)(feats))).max(axis=0)
    fastest = float(np.linalg.norm(np.asarray(feats)[:, :3], axis=1).max())
    assert fastest == pytest.approx(record["report"]["largest_airspeed"], rel=1e-5)
    far = np.abs(_largest_at(model, 3.0 * fastest)).max(axis=0)
    assert np.all(far <= on_train + 1e-6), (far, on_train)
    # unbounded, the same network leaves what it learned out there (what the bound is for)
    loose = np.abs(_largest_at(model.replace(bound="none"), 3.0 * fastest)).max(axis=0)
    assert np.any(loose > on_train)
    for aero in ("basic", "full"):
        shipped, _, rec = remainder_lib.load(
            controllers.model_directory("pi-wan-physics", aero=aero)
        )
        assert rec["aero"] == aero
        far = np.abs(_largest_at(shipped, 3.0 * rec["report"]["largest_airspeed"])).max(axis=0)
        assert np.all(far <= np.asarray(rec["report"]["limit"]) + 1e-6)
    est = controllers.make_estimator("pi-wan-physics", models_dir=tmp_path / "root")
    assert est.kind == "physics" and est.physics.remainder is not None
    np.testing.assert_allclose(float(est.physics.prior.rotor_drag), prior.rotor_drag)
    # bad input: one line, exit 2
    assert cli.main([*argv[:-1], "--channels", "8"]) == 2
    assert "do not apply to pi-wan-physics" in capsys.readouterr().err
    # a root without a model flies the shipped one and says so; a broken file is refused
    with pytest.warns(Notice, match="pi-wan-physics flies"):
        as_shipped = controllers.make_estimator("pi-wan-physics", models_dir=tmp_path / "empty")
    assert as_shipped.physics.remainder is not None
    (out_dir / "remainder.json").write_text("{")
    with pytest.raises(ValueError, match="cannot read the remainder model"):
        controllers.make_estimator("pi-wan-physics", models_dir=tmp_path / "root")


def test_the_remainder_along_the_horizon_is_the_model_at_the_predicted_states():
    """The prediction model of pi-wan-physics (the shipped full-plant model, wired through
    the estimator as the controller wires it) rolls out exactly the nominal model plus the
    law plus the remainder (its acceleration and its rate offset) evaluated directly at
    every state RK4 visits, as the earlier model (``linearization="jacfwd"``) does; with
    ``remainder_at="step"`` the remainder is evaluated at each predicted state and held over
    its step, within 2 mm over 0.2 s; without the remainder the rollout differs, so the term
    is there."""
    est = controllers.make_estimator("pi-wan-physics", aero="full")
    x0 = HOVER.at[7:].set(jnp.array([4.0, -1.5, 0.8]))
    st = pw.estimators.disturbance.init(est, x0, HOVER_U)
    st = st.replace(
        physics=st.physics.replace(mean=st.physics.mean.at[:3].set(jnp.array([3.0, 1.0, 0.0])))
    )
    p = mpc_controller._physics_input(est, st, jnp.zeros(3))
    assert p.remainder is est.physics.remainder
    mpc = mpc_controller.default_mpc(pw.plant.make("jax", aero="full"), horizon=10)
    model = mpc_controller.PhysicsDynamics(mpc.dt, PARAMS.mass, PARAMS.air_density)
    inputs = jnp.tile(HOVER_U, (10, 1)).at[:, 0].add(2.0).at[:, 1].set(0.4)
    ours = pw.control.mpc.rollout(mpc.replace(dynamics=model), x0, inputs, p)
    rem = est.physics.remainder

    assert rem.rates  # the shipped models learn the rate offset too

    def remainder_at(x):
        # the remainder straight from its features at this state: the airspeed at the
        # filter's wind, in the body frame
        out = rem.body(nominal.rotate_inv(x[3:7], x[7:] - p.wind))
        return nominal.rotate(x[3:7], out[:3]), out[3:]  # acceleration (world), rates (body)

    def step(x0, u, per_stage):
        held = remainder_at(x0)

        def xdot(x, u):
            accel, rate = remainder_at(x) if per_stage else held
            dx = nominal.xdot(x, u.at[1:].add(rate))
            law = aero_filter.drag_accel(x, u, p.wind, p.rotor_coeff, p.cda, PARAMS.mass,
                                         PARAMS.air_density)  # fmt: skip
            return jnp.concatenate([dx[:7], dx[7:] + law + accel + p.offset])

        return nominal.rk4(xdot, mpc.dt)(x0, u)

    earlier = dataclasses.replace(model, linearization="jacfwd")
    np.testing.assert_allclose(
        pw.control.mpc.rollout(mpc.replace(dynamics=earlier), x0, inputs, p), ours, atol=1e-6
    )
    held = dataclasses.replace(model, remainder_at="step")
    held = pw.control.mpc.rollout(mpc.replace(dynamics=held), x0, inputs, p)
    assert 0.0 < float(jnp.abs(held - ours)[:, :3].max()) < 2e-3  # m over 0.2 s
    for per_stage, got in ((True, ours), (False, held)):
        direct = [x0]
        for u in inputs:
            direct.append(step(direct[-1], u, per_stage))
        np.testing.assert_allclose(got, jnp.stack(direct), rtol=1e-5, atol=1e-5)
    without = pw.control.mpc.rollout(
        mpc.replace(dynamics=model), x0, inputs, p.replace(remainder=None)
    )
    assert float(jnp.abs(ours - without)[:, 7:].max()) > 0.01  # m/s
    assert float(jnp.abs(ours - without)[:, 3:7].max()) > 1e-3  # the attitude turned


@pytest.mark.parametrize(
    ("name", "remainder_at", "actuator"),
    [("physics-dob", "stage", "on"), ("pi-wan-physics", "stage", "off"),
     pytest.param("pi-wan-physics", "step", "on", marks=pytest.mark.slow)],  # not the default
)  # fmt: skip
def test_the_physics_models_jacobians_in_closed_form_are_jacfwds(name, remainder_at, actuator):
    """One step of physics-dob's and pi-wan-physics' prediction models (``full`` plant, the
    structure's terms and the shipped remainder at every stage or held per step; alone and
    inside the actuator model): the Jacobians the solver reads (written out, or one
    batch-minor forward-mode pass) equal ``jax.jacfwd`` of the same step to float32
    rounding, one problem and batch-minor alike; physics-dob's step is the earlier model's
    bit for bit."""
    plant = pw.plant.make("jax", aero="full")
    actuated = actuator == "on"
    ctrl = controllers.mpc_controller(name, plant, actuator_model=actuator)
    ctrl = mpc_controller.with_model_form(ctrl, remainder_at=remainder_at)
    model = ctrl.mpc.dynamics
    x = HOVER.at[3:7].set(nominal.quat_normalize(jnp.array([0.95, 0.1, -0.2, 0.15])))
    x = x.at[7:].set(jnp.array([3.0, -2.0, 0.7]))
    u = jnp.array([10.3, 0.8, -0.5, 0.3])
    st = pw.estimators.disturbance.init(ctrl.estimator, x, u)
    p = ctrl.term.initial_input(ctrl.estimator, st, jnp.array([0.1, 0.0, -0.2]), jnp.float32)
    p = p.replace(wind=jnp.array([3.0, 1.0, 0.5]), terms=jnp.array([0.05, 0.6, 0.01]))
    if actuated:
        x = jnp.concatenate([x, model.steady(u) + 0.1])
    jx, ju = model.jacobians(x, u, p)
    fx, fu = jax.jacfwd(lambda a, b: model(a, b, p), argnums=(0, 1))(x, u)
    np.testing.assert_allclose(jx, fx, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ju, fu, rtol=1e-5, atol=1e-6)
    lanes = jnp.stack([x, x * 1.001, x * 0.999], -1)
    lane_p = jax.tree.map(lambda a: jnp.stack([a] * 3, -1), p)
    bx, bu = model.jacobians(lanes, jnp.stack([u] * 3, -1), lane_p)
    np.testing.assert_allclose(bx[..., 0], jx, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(bu[..., 0], ju, rtol=1e-6, atol=1e-7)
    if name == "physics-dob":
        inner = model.inner if actuated else model
        earlier = dataclasses.replace(inner, linearization="jacfwd")
        earlier = dataclasses.replace(model, inner=earlier) if actuated else earlier
        np.testing.assert_array_equal(model(x, u, p), earlier(x, u, p))


@jax.jit
def _filtered(filt, winds):
    """The filter fed, noise-free, the residual of the plant's law at hover in ``winds
    (T, 3)``: its mean and its covariance's extreme eigenvalues at every step."""

    def body(state, wind):
        law = aero_filter.drag_accel(
            HOVER, HOVER_U, wind, PARAMS.mass * PARAMS.rotor_drag, jnp.asarray(PARAMS.cda),
            PARAMS.mass, PARAMS.air_density,
        )  # fmt: skip
        measured = aero_filter.nominal_step_mean(HOVER, HOVER_U, filt.dt) + law
        state = aero_filter.update(filt, state, HOVER, HOVER_U, measured)
        eig = jnp.linalg.eigvalsh(state.cov)
        return state, (state.mean, eig[0], eig[-1], jnp.abs(state.cov - state.cov.T).max())

    return jax.lax.scan(body, aero_filter.init(filt), winds)[1]


def test_the_filter_reaches_a_wind_follows_a_step_and_its_covariance_stays_bounded():
    """Noise-free, with the untuned defaults and the plant's coefficients: 5 m/s within 5 %
    in 2 s, a 2 m/s step within 10 % of it in 1 s, and over 60 s of hover in still air (no
    excitation) a covariance that stays symmetric, positive and below its stationary bound."""
    filt = aero_filter.make(aero_filter.Coefficients.of_plant(PARAMS))
    steps = int(round(60.0 / filt.dt))
    per_s = int(round(1.0 / filt.dt))
    winds = jnp.zeros((steps, 3)).at[:, 0].set(5.0).at[30 * per_s :, 0].set(7.0)
    mean, _, _, _ = (np.asarray(a) for a in _filtered(filt, winds))
    assert np.all(np.abs(mean[2 * per_s : 30 * per_s, 0] - 5.0) < 0.05 * 5.0)
    assert np.all(np.abs(mean[31 * per_s :, 0] - 7.0) < 0.1 * 2.0)
    np.testing.assert_allclose(mean[2 * per_s :, 1:3], 0.0, atol=0.05)

    mean, low, high, asym = (np.asarray(a) for a in _filtered(filt, jnp.zeros((steps, 3))))
    bound = max(v**2 for k, v in filt.settings.describe().items() if k.endswith("sigma"))
    assert np.all(np.isfinite(high)) and high.max() <= bound * (1 + 1e-4)
    assert low.min() > -1e-6 * bound and asym.max() <= 1e-6 * bound
    np.testing.assert_allclose(mean[:, :3], 0.0, atol=1e-3)  # no wind made up


@pytest.mark.slow  # a check another default test flies past; slow tier: the 6 minutes
def test_with_no_drag_law_physics_dob_is_the_observer(twin_plant):
    """Coefficients zero and the bias held at zero: the law adds nothing, the observer sees
    the plain residual, and the closed loop flies DOB-MPC's (same window and gain, the same
    weights: the families' tuned ones differ)."""
    dob = controllers.make_estimator("dob")
    filt = aero_filter.make(aero_filter.Coefficients.of(0.0, (0.0, 0.0, 0.0)),
                            {"bias_sigma": 1e-6})  # fmt: skip
    ours = pw.estimators.disturbance.make("physics", gain=dob.gain, n_t=dob.n_t, physics=filt)
    runs = {
        name: closed_loop.track(
            name,
            "circle",
            (4.0, 1.0),
            plant=twin_plant,
            seconds=SHORT_S,
            estimator=est,
            weights="paper",
        )  # fmt: skip
        for name, est in (("dob", dob), ("physics-dob", ours))
    }
    np.testing.assert_allclose(runs["physics-dob"].positions, runs["dob"].positions, atol=1e-5)
    np.testing.assert_allclose(runs["physics-dob"].disturbance, runs["dob"].disturbance,
                               atol=1e-4)  # fmt: skip


def test_pi_wan_physics_flies_a_short_episode_on_its_shipped_model(twin_plant):
    """The default tier's flight of pi-wan-physics (the shipped remainder on the law and the
    physics-dob filter) on the suite's short shape, beside DOB-MPC's flight of the test
    above (the same graph): under ``basic``, where the law explains the drag and the
    remainder is small, it flies within 5 % of the observer with the same estimate (both at
    the paper's weights: their families' searched weights differ)."""
    runs = {
        name: closed_loop.track(
            name, "circle", (4.0, 1.0), plant=twin_plant, seconds=SHORT_S, weights="paper"
        )
        for name in ("dob", "pi-wan-physics")
    }
    ours, dob = runs["pi-wan-physics"], runs["dob"]
    assert np.all(np.isfinite(np.asarray(ours.states)))
    assert abs(float(ours.rmse) / float(dob.rmse) - 1.0) < 0.05
    np.testing.assert_allclose(ours.disturbance[-1], dob.disturbance[-1], atol=0.05)
    assert float(jnp.linalg.norm(ours.disturbance[-1])) > 1.0  # the wind's drag is seen


def test_one_step_predictions_use_only_the_steps_before(grid_data):
    est = controllers.make_estimator("physics-dob")
    states, inputs, accel = grid_data.states[0], grid_data.inputs[0], grid_data.accel[0]
    preds = pw.estimators.disturbance.one_step_predictions(est, states, inputs, accel)
    k = 60
    later = pw.estimators.disturbance.one_step_predictions(
        est, states, inputs, accel.at[k:].add(3.0)
    )
    np.testing.assert_array_equal(np.asarray(preds[: k + 1]), np.asarray(later[: k + 1]))
    assert np.abs(np.asarray(later[k + 1] - preds[k + 1])).max() > 0.1
    # it predicts the label better than the observer's held residual
    dob = controllers.make_estimator("dob")
    rmse = lambda e: float(jnp.sqrt(jnp.mean((e - accel[1:]) ** 2)))  # noqa: E731
    ours = rmse(preds[1:])
    theirs = rmse(pw.estimators.disturbance.one_step_predictions(dob, states, inputs, accel)[1:])
    assert ours < theirs


def test_along_the_horizon_one_step_is_table_one(full_grid_data):
    """``evaluation.prediction``'s rows along the horizon on the suite's ``full`` flights:
    at one step each equals Table I's one-step row episode by episode; holding gets worse
    with the horizon, and the rows that cannot look ahead (the observer, nom) are not
    re-scored with a held input."""
    data = full_grid_data
    online = {
        "dob": [controllers.make_estimator("dob")],
        "physics-dob": [controllers.make_estimator("physics-dob", aero="full")],
    }
    steps = prediction.horizon_steps((0.1, 0.4), data.control_dt)
    assert steps == (1, 5, 20)
    sq = prediction.horizon_errors(data, {}, 20, online, steps)
    count = sq.pop("_count")
    table_one = prediction.prediction_rmse(data, {}, 20, online)
    for row in ("nom", "dob", "physics-dob"):
        per_episode = np.sqrt(sq[row][0][:, 0] / count[:, 0])
        want = [table_one[row][e][0] for e in range(data.num_episodes)]
        np.testing.assert_allclose(per_episode, want, rtol=1e-5)
    assert set(sq) == {"nom", "dob", "physics-dob", "physics-dob" + prediction.HELD}
    table = prediction.horizon_table(data, {}, 20, online, (0.1, 0.4))
    at = lambda row, i: table["overall"][row][i]["mean"]  # noqa: E731
    assert table["horizons_s"] == [0.02, 0.1, 0.4]
    assert at("dob", 2) > 5 * at("dob", 0)  # holding gets worse with the horizon
    assert "| physics-dob (input held) |" in prediction.horizon_markdown(table)
    with pytest.raises(ValueError, match="whole number"):
        prediction.horizon_steps((0.03,), data.control_dt)


def test_along_the_horizon_reads_only_the_past_and_the_stand_in(full_grid_data):
    """Changing the flight after now everywhere but at the stand-in leaves the prediction
    of now for that step unchanged; changing the stand-in moves it."""
    est = controllers.make_estimator("physics-dob", aero="full")
    states, inputs, accel = (jnp.asarray(a[:1]) for a in (
        full_grid_data.states, full_grid_data.inputs, full_grid_data.accel))  # fmt: skip
    t, k = 60, 20
    run = prediction._lookahead((1, k), False)
    before = np.asarray(run(est, states, inputs, accel))[0, 1, t]
    rows = jnp.arange(states.shape[1])
    future = ((rows > t) & (rows != t + k - 1))[None, :, None]
    vel = jnp.asarray([0, 0, 0, 0, 0, 0, 0, 1.0, 1.0, 0])[None, None]
    thrust = jnp.asarray([1.0, 0, 0, 0])[None, None]
    noisy = run(est, states + 0.5 * future * vel, inputs + 2.0 * future * thrust,
                accel + 3.0 * future)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(noisy)[0, 1, t], before)
    stand_in = (rows == t + k - 1)[None, :, None]
    moved = run(est, states + 2.0 * stand_in * vel, inputs, accel)
    assert np.abs(np.asarray(moved)[0, 1, t] - before).max() > 0.05


@pytest.mark.slow  # 10 s flights: the filter settles (in 3 s it has not), a graph of its own
def test_along_the_horizon_the_drag_law_beats_holding_on_a_full_flight():
    """0.4 s ahead (20 steps) on 10 s flights of the twin under ``full``: physics-dob, its
    drag law at the recorded state there, predicts v' better than the observer's held
    residual, with the input of then or of now."""
    cfg = collect.CollectConfig(
        wind_x=(2.0, 6.0), wind_y=(-3.0, 3.0), trajectories=("circle", "spiral"),
        seconds=10.0, backend="jax", chunk=8, aero="full",
    )  # fmt: skip
    data = collect.collect(cfg, progress=False)
    online = {
        "dob": [controllers.make_estimator("dob")],
        "physics-dob": [controllers.make_estimator("physics-dob", aero="full")],
    }
    table = prediction.horizon_table(data, {}, 20, online, (0.4,))
    at = lambda row: table["overall"][row][1]["mean"]  # noqa: E731
    assert at("physics-dob") < 0.95 * at("dob"), table["overall"]
    assert at("physics-dob" + prediction.HELD) < at("dob")


# The slow tier: 57 s of tracing and compiling on 2 cores (the drag law's Jacobians in the
# MPC are jacfwd's, so the gradient is of second order through them; 32 s with written-out
# ones, 20 s for DOB-MPC's loop).
# pi-wan-physics on the full plant (its learned remainder in the filter's Jacobians and at
# every predicted state): the same check, slow tier as well.
@pytest.mark.slow
@pytest.mark.parametrize("name, aero", [("physics-dob", "basic"), ("pi-wan-physics", "full")])
def test_gradients_through_the_physics_dob_loop_match_finite_differences(name, aero):
    """d(tracking error)/d(Λ, the filter's noises) through the plant, the filter, the drag
    law (and pi-wan-physics' remainder) along the horizon and the MPC, against central
    differences in float64."""
    with jax.enable_x64(True):
        plant = pw.plant.make("jax", aero=aero)
        # a short horizon and window, one episode: float64 gradients of the loop compile
        # for minutes on 2 cores at the closed loop's full size
        mpc = mpc_controller.default_mpc(plant, horizon=6, step_lengths=(1.0,))
        est = controllers.make_estimator(name, tuned={"n_t": 4}, aero=aero)
        traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate"))
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tuning.hand_set(est))
        flat, unravel = ravel_pytree(params)
        batch = scenarios.stack_scenarios(
            [scenarios.scenario(traj, pw.wind.constant(4.0, 1.0), t0=3.0)]
        )
        kw = dict(steps=10, burn_in=2)
        loss = lambda v: tuning.batch_loss(unravel(v), plant, mpc, est, batch, **kw)  # noqa: E731
        value_and_grad = stored_jit(jax.value_and_grad(loss), "test-physics-dob-grad")
        grad = np.asarray(value_and_grad(flat)[1])
        names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(params)]
        sizes = [int(np.size(leaf)) for leaf in jax.tree.leaves(params)]
        start = dict(zip(names, np.cumsum([0, *sizes[:-1]]), strict=True))
        eps = 1e-6
        for name in (".gain", ".physics.log_wind_sigma", ".physics.log_meas_sigma",
                     ".physics.log_bias_sigma"):  # fmt: skip
            i = int(start[name])
            e = jnp.zeros_like(flat).at[i].set(eps)
            fd = (float(value_and_grad(flat + e)[0]) - float(value_and_grad(flat - e)[0])) / (
                2 * eps
            )
            assert abs(grad[i]) > 1e-9, name
            np.testing.assert_allclose(grad[i], fd, rtol=1e-3, atol=1e-3 * np.abs(grad).max())
