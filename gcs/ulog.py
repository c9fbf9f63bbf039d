"""A flight's tlog as a PX4 ULog (``.ulg``), so PX4's own tools read it: Flight Review,
PlotJuggler, pyulog.  The vehicle's MAVLink telemetry maps onto PX4's topics and field names
(the ones this vehicle has data for), timestamps in vehicle time (µs since the vehicle booted):

  vehicle_local_position    LOCAL_POSITION_NED (x, y, z, vx, vy, vz; heading from ATTITUDE;
                            ref_lat/ref_lon/ref_alt from HOME_POSITION)
  vehicle_global_position   GLOBAL_POSITION_INT (lat, lon deg; alt m)
  vehicle_attitude          ATTITUDE_QUATERNION (q[4]: w, x, y, z, as MAVLink and PX4 both order it)
  vehicle_angular_velocity  ATTITUDE (xyz[3]: body rates, rad/s)
  actuator_motors           ACTUATOR_OUTPUT_STATUS (control[12]: PWM % / 100 in [0, 1], NaN unused)
  actuator_outputs          SERVO_OUTPUT_RAW (output[16]: µs)
  vehicle_status            the firmware's HEARTBEAT (arming_state, nav_state in PX4's numbering)
  trajectory_setpoint       POSITION_TARGET_LOCAL_NED (position, velocity, acceleration, yaw,
                            yawspeed; what its type_mask ignores is NaN, PX4's "not controlled")
  logged messages ('L')     STATUSTEXT (level '0' + MAVLink severity, as PX4's logger writes it)
  parameters ('P')          PARAM_VALUE seen in the tlog (the first value of each in the header,
                            changes in the data section), MAV_TYPE and MAV_SYS_ID

The binary format (https://docs.px4.io/main/en/dev_log/ulog_file_format.html) is written here,
not by pyulog: a 16-byte header, the flag bits, formats, info and parameters, then subscriptions
('A'), data ('D') and logging ('L') messages, all little-endian and packed.
"""

from __future__ import annotations

import math
import struct
import subprocess
from pathlib import Path
from typing import BinaryIO

from mavlink_links import FIRMWARE_COMPID, VEHICLE_SYSID, mavlink

HEADER_MAGIC = b"ULog\x01\x12\x35"
ULOG_VERSION = 1
TYPE_CODES = {"int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
              "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "char": "c"}
N_MOTORS = 4

Field = tuple[str, str]  # (type, name), e.g. ("float[4]", "q")

TOPICS: dict[str, list[Field]] = {
    # PX4's field names; the widest first, as PX4's logger packs them (pyulog reads any order)
    "vehicle_local_position": [
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("uint64_t", "ref_timestamp"),
        ("double", "ref_lat"), ("double", "ref_lon"),
        ("float", "x"), ("float", "y"), ("float", "z"), ("float", "vx"), ("float", "vy"), ("float", "vz"),
        ("float", "heading"), ("float", "ref_alt"),
        ("bool", "xy_valid"), ("bool", "z_valid"), ("bool", "v_xy_valid"), ("bool", "v_z_valid"),
        ("bool", "xy_global"), ("bool", "z_global")],
    "vehicle_global_position": [
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("double", "lat"), ("double", "lon"),
        ("float", "alt")],
    "vehicle_attitude": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[4]", "q")],
    "vehicle_angular_velocity": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                 ("float[3]", "xyz")],
    "actuator_motors": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[12]", "control"),
                        ("uint16_t", "reversible_flags")],
    "actuator_outputs": [("uint64_t", "timestamp"), ("float[16]", "output"), ("uint32_t", "noutputs")],
    "vehicle_status": [
        ("uint64_t", "timestamp"), ("uint64_t", "armed_time"), ("uint64_t", "nav_state_timestamp"),
        ("uint8_t", "arming_state"), ("uint8_t", "nav_state"), ("uint8_t", "hil_state"),
        ("uint8_t", "vehicle_type"), ("uint8_t", "system_type"), ("uint8_t", "system_id"),
        ("uint8_t", "component_id")],
    "trajectory_setpoint": [
        ("uint64_t", "timestamp"), ("float[3]", "position"), ("float[3]", "velocity"), ("float[3]", "acceleration"),
        ("float[3]", "jerk"), ("float", "yaw"), ("float", "yawspeed")],
}
"""Each topic's ULog format: PX4's message definitions (msg/*.msg), the fields this vehicle fills."""

