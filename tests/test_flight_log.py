"""Users' own flight logs: the CSV importer, its labels, its errors, and a model trained on it."""

import json

import numpy as np
import pytest
from conftest import LONG_S

from piwan_jax import cli
from piwan_jax.learn import collect, train
from piwan_jax.learn import dataset as data_lib
from piwan_jax.logs import rows as flight_log
from piwan_jax.model import checkpoint, nominal


def _synthetic_log(rate=200.0, seconds=3.0, flights=2):
    """A log at ``rate`` Hz with analytic velocity, so the labels have a closed form."""
    t = np.arange(int(seconds * rate)) / rate
    rows = []
    for e in range(flights):
        v = np.stack([np.sin(2 * t + e), np.cos(t), 0.1 * t], axis=1)
        p = np.stack([-np.cos(2 * t + e) / 2, np.sin(t), 0.05 * t**2 + 1.0], axis=1)
        angle = 0.2 * np.sin(t)
        q = np.stack([np.cos(angle / 2), np.sin(angle / 2), 0 * t, 0 * t], axis=1)
        u = np.stack([9.81 + 0 * t, 0.1 * np.cos(t), 0 * t, 0 * t], axis=1)
        rows.append((t + 10.0 * e, np.concatenate([p, q, v], axis=1), u, np.full(len(t), e)))
    times, states, inputs, episode = (np.concatenate(c) for c in zip(*rows, strict=True))
    return times, states, inputs, episode


def test_resampled_labels_are_the_mean_acceleration_of_each_step(tmp_path):
    times, states, inputs, episode = _synthetic_log()
    path = flight_log.write_csv(tmp_path / "log.csv", times, states, inputs, episode=episode)
    ds = flight_log.read_csv(path, segment_seconds=LONG_S, smooth_window=5)
    # 3 s at 200 Hz -> 2.995 s on the 50 Hz grid: two whole 1 s segments per flight.
    assert ds.states.shape == (4, 50, 10) and ds.names == ("log:0", "log:0", "log:1", "log:1")
    dt = 0.02
    t = dt * np.arange(50)
    # Exact mean acceleration over [t, t + dt] of flight 0, first segment, from v(t).
    v = lambda s: np.stack([np.sin(2 * s), np.cos(s), 0.1 * s], axis=1)  # noqa: E731
    expected = (v(t + dt) - v(t)) / dt
    np.testing.assert_allclose(ds.accel[0], expected, atol=2e-3)
    np.testing.assert_allclose(ds.states[1, 0, 7:], v(np.array([1.0]))[0], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(ds.states[..., 3:7], axis=-1), 1.0, atol=1e-6)
    x, u = ds.states[2, 7], ds.inputs[2, 7]
    np.testing.assert_allclose(ds.nominal[2, 7], nominal.accel(x, u), rtol=1e-5)
    meta = json.loads(ds.meta)
    assert meta["kind"] == "import-csv" and meta["config"]["labels"] == "savitzky-golay"


def test_measured_acceleration_is_used_when_logged(tmp_path):
    times, states, inputs, _ = _synthetic_log(rate=50.0, flights=1)
    accel = np.tile([[0.5, -1.0, 2.0]], (len(times), 1))
    path = flight_log.write_csv(tmp_path / "a.csv", times, states, inputs, accel=accel)
    ds = flight_log.read_csv(path, segment_seconds=LONG_S)
    np.testing.assert_allclose(ds.accel, np.broadcast_to([0.5, -1.0, 2.0], ds.accel.shape))
    assert json.loads(ds.meta)["config"]["labels"] == "measured"


