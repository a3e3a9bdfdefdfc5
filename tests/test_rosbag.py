"""ROS bags: a simulated flight written as ROS 2 and ROS 1 bags imports as the same flight's
CSV does; frames from a hand-written NED/FRD bag; malformed bags refused with one line; the
logged controller scored against its set-point."""

import json

import numpy as np
import pytest
from conftest import LONG_S

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.learn import dataset as data_lib
from piwan_jax.logs import rosbag
from piwan_jax.logs import rows as flight_log

rosbags = pytest.importorskip("rosbags")
HOVER = 0.45  # the normalised thrust that hovers the written vehicle
T0 = 1.7e9  # s, a ROS-like epoch stamp: the importer must keep its precision
SEGMENT_S = 0.48  # 24 steps: two segments of the 50-step flight's 49 labels


@pytest.fixture(scope="module")
def flight(twin_plant):
    traj = pw.trajectories.get("circle")
    return pw.closed_loop.track(
        "nom", traj, pw.wind.constant(3.0, 1.0), plant=twin_plant, seconds=LONG_S
    )


def _arrays(flight):
    return (
        T0 + np.asarray(flight.times, float),
        np.asarray(flight.states, float),
        np.asarray(flight.inputs, float),
        np.asarray(flight.references, float),
    )


@pytest.mark.parametrize(
    "kind", [dict(storage="mcap"), dict(storage="sqlite3"), dict(ros1=True)], ids=str
)
def test_a_written_bag_imports_as_the_same_flights_csv(flight, tmp_path, kind):
    times, states, inputs, refs = _arrays(flight)
    csv = flight_log.write_csv(tmp_path / "f.csv", times, states, inputs, setpoint=refs)
    bag = tmp_path / ("f.bag" if kind.get("ros1") else "f")
    rosbag.write_bag(bag, times, states, inputs, hover_thrust=HOVER, setpoint=refs, **kind)
    a = flight_log.read_csv(csv, segment_seconds=SEGMENT_S)
    b = rosbag.read_bag(
        bag, segment_seconds=SEGMENT_S, hover_thrust=HOVER, topics={"reference": "/reference"}
    )
    assert a.states.shape == b.states.shape == (2, 24, 10)
    for field in ("states", "inputs", "accel", "nominal", "setpoint"):
        np.testing.assert_allclose(
            getattr(b, field), getattr(a, field), rtol=1e-5, atol=1e-6, err_msg=field
        )
    meta = json.loads(b.meta)
    assert meta["kind"] == "import-rosbag" and meta["flights"] == 1
    assert meta["log"]["format"] == ("rosbag1" if kind.get("ros1") else "rosbag2")
    assert meta["log"]["frames"]["velocity"] == "body, rotated to world"


