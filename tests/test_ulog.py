"""PX4 ULog import: PyULog's 2024 sample flight, read against pyulog's own reading of it."""

import json
from pathlib import Path

import numpy as np
import pytest

from piwan_jax import cli
from piwan_jax.learn import dataset as data_lib
from piwan_jax.logs import frames, ulog

pyulog = pytest.importorskip("pyulog")
SAMPLE = Path(__file__).parent / "data" / "sample_px4_events.ulg"


def _airborne_seconds(log) -> float:
    """From pyulog's arrays, not the importer: the time between the last landed -> flying
    switch of vehicle_land_detected while armed, and the next landing."""
    land = next(d.data for d in log.data_list if d.name == "vehicle_land_detected")
    t = land["timestamp"] * 1e-6
    flying = land["landed"] == 0
    start = t[np.argmax(flying)]
    end = t[np.argmax(~flying & (t > start))]
    return float(end - start)


def test_the_sample_flight_imports_with_its_duration_segments_and_climb():
    log = pyulog.ULog(str(SAMPLE))
    airborne = _airborne_seconds(log)  # 11.4 s
    data = ulog.read_ulog(SAMPLE, segment_seconds=5.0)
    meta = json.loads(data.meta)
    assert data.num_episodes == int(airborne // 5.0) == 2 and data.steps == 250
    assert meta["kind"] == "import-ulog" and meta["flights"] == 1
    assert meta["log"]["hover_thrust"] == "hover_thrust_estimate.hover_thrust"
    assert meta["log"]["labels"] == "vehicle_local_position.ax/ay/az"
    # the vehicle climbs: NED z goes down to -2.16 m, so ENU z goes up to +2.16 m
    pos = next(d.data for d in log.data_list if d.name == "vehicle_local_position")
    z = np.asarray(data.states)[..., 2]
    np.testing.assert_allclose(z.max(), -pos["z"].min(), atol=0.05)
    # hovering at its estimated hover thrust is about g
    np.testing.assert_allclose(np.median(np.asarray(data.inputs)[..., 0]), 9.81, rtol=0.1)
    q = np.asarray(data.states)[..., 3:7]
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)


def test_frames_a_known_climb_and_a_known_yaw():
    np.testing.assert_array_equal(frames.ned_to_enu(np.array([1.0, 2.0, -3.0])), [2.0, 1.0, 3.0])
    # nose east in NED (yaw +90 deg about down): in ENU the body x is +x, its z is up
    yaw_east = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    q = ulog.attitude_to_enu_flu(yaw_east)
    w, x, y, z = q
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    np.testing.assert_allclose(rot @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rot @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)
    # level, nose north: the identity in NED is a 90 deg yaw in ENU (body x to +y)
    level = ulog.attitude_to_enu_flu(np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(np.abs(level), [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)], atol=1e-12)


def test_the_2016_topic_names_read_alike():
    """PX4 2016: the collective thrust in vehicle_rates_setpoint.thrust (0..1), no
    acceleration in vehicle_local_position (the label is then derived from velocity)."""
    new = pyulog.ULog(str(SAMPLE))
    old = pyulog.ULog(str(SAMPLE))
    for d in old.data_list:
        if d.name == "vehicle_local_position_setpoint":
            d.name = "unused"  # its place is taken by the set-point below
        if d.name == "vehicle_rates_setpoint":
            d.data["thrust"] = -d.data.pop("thrust_body[2]")
        if d.name == "vehicle_local_position":
            for k in ("ax", "ay", "az"):
                d.data.pop(k)
        if d.name == "trajectory_setpoint":  # 2016: the set-point's topic and fields
            d.name = "vehicle_local_position_setpoint"
            for i, k in enumerate("xyz"):
                d.data[k] = d.data.pop(f"position[{i}]")
    kw = dict(dt=0.02, segment_seconds=5.0, smooth_window=9, hover_thrust=None,
              names=ulog.TOPICS)  # fmt: skip
    a, b = ulog.from_ulog(new, SAMPLE, **kw), ulog.from_ulog(old, SAMPLE, **kw)
    np.testing.assert_allclose(np.asarray(b.inputs), np.asarray(a.inputs), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(b.states), np.asarray(a.states), rtol=1e-6)
    assert json.loads(b.meta)["log"]["labels"] == "savitzky-golay"
    np.testing.assert_allclose(np.asarray(b.setpoint), np.asarray(a.setpoint), rtol=1e-6)
    assert json.loads(b.meta)["log"]["setpoint"].startswith("vehicle_local_position_setpoint.x")
    assert json.loads(b.meta)["log"]["thrust"].startswith("vehicle_rates_setpoint.thrust,")