def test_smoothing_removes_most_of_the_velocity_noise():
    rng = np.random.default_rng(0)
    t = 0.02 * np.arange(400)
    v = np.sin(t)[:, None]
    noisy = v + rng.normal(0, 0.01, v.shape)
    raw = np.diff(noisy, axis=0) / 0.02
    smooth = np.diff(flight_log._savgol_smooth(noisy, 9), axis=0) / 0.02
    truth = np.diff(v, axis=0) / 0.02
    assert np.std(smooth - truth) < 0.25 * np.std(raw - truth)
    # A quadratic is reproduced exactly, ends included.
    quad = (t**2)[:, None]
    np.testing.assert_allclose(flight_log._savgol_smooth(quad, 9), quad, atol=1e-9)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda h, r: (h.replace("qw,", "qq,"), r), "lacks the columns qw"),
        (lambda h, r: (h, []), "no data rows"),
        (lambda h, r: (h, [r[0].replace(r[0].split(",")[3], "abc", 1)] + r[1:]), "line 2"),
        (lambda h, r: (h, [r[0].replace(r[0].split(",")[3], "nan", 1)] + r[1:]), "NaN"),
        (lambda h, r: (h, r[::-1]), "strictly increasing"),
    ],
    ids=["missing-column", "no-rows", "not-a-number", "nan", "unsorted"],
)
def test_bad_logs_are_refused_with_the_fix(tmp_path, edit, match):
    times, states, inputs, _ = _synthetic_log(rate=50.0, flights=1)
    path = flight_log.write_csv(tmp_path / "log.csv", times, states, inputs)
    header, *rows = path.read_text().splitlines()
    header, rows = edit(header, rows)
    path.write_text("\n".join([header, *rows]) + "\n")
    with pytest.raises(ValueError, match=match):
        flight_log.read_csv(path, segment_seconds=LONG_S)


def test_a_quaternion_far_from_unit_norm_is_refused(tmp_path):
    times, states, inputs, _ = _synthetic_log(rate=50.0, flights=1)
    states[5, 3:7] *= 1.5
    path = flight_log.write_csv(tmp_path / "q.csv", times, states, inputs)
    with pytest.raises(ValueError, match="unit quaternion"):
        flight_log.read_csv(path)
    with pytest.raises(ValueError, match="no flight log"):
        flight_log.read_csv(tmp_path / "missing.csv")
    states[5, 3:7] /= 1.5
    good = flight_log.write_csv(tmp_path / "good.csv", times, states, inputs)
    with pytest.raises(ValueError, match="segment_seconds"):
        flight_log.read_csv(good, segment_seconds=30.0)


