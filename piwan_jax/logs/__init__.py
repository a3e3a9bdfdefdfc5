"""Flight logs as datasets: ``read_log`` reads any log by its kind (what ``piwan import``
reads): a PX4 ULog (``.ulg``, ``logs.ulog``), a ROS bag (``.bag``, ``.db3``, ``.mcap`` or a
ROS 2 bag directory, ``logs.rosbag``) or a CSV in this package's columns (``logs.rows``);
``logs.frames`` turns NED/FRD into this package's ENU/FLU.

The plug-in point for a new format is ``logs.rows.from_rows``: a reader that gives the log's
rows in this package's frames (time, position, attitude, velocity, commanded thrust and
rates, whether airborne; optionally the measured acceleration and the set-point) gets the
dataset the other readers give (resampled, smoothed, segmented, labelled)."""

from __future__ import annotations

from piwan_jax.base import defaults
from piwan_jax.logs import rosbag, ulog
from piwan_jax.logs import rows as flight_log


def parse_topics(items) -> dict:
    """``["key=name", ...]`` (``--topic``, repeatable) as ``{key: name}``."""
    topics = {}
    for item in items:
        key, sep, name = str(item).partition("=")
        if not sep or not key or not name:
            raise ValueError(f"--topic takes KEY=NAME, got {item!r}")
        topics[key] = name
    return topics


def read_log(
    path, *, dt: float = defaults.CONTROL_DT, segment_seconds: float = 5.0,
    smooth_window: int = 9, hover_thrust: float | None = None, topics=None,
):  # fmt: skip
    """The log at ``path`` as a ``dataset.Dataset``; ``topics`` a ``{key: topic}`` dict or
    ``--topic``'s ``KEY=NAME`` strings (ULog and bags only, as ``hover_thrust``)."""
    if topics is not None and not isinstance(topics, dict):
        topics = parse_topics(topics)
    kw = dict(dt=dt, segment_seconds=segment_seconds, smooth_window=smooth_window)
    if str(path).lower().endswith(".ulg"):
        return ulog.read_ulog(path, hover_thrust=hover_thrust, topics=topics, **kw)
    if rosbag.is_bag(path):
        return rosbag.read_bag(path, hover_thrust=hover_thrust, topics=topics, **kw)
    if topics or hover_thrust is not None:
        raise ValueError("--topic and --hover-thrust are for ULog files (.ulg) and ROS bags")
    return flight_log.read_csv(path, **kw)