def test_the_command_imports_it_and_refuses_malformed_logs(tmp_path, capsys):
    out = tmp_path / "flight.npz"
    assert cli.main(["import", str(SAMPLE), "--out", str(out), "--json"]) == 0
    answer = json.loads(capsys.readouterr().out)
    assert answer["episodes"] == 2 and answer["log"]["frames"]["world"] == "NED -> ENU"
    assert data_lib.load(out).num_episodes == 2
    truncated = tmp_path / "truncated.ulg"
    truncated.write_bytes(SAMPLE.read_bytes()[:2000])
    bad = {
        "truncated": ["import", str(truncated), "--out", str(tmp_path / "a.npz")],
        "no position": [
            "import",
            str(SAMPLE),
            "--out",
            str(tmp_path / "b.npz"),
            "--topic",
            "position=nope",
        ],  # fmt: skip
        "a csv with ulog flags": [
            "import",
            str(tmp_path / "x.csv"),
            "--out",
            "y.npz",
            "--hover-thrust",
            "0.5",
        ],  # fmt: skip
    }
    for what, argv in bad.items():
        assert cli.main(argv) == 2, what
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (what, err)
    capsys.readouterr()
    cli.main(bad["no position"])
    assert "vehicle_attitude" in capsys.readouterr().err  # it lists what the log has


def test_thrust_without_a_hover_thrust_is_refused():
    log = pyulog.ULog(str(SAMPLE))
    log.initial_parameters.pop("MPC_THR_HOVER")
    names = {**ulog.TOPICS, "hover": "no_such_topic"}
    kw = dict(dt=0.02, segment_seconds=5.0, smooth_window=9, names=names)
    with pytest.raises(ValueError, match="--hover-thrust"):
        ulog.from_ulog(log, SAMPLE, hover_thrust=None, **kw)
    assert ulog.from_ulog(log, SAMPLE, hover_thrust=0.48, **kw).num_episodes == 2


def test_the_logged_controller_is_scored_against_trajectory_setpoint(capsys):
    """``evaluate --flight`` on the sample: its set-point from pyulog's own arrays (the last
    ``trajectory_setpoint`` before a step, NED to ENU) and the RMSE from them."""
    log = pyulog.ULog(str(SAMPLE))
    data = ulog.read_ulog(SAMPLE, segment_seconds=5.0)
    sp = next(d.data for d in log.data_list if d.name == "trajectory_setpoint")
    # nearly every imported set-point is one pyulog holds, NED z turned up (the rest lie
    # on a resampling step between two), and the climb's 2.19 m is there
    held = {round(float(v), 3) for v in -np.asarray(sp["position[2]"], float) if np.isfinite(v)}
    z = np.asarray(data.setpoint)[..., 2].ravel()
    assert np.isfinite(z).all()
    assert np.mean([round(float(v), 3) in held for v in z]) > 0.95
    np.testing.assert_allclose(z.max(), max(held), atol=2e-3)
    assert cli.main(["evaluate", "--flight", str(SAMPLE), "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    err = np.linalg.norm(np.asarray(data.states)[..., :3] - np.asarray(data.setpoint), axis=-1)
    np.testing.assert_allclose(table["overall"]["rmse"], np.sqrt(np.mean(err**2)), rtol=1e-5)
    assert table["overall"]["steps"] == err.size and len(table["segments"]) == 2
    assert 0.01 < table["overall"]["rmse"] < 0.5  # a SITL hover-and-climb tracks to cm