@pytest.mark.slow  # training to convergence: the slow tier
def test_a_model_trained_on_a_noisy_log_beats_nominal_on_held_out_flights(tmp_path, capsys):
    """The issue's end-to-end check: plant flights written as a CSV with sensor noise,
    imported by the CLI, trained with `piwan train`, evaluated on held-out episodes against
    the plant's true acceleration."""
    cfg = collect.CollectConfig(
        wind_x=(0.0, 3.0, 5.0),
        wind_y=(-2.0, 2.0),
        trajectories=("circle", "lemniscate"),
        seconds=6.0,
        backend="jax",
        chunk=12,
    )
    truth = collect.collect(cfg, progress=False)
    e, n = truth.num_episodes, truth.steps
    rng = np.random.default_rng(0)
    states = np.asarray(truth.states).copy()
    for block, sigma in (((0, 3), 0.005), ((3, 7), 0.002), ((7, 10), 0.02)):
        states[..., block[0] : block[1]] += rng.normal(0, sigma, states[..., slice(*block)].shape)
    log = flight_log.write_csv(
        tmp_path / "flights.csv",
        np.tile(0.02 * np.arange(n), e),
        states.reshape(-1, 10),
        np.asarray(truth.inputs).reshape(-1, 4),
        episode=np.repeat(np.arange(e), n),
    )
    out = tmp_path / "log.npz"
    argv = ["import-csv", str(log), "--out", str(out), "--segment-seconds", "3", "--json"]
    assert cli.main(argv) == 0
    imported = data_lib.load(out)
    assert imported.num_episodes == e  # one whole 3 s segment per 6 s flight
    train_set, held_out = data_lib.split(imported, val_fraction=0.25, seed=0)
    tcfg = train.TrainConfig(
        variant="tcn", epochs=2, steps_per_epoch=50, batch_size=64, window=12, channels=16,
        val_windows=512,
    )  # fmt: skip
    state, _, norm = train.fit(tcfg, train_set, seeds=(0,), progress=False)
    model = checkpoint.load_model(
        train.save_model(tmp_path / "models" / "tcn", tcfg, state.best_params, norm, {"seeds": 1})
    )
    windows, _, nom, _ = data_lib.all_windows(held_out, 12)
    flights = [int(name.split(":")[1]) for name in held_out.names]
    true = np.asarray(truth.accel)[flights, 11 : held_out.steps].reshape(-1, 3)

    def rmse(pred):
        return float(np.sqrt(np.mean(np.sum((np.asarray(pred) - true) ** 2, axis=-1))))

    assert rmse(model.predict(windows, seed=0)) < 0.6 * rmse(nom)

    # `piwan evaluate --prediction` scores a user's dataset per flight and overall (the
    # paper's layout has nothing to show for it), from outside any checkout of the repo.
    capsys.readouterr()
    test_path = data_lib.save(held_out, tmp_path / "held_out.npz")
    argv = ["evaluate", "--prediction", "--test-data", str(test_path)]
    argv += ["--models", str(tmp_path / "models"), "--json"]
    assert cli.main(argv) == 0
    table = json.loads(capsys.readouterr().out)
    assert set(table["rows_by_flight"]["tcn"]) == set(held_out.names)
    assert table["overall"]["tcn"]["mean"] < 0.8 * table["overall"]["nom"]["mean"]
    # only what applies to a user's flights: no paper rows, split or paper wind
    for key in ("rows", "rows_wind_average", "winds_averaged", "split", "wind"):
        assert key not in table, key
    assert table["source"] == "imported flight logs" and table["episodes"] == len(held_out.names)
    assert cli.main(argv[:-1]) == 0
    text = capsys.readouterr().out
    assert "per flight" in text and "| tcn |" in text and held_out.names[0] in text
    short = data_lib.save(held_out.select([0]).replace(
        states=held_out.states[:1, :5], inputs=held_out.inputs[:1, :5],
        accel=held_out.accel[:1, :5], nominal=held_out.nominal[:1, :5],
        wind=held_out.wind[:1, :5],
    ), tmp_path / "short.npz")  # fmt: skip
    argv_short = ["evaluate", "--prediction", "--test-data", str(short)]
    assert cli.main([*argv_short, "--models", str(tmp_path / "models")]) == 2
    assert "nothing to score" in capsys.readouterr().err


def test_a_csv_setpoint_may_be_blank_and_is_scored_where_given(tmp_path):
    """``px_d, py_d, pz_d``: kept as the dataset's set-point, blank where the logged
    controller had none; ``logged_tracking`` scores only the rows that have one."""
    times, states, inputs, _ = _synthetic_log(rate=50.0, flights=1)
    setpoint = states[:, :3] + np.array([0.3, 0.0, -0.4])  # 0.5 m off everywhere
    path = flight_log.write_csv(tmp_path / "sp.csv", times, states, inputs, setpoint=setpoint)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cols = [header.index(c) for c in flight_log.SETPOINT]
    for i, line in enumerate(lines[1:76], start=1):  # the first 1.5 s: no set-point
        cells = line.split(",")
        for c in cols:
            cells[c] = ""
        lines[i] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    ds = flight_log.read_csv(path, segment_seconds=LONG_S)
    assert ds.setpoint.shape == ds.states.shape[:2] + (3,)
    table = flight_log.logged_tracking(ds)
    first, second = table["segments"][:2]
    assert first["steps"] == 0 and first["rmse"] is None
    np.testing.assert_allclose(second["rmse"], 0.5, rtol=1e-5)
    assert 0 < second["steps"] < 50 and table["overall"]["steps"] == second["steps"]
    saved = data_lib.load(data_lib.save(ds, tmp_path / "sp.npz"))
    np.testing.assert_array_equal(np.asarray(saved.setpoint), np.asarray(ds.setpoint))
    assert (
        data_lib.load(data_lib.save(ds.replace(setpoint=None), tmp_path / "no.npz")).setpoint
        is None
    )
