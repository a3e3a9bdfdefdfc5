"""Never lose work, same seed same result, and no crash when a controller diverges."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.evaluation import prediction
from piwan_jax.evaluation import tracking as evaluate
from piwan_jax.learn import collect, train
from piwan_jax.learn import dataset as data_lib
from piwan_jax.model import checkpoint

TINY_COLLECT = dict(
    wind_x=(0.0, 4.0),
    wind_y=(0.0,),
    trajectories=("circle", "lemniscate"),
    seconds=2.0,
    backend="jax",
    chunk=4,
)
TINY_TRAIN = dict(
    variant="tcn", epochs=6, steps_per_epoch=100, batch_size=32, window=8, channels=8
)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    return data_lib.save(
        collect.collect(collect.CollectConfig(**TINY_COLLECT), progress=False), path
    )


def _train_command(dataset, out, workdir):
    cfg = TINY_TRAIN
    return [
        sys.executable, "-m", "piwan_jax.cli", "train", "--variant", cfg["variant"],
        "--data", str(dataset), "--out", str(out), "--workdir", str(workdir), "--seeds", "0",
        "--epochs", str(cfg["epochs"]), "--steps-per-epoch", str(cfg["steps_per_epoch"]),
        "--batch-size", str(cfg["batch_size"]), "--window", str(cfg["window"]),
        "--channels", str(cfg["channels"]), "--json",
    ]  # fmt: skip


def _epochs_done(workdir) -> int:
    path = workdir / "history.json"
    try:
        return len(json.loads(path.read_text()))
    except (OSError, ValueError):
        return 0


def _run_until(cmd, workdir, epochs: int, sig) -> int:
    """Start ``cmd``, send ``sig`` once ``epochs`` epochs are checkpointed, return its exit."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while _epochs_done(workdir) < epochs and proc.poll() is None:
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("training never reached the epoch to interrupt")
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err.decode()


@pytest.mark.slow
def test_training_killed_by_sigterm_resumes_bit_identically(tiny_dataset, tmp_path):
    """A scheduler's kill mid-run (SIGTERM; Ctrl-C takes the same path as KeyboardInterrupt,
    tested in-process in test_learning), then the same command again."""
    cfg = train.TrainConfig(**TINY_TRAIN)
    reference, _, _ = train.fit(cfg, data_lib.load(tiny_dataset), seeds=(0,), progress=False)
    out, workdir = tmp_path / "model", tmp_path / "work"
    cmd = _train_command(tiny_dataset, out, workdir)
    code, err = _run_until(cmd, workdir, 2, signal.SIGTERM)
    if code == 0:
        pytest.skip("training finished before the signal arrived (machine too fast)")
    assert code == 130 and "rerun the same command to resume" in err, err
    assert not out.exists()  # nothing half-written where the model goes
    assert 2 <= _epochs_done(workdir) < cfg.epochs
    resumed = subprocess.run(cmd, env=dict(os.environ, JAX_PLATFORMS="cpu"), capture_output=True)
    assert resumed.returncode == 0, resumed.stderr.decode()
    history = json.loads((workdir / "history.json").read_text())
    assert [row["epoch"] for row in history] == list(range(1, cfg.epochs + 1))
    model = checkpoint.load_model(out)
    for a, b in zip(
        jax.tree.leaves(reference.best_params), jax.tree.leaves(model.params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # the pipeline twice (collect, train two seeds, Table I): the slow tier
def test_same_seed_gives_bit_identical_data_parameters_and_tables(tiny_dataset):
    """A small pipeline twice: collect (closed-loop flights in gusts), train PI-WAN (PI
    samples redrawn on device) for two seeds, Table I."""

    def pipeline():
        cfg = collect.CollectConfig(**{**TINY_COLLECT, "gust": 1.0, "seed": 3})
        dataset = collect.collect(cfg, progress=False)
        tcfg = train.TrainConfig(
            **{**TINY_TRAIN, "variant": "pi-wan", "epochs": 2, "steps_per_epoch": 30}
        )
        state, _, norm = train.fit(tcfg, dataset, seeds=(0, 1), progress=False)
        model = checkpoint.TrainedModel(
            params=state.best_params, norm=norm, spec=tcfg.spec, meta="{}"
        )
        table = prediction.prediction_table(dataset, {"pi-wan": model}, window=tcfg.window)
        return data_lib.digest(dataset), state.best_params, table

    first, second = pipeline(), pipeline()
    assert first[0] == second[0]
    for a, b in zip(jax.tree.leaves(first[1]), jax.tree.leaves(second[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert json.dumps(first[2], sort_keys=True) == json.dumps(second[2], sort_keys=True)


def test_stress_sweep_flags_divergence_and_never_crashes():
    # At 29 m/s the vehicle cannot fight the wind (drag alone ~ 9 m/s^2 at scale 1, here
    # tripled, 30 % more mass): those episodes diverge and the sweep reports it instead of
    # raising; the same vehicle in still air holds.
    out = evaluate.stress_sweep(
        ("nom",),
        trajectory_names=("lemniscate_e",),
        speeds=(0.0, 29.0),
        gust=0.5,
        mass_scales=(1.3,),
        drag_scales=(3.0,),
        plant=pw.plant.make("jax"),
        seconds=3.0,
        progress=False,
    )
    row = out["controllers"]["nom"]
    assert row["diverged_fraction_by_speed"] == {"0": 0.0, "29": 1.0}
    assert row["diverged_fraction"] == 0.5 and out["episodes_per_controller"] == 2
    assert row["median_rmse_held"] < 1.0
