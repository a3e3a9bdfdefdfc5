"""Bad input is refused at every public boundary with a ValueError (API) or exit 2 and one
line (CLI) that names the argument and what to do: one test per case."""

import json
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.control import controllers, layout, mpc
from piwan_jax.estimators import disturbance
from piwan_jax.learn import collect, train
from piwan_jax.learn import dataset as data_lib
from piwan_jax.loop import closed_loop, scenarios
from piwan_jax.model import checkpoint, nominal

HOVER = np.asarray(nominal.hover_state())
SHIPPED = layout.checkpoint_root() / "pi-wan"


def _state(**changes):
    x = HOVER.copy()
    for index, value in changes.items():
        x[int(index[1:])] = value
    return x


def _rollout(x0=HOVER, controls=None):
    controls = np.tile(np.asarray(nominal.hover_input()), (5, 1)) if controls is None else controls
    return pw.plant.rollout(pw.plant.make("jax"), x0, controls, pw.wind.still())


API_CASES = {
    "state-shape": (lambda: pw.plant.check_state(np.zeros(9)), r"shape \(10,\)"),
    "state-nan": (lambda: pw.plant.check_state(_state(i7=np.nan)), "NaN"),
    "state-not-numbers": (lambda: pw.plant.check_state(["a"] * 10), "10 numbers"),
    "quaternion-norm": (lambda: pw.plant.check_state(_state(i3=2.0)), "unit norm"),
    "controls-shape": (lambda: _rollout(controls=np.zeros((5, 3))), r"\(N, 4\)"),
    "controls-nan": (lambda: _rollout(controls=np.full((5, 4), np.nan)), "finite"),
    "nominal-shape": (lambda: nominal.xdot(jnp.zeros(9), jnp.zeros(4)), "jax.vmap"),
    "trajectory-name": (lambda: pw.trajectories.get("square"), "unknown trajectory"),
    "trajectory-type": (lambda: closed_loop.track("nom", 42), "trajectory must"),
    "custom-not-callable": (lambda: pw.trajectories.custom("circle"), "callable"),
    "custom-shape": (lambda: pw.trajectories.custom(lambda t: jnp.zeros(2)), r"shape \(3,\)"),
    "custom-nan": (lambda: pw.trajectories.custom(lambda t: jnp.full(3, jnp.nan)), "not finite"),
    "custom-duration": (lambda: pw.trajectories.custom(lambda t: jnp.zeros(3), "x"), "duration"),
    "module-import": (lambda: pw.trajectories.resolve("no_such_mod_xyz:f"), "cannot import"),
    "module-function": (lambda: pw.trajectories.resolve("math:no_such_fn"), "no function"),
    "controller-name": (lambda: closed_loop.track("pid", "circle"), "unknown controller"),
    "variant-name": (lambda: train.TrainConfig(variant="rnn"), "variant"),
    "estimator-kind": (lambda: disturbance.make("kalman"), "kind"),
    "estimator-gain": (lambda: disturbance.make("dob", gain=[1.0, 2.0]), "gain"),
    "estimator-window": (lambda: disturbance.make("dob", n_t=0), "positive integers"),
    "model-seed": (lambda: controllers.make_estimator("pi-wan", seed=99), "seed must be"),
    "wind-type": (lambda: closed_loop.track("nom", "circle", "fast"), "wind must"),
    "wind-range": (lambda: pw.wind.constant(40.0, 0.0), "within"),
    "wind-nan": (lambda: pw.wind.constant(np.nan, 0.0), "finite"),
    "wind-not-number": (lambda: pw.wind.constant("a", 0.0), "mean wind"),
    "gust-sigma": (lambda: pw.wind.dryden(sigma=-1.0), "sigma"),
    "wind-frequency": (lambda: pw.wind.sinusoid(frequency=-1.0), "frequency"),
    "mass-scale": (lambda: closed_loop.track("nom", "circle", mass_scale=5.0), "mass_scale"),
    "drag-scale": (lambda: closed_loop.track("nom", "circle", drag_scale=-1.0), "drag_scale"),
    "seconds": (lambda: closed_loop.track("nom", "circle", seconds=-1.0), "seconds"),
    "correction": (lambda: closed_loop.track("nom", "circle", correction=[1, 2]), "correction"),
    "reference": (lambda: closed_loop.track("nom", "circle", reference="x"), "unknown reference"),
    "t0": (lambda: closed_loop.track("nom", "circle", t0=-1.0), "t0 must be"),
    "x0-offset": (lambda: scenarios.scenario("circle", x0_offset=[0.0] * 9), "x0_offset"),
    "batch-lengths": (
        lambda: closed_loop.track_many("nom", ["circle"], [pw.wind.still()] * 2),
        "equally many",
    ),
    "mpc-horizon": (lambda: mpc.make(horizon=0), "horizon"),
    "train-epochs": (lambda: train.TrainConfig(epochs=0), "epochs"),
    "collect-wind": (lambda: collect.CollectConfig(wind_x=(20.0,)), "within 15"),
    "fit-seeds": (lambda: train.fit(train.TrainConfig(), None, seeds=()), "seed"),
}


@pytest.mark.parametrize("case", API_CASES, ids=list(API_CASES))
def test_api_refuses(case):
    fn, match = API_CASES[case]
    with pytest.raises(ValueError, match=match):
        fn()


@pytest.fixture
def model_copy(tmp_path):
    return Path(shutil.copytree(SHIPPED, tmp_path / "model"))


def _corrupt_sidecar(d: Path):
    (d / "model.json").write_text("{not json")


def _future_format(d: Path):
    meta = json.loads((d / "model.json").read_text())
    (d / "model.json").write_text(json.dumps({**meta, "format": 99}))


