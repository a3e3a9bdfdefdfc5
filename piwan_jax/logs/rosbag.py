"""ROS bags (ROS 2 ``.db3`` / ``.mcap`` or their directory, ROS 1 ``.bag``) as datasets
(``piwan import BAG``), read with ``rosbags`` (no ROS install).

Topics are chosen by message type; ``--topic key=name`` picks one where the bag has several
of a type, or where the key has no default:

==================  ======================================  ==================================
key                 message type                            read
==================  ======================================  ==================================
``odometry``        ``nav_msgs/Odometry``                   pose (in ``header.frame_id``);
                                                            twist (in ``child_frame_id``,
                                                            as the message defines it)
``pose``, ``twist`` ``geometry_msgs/PoseStamped``,          instead of ``odometry``, given
                    ``geometry_msgs/TwistStamped``          both; a twist in the pose's frame
                    (or their ``WithCovariance`` forms)     is world velocity, else body; the
                                                            body frame's convention is read
                                                            from the command's ``frame_id``
``command``         ``mavros_msgs/AttitudeTarget``          ``body_rate`` (rad/s) and
                                                            ``thrust`` (0..1): the commanded
                                                            inputs; rows on its stamps
``state``           ``mavros_msgs/State``                   ``armed`` (optional)
``extended_state``  ``mavros_msgs/ExtendedState``           ``landed_state`` (optional; 1 is
                                                            on the ground)
``accel``           ``sensor_msgs/Imu``                     only with ``--topic``: the label,
                                                            ``v' = R f - g e_z`` from the
                                                            specific force ``f``
``reference``       ``geometry_msgs/PoseStamped``,          only with ``--topic``: the logged
                    ``geometry_msgs/PointStamped`` or       controller's position set-point
                    ``mavros_msgs/PositionTarget``
==================  ======================================  ==================================

Frames: REP 103, ENU world and FLU body, unless a frame's name ends in ``_ned`` / ``_frd``
(REP 105), then converted like a PX4 log (``piwan_jax.logs.frames``). Thrust is mapped to m/s^2
as ``g * thrust / hover thrust`` with ``--hover-thrust`` (a bag carries no autopilot
parameters, so it is required). Time stamps are the messages' ``header.stamp`` (the bag's
record time where a stamp is zero). Without a ``state`` topic every row counts as airborne
(recorded in the sidecar). The rest is the ULog path: resampled, split into flights at gaps
and landings, cut into equal segments (``rows.from_rows``).

``write_bag`` writes a simulated flight as such a bag (ROS 2 or ROS 1), for trying the
importer and ROS tools on known data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.logs import frames
from piwan_jax.logs import rows as flight_log_lib

TYPES = {
    "odometry": ("nav_msgs/msg/Odometry",),
    "pose": ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"),
    "twist": ("geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/TwistWithCovarianceStamped"),
    "command": ("mavros_msgs/msg/AttitudeTarget",),
    "state": ("mavros_msgs/msg/State",),
    "extended_state": ("mavros_msgs/msg/ExtendedState",),
    "accel": ("sensor_msgs/msg/Imu",),
    "reference": (
        "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/PointStamped",
        "mavros_msgs/msg/PositionTarget",
    ),
}
OPTIONAL = ("state", "extended_state")
BY_NAME_ONLY = ("pose", "twist", "accel", "reference")  # no default topic
# Where a bag has several topics of a type: MAVROS's names, first one found wins.
PREFERRED = {
    "odometry": ("/mavros/local_position/odom",),
    "command": ("/mavros/setpoint_raw/attitude", "/mavros/setpoint_raw/target_attitude"),
    "state": ("/mavros/state",),
    "extended_state": ("/mavros/extended_state",),
}
SUFFIXES = (".bag", ".db3", ".mcap")
ON_GROUND = 1  # mavros_msgs/ExtendedState.LANDED_STATE_ON_GROUND
# AttitudeTarget.type_mask bits that make body_rate or thrust meaningless
IGNORE_RATES, IGNORE_THRUST = 1 | 2 | 4, 64

# MAVROS's messages, field for field as mavros_msgs defines them (ROS 2 .msg syntax), for
# bags that carry no message definitions and for ``write_bag``.
MAVROS_MSGS = {
    "mavros_msgs/msg/AttitudeTarget": """std_msgs/Header header