ARMING_STATE_DISARMED, ARMING_STATE_ARMED = 1, 2
NAV_STATE = {"POSCTL": 2, "AUTO.MISSION": 3, "AUTO.LOITER": 4, "AUTO.RTL": 5, "OFFBOARD": 14, "AUTO.TAKEOFF": 17,
             "AUTO.LAND": 18}
"""Our modes (PX4's custom_mode encoding, :data:`mavlink_links.PX4_MODES`) -> vehicle_status.nav_state."""
VEHICLE_TYPE_ROTARY_WING = 1
HIL_STATE_ON = 1

INFO = {"sys_name": "uav_sac", "ver_hw": "UAV_SAC_SITL", "sys_os_name": "Linux", "sys_toolchain": "python",
        "sys_mcu": "JSBSim AR.Drone 2.0 model (SITL)"}
"""ulog_info's header strings: sys_name and ver_hw are what Flight Review shows and keys on."""


def _pack_format(fields: list[Field]) -> struct.Struct:
    codes = []
    for typ, _ in fields:
        base, _, n = typ.partition("[")
        codes.append((n.rstrip("]") if n else "") + TYPE_CODES[base])
    return struct.Struct("<" + "".join(codes))


class ULogWriter:
    """Writes a ULog file: :meth:`definitions` once (formats, info, parameters), then
    :meth:`subscribe`, :meth:`data`, :meth:`log` and :meth:`parameter` in the data section."""

    def __init__(self, fh: BinaryIO, start_usec: int) -> None:
        self.fh = fh
        self.structs: dict[int, struct.Struct] = {}
        self.ids: dict[str, int] = {}
        fh.write(HEADER_MAGIC + bytes([ULOG_VERSION]) + struct.pack("<Q", start_usec))
        # flag bits: the first message after the header; no compat/incompat flags, nothing appended
        self._message("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))

    def _message(self, kind: str, payload: bytes) -> None:
        self.fh.write(struct.pack("<HB", len(payload), ord(kind)) + payload)

    def definitions(self, topics: dict[str, list[Field]], info: dict[str, str | int],
                    parameters: dict[str, float | int]) -> None:
        for name, fields in topics.items():
            self._message("F", f"{name}:{''.join(f'{t} {n};' for t, n in fields)}".encode())
        for key, value in info.items():
            self._key_value("I", key, value)
        for key, value in parameters.items():
            self.parameter(key, value)

    def _key_value(self, kind: str, key: str, value: str | int | float) -> None:
        if isinstance(value, str):
            raw = value.encode()
            typed, packed = f"char[{len(raw)}] {key}", raw
        elif isinstance(value, int):
            typed, packed = f"int32_t {key}", struct.pack("<i", value)
        else:
            typed, packed = f"float {key}", struct.pack("<f", value)
        self._message(kind, bytes([len(typed)]) + typed.encode() + packed)

    def parameter(self, name: str, value: int | float) -> None:
        """A parameter: int32_t for ints, float otherwise (PX4's two parameter types)."""
        self._key_value("P", name, value)

    def subscribe(self, topic: str, fields: list[Field], multi_id: int = 0) -> int:
        msg_id = len(self.ids)
        self.ids[topic] = msg_id
        self.structs[msg_id] = _pack_format(fields)
        self._message("A", struct.pack("<BH", multi_id, msg_id) + topic.encode())
        return msg_id

    def data(self, topic: str, values: list) -> None:
        msg_id = self.ids[topic]
        self._message("D", struct.pack("<H", msg_id) + self.structs[msg_id].pack(*values))

    def log(self, severity: int, timestamp_usec: int, text: str) -> None:
        """A logged message: PX4 writes the level as the ASCII digit of the syslog severity."""
        self._message("L", struct.pack("<BQ", ord("0") + min(max(severity, 0), 7), timestamp_usec) + text.encode())


def _flatten(values) -> list:
    out = []
    for v in values:
        out.extend(v if isinstance(v, list | tuple) else [v])
    return out


def _vehicle_usec(msg) -> int | None:
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return int(t) * 1000
    t = getattr(msg, "time_usec", None)
    return int(t) if t is not None else None


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _param_value(msg) -> int | float:
    if msg.param_type in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64):
        return float(msg.param_value)
    return int(msg.param_value)


