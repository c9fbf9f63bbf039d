"""The one definition of the attitude conventions: ZYX Euler angles, Hamilton quaternions
(scalar first, MAVLink's order), body(FRD)->world(NED) rotation matrices.  Pure math on
floats (it runs in every hot loop), no JSBSim."""

from __future__ import annotations

import math


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def quaternion_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def rotation_rows_from_quaternion(q) -> tuple[float, ...]:
    """Row-major body->world matrix as 9 floats."""
    w, x, y, z = (float(v) for v in q)
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )


def rotation_rows_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """Row-major body->world matrix for ZYX Euler angles, as 9 floats."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,
        cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy,
        -sp, sr * cp, cr * cp,
    )


def euler_from_rotation_rows(rows) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a body(FRD)->world(NED) rotation given as 9 row-major values (the
    inverse of :func:`rotation_rows_from_euler`; pitch clamped at +-90 degrees)."""
    return (math.atan2(rows[7], rows[8]), -math.asin(max(-1.0, min(1.0, rows[6]))), math.atan2(rows[3], rows[0]))
