"""Frame conventions of flight logs, turned into this package's: world ENU (x east, y north,
z up), body FLU (x forward, y left, z up), quaternions w first, body to world.

PX4 logs world NED and body FRD; ROS (REP 103) logs ENU and FLU unless a frame's name ends
in ``_ned`` / ``_frd`` (REP 105's suffixes). Every conversion is a fixed rotation, exact in
floating point (entries 0, +-1 and +-sqrt(1/2) only).
"""

from __future__ import annotations

import numpy as np

Q_ENU_NED = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])  # NED axes in ENU, w first
Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])  # FLU axes in FRD: a half turn about x


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``(..., 4)`` quaternions, w first."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)  # fmt: skip


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` vectors ``v`` rotated by the ``(..., 4)`` unit quaternions ``q``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` NED vectors in ENU."""
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` FRD body vectors (or body rates) in FLU."""
    return v * np.array([1.0, -1.0, -1.0])


def attitude_to_enu_flu(q: np.ndarray, *, world_ned: bool = True, body_frd: bool = True):
    """``(..., 4)`` attitudes (body to world, in the log's frames) as FLU body to ENU."""
    if world_ned:
        q = quat_mul(Q_ENU_NED, q)
    if body_frd:
        q = quat_mul(q, Q_FRD_FLU)
    return q


def is_ned(frame_id: str) -> bool:
    """REP 105: a frame named ``..._ned`` is north-east-down."""
    return str(frame_id).lower().endswith("_ned")


def is_frd(frame_id: str) -> bool:
    """REP 105: a body frame named ``..._frd`` is forward-right-down."""
    return str(frame_id).lower().endswith("_frd")
