"""Ids, ports, modes and units of the wire: the conventions every process shares."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

# Ports (PX4 SITL defaults; all configurable, tests use free ones)
DEFAULT_HIL_PORT = 4560
"""The firmware listens here; the simulator sends its state here."""
DEFAULT_GCS_PORT = 14550
"""The vehicle sends to the ground station here (MAVProxy, QGC, ``uav gcs``)."""
DEFAULT_API_PORT = 14540
"""The vehicle sends to the companion / API here (``uav companion``, MAVSDK)."""

# The fixed home of the local NED frame (PX4 SITL's), for the integer-degree messages
# (HIL_STATE_QUATERNION, GLOBAL_POSITION_INT, HOME_POSITION); flat-earth around it.
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6378137.0


def ned_to_latlon(north: float, east: float) -> tuple[float, float]:
    """Local NED (m from home) -> latitude, longitude (deg), flat earth around home."""
    lat = HOME_LAT_DEG + math.degrees(north / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon


def latlon_to_ned(lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """Latitude, longitude (deg) -> local north, east (m from home): the inverse of ned_to_latlon."""
    north = math.radians(lat_deg - HOME_LAT_DEG) * EARTH_RADIUS_M
    east = math.radians(lon_deg - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
    return north, east


# Flight modes, PX4's encoding (MAVProxy and MAVSDK decode modes only for PX4 and ArduPilot):
# custom_mode = main mode << 16 | sub mode << 24.  The one table for firmware and clients.
PX4_MODES = {
    "POSCTL": (3, 0), "OFFBOARD": (6, 0), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
}
PX4_MAIN_AUTO = 4


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(custom_mode: int) -> str:
    """PX4 custom mode -> our name (or 'PX4 main/sub' for one this vehicle does not have)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for name, (m, s) in PX4_MODES.items():
        if (m, s) == (main, sub):
            return name
    return f"PX4 {main}/{sub}"


def pwm_to_hil(pwm) -> list[float]:
    """HIL_ACTUATOR_CONTROLS.controls[0:4] = PWM / 100 in [0, 1] (the HIL wire's normalisation)."""
    return [float(p) / 100.0 for p in pwm]


def hil_to_pwm(controls) -> list[float]:
    """Inverse of :func:`pwm_to_hil`, clipped; non-finite values give 0 (motor idle)."""
    return [min(max(float(c), 0.0), 1.0) * 100.0 if math.isfinite(c) else 0.0 for c in controls[:4]]


NO_PLAN = [math.nan] * 4
"""controls[4:8] of SET_ACTUATOR_CONTROL_TARGET and HIL_ACTUATOR_CONTROLS when a command carries
no plan (the motors hold it if the next command is lost)."""


def finite_odometry(msg) -> bool:
    """An ODOMETRY whose position, velocity, rates and quaternion are all finite (a NaN or inf
    anywhere: dropped by whoever reads it; float32 values cannot overflow the sum)."""
    return math.isfinite(msg.x + msg.y + msg.z + msg.vx + msg.vy + msg.vz + msg.rollspeed + msg.pitchspeed
                         + msg.yawspeed + sum(msg.q))


def motor_command_fields(time_usec: int, pwm, plan_pwm=None, armed: bool = True) -> tuple:
    """HIL_ACTUATOR_CONTROLS's fields (pymavlink order) as the firmware sends them: controls[0:4]
    = PWM / 100, [4:8] the plan (the next step's PWM / 100; NaN: none), the armed flag in
    ``mode``; the one packer of the motor command (firmware, tests, the in-process lossy link)."""
    plan = NO_PLAN if plan_pwm is None else pwm_to_hil(plan_pwm)
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (HIL_ARMED_FLAG if armed else 0)
    return (max(int(time_usec), 0), pwm_to_hil(pwm) + plan + [0.0] * 8, flags, 0)


def hil_plan_to_pwm(controls) -> list[float] | None:
    """The plan in HIL_ACTUATOR_CONTROLS.controls[4:8] (the next step's PWM / 100, flown if the
    next command is lost or late) as PWM, clipped; None when absent or not all finite."""
    plan = controls[4:8]
    if len(plan) < 4 or not all(math.isfinite(c) for c in plan):
        return None
    return hil_to_pwm(plan)


# Identities
VEHICLE_SYSID = 1
FIRMWARE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
SIM_COMPID = mavlink.MAV_COMP_ID_USER1  # the simulator's HIL link
COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190

# Normalised actuator range on the wire: SET_ACTUATOR_CONTROL_TARGET.controls[0:4] carry the
# policy's action a in [-1, 1] (PWM = (a + 1) * 50, flightsim.constants.action_to_pwm);
# HIL_ACTUATOR_CONTROLS.controls[0:4] carry PWM / 100 in [0, 1].  controls[4:8] of each carry
# the plan in the same units: the next step's command, flown if that step's command is lost or
# late (NaN: no plan).
HIL_ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
