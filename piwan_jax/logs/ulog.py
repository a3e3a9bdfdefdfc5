"""PX4 ULog flight logs (``.ulg``) as datasets (``piwan import LOG.ulg``), read with pyulog.

Topics (``--topic key=name`` overrides each; PX4's names of 2016 and of 2024 alike):

=============  ================================  ==============================================
key            default topic                     what is read
=============  ================================  ==============================================
``position``   ``vehicle_local_position``        ``x, y, z``, ``vx, vy, vz`` (NED); ``ax, ay,
                                                 az`` when logged (PX4 >= 1.13): the label
``attitude``   ``vehicle_attitude``              ``q[0..3]`` (w first, FRD body to NED)
``rates``      ``vehicle_rates_setpoint``        ``roll, pitch, yaw`` (FRD, rad/s) and the
                                                 collective thrust: ``thrust`` (2016, 0..1) or
                                                 ``-thrust_body[2]`` (2024)
``hover``      ``hover_thrust_estimate``         ``hover_thrust`` where ``valid`` (optional)
``landed``     ``vehicle_land_detected``         ``landed`` (optional)
``status``     ``vehicle_status``                ``arming_state`` (2: armed)
``reference``  ``trajectory_setpoint``           ``position[0..2]`` (NED; 2016:
               (2016: ``vehicle_local_position_   ``x, y, z``): the logged controller's position
               setpoint``)                       set-point, NaN where it had none (optional)
=============  ================================  ==============================================

Frames: PX4 logs NED (world) and FRD (body); the dataset is ENU (x east, y north, z up) and
FLU: positions, velocities and accelerations ``(y, x, -z)``, body rates ``(p, -q, -r)``,
attitude ``q_ENU<-NED * q * q_FRD<-FLU``. The thrust is mapped to m/s^2 as ``g * thrust /
hover thrust`` (a linear thrust curve), the hover thrust from ``hover_thrust_estimate``
(interpolated in time), else the ``MPC_THR_HOVER`` parameter, else ``hover_thrust``; the
label is ``vehicle_local_position``'s acceleration (NED kinematic acceleration, i.e. ``v'``
rotated to ENU) where logged, else the Savitzky-Golay derivative of velocity, as for a CSV.
Rows are kept where the vehicle is armed and not landed, on the rate set-points' time
stamps; a gap of more than ``rows.GAP_S`` between them, or a landing, starts a new
flight; each flight is resampled to the control period and cut into equal segments like a
CSV's (``rows.from_rows``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.logs import frames
from piwan_jax.logs import rows as flight_log_lib

TOPICS = {
    "position": "vehicle_local_position",
    "attitude": "vehicle_attitude",
    "rates": "vehicle_rates_setpoint",
    "hover": "hover_thrust_estimate",
    "landed": "vehicle_land_detected",
    "status": "vehicle_status",
    "reference": "trajectory_setpoint",
}
OPTIONAL = ("hover", "landed", "reference")
# PX4 before trajectory_setpoint (2016): the position controller's set-point topic
REFERENCE_2016 = "vehicle_local_position_setpoint"
ARMED = 2  # vehicle_status.arming_state: ARMING_STATE_ARMED, in both generations


def attitude_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    """``(..., 4)`` PX4 attitudes (FRD body to NED) as FLU body to ENU, w first."""
    return frames.attitude_to_enu_flu(q_ned_frd, world_ned=True, body_frd=True)


def _topic(log, key: str, names: dict, available: list[str]):
    name = names[key]
    found = [d for d in log.data_list if d.name == name]
    if not found:
        if key in OPTIONAL:
            return None
        raise ValueError(
            f"the log has no {name} topic (for {key}); it has: {', '.join(available)}; "
            f"choose one with --topic {key}=NAME"
        )
    return found[0].data


def _fields(data: dict, names, topic: str) -> np.ndarray:
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(
            f"topic {topic} lacks {', '.join(missing)}: not the message type expected "
            f"(it has {', '.join(sorted(data))})"
        )
    return np.stack([np.asarray(data[n], dtype=float) for n in names], axis=-1)


def read_ulog(
    path, *, dt: float = defaults.CONTROL_DT, segment_seconds: float = 5.0,
    smooth_window: int = 9, hover_thrust: float | None = None, topics: dict | None = None,
    name: str | None = None,
):  # fmt: skip
    """A PX4 ULog file (see the module's notes) as a ``dataset.Dataset``."""
    path = Path(path)
    flight_log_lib.check_settings(dt, segment_seconds, smooth_window)
    if not path.is_file():
        raise ValueError(f"no flight log at {path}: give the path of a .ulg file")
    try:
        from pyulog import ULog
    except ImportError:
        raise ValueError("reading a ULog needs pyulog: pip install 'piwan_jax[logs]'") from None
    names = {**TOPICS, **(topics or {})}
    unknown = sorted(set(names) - set(TOPICS))
    if unknown:
        raise ValueError(f"unknown --topic keys {unknown}: choose of {', '.join(TOPICS)}")
    try:
        log = ULog(str(path))
    except Exception as err:  # pyulog raises whatever its parser met
        raise ValueError(
            f"{path} is not a readable ULog file ({type(err).__name__}: {err})"
        ) from None
    return from_ulog(
        log, path, dt=dt, segment_seconds=segment_seconds, smooth_window=smooth_window,
        hover_thrust=hover_thrust, names=names, name=name,
    )  # fmt: skip


def _hover(log, hover, names, t, hover_thrust, path):
    """``(hover thrust (M,) normalised, where it came from)`` at the rows' times: the hover
    topic, else the ``MPC_THR_HOVER`` parameter, else ``--hover-thrust``."""
    hover_values, hover_source = None, None
    if hover is not None and "hover_thrust" in hover:
        ok = np.asarray(hover.get("valid", np.ones(len(hover["timestamp"]))), bool)
        ok &= np.isfinite(np.asarray(hover["hover_thrust"], dtype=float))
        if ok.any():
            t_h = np.asarray(hover["timestamp"], dtype=float)[ok] * 1e-6
            hover_values = np.interp(t, t_h, np.asarray(hover["hover_thrust"], float)[ok])
            hover_source = f"{names['hover']}.hover_thrust"
    if hover_values is None and "MPC_THR_HOVER" in log.initial_parameters:
        hover_values = np.full_like(t, float(log.initial_parameters["MPC_THR_HOVER"]))
        hover_source = "parameter MPC_THR_HOVER"
    if hover_values is None and hover_thrust is not None:
        hover_values, hover_source = np.full_like(t, float(hover_thrust)), "--hover-thrust"
    if hover_values is None:
        raise ValueError(
            f"{path} has no hover thrust (no {names['hover']} topic, no MPC_THR_HOVER "
            "parameter): give --hover-thrust, the normalised thrust that hovers the vehicle"
        )
    if not np.all((hover_values > 0) & (hover_values <= 1)):
        raise ValueError(f"{path}: hover thrust outside (0, 1]: {hover_values.min():.3f}")
    return hover_values, hover_source


def _airborne(status, landed, names, t) -> np.ndarray:
    """``(M,)`` bool: armed (and not landed, where the log says) at the rows' times."""
    t_st = np.asarray(status["timestamp"], dtype=float) * 1e-6
    airborne = (
        flight_log_lib.held(t_st, _fields(status, ("arming_state",), names["status"])[:, 0], t)
        == ARMED
    )
    if landed is not None:
        t_ld = np.asarray(landed["timestamp"], dtype=float) * 1e-6
        airborne &= flight_log_lib.held(t_ld, np.asarray(landed["landed"], dtype=float), t) == 0
    return airborne


def _labels(pos, names, t_pos, t, airborne):
    """``(measured acceleration (M, 3) ENU or None, the labels' source)``: PX4's estimate
    where it logged a finite one over every airborne row, else smoothed differences."""
    a, labels = None, "savitzky-golay"
    if all(k in pos for k in ("ax", "ay", "az")):
        a = frames.ned_to_enu(
            flight_log_lib.resample(t_pos, _fields(pos, ("ax", "ay", "az"), names["position"]), t)
        )
        if np.all(np.isfinite(a[airborne])):
            labels = f"{names['position']}.ax/ay/az"
        else:
            a = None
    return a, labels


def _setpoint(reference, reference_name, t):
    """``(position set-point (M, 3) ENU or None, its source)``, each held until the next."""
    sp, setpoint_source = None, None
    if reference is not None:
        fields = ("position[0]", "position[1]", "position[2]")
        if not all(f in reference for f in fields):
            fields = ("x", "y", "z")
        t_sp = np.asarray(reference["timestamp"], dtype=float) * 1e-6
        # a set-point holds until the next (a step, not a ramp); NaN where PX4 controlled
        # velocity or attitude instead of position
        sp = frames.ned_to_enu(
            flight_log_lib.held(t_sp, _fields(reference, fields, reference_name), t)
        )
        sp[t < t_sp[0]] = np.nan
        setpoint_source = f"{reference_name}.{'/'.join(fields)}, held"
    return sp, setpoint_source


def from_ulog(
    log, path, *, dt, segment_seconds, smooth_window, hover_thrust, names, name=None
):  # fmt: skip
    """``read_ulog`` of a log pyulog has already read (``pyulog.ULog``), ``names`` every
    key's topic."""
    path = Path(path)
    available = sorted({d.name for d in log.data_list})
    pos = _topic(log, "position", names, available)
    att = _topic(log, "attitude", names, available)
    rates = _topic(log, "rates", names, available)
    status = _topic(log, "status", names, available)
    hover = _topic(log, "hover", names, available)
    landed = _topic(log, "landed", names, available)
    reference, reference_name = _topic(log, "reference", names, available), names["reference"]
    if reference is None and reference_name == TOPICS["reference"]:
        reference_name = REFERENCE_2016
        reference = _topic(log, "reference", {"reference": reference_name}, available)

    t = np.asarray(rates["timestamp"], dtype=float) * 1e-6  # s, the rows' time stamps
    t_pos = np.asarray(pos["timestamp"], dtype=float) * 1e-6
    t_att = np.asarray(att["timestamp"], dtype=float) * 1e-6
    inside = (t >= max(t_pos[0], t_att[0])) & (t <= min(t_pos[-1], t_att[-1]))
    t = t[inside]
    if len(t) < 2:
        raise ValueError(f"{path}: position, attitude and rate set-points never overlap in time")
    p = frames.ned_to_enu(
        flight_log_lib.resample(t_pos, _fields(pos, ("x", "y", "z"), names["position"]), t)
    )
    v = frames.ned_to_enu(
        flight_log_lib.resample(t_pos, _fields(pos, ("vx", "vy", "vz"), names["position"]), t)
    )
    q_log = flight_log_lib.continuous_signs(
        _fields(att, ("q[0]", "q[1]", "q[2]", "q[3]"), names["attitude"])
    )
    q = flight_log_lib.resample(t_att, q_log, t)
    q = attitude_to_enu_flu(q / np.linalg.norm(q, axis=1, keepdims=True))
    body = _fields(rates, ("roll", "pitch", "yaw"), names["rates"])[inside]
    w = frames.frd_to_flu(body)
    if "thrust_body[2]" in rates:
        thrust, thrust_field = -np.asarray(rates["thrust_body[2]"], dtype=float), "thrust_body[2]"
    else:
        thrust, thrust_field = _fields(rates, ("thrust",), names["rates"])[:, 0], "thrust"
    thrust = thrust[inside]

    hover_values, hover_source = _hover(log, hover, names, t, hover_thrust, path)
    collective = defaults.GRAVITY * thrust / hover_values

    airborne = _airborne(status, landed, names, t)
    a, labels = _labels(pos, names, t_pos, t, airborne)
    sp, setpoint_source = _setpoint(reference, reference_name, t)
    digest = io_lib.digest(path)  # once: the dataset's record and the log's
    extra = {
        "log": {
            "format": "ulog",
            "topics": names,
            "frames": {"world": "NED -> ENU", "body": "FRD -> FLU"},
            "thrust": f"{names['rates']}.{thrust_field}, m/s^2 = g * thrust / hover thrust",
            "hover_thrust": hover_source,
            "labels": labels,
            "setpoint": setpoint_source,
            "airborne": f"{names['status']}.arming_state == {ARMED}"
            + (f" and {names['landed']}.landed == 0" if landed is not None else ""),
            "sha256": digest,
        }
    }
    return flight_log_lib.from_rows(
        path, t, p, q, v, np.concatenate([collective[:, None], w], axis=1), airborne,
        accel=a, setpoint=sp, dt=dt, segment_seconds=segment_seconds,
        smooth_window=smooth_window, name=name, kind="import-ulog", extra=extra, digest=digest,
    )  # fmt: skip