def _setpoint(msg) -> list:
    mask = msg.type_mask
    nan = float("nan")

    def masked(bits: tuple[int, int, int], values) -> list[float]:
        return [nan if mask & b else float(v) for b, v in zip(bits, values, strict=True)]

    return [masked((1, 2, 4), (msg.x, msg.y, msg.z)), masked((8, 16, 32), (msg.vx, msg.vy, msg.vz)),
            masked((64, 128, 256), (msg.afx, msg.afy, msg.afz)), [nan] * 3,
            nan if mask & 1024 else float(msg.yaw), nan if mask & 2048 else float(msg.yaw_rate)]


class _Converter:
    """MAVLink messages (tlog order) -> (topic, values) rows, in vehicle time."""

    def __init__(self) -> None:
        self.now = 0  # the latest vehicle time seen: the stamp of messages without a clock
        self.heading = float("nan")
        self.ref = (0, float("nan"), float("nan"), float("nan"), False)  # ref_timestamp, lat, lon, alt, valid
        self.armed_time = 0
        self.nav = (None, 0)  # (nav_state, since)
        self.last: dict[str, int] = {}

    def rows(self, m) -> list[tuple[str, int, list]]:
        t = m.get_type()
        own = _vehicle_usec(m)
        if own is not None and own > 0:
            self.now = max(self.now, own)
        ts = own if own is not None and own > 0 else self.now
        if t == "LOCAL_POSITION_NED":
            ref_ts, lat, lon, alt, valid = self.ref
            return [("vehicle_local_position", ts, [ts, ts, ref_ts, lat, lon, m.x, m.y, m.z, m.vx, m.vy, m.vz,
                                                   self.heading, alt, True, True, True, True, valid, valid])]
        if t == "GLOBAL_POSITION_INT":
            return [("vehicle_global_position", ts, [ts, ts, m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0])]
        if t == "ATTITUDE_QUATERNION":
            return [("vehicle_attitude", ts, [ts, ts, [m.q1, m.q2, m.q3, m.q4]])]
        if t == "ATTITUDE":
            self.heading = m.yaw
            return [("vehicle_angular_velocity", ts, [ts, ts, [m.rollspeed, m.pitchspeed, m.yawspeed]])]
        if t == "ACTUATOR_OUTPUT_STATUS":
            control = [float(v) / 100.0 for v in m.actuator[:N_MOTORS]] + [float("nan")] * (12 - N_MOTORS)
            return [("actuator_motors", ts, [ts, ts, control, 0])]
        if t == "SERVO_OUTPUT_RAW":
            out = [float(getattr(m, f"servo{i}_raw", 0) or 0) for i in range(1, 17)]
            return [("actuator_outputs", ts, [ts, out, N_MOTORS])]
        if t == "POSITION_TARGET_LOCAL_NED":
            return [("trajectory_setpoint", ts, [ts, *_setpoint(m)])]
        if t == "HOME_POSITION":
            self.ref = (self.now, m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0, True)
        if t == "HEARTBEAT" and m.get_srcComponent() == FIRMWARE_COMPID:
            from mavlink_links import mode_name

            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed and not self.armed_time:
                self.armed_time = ts
            elif not armed:
                self.armed_time = 0
            nav = NAV_STATE.get(mode_name(m.custom_mode), 0)
            if nav != self.nav[0]:
                self.nav = (nav, ts)
            return [("vehicle_status", ts, [ts, self.armed_time, self.nav[1],
                                            ARMING_STATE_ARMED if armed else ARMING_STATE_DISARMED, nav, HIL_STATE_ON,
                                            VEHICLE_TYPE_ROTARY_WING, m.type, m.get_srcSystem(),
                                            m.get_srcComponent()])]
        return []


