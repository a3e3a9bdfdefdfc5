import json
import subprocess
import sys

import numpy as np
import pytest

from piwan_jax import cli


def test_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    assert "fly" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["fly", "track"])
def test_subcommand_help_exits_zero(command, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--help"])
    assert exc.value.code == 0


def test_fly_json_and_figure(tmp_path, capsys):
    fig = tmp_path / "fly.png"
    code = cli.main(
        ["fly", "--backend", "jax", "--wind", "5,0", "--seconds", "4", "--json", "--out", str(fig)]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["trajectory"] == "circle" and out["wind"] == [5.0, 0.0, 0.0]
    assert out["rmse"] > out["rmse_still_air"] > 0.0
    assert out["mean_offset"][0] > 0.05  # pushed downwind
    assert fig.stat().st_size > 10_000


@pytest.mark.usefixtures("mjx_plant")
def test_track_json_follows_the_contract(capsys):
    argv = ["track", "--controller", "nom", "--trajectory", "circle", "--wind", "0,0", "--json"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["controller"] == "nom" and out["trajectory"] == "circle"
    assert out["wind"] == [0.0, 0.0, 0.0] and out["backend"] == "mjx"
    assert 0.0 < out["rmse"] < 0.15 and out["seconds"] == pytest.approx(20.0)
    assert out["mpc_fallbacks"] == 0 and out["reference"] == "aware"
    assert out["actuator_model"] is True  # best: nom flies the training cells better with it
    assert out["sensing"]["profile"] == "ideal" and out["sensing"]["seeds"] == [0]


@pytest.mark.parametrize("command", ["demo", "track", "sweep", "evaluate", "reproduce"])
def test_every_command_that_flies_an_mpc_takes_the_actuator_switch(command):
    parser = cli.build_parser()
    default = "off" if command == "reproduce" else "best"  # the paper's setup: off
    assert parser.parse_args([command]).actuator_model == default
    assert parser.parse_args([command, "--actuator-model"]).actuator_model == "on"
    if command != "reproduce":
        assert parser.parse_args([command]).moment_estimate == "best"
        assert parser.parse_args([command, "--moment-estimate"]).moment_estimate == "on"


@pytest.mark.slow  # a check another default test flies past; slow tier: the 6 minutes
def test_track_under_a_sensing_profile_records_it_and_refuses_bad_values(capsys):
    argv = ["track", "--controller", "oracle", "--trajectory", "circle", "--wind", "3,0"]
    argv += ["--backend", "jax", "--seconds", "1", "--json", "--sensing", "onboard"]
    argv += ["--sensing-set", "mocap_latency=0.031", "--sensing-seed", "4"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    sensing = out["sensing"]
    assert sensing["profile"] == "onboard" and sensing["mpc_every"] == 3
    assert sensing["physics_steps"]["mocap_latency"] == 16 and sensing["seeds"] == [4]
    assert sensing["rounding"] and 0 < out["rmse"] < 0.1
    for bad in ("pos_sigma=-1", "nope=1", "mpc_every=0"):
        assert cli.main([*argv[:-4], "--sensing-set", bad]) == 2
        assert "sensing" in capsys.readouterr().err
    # The nominal plant has no physics substeps for the sensors: one line, exit 2.
    nominal = [a if a != "jax" else "nominal" for a in argv[:-4]]
    assert cli.main(nominal) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nominal plant flies only ideal sensing" in err


def test_console_script_is_installed():
    """The default tier's one subprocess run of the command (its coverage counts too)."""
    proc = subprocess.run(
        [sys.executable, "-m", "piwan_jax.cli", "fly", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and "--trajectory" in proc.stdout


@pytest.mark.slow
def test_the_cli_tests_pass_from_an_unactivated_interpreter(tmp_path):
    """Nothing assumes ``PATH``: the suite's fast CLI tests, run by this interpreter with its
    own bin directory (where ``piwan`` lives) off ``PATH``, as ``venv/bin/python -m pytest``
    runs them from a venv that is not activated."""
    import os

    bindir = os.path.dirname(sys.executable)
    path = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep) if p != bindir)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTEST_"))}
    env["PATH"] = path
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", os.path.join(here, "test_cli.py"), "-p", "no:xdist",
         "-o", "addopts=", "-q", "-k", "help or contract or sensing_profile",
         "-p", "no:cacheprovider"],
        env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "5 passed" in proc.stdout


def test_demo_runs_from_the_shipped_checkpoints(tmp_path, capsys):
    fig = tmp_path / "demo.png"
    argv = ["demo", "--backend", "jax", "--seconds", "3", "--json", "--out", str(fig)]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["rmse"]) == {"nom", "pi-wan"} and out["trajectory"] == "lemniscate_e"
    assert out["rmse"]["pi-wan"] < out["rmse"]["nom"]
    assert fig.stat().st_size > 10_000


@pytest.mark.slow  # a batch of episodes and its figures (13 s): the pipeline's tier
def test_sweep_writes_heat_maps_and_json(tmp_path, capsys):
    argv = [
        "sweep",
        "--backend",
        "jax",
        "--controllers",
        "nom,dob",
        "--trajectories",
        "spiral",
        "--wind-x",
        "0,6",
        "--wind-y",
        "0",
        "--seconds",
        "2",
        "--out",
        str(tmp_path),
        "--json",
    ]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 4
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    nom = np.array(sweep["rmse"]["nom"])
    assert nom.shape == (1, 1, 2)
    assert nom[0, 0, 1] > nom[0, 0, 0]  # more wind, more error for Nom-MPC
    assert sweep["reference"] == "aware" and np.all(np.array(sweep["rmse"]["dob"]) < nom)
    assert (tmp_path / "heatmap.png").stat().st_size > 10_000
    assert cli.main(["sweep", "--controllers", "nope", "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_reproduce_tiny_profile_runs_every_stage(tmp_path, capsys):
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--profile", "tiny", "--out", str(out), "--backend", "jax"]) == 0
    report = (out / "report.md").read_text()
    for needle in ("Table I", "Table II", "heatmap.png", "tracks.png", "prediction.png"):
        assert needle in report, needle
    for stage in ("collect", "train pi-wan", "train pi-wan-physics", "table II", "heat maps",
                  "figures"):  # fmt: skip
        assert f"| {stage} |" in report, stage
    # pi-wan-physics learned on this run's data, against the coefficients it identified
    # (the default plant's PID level of the run's checkpoints)
    path = out / "checkpoints" / "pid" / "pi-wan-physics" / "remainder.json"
    record = json.loads(path.read_text())
    assert (
        record["prior_file"].endswith("physics-dob.json") and "--profile tiny" in record["command"]
    )
    for name in ("tracks.png", "prediction.png", "prediction_rmse.png", "heatmap.png"):
        assert (out / name).stat().st_size > 10_000, name
    table2 = json.loads((out / "table2.json").read_text())
    assert table2["table"] == "tracking_rmse" and set(table2["rows"]) >= {"nom", "pi-wan", "dob"}
    assert table2["reference"] == "aware" and "aware references" in report
    assert table2["weights"] == "paper"  # the paper's reproduction flies the paper's weights


def test_evaluate_finds_the_shipped_models_outside_the_repository(tmp_path, monkeypatch, capsys):
    """One default for every command: run from any directory, `piwan evaluate` reads the
    shipped models as `track` and `demo` do (it used to look for ./checkpoints)."""
    import shutil
    from pathlib import Path

    import jax.numpy as jnp

    from piwan_jax.base import defaults, io
    from piwan_jax.control import layout
    from piwan_jax.learn import dataset

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(defaults.CHECKPOINTS_ENV, raising=False)
    rng = np.random.default_rng(0)
    states = np.zeros((2, 30, 10), np.float32)
    states[..., 3] = 1.0
    states[..., 7:] = rng.normal(0, 1, (2, 30, 3))
    ds = dataset.Dataset(
        states=jnp.asarray(states),
        inputs=jnp.tile(jnp.array([9.81, 0.0, 0.0, 0.0]), (2, 30, 1)),
        accel=jnp.asarray(rng.normal(0, 1, (2, 30, 3)), jnp.float32),
        nominal=jnp.zeros((2, 30, 3)),
        wind=jnp.zeros((2, 30, 3)),
        episode_wind=jnp.tile(jnp.array([5.0, 0.0, 0.0]), (2, 1)),
        names=("circle", "lemniscate_e"),
    )
    dataset.save(ds, tmp_path / "test.npz")
    # a dataset without a sidecar reads as flown under the P loop, so it is asked for
    argv = ["evaluate", "--prediction", "--test-data", "test.npz", "--rate-loop", "p", "--json"]
    assert cli.main(argv) == 0
    table = json.loads(capsys.readouterr().out)
    # the models, and the one-step rows of the adaptive estimator and the observers
    online = {"pi-wan + online correction", "dob", "physics-dob", "pi-wan-physics"}
    assert set(table["rows"]) == {"nom", *defaults.VARIANTS, *online}
    assert set(table["rows"]["pi-wan"]) == {"circle", "lemniscate_e"}
    assert not (tmp_path / "checkpoints").exists()
    # each row names what it scored: the P loop's level-less models, as asked for
    shipped = layout.shipped_root()
    assert table["models"]["pi-wan"] == {
        "model": str(shipped / "pi-wan"), "model_sha256": io.digest(shipped / "pi-wan"),
    }  # fmt: skip
    assert table["models"]["nom"] == {} and "coefficients" in table["models"]["physics-dob"]

    # A flight log is its own plant: scored with the level-less models of --models even
    # where the PID's level exists there, whatever --rate-loop says; and what a row takes
    # from elsewhere (here physics-dob's coefficients) is named, in a notice and the JSON.
    models = tmp_path / "models"
    shutil.copytree(shipped / "pi-wan", models / "pi-wan")
    shutil.copytree(shipped / "pid" / "pi-wan", models / "pid" / "pi-wan")
    log = ds.replace(meta=json.dumps({"kind": "import-csv"}))
    dataset.save(log, tmp_path / "log.npz")
    argv = ["evaluate", "--prediction", "--test-data", "log.npz", "--models", "models", "--json"]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    table = json.loads(captured.out)
    assert table["models"]["pi-wan"]["model"] == str(Path("models") / "pi-wan")
    assert set(table["overall"]) >= {"nom", "pi-wan"} and "tcn" not in table["overall"]
    assert table["models"]["physics-dob"]["coefficients"] == str(shipped / "physics-dob.json")
    assert f"using {shipped / 'physics-dob.json'}" in captured.err