uint8 IGNORE_ROLL_RATE = 1
uint8 IGNORE_PITCH_RATE = 2
uint8 IGNORE_YAW_RATE = 4
uint8 IGNORE_THRUST = 64
uint8 IGNORE_ATTITUDE = 128
uint8 type_mask
geometry_msgs/Quaternion orientation
geometry_msgs/Vector3 body_rate
float32 thrust
""",
    "mavros_msgs/msg/State": """std_msgs/Header header
bool connected
bool armed
bool guided
bool manual_input
string mode
uint8 system_status
""",
    "mavros_msgs/msg/ExtendedState": """std_msgs/Header header
uint8 LANDED_STATE_UNDEFINED = 0
uint8 LANDED_STATE_ON_GROUND = 1
uint8 LANDED_STATE_IN_AIR = 2
uint8 LANDED_STATE_TAKEOFF = 3
uint8 LANDED_STATE_LANDING = 4
uint8 vtol_state
uint8 landed_state
""",
    "mavros_msgs/msg/PositionTarget": """std_msgs/Header header
uint8 coordinate_frame
uint16 type_mask
geometry_msgs/Point position
geometry_msgs/Vector3 velocity
geometry_msgs/Vector3 acceleration_or_force
float32 yaw
float32 yaw_rate
""",
}


def is_bag(path) -> bool:
    """Whether ``path`` names a ROS bag: a ``.bag`` / ``.db3`` / ``.mcap`` file or a ROS 2
    bag directory (one with ``metadata.yaml``)."""
    path = Path(path)
    return path.suffix.lower() in SUFFIXES or (path / "metadata.yaml").is_file()


def typestore(ros1: bool = False):
    """rosbags' typestore of the standard messages (ROS 2 Humble or ROS 1 Noetic) with
    MAVROS's messages registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {}
    for name, text in MAVROS_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _stamp(msg, log_time_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None and (header.stamp.sec or header.stamp.nanosec):
        return header.stamp.sec + 1e-9 * header.stamp.nanosec
    return 1e-9 * log_time_ns


def _choose(key: str, given: dict, topics: dict, path) -> str | None:
    """The topic of ``key``: the one given, else the one of its type (MAVROS's name first
    where there are several); ``None`` for an optional key the bag lacks."""
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "no topics"
    if key in given:
        name = given[key]
        if name not in topics:
            raise ValueError(f"{path} has no topic {name} (for {key}); it has: {listing}")
        if topics[name] not in TYPES[key]:
            raise ValueError(
                f"topic {name} is {topics[name]}, not a message type {key} reads "
                f"({', '.join(TYPES[key])})"
            )
        return name
    if key in BY_NAME_ONLY:
        return None
    found = sorted(t for t, m in topics.items() if m in TYPES[key])
    if len(found) > 1:
        preferred = [t for t in PREFERRED.get(key, ()) if t in found]
        if not preferred:
            raise ValueError(
                f"{path} has several {TYPES[key][0]} topics ({', '.join(found)}): choose one "
                f"with --topic {key}=NAME"
            )
        found = preferred[:1]
    if not found:
        if key in OPTIONAL:
            return None
        raise ValueError(
            f"{path} has no {' or '.join(TYPES[key])} topic (for {key}); it has: {listing}; "
            f"choose one with --topic {key}=NAME"
        )
    return found[0]


def _read_messages(reader, path: Path, chosen: dict):
    """``{key: (times (M,), messages, frame_id)}`` of the chosen topics of an open
    ``AnyReader``, sorted by stamp."""
    out = {}
    by_topic = {v: k for k, v in chosen.items() if v is not None}
    conns = [c for c in reader.connections if c.topic in by_topic]
    collected = {k: [] for k in by_topic.values()}
    try:
        for conn, log_time, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            collected[by_topic[conn.topic]].append((_stamp(msg, log_time), msg))
    except Exception as err:  # a torn or foreign record, as rosbags met it
        raise ValueError(
            f"{path}: a message could not be read ({type(err).__name__}: {err})"
        ) from None
    for key, items in collected.items():
        if not items:
            raise ValueError(f"{path}: topic {chosen[key]} (for {key}) has no messages")
        items.sort(key=lambda item: item[0])
        times = np.array([t for t, _ in items])
        msgs = [m for _, m in items]
        header = getattr(msgs[0], "header", None)
        out[key] = (times, msgs, header.frame_id if header is not None else "")
    return out


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _wxyz(q) -> list[float]:
    return [q.w, q.x, q.y, q.z]


def _pose_of(msg):
    """The geometry_msgs/Pose of a PoseStamped, PoseWithCovarianceStamped or Odometry."""
    pose = msg.pose
    return pose.pose if hasattr(pose, "pose") else pose


def _twist_of(msg):
    twist = msg.twist
    return twist.twist if hasattr(twist, "twist") else twist


def read_bag(
    path, *, dt: float = defaults.CONTROL_DT, segment_seconds: float = 5.0,
    smooth_window: int = 9, hover_thrust: float | None = None, topics: dict | None = None,
    name: str | None = None,
):  # fmt: skip
    """A ROS bag (see the module's notes) as a ``dataset.Dataset``."""
    path = Path(path)
    flight_log_lib.check_settings(dt, segment_seconds, smooth_window)
    if not path.exists():
        raise ValueError(f"no flight log at {path}: give a .bag, .db3 or .mcap file or a bag")
    given = dict(topics or {})
    unknown = sorted(set(given) - set(TYPES))
    if unknown:
        raise ValueError(f"unknown --topic keys {unknown}: choose of {', '.join(TYPES)}")
    if hover_thrust is None:
        raise ValueError(
            f"{path}: a bag has no hover thrust: give --hover-thrust, the normalised thrust "
            "(0..1, as AttitudeTarget.thrust) that hovers the vehicle"
        )
    if not 0 < hover_thrust <= 1:
        raise ValueError(f"--hover-thrust must be in (0, 1], got {hover_thrust}")
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise ValueError("reading a ROS bag needs rosbags: pip install 'piwan_jax[logs]'") from None
    split = "pose" in given or "twist" in given
    if split and not ("pose" in given and "twist" in given):
        raise ValueError("--topic pose=... and --topic twist=... go together (or odometry=...)")
    keys = ["command", *OPTIONAL, *BY_NAME_ONLY, *([] if split else ["odometry"])]
    try:
        reader = AnyReader([path], default_typestore=typestore(path.suffix.lower() == ".bag"))
        reader.open()
    except Exception as err:  # rosbags raises whatever its storage layer met
        raise ValueError(
            f"{path} is not a readable ROS bag ({type(err).__name__}: {err})"
        ) from None
    try:  # one pass over the bag: its topics, then the chosen topics' messages
        available = {c.topic: c.msgtype for c in reader.connections}
        chosen = {k: _choose(k, given, available, path) for k in keys}
        got = _read_messages(reader, path, chosen)
    finally:
        reader.close()
    return _dataset(path, got, chosen, hover_thrust, dt, segment_seconds, smooth_window, name)


def _pose(got, cmd_frame):
    """``(t_pose, positions, quaternions, t_vel, velocities, velocity in body?, world frame,
    body frame)`` of the bag's odometry, or of its pose and twist topics."""
    if "odometry" in got:
        t_pose, msgs, world = got["odometry"]
        body = msgs[0].child_frame_id
        pos = np.array([_xyz(_pose_of(m).position) for m in msgs])
        quat = np.array([_wxyz(_pose_of(m).orientation) for m in msgs])
        vel, t_vel, vel_in_body = np.array([_xyz(_twist_of(m).linear) for m in msgs]), t_pose, True
    else:
        t_pose, msgs, world = got["pose"]
        body = cmd_frame  # a PoseStamped names no body frame: the commands' is the hint
        pos = np.array([_xyz(_pose_of(m).position) for m in msgs])
        quat = np.array([_wxyz(_pose_of(m).orientation) for m in msgs])
        t_vel, tw, twist_frame = got["twist"]
        vel = np.array([_xyz(_twist_of(m).linear) for m in tw])
        vel_in_body = twist_frame != world
    return t_pose, pos, quat, t_vel, vel, vel_in_body, world, body


def _airborne(got, chosen, t):
    """``(airborne (M,) bool, the rule)``: armed and not on the ground, where the bag says."""
    airborne, rules = np.ones(len(t), bool), []
    if "state" in got:
        t_st, st, _ = got["state"]
        airborne &= flight_log_lib.held(t_st, np.array([m.armed for m in st]), t)
        rules.append(f"{chosen['state']}.armed")
    if "extended_state" in got:
        t_ex, ex, _ = got["extended_state"]
        landed = np.array([m.landed_state for m in ex])
        airborne &= flight_log_lib.held(t_ex, landed, t) != ON_GROUND
        rules.append(f"{chosen['extended_state']}.landed_state != {ON_GROUND}")
    airborne_rule = " and ".join(rules) or "every row (no State or ExtendedState topic)"

    return airborne, airborne_rule


def _accel(got, chosen, q, t):
    """``(acceleration (M, 3) world or None, the labels' source)`` from the IMU's specific
    force at attitudes ``q`` (ENU/FLU)."""
    accel, labels = None, "savitzky-golay"
    if "accel" in got:
        t_imu, imu, imu_frame = got["accel"]
        f = flight_log_lib.resample(t_imu, np.array([_xyz(m.linear_acceleration) for m in imu]), t)
        f = frames.frd_to_flu(f) if frames.is_frd(imu_frame) else f
        # the IMU measures the specific force in the body: v' = R f - g e_z
        accel = frames.rotate(q, f) - np.array([0.0, 0.0, defaults.GRAVITY])
        labels = f"{chosen['accel']}.linear_acceleration, v' = R f - g e_z"
    return accel, labels


def _setpoint(got, chosen, t):
    """``(position set-point (M, 3) ENU or None, its source)``, each held until the next."""
    setpoint, setpoint_source = None, None
    if "reference" in got:
        t_sp, sp, sp_frame = got["reference"]
        ref = np.array([_xyz(_position_of(m)) for m in sp])
        ref = frames.ned_to_enu(ref) if frames.is_ned(sp_frame) else ref
        setpoint = flight_log_lib.held(t_sp, ref, t)
        setpoint[t < t_sp[0]] = np.nan
        setpoint_source = f"{chosen['reference']}, held"
    return setpoint, setpoint_source


def _dataset(path, got, chosen, hover_thrust, dt, segment_seconds, smooth_window, name):
    t_cmd, cmds, cmd_frame = got["command"]
    masks = np.array([m.type_mask for m in cmds])
    if np.any(masks & IGNORE_RATES) or np.any(masks & IGNORE_THRUST):
        raise ValueError(
            f"{path}: {chosen['command']} has messages whose type_mask ignores the body rates "
            "or the thrust: they do not command this package's inputs (rates + thrust)"
        )
    t_pose, pos, quat, t_vel, vel, vel_in_body, world, body = _pose(got, cmd_frame)
    ned, frd = frames.is_ned(world), frames.is_frd(body)

    inside = (t_cmd >= max(t_pose[0], t_vel[0])) & (t_cmd <= min(t_pose[-1], t_vel[-1]))
    t = t_cmd[inside]
    if len(t) < 2:
        raise ValueError(f"{path}: the pose and the commands never overlap in time")
    p = flight_log_lib.resample(t_pose, pos, t)
    q = flight_log_lib.resample(t_pose, flight_log_lib.continuous_signs(quat), t)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q_log = q  # in the log's frames: rotates the log's body vectors into its world
    v = flight_log_lib.resample(t_vel, vel, t)
    if vel_in_body:
        v = frames.rotate(q_log, v)
    if ned:
        p, v = frames.ned_to_enu(p), frames.ned_to_enu(v)
    q = frames.attitude_to_enu_flu(q_log, world_ned=ned, body_frd=frd)
    rates = np.array([_xyz(m.body_rate) for m in cmds])[inside]
    if frames.is_frd(cmd_frame):
        rates = frames.frd_to_flu(rates)
    thrust = np.array([m.thrust for m in cmds], dtype=float)[inside]
    u = np.concatenate([defaults.GRAVITY * thrust[:, None] / hover_thrust, rates], axis=1)

    airborne, airborne_rule = _airborne(got, chosen, t)
    accel, labels = _accel(got, chosen, q, t)
    setpoint, setpoint_source = _setpoint(got, chosen, t)
    digest = io_lib.digest(path)  # once: the dataset's record and the log's
    extra = {
        "log": {
            "format": "rosbag1" if path.suffix.lower() == ".bag" else "rosbag2",
            "topics": {k: v for k, v in chosen.items() if v is not None},
            "frames": {
                "world": f"{world or '(none)'}: " + ("NED -> ENU" if ned else "ENU"),
                "body": f"{body or '(none)'}: " + ("FRD -> FLU" if frd else "FLU"),
                "velocity": "body, rotated to world" if vel_in_body else "world",
            },
            "thrust": f"{chosen['command']}.thrust, m/s^2 = g * thrust / hover thrust",
            "hover_thrust": f"--hover-thrust {hover_thrust}",
            "labels": labels,
            "setpoint": setpoint_source,
            "airborne": airborne_rule,
            "sha256": digest,
        }
    }
    return flight_log_lib.from_rows(
        path, t, p, q, v, u, airborne, accel=accel, setpoint=setpoint, dt=dt,
        segment_seconds=segment_seconds, smooth_window=smooth_window, name=name,
        kind="import-rosbag", extra=extra, digest=digest,
    )  # fmt: skip


def _position_of(msg):
    """The position of a reference message (PointStamped, PositionTarget, PoseStamped)."""
    if hasattr(msg, "point"):
        return msg.point
    return msg.position if hasattr(msg, "position") else _pose_of(msg).position


_MSGTYPES = {
    "/mavros/local_position/odom": "nav_msgs/msg/Odometry",
    "/mavros/setpoint_raw/attitude": "mavros_msgs/msg/AttitudeTarget",
    "/mavros/state": "mavros_msgs/msg/State",
    "/reference": "geometry_msgs/msg/PoseStamped",
}


def _bag_streams(types, ros1, times, states, inputs, hover_thrust, setpoint, armed) -> dict:
    """``{topic: [message per row]}`` of a flight as MAVROS records it (``write_bag``)."""
    T = types  # noqa: N806 - message classes

    def header(t, frame):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)))
        extra = {"seq": 0} if ros1 else {}
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **extra)

    def vec(v):
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def point(v):
        return T["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(q):
        return T["geometry_msgs/msg/Quaternion"](
            x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])
        )

    cov = np.zeros(36)
    quats = states[:, 3:7] / np.linalg.norm(states[:, 3:7], axis=1, keepdims=True)
    conj = quats * np.array([1.0, -1.0, -1.0, -1.0])
    v_body = frames.rotate(conj, states[:, 7:10])  # nav_msgs/Odometry: twist in the child frame
    streams = {"/mavros/local_position/odom": [], "/mavros/setpoint_raw/attitude": []}
    streams["/mavros/state"] = []
    if setpoint is not None:
        streams["/reference"] = []
    for k, t in enumerate(times):
        streams["/mavros/local_position/odom"].append(T["nav_msgs/msg/Odometry"](
            header=header(t, "map"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](position=point(states[k, :3]),
                                                 orientation=quat(quats[k])),
                covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=vec(v_body[k]),
                                                   angular=vec(inputs[k, 1:])),
                covariance=cov),
        ))  # fmt: skip
        streams["/mavros/setpoint_raw/attitude"].append(T["mavros_msgs/msg/AttitudeTarget"](
            header=header(t, "base_link"), type_mask=128, orientation=quat(quats[k]),
            body_rate=vec(inputs[k, 1:]),
            thrust=float(inputs[k, 0] * hover_thrust / defaults.GRAVITY),
        ))  # fmt: skip
        streams["/mavros/state"].append(T["mavros_msgs/msg/State"](
            header=header(t, ""), connected=True, armed=bool(armed[k]), guided=True,
            manual_input=False, mode="OFFBOARD", system_status=4,
        ))  # fmt: skip
        if setpoint is not None:
            streams["/reference"].append(T["geometry_msgs/msg/PoseStamped"](
                header=header(t, "map"), pose=T["geometry_msgs/msg/Pose"](
                    position=point(setpoint[k]), orientation=quat([1.0, 0.0, 0.0, 0.0])),
            ))  # fmt: skip
    return streams