def read_tlog(tlog: Path) -> list:
    """The vehicle's messages in a tlog (pymavlink's format), in order."""
    from mavlink_links import mavutil

    if not Path(tlog).exists():
        raise FileNotFoundError(f"tlog not found: {tlog}")
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    out = []
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA" and m.get_srcSystem() == VEHICLE_SYSID:
            out.append(m)
    return out


def tlog_to_ulog(tlog: Path, ulg: Path) -> dict[str, int]:
    """Write ``tlog``'s flight as the ULog ``ulg``; returns the rows written per topic (and
    'logged' for the STATUSTEXTs).  A topic's samples whose vehicle time goes back (a vehicle
    that restarted within the tlog) are left out, so each topic's timestamps are monotonic.
    ValueError if the tlog holds nothing from the vehicle."""
    msgs = read_tlog(tlog)
    if not msgs:  # an empty .ulg would open as a flight of nothing
        raise ValueError(f"no messages from the vehicle (system {VEHICLE_SYSID}) in {tlog}")
    conv = _Converter()
    rows: list[tuple[str, int, list]] = []
    events: list[tuple[int, int, str]] = []
    params: dict[str, int | float] = {"MAV_TYPE": mavlink.MAV_TYPE_QUADROTOR, "MAV_SYS_ID": VEHICLE_SYSID}
    seen_params: set[str] = set()
    changes: list[tuple[int, str, int | float]] = []
    for m in msgs:
        t = m.get_type()
        for topic, ts, values in conv.rows(m):
            if ts >= conv.last.get(topic, 0):
                conv.last[topic] = ts
                rows.append((topic, ts, _flatten(values)))
        if t == "STATUSTEXT":
            events.append((conv.now, m.severity, m.text))
        elif t == "PARAM_VALUE":
            name, value = m.param_id, _param_value(m)
            if name not in seen_params:
                seen_params.add(name)
                params[name] = value
            elif params.get(name) != value:
                changes.append((conv.now, name, value))
    start = min([ts for _, ts, _ in rows] + [ts for ts, _, _ in events], default=0)
    counts = {topic: 0 for topic in TOPICS}
    Path(ulg).parent.mkdir(parents=True, exist_ok=True)
    with open(ulg, "wb") as fh:
        w = ULogWriter(fh, start)
        info: dict[str, str | int] = {**INFO, "ver_sw": _git_revision(), "time_ref_utc": 0,
                                      "sys_log_source": Path(tlog).name}
        w.definitions(TOPICS, info, {k: v for k, v in params.items() if _finite(v)})
        used = [topic for topic in TOPICS if any(r[0] == topic for r in rows)]
        for topic in used:
            w.subscribe(topic, TOPICS[topic])
        ev, ch = iter(events), iter(changes)
        next_ev, next_ch = next(ev, None), next(ch, None)
        for topic, ts, values in rows:
            while next_ev is not None and next_ev[0] <= ts:
                w.log(next_ev[1], next_ev[0], next_ev[2])
                next_ev = next(ev, None)
            while next_ch is not None and next_ch[0] <= ts:
                w.parameter(next_ch[1], next_ch[2])
                next_ch = next(ch, None)
            w.data(topic, values)
            counts[topic] += 1
        while next_ev is not None:
            w.log(next_ev[1], next_ev[0], next_ev[2])
            next_ev = next(ev, None)
    counts["logged"] = len(events)
    return {k: v for k, v in counts.items() if v}


def _finite(v: int | float) -> bool:
    return isinstance(v, int) or math.isfinite(v)


__all__ = ["TOPICS", "ULogWriter", "tlog_to_ulog", "read_tlog"]