def _truncated_arrays(d: Path):
    for f in (d / "arrays").rglob("*"):
        if f.is_file() and f.stat().st_size > 100:
            f.write_bytes(f.read_bytes()[:50])


def _emptied(d: Path):
    shutil.rmtree(d)
    d.mkdir()


CHECKPOINT_CASES = {
    "missing": (lambda d: shutil.rmtree(d), "no model directory"),
    "empty": (_emptied, "not a piwan_jax model"),
    "corrupt-sidecar": (_corrupt_sidecar, "corrupt"),
    "incompatible-version": (_future_format, "model format 99"),
    "corrupt-arrays": (_truncated_arrays, "could not be restored"),
}


@pytest.mark.parametrize("case", CHECKPOINT_CASES, ids=list(CHECKPOINT_CASES))
def test_bad_checkpoint_directory_is_refused(case, model_copy):
    damage, match = CHECKPOINT_CASES[case]
    damage(model_copy)
    with pytest.raises(ValueError, match=match):
        checkpoint.load_model(model_copy)


def test_dataset_from_a_newer_version_is_refused(tmp_path):
    ds = data_lib.Dataset(
        states=jnp.zeros((1, 4, 10)),
        inputs=jnp.zeros((1, 4, 4)),
        accel=jnp.zeros((1, 4, 3)),
        nominal=jnp.zeros((1, 4, 3)),
        wind=jnp.zeros((1, 4, 3)),
        episode_wind=jnp.zeros((1, 3)),
        names=("x",),
        meta=json.dumps({"format": 99}),
    )
    path = data_lib.save(ds, tmp_path / "d.npz")
    with pytest.raises(ValueError, match="format 99"):
        data_lib.load(path)


@pytest.fixture
def bad_module(tmp_path, monkeypatch):
    (tmp_path / "badtraj.py").write_text(
        "import jax.numpy as jnp\ndef flat(t):\n    return jnp.zeros(2)\n"
        "def broken(t):\n    raise RuntimeError('no')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))


ARGPARSE_CASES = {
    "wind-one-number": (["fly", "--wind", "5"], "--wind"),
    "wind-not-numbers": (["fly", "--wind", "a,b"], "--wind"),
    "wind-four-numbers": (["track", "--wind", "1,2,3,4"], "--wind"),
    "mass-scale-negative": (["fly", "--mass-scale", "-1"], "positive"),
    "seconds-zero": (["track", "--seconds", "0"], "positive"),
    "gust-negative": (["track", "--gust", "-1"], ">= 0"),
    "unknown-option": (["fly", "--bogus"], "unrecognized"),
    "unknown-command": (["nosuchcommand"], "invalid choice"),
    "variant-choice": (["train", "--variant", "rnn"], "invalid choice"),
    "seeds-not-integers": (["train", "--variant", "tcn", "--seeds", "a"], "integers"),
    "reference-choice": (["track", "--reference", "wind-free"], "invalid choice"),
    "reference-choice-sweep": (["sweep", "--reference", "x"], "invalid choice"),
    "backend-choice": (["evaluate", "--tracking", "--backend", "pybullet"], "invalid choice"),
}


@pytest.mark.parametrize("case", ARGPARSE_CASES, ids=list(ARGPARSE_CASES))
def test_cli_bad_argument_exits_2_with_one_line(case, capsys):
    argv, needle = ARGPARSE_CASES[case]
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


CLI_CASES = {
    "trajectory-name": (["fly", "--trajectory", "square", "--out", ""], "unknown trajectory"),
    "module-import": (["track", "--trajectory", "no_such_mod_xyz:f"], "cannot import"),
    "module-shape": (["track", "--trajectory", "badtraj:flat"], "shape (3,)"),
    "module-raises": (["track", "--trajectory", "badtraj:broken"], "could not be evaluated"),
    "controller": (["track", "--controller", "pid"], "unknown controller"),
    "mass-scale-range": (["fly", "--mass-scale", "5", "--out", ""], "mass_scale"),
    "dataset-missing": (["train", "--variant", "tcn", "--data", "/nonexistent.npz"], "no dataset"),
    "models-missing": (["evaluate", "--prediction", "--models", "/nonexistent"], "no trained"),
    "nothing-to-evaluate": (["evaluate"], "--prediction"),
    "log-missing": (["import-csv", "/nonexistent.csv", "--out", "/tmp/x.npz"], "no flight log"),
}


@pytest.mark.usefixtures("bad_module")
@pytest.mark.parametrize("case", CLI_CASES, ids=list(CLI_CASES))
def test_cli_bad_input_exits_2_with_one_line(case, capsys):
    argv, needle = CLI_CASES[case]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert err.startswith(f"piwan {argv[0]}: error:")


def test_prediction_under_full_refuses_test_data_flown_under_basic(tmp_path, capsys):
    """`--aero full` with a basic test set is refused: it used to score the basic flights
    silently and label them basic."""
    ds = data_lib.Dataset(
        states=jnp.zeros((1, 4, 10)), inputs=jnp.zeros((1, 4, 4)), accel=jnp.zeros((1, 4, 3)),
        nominal=jnp.zeros((1, 4, 3)), wind=jnp.zeros((1, 4, 3)), episode_wind=jnp.zeros((1, 3)),
        names=("x",), meta=json.dumps({}),
    )  # fmt: skip
    path = data_lib.save(ds, tmp_path / "basic.npz")
    assert data_lib.load(path).aero == "basic"
    argv = ["evaluate", "--prediction", "--aero", "full", "--test-data", str(path)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "flown under basic" in err and "--test-data" in err, err