def test_the_logged_controllers_rmse_is_the_flights(flight, tmp_path, capsys):
    times, states, inputs, refs = _arrays(flight)
    bag = rosbag.write_bag(tmp_path / "f", times, states, inputs, hover_thrust=HOVER, setpoint=refs)
    argv = ["evaluate", "--flight", str(bag), "--hover-thrust", str(HOVER)]
    argv += ["--topic", "reference=/reference", "--segment-seconds", "0.48", "--json"]
    assert cli.main(argv) == 0
    table = json.loads(capsys.readouterr().out)
    # the 48 steps the two segments hold, from the flight itself (not through the importer)
    err = np.linalg.norm(states[:48, :3] - refs[:48], axis=1)
    assert table["overall"]["steps"] == 48
    np.testing.assert_allclose(table["overall"]["rmse"], np.sqrt(np.mean(err**2)), rtol=1e-4)
    np.testing.assert_allclose(table["overall"]["max"], err.max(), rtol=1e-4)
    first = np.sqrt(np.mean(err[:24] ** 2))
    np.testing.assert_allclose(table["segments"][0]["rmse"], first, rtol=1e-4)
    # the dataset `piwan import` wrote scores alike; a dataset without a set-point is refused
    out = tmp_path / "f.npz"
    argv = ["import", str(bag), "--hover-thrust", str(HOVER), "--out", str(out)]
    assert cli.main([*argv, "--topic", "reference=/reference", "--segment-seconds", "0.48"]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--flight", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["overall"] == pytest.approx(table["overall"], rel=1e-6)
    bare = data_lib.save(data_lib.load(out).replace(setpoint=None), tmp_path / "bare.npz")
    assert cli.main(["evaluate", "--flight", str(bare)]) == 2
    assert "no position set-point" in capsys.readouterr().err


def _ned_bag(path, *, climb_rate=1.0, ros1=False):
    """Two seconds of a hand-written MAVROS-like bag in NED/FRD: nose east (yaw +90 deg about
    down), flying forward at 2 m/s and climbing at ``climb_rate``, yawing at 0.2 rad/s."""
    from rosbags.rosbag2 import Writer

    store = rosbag.typestore(ros1)
    T = store.types  # noqa: N806
    c = np.sqrt(0.5)

    def header(t, frame):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round(t % 1 * 1e9)))
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def vec(kind, x, y, z):
        return T[f"geometry_msgs/msg/{kind}"](x=x, y=y, z=z)

    q_east = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=c, w=c)
    with Writer(path, version=9) as w:
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        cmd = w.add_connection("/cmd", "mavros_msgs/msg/AttitudeTarget", typestore=store)
        imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        pose_c = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        vel_c = w.add_connection("/vel", "geometry_msgs/msg/TwistStamped", typestore=store)
        for k in range(101):
            t = 10.0 + 0.02 * k
            pose = T["geometry_msgs/msg/Pose"](
                position=vec("Point", 0.0, 2.0 * 0.02 * k, -climb_rate * 0.02 * k),
                orientation=q_east,
            )
            # the twist in the child frame (FRD): forward 2 m/s, up is -z
            twist = T["geometry_msgs/msg/Twist"](
                linear=vec("Vector3", 2.0, 0.0, -climb_rate), angular=vec("Vector3", 0, 0, 0.2)
            )
            msg = T["nav_msgs/msg/Odometry"](
                header=header(t, "odom_ned"), child_frame_id="base_link_frd",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=twist, covariance=np.zeros(36)),
            )  # fmt: skip
            w.write(odom, int(t * 1e9), store.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
            # the same pose, and the velocity in the world frame (NED): north 0, east 2, up 1
            stamped = T["geometry_msgs/msg/PoseStamped"](header=header(t, "odom_ned"), pose=pose)
            w.write(pose_c, int(t * 1e9), store.serialize_cdr(stamped, stamped.__msgtype__))
            vel = T["geometry_msgs/msg/TwistStamped"](
                header=header(t, "odom_ned"),
                twist=T["geometry_msgs/msg/Twist"](
                    linear=vec("Vector3", 0.0, 2.0, -climb_rate), angular=vec("Vector3", 0, 0, 0)
                ),
            )
            w.write(vel_c, int(t * 1e9), store.serialize_cdr(vel, vel.__msgtype__))
            target = T["mavros_msgs/msg/AttitudeTarget"](
                header=header(t, "base_link_frd"), type_mask=128, orientation=q_east,
                body_rate=vec("Vector3", 0.1, 0.0, 0.2), thrust=np.float32(HOVER),
            )  # fmt: skip
            w.write(cmd, int(t * 1e9), store.serialize_cdr(target, target.__msgtype__))
            # level, pushed forward at 1 m/s^2: the specific force in FRD is (1, 0, -g)
            reading = T["sensor_msgs/msg/Imu"](
                header=header(t, "imu_frd"), orientation=q_east,
                orientation_covariance=np.zeros(9), angular_velocity=vec("Vector3", 0, 0, 0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec("Vector3", 1.0, 0.0, -9.81),
                linear_acceleration_covariance=np.zeros(9),
            )  # fmt: skip
            w.write(imu, int(t * 1e9), store.serialize_cdr(reading, reading.__msgtype__))
    return path


def test_frames_a_known_climb_and_a_known_yaw(tmp_path):
    data = rosbag.read_bag(_ned_bag(tmp_path / "ned"), segment_seconds=1.0, hover_thrust=HOVER)
    x = np.asarray(data.states)
    # forward 2 m/s with the nose east, climbing: NED (0, 2, -1) is ENU (2, 0, +1), z rises
    np.testing.assert_allclose(x[..., 7:10], np.broadcast_to([2.0, 0.0, 1.0], x[..., 7:].shape),
                               atol=1e-6)  # fmt: skip
    assert x[0, -1, 2] > x[0, 0, 2] + 0.9
    # nose east in NED is body x along ENU's +x, body z up
    w, qx, qy, qz = x[0, 0, 3:7]
    forward = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + w * qz), 2 * (qx * qz - w * qy)]
    up = [2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx * qx + qy * qy)]
    np.testing.assert_allclose(forward, [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-6)
    # FRD rates (p, q, r) are FLU (p, -q, -r); thrust at hover is g
    u = np.asarray(data.inputs)
    np.testing.assert_allclose(u[0, 0], [9.81, 0.1, 0.0, -0.2], rtol=1e-6, atol=1e-7)
    log = json.loads(data.meta)["log"]
    assert log["frames"]["world"] == "odom_ned: NED -> ENU"
    assert log["frames"]["body"] == "base_link_frd: FRD -> FLU"
    assert log["airborne"].startswith("every row") and log["labels"] == "savitzky-golay"
    # the IMU as the label: forward (east) 1 m/s^2, gravity taken out
    imu = rosbag.read_bag(
        tmp_path / "ned", segment_seconds=1.0, hover_thrust=HOVER, topics={"accel": "/imu"}
    )
    np.testing.assert_allclose(imu.accel, np.broadcast_to([1.0, 0.0, 0.0], imu.accel.shape),
                               atol=1e-5)  # fmt: skip
    assert json.loads(imu.meta)["log"]["labels"].startswith("/imu.linear_acceleration")
    # pose + twist instead of odometry: the twist in the pose's frame is world velocity
    split = rosbag.read_bag(
        tmp_path / "ned", segment_seconds=1.0, hover_thrust=HOVER,
        topics={"pose": "/pose", "twist": "/vel"},
    )  # fmt: skip
    np.testing.assert_allclose(split.states, data.states, atol=1e-6)
    assert json.loads(split.meta)["log"]["frames"]["velocity"] == "world"


def test_malformed_bags_are_refused_with_one_line(flight, tmp_path, capsys):
    times, states, inputs, _ = _arrays(flight)
    good = rosbag.write_bag(tmp_path / "good", times, states, inputs, hover_thrust=HOVER)
    ros1 = rosbag.write_bag(tmp_path / "g1.bag", times, states, inputs, hover_thrust=HOVER,
                            ros1=True)  # fmt: skip
    torn = tmp_path / "torn.bag"
    torn.write_bytes(ros1.read_bytes()[:3000])
    mcap = next(good.glob("*.mcap"))
    torn2 = tmp_path / "torn.mcap"
    torn2.write_bytes(mcap.read_bytes()[:3000])
    imp = ["import", "--out", str(tmp_path / "x.npz"), "--segment-seconds", "0.48"]
    cases = {
        "truncated ROS 1": ([str(torn), "--hover-thrust", "0.45"], "torn.bag"),
        "truncated ROS 2": ([str(torn2), "--hover-thrust", "0.45"], "torn.mcap"),
        "no position topic": (
            [str(good), "--hover-thrust", "0.45", "--topic", "odometry=/nope"],
            "/mavros/setpoint_raw/attitude (mavros_msgs/msg/AttitudeTarget)",
        ),
        "thrust without a hover thrust": ([str(good)], "--hover-thrust"),
        "an unknown message type": (
            [str(good), "--hover-thrust", "0.45", "--topic", "command=/mavros/state"],
            "mavros_msgs/msg/State",
        ),
        "an unknown key": ([str(good), "--hover-thrust", "0.45", "--topic", "gps=/x"], "gps"),
    }
    for what, (argv, says) in cases.items():
        assert cli.main([*imp, *argv]) == 2, what
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], (what, err)
    with pytest.raises(ValueError, match="exists"):
        rosbag.write_bag(good, times, states, inputs, hover_thrust=HOVER)