def _write_atomic(path: Path, store, ros1: bool, storage: str, times, streams: dict) -> Path:
    """Write ``streams`` as a bag beside ``path``, then rename it onto ``path`` (an
    interrupted write leaves nothing there)."""
    import os
    import shutil
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        target = scratch / path.name
        if ros1:
            from rosbags.rosbag1 import Writer as Writer1

            writer, serialize = Writer1(target), store.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
            writer, serialize = (
                Writer2(target, version=9, storage_plugin=plugin),
                store.serialize_cdr,
            )
        with writer:
            for topic, msgs in streams.items():
                conn = writer.add_connection(topic, _MSGTYPES[topic], typestore=store)
                for t, msg in zip(times, msgs, strict=True):
                    writer.write(conn, int(round(t * 1e9)), serialize(msg, _MSGTYPES[topic]))
        os.replace(target, path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return path


def write_bag(
    path, times, states, inputs, *, hover_thrust: float, setpoint=None, ros1: bool = False,
    storage: str = "mcap", armed=None,
) -> Path:  # fmt: skip
    """Write a flight as MAVROS would record it: ``times (M,)`` s, ``states (M, 10)`` and
    ``inputs (M, 4)`` in this package's frames, as ``/mavros/local_position/odom``
    (Odometry, ``map`` -> ``base_link``, twist in the body frame), the commands as
    ``/mavros/setpoint_raw/attitude`` (thrust ``u_0 * hover_thrust / g``), ``/mavros/state``
    (``armed (M,)``, default all armed) and, given ``setpoint (M, 3)``, ``/reference``
    (PoseStamped). ROS 2 (a bag directory, ``storage`` ``"mcap"`` or ``"sqlite3"``) or, with
    ``ros1``, ROS 1 (a ``.bag`` file). Written beside ``path`` and renamed onto it, so an
    interrupted write leaves nothing at ``path``; an existing ``path`` is refused."""
    path = Path(path)
    if path.exists():
        raise ValueError(f"{path} exists: a bag is written once; choose a new path")
    times = np.asarray(times, dtype=float)
    states, inputs = np.asarray(states, dtype=float), np.asarray(inputs, dtype=float)
    m = len(times)
    if states.shape != (m, 10) or inputs.shape != (m, 4):
        raise ValueError(
            f"states must be ({m}, 10) and inputs ({m}, 4), got {states.shape}, {inputs.shape}"
        )
    if storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    armed = np.ones(m, bool) if armed is None else np.asarray(armed, bool)
    store = typestore(ros1)
    streams = _bag_streams(store.types, ros1, times, states, inputs, hover_thrust, setpoint, armed)
    return _write_atomic(path, store, ros1, storage, times, streams)
