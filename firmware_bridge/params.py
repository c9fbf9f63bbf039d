"""The vehicle's parameters (PARAM protocol).  Each one changes behaviour; all are REAL32."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    minimum: float
    maximum: float
    unit: str
    """SI unit ('' for a choice or a flag)."""
    description: str


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("FS_TIMEOUT", 0.25, 0.05, 5.0, "s",
              "without a companion motor command (armed, companion in control) before the failsafe: wall "
              "clock in real time, vehicle time in lockstep"),
    ParamSpec("FS_LOCKSTEP_T", 2.0, 0.5, 60.0, "s",
              "lockstep only: wall clock without a companion motor command (in control) before the failsafe; "
              "the vehicle waits frozen meanwhile, so this only has to outlast a busy host's stalls"),
    ParamSpec("FS_ACTION", 0.0, 0.0, 1.0, "",
              "companion-loss failsafe: 0 = land where it is, 1 = return to home (AUTO.RTL)"),
    ParamSpec("COM_OF_LOSS_T", 1.0, 0.1, 60.0, "s",
              "wall clock: OFFBOARD needs a setpoint this recent to start, and holds (AUTO.LOITER) when none comes"),
    ParamSpec("RTL_RETURN_ALT", 2.0, 0.5, 50.0, "m",
              "AUTO.RTL climbs to at least this height above home, returns, lands"),
    ParamSpec("GF_RADIUS", 10.0, 0.5, 1000.0, "m", "horizontal geofence radius around home for targets"),
    ParamSpec("GF_FLOOR", 0.3, 0.0, 10.0, "m", "lowest accepted target height above home (below = refused)"),
    ParamSpec("GF_MAX_ALT", 10.0, 0.5, 200.0, "m", "highest accepted target height above home"),
    ParamSpec("MIS_TAKEOFF_ALT", 1.7, 0.3, 20.0, "m", "default takeoff height above home (the paper's 1.7 m)"),
    ParamSpec("NAV_ACC_RAD", 0.2, 0.05, 10.0, "m",
              "mission: a waypoint is reached within this distance (3D) when its item gives no radius (param2 0)"),
    ParamSpec("MPC_XY_CRUISE", 0.5, 0.05, 5.0, "m/s",
              "mission: the target in force moves along each leg at this speed (a moving setpoint, as a stream)"),
    ParamSpec("MPC_ACC_HOR", 0.25, 0.05, 10.0, "m/s^2",
              "mission: each leg's target speeds up to MPC_XY_CRUISE and slows down to its waypoint at this rate"),
    ParamSpec("TGT_SPEED_MAX", 2.0, 0.05, 20.0, "m/s",
              "the target in force moves toward a new setpoint at most this fast"),
    ParamSpec("COM_ARM_TILT", 30.0, 1.0, 90.0, "deg", "arming on the ground is refused beyond this tilt"),
    ParamSpec("CTRL_SRC", 0.0, 0.0, 1.0, "", "who flies OFFBOARD/LOITER: 0 = companion (SAC), 1 = firmware baseline"),
    ParamSpec("LND_SPEED", 0.5, 0.1, 2.0, "m/s", "land-mode descent speed"),
    ParamSpec("TEL_RATE_ATT", 10.0, 0.0, 200.0, "Hz", "sim time: ATTITUDE and ATTITUDE_QUATERNION"),
    ParamSpec("TEL_RATE_POS", 10.0, 0.0, 200.0, "Hz", "sim time: LOCAL_POSITION_NED and GLOBAL_POSITION_INT"),
    ParamSpec("TEL_RATE_ACT", 5.0, 0.0, 200.0, "Hz", "sim time: SERVO_OUTPUT_RAW and ACTUATOR_OUTPUT_STATUS"),
    ParamSpec("TEL_RATE_TGT", 2.0, 0.0, 200.0, "Hz", "sim time: POSITION_TARGET_LOCAL_NED to ground stations"),
    ParamSpec("TEL_RATE_SYS", 1.0, 0.0, 50.0, "Hz",
              "sim time: SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, BATTERY_STATUS"),
    ParamSpec("TEL_RATE_HUD", 4.0, 0.0, 50.0, "Hz", "sim time: GPS_RAW_INT and VFR_HUD"),
)


class Params:
    """Name -> value with range checks; ``index`` order is the PARAM protocol's."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self.specs = {s.name: s for s in PARAM_SPECS}
        self.order = [s.name for s in PARAM_SPECS]
        self.values = {s.name: float(s.default) for s in PARAM_SPECS}
        for k, v in (overrides or {}).items():
            self.set(k, v)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def set(self, name: str, value: float) -> float:
        """Set a parameter; raises KeyError (unknown) or ValueError (non-finite / out of range)."""
        if name not in self.specs:
            raise KeyError(f"unknown parameter {name!r}")
        spec = self.specs[name]
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"{name}: value must be finite")
        if not spec.minimum <= v <= spec.maximum:
            raise ValueError(f"{name}: {v:g} outside [{spec.minimum:g}, {spec.maximum:g}]")
        self.values[name] = v
        return v

    def index(self, name: str) -> int:
        return self.order.index(name)
