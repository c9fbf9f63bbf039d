"""Ground-station client: a pymavlink link to the vehicle with waits on ACKs and effects.

Every call either returns what it waited for or raises :class:`GcsError` with a message a
person can act on (refused, timed out, no vehicle).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from flightsim.constants import CONTROL_DT_S, MOTOR_NAMES
from gcs.plan import PlanItem
from mavlink_links import (
    DEFAULT_GCS_PORT,
    FIRMWARE_COMPID,
    HOME_ALT_M,
    PX4_MODES,
    VEHICLE_SYSID,
    connect,
    mavlink,
    mode_name,
    ned_to_latlon,
)

VEHICLE = (VEHICLE_SYSID, FIRMWARE_COMPID)
"""The (target_system, target_component) every command addresses."""

SETPOINT_STREAM_S = 0.1
"""A held OFFBOARD setpoint is re-sent this often (wall clock): well inside COM_OF_LOSS_T."""

TRACK_AHEAD_S = 1.0
"""A streamed path is sent this far ahead of the vehicle's clock (vehicle time): each setpoint
waits on the vehicle for its stamp, so a ground station that falls behind a lockstep vehicle
(up to ~1 s at its fastest) still hands over every setpoint before its time."""
TRACK_TOLERANCE_M = 0.001
"""A streamed path includes, besides one point per stream period, each point where the last
one's extrapolation would be further off than this: a corner is streamed where it is."""

RESULT_NAMES = {v: k.replace("MAV_RESULT_", "") for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_")
                and isinstance(v, int)}
MISSION_RESULT_NAMES = {e: v.name.replace("MAV_MISSION_", "") for e, v in mavlink.enums["MAV_MISSION_RESULT"].items()}
MISSION_COUNT_RETRY_S = 1.0
"""An upload's MISSION_COUNT is sent again after this long without a request (then the vehicle
asks again for any item it is missing)."""
MISSION_END_MODES = ("AUTO.LOITER", "AUTO.RTL")
"""Modes a mission hands over to by itself: its end (holding), an RTL item."""


class GcsError(RuntimeError):
    """A refusal or a timeout, with the reason."""


@dataclass
class Snapshot:
    latest: dict = field(default_factory=dict)
    statustexts: list[str] = field(default_factory=list)
    heartbeat_wall: float = 0.0
    counts: dict = field(default_factory=dict)


class VehicleClient:
    POSITION_MASK = 0b110111111000  # use x, y, z only
    POSITION_VELOCITY_MASK = 0b110111000000  # x, y, z and vx, vy, vz

    def __init__(self, port: int = DEFAULT_GCS_PORT, signing_key: bytes | None = None, timeout_s: float = 10.0):
        self.port = port
        self.conn = connect(f"udpin:127.0.0.1:{port}", key=signing_key)
        self.snap = Snapshot()
        self._chunks: dict[int, dict[int, str]] = {}  # long STATUSTEXTs being reassembled, by id
        self.timeout_s = timeout_s
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump(0.2)
            if "HEARTBEAT" in self.snap.latest and "LOCAL_POSITION_NED" in self.snap.latest:
                return
        raise GcsError(f"no vehicle heard on UDP port {port} within {timeout_s:.0f} s "
                       "(is `uav sim` running with this --gcs-port? a signing key mismatch also looks like this)")

    def close(self) -> None:
        self.conn.close()

    def vehicle_address(self) -> tuple[str, int]:
        """Where the vehicle's ground-station link sends from (and listens for replies)."""
        return next(iter(self.conn.clients))

    # ------------------------------------------------------------------ receiving
    def _take(self, m) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        if m.get_srcSystem() != VEHICLE_SYSID and t != "COMMAND_ACK":
            return
        self.snap.latest[t] = m
        self.snap.counts[t] = self.snap.counts.get(t, 0) + 1
        if t == "HEARTBEAT" and m.get_srcComponent() == FIRMWARE_COMPID:
            self.snap.heartbeat_wall = time.monotonic()
        elif t == "STATUSTEXT":
            self._statustext(m)

    def _statustext(self, m) -> None:
        """A STATUSTEXT, or a chunk of a long one (MAVLink 2: a non-zero id; the text is complete at
        a chunk shorter than 50 characters)."""
        text = m.text.rstrip("\x00")
        text_id = getattr(m, "id", 0)
        if not text_id:
            self.snap.statustexts.append(text)
            return
        parts = self._chunks.setdefault(text_id, {})
        parts[getattr(m, "chunk_seq", 0)] = text
        if len(text) < 50:
            self.snap.statustexts.append("".join(parts[k] for k in sorted(parts)))
            del self._chunks[text_id]

    def pump(self, wait_s: float = 0.0, until=None):
        """Read everything waiting (and up to ``wait_s`` more); returns the first message ``until`` accepts."""
        deadline = time.monotonic() + wait_s
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                # wait in the kernel (select), not in a polling loop that steals the vehicle's CPU
                m = self.conn.recv_match(blocking=True, timeout=min(left, 0.05))
                if m is None:
                    continue
            self._take(m)
            if until is not None and until(m):
                return m

    def latest(self, kind: str):
        return self.snap.latest.get(kind)

    def position(self) -> np.ndarray:
        lp = self.latest("LOCAL_POSITION_NED")
        return np.array([lp.x, lp.y, lp.z])

    def sim_time_ms(self) -> int:
        lp = self.latest("LOCAL_POSITION_NED")
        return int(lp.time_boot_ms)

    def armed(self) -> bool:
        hb = self.latest("HEARTBEAT")
        return bool(hb and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> str:
        hb = self.latest("HEARTBEAT")
        return mode_name(hb.custom_mode) if hb else "unknown"

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_s: float = 3.0, retries: int = 2,
                frame: int | None = None) -> None:
        """COMMAND_LONG (or, with a ``frame``, COMMAND_INT: params 5 and 6 as int32, e.g. degE7)
        and its COMMAND_ACK; a refusal raises with the vehicle's reason."""
        p = list(params) + [0.0] * (7 - len(params))
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        for attempt in range(retries + 1):
            n_text = len(self.snap.statustexts)
            if frame is None:
                self.conn.mav.command_long_send(*VEHICLE, command, attempt, *p)
            else:
                self.conn.mav.command_int_send(*VEHICLE, frame, command, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
            ack = self.pump(timeout_s / (retries + 1),
                            until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == command)
            if ack is not None:
                if ack.result != mavlink.MAV_RESULT_ACCEPTED:
                    self.pump(0.2)  # the reason, in a STATUSTEXT, may follow the ACK
                    reason = "; ".join(self.snap.statustexts[n_text:]) or "no reason given"
                    raise GcsError(f"{name} refused ({RESULT_NAMES.get(ack.result, ack.result)}): {reason}")
                return
        raise GcsError(f"{name}: no COMMAND_ACK within {timeout_s:.1f} s")

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.wait(lambda: self.armed(), 3.0, "vehicle did not report armed")

    def disarm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        self.wait(lambda: not self.armed(), 3.0, "vehicle did not report disarmed")

    def set_mode(self, name: str) -> None:
        if name not in PX4_MODES:
            raise GcsError(f"unknown mode {name!r}; valid: {sorted(PX4_MODES)}")
        main, sub = PX4_MODES[name]
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        self.wait(lambda: self.mode() == name, 3.0, f"vehicle did not enter {name}")

    def takeoff(self, altitude_m: float | None, timeout_s: float = 30.0) -> None:
        alt = float("nan") if altitude_m is None else float(altitude_m)
        n_text = len(self.snap.statustexts)
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), alt)
        self.wait(lambda: "takeoff complete" in self.snap.statustexts[n_text:] or not self.armed(), timeout_s,
                  "takeoff did not complete")
        if not self.armed():
            raise GcsError("vehicle disarmed during takeoff: " + "; ".join(self.snap.statustexts[n_text:]))
        self.pump(0.2)

    def land(self, timeout_s: float = 60.0) -> None:
        self.command(mavlink.MAV_CMD_NAV_LAND)
        self.wait(lambda: not self.armed(), timeout_s, "did not land and disarm")
        self.pump(0.3)  # the last positions may trail the disarm heartbeat

    def wait(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump(0.01)
            if cond():
                return
        raise GcsError(f"timeout after {timeout_s:.0f} s: {what}")

    def send_setpoint(self, position_ned, velocity_ned=None, time_boot_ms: int = 0,
                      yaw_rad: float | None = None) -> None:
        """A LOCAL_NED setpoint; ``yaw_rad`` None means "hold the heading" (the yaw field ignored)."""
        p = [float(v) for v in position_ned]
        mask = self.POSITION_MASK if velocity_ned is None else self.POSITION_VELOCITY_MASK
        v = [0.0, 0.0, 0.0] if velocity_ned is None else [float(x) for x in velocity_ned]
        yaw = 0.0
        if yaw_rad is not None:
            mask &= ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
            yaw = float(yaw_rad)
        self.conn.mav.set_position_target_local_ned_send(time_boot_ms, *VEHICLE, mavlink.MAV_FRAME_LOCAL_NED,
                                                         mask, *p, *v, 0, 0, 0, yaw, 0)

    def target_in_force(self) -> np.ndarray | None:
        t = self.latest("POSITION_TARGET_LOCAL_NED")
        return None if t is None else np.array([t.x, t.y, t.z])

    def heading(self) -> float:
        return float(self.latest("ATTITUDE").yaw)

    def reposition(self, position_ned, yaw_rad: float | None = None) -> None:
        """MAV_CMD_DO_REPOSITION (COMMAND_INT, lat/lon degE7, altitude AMSL), as MAVSDK's
        goto_location: the vehicle holds there in AUTO.LOITER (degE7 rounds to ~1 cm)."""
        lat, lon = ned_to_latlon(float(position_ned[0]), float(position_ned[1]))
        home = self.latest("HOME_POSITION")
        home_alt = home.altitude / 1000.0 if home is not None else HOME_ALT_M
        alt = home_alt - float(position_ned[2]) + (home.z if home is not None else 0.0)
        yaw = math.degrees(yaw_rad) if yaw_rad is not None else float("nan")
        self.command(mavlink.MAV_CMD_DO_REPOSITION, -1, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, yaw,
                     round(lat * 1e7), round(lon * 1e7), alt, frame=mavlink.MAV_FRAME_GLOBAL)

    def goto(self, position_ned, tolerance_m: float = 0.1, settle_s: float = 1.0, timeout_s: float = 60.0,
             yaw_rad: float | None = None, yaw_tolerance_rad: float = math.radians(5.0)) -> float:
        """Fly to a position the way the mode in force takes one (PX4's rules): DO_REPOSITION in
        AUTO.LOITER, a setpoint stream in OFFBOARD (10 Hz of wall clock), one setpoint in POSCTL;
        wait until within tolerance (and, with a yaw, within ``yaw_tolerance_rad``) for
        ``settle_s`` sim s."""
        target = np.asarray(position_ned, dtype=np.float64)
        if not np.all(np.isfinite(target)) or (yaw_rad is not None and not math.isfinite(yaw_rad)):
            raise GcsError("target must be finite")
        if not self.armed():
            raise GcsError("vehicle is disarmed: arm and take off first")
        n_text = len(self.snap.statustexts)
        mode = self.mode()
        streaming = mode == "OFFBOARD"
        if mode == "AUTO.LOITER":
            self.reposition(target, yaw_rad)
        else:
            self.send_setpoint(target, yaw_rad=yaw_rad)
        last_sent = time.monotonic()
        deadline = time.monotonic() + timeout_s
        inside_since = None
        while time.monotonic() < deadline:
            self.pump(0.01)
            if streaming and time.monotonic() - last_sent >= SETPOINT_STREAM_S:
                self.send_setpoint(target, yaw_rad=yaw_rad)
                last_sent = time.monotonic()
            refused = [t for t in self.snap.statustexts[n_text:] if "refused" in t or "geofence" in t]
            if refused:
                raise GcsError(refused[0])
            if not self.armed():
                raise GcsError("vehicle disarmed during goto: " + "; ".join(self.snap.statustexts[n_text:]))
            d = float(np.linalg.norm(self.position() - target))
            now = self.sim_time_ms()
            yaw_ok = yaw_rad is None or abs(math.remainder(self.heading() - yaw_rad, 2 * math.pi)) <= yaw_tolerance_rad
            if d <= tolerance_m and yaw_ok:
                inside_since = now if inside_since is None else inside_since
                if now - inside_since >= settle_s * 1000:
                    return d
            else:
                inside_since = None
        raise GcsError(f"timeout: still {np.linalg.norm(self.position() - target):.2f} m from the target")

    def return_to_launch(self, timeout_s: float = 120.0) -> None:
        """AUTO.RTL: climb to RTL_RETURN_ALT, fly home, land; waits for the disarm."""
        self.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        self.wait(lambda: not self.armed(), timeout_s, "did not return, land and disarm")
        self.pump(0.3)

    def set_message_interval(self, msg_id: int, hz: float) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0 else -1)

    def track(self, positions: np.ndarray, velocities: np.ndarray, dt: float = CONTROL_DT_S, tolerance_m: float = 0.1,
              timeout_s: float = 300.0, period_s: float | None = None) -> dict:
        """Go to the path's start, then stream it in the vehicle's time; returns tracking figures.

        Each setpoint is a path point's position and velocity stamped with the vehicle time it is
        for, sent ``TRACK_AHEAD_S`` ahead: the vehicle flies ``p + v * (now - stamp)`` from each
        stamp to the next, the environment's moving target at every control step, whatever the
        stream's period (``period_s``, default every point) and however far behind the vehicle
        this client reads.  Distances are sampled from LOCAL_POSITION_NED (asked at the control
        rate) against the path at that time (``distances_m``, one per step, NaN where missed).
        """
        sent_at = stream_points(positions, velocities, dt, period_s or dt)
        self.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1.0 / dt)
        # the target in force at the same rate: held between 2 Hz reports, a moving one would
        # look to lag the drone by up to speed / 2 Hz (a saw-tooth in a recording's distance)
        self.set_message_interval(mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 1.0 / dt)
        self.goto(positions[0], tolerance_m=tolerance_m, settle_s=1.0)
        before = self.mode()
        if before not in ("OFFBOARD", "POSCTL"):  # a setpoint stream is OFFBOARD's (PX4), begun with one
            self.send_setpoint(positions[0])
            self.set_mode("OFFBOARD")
        self.pump(0.05)
        ahead = int(round(TRACK_AHEAD_S / dt))
        # the path begins ahead of the clock too, on a vehicle holding its start: not in the past
        # of a vehicle this client reads late, where its first setpoint would jump the target on
        t0 = self.sim_time_ms() + int(round(ahead * dt * 1000))
        steps = len(positions) - 1
        dists = np.full(steps, np.nan)
        deadline = time.monotonic() + timeout_s
        n_sent = 0
        k = 0
        while time.monotonic() < deadline:
            while n_sent < len(sent_at) and sent_at[n_sent] <= k + ahead:
                i = sent_at[n_sent]
                self.send_setpoint(positions[i], velocities[i], t0 + int(round(i * dt * 1000)))
                n_sent += 1
            m = self.pump(0.002, until=lambda m: m.get_type() == "LOCAL_POSITION_NED")
            if m is None:
                continue
            if not self.armed():
                raise GcsError("vehicle disarmed during track: " + "; ".join(self.snap.statustexts[-3:]))
            k = int(round((m.time_boot_ms - t0) / (dt * 1000)))
            if 0 < k <= steps:
                pos = np.array([m.x, m.y, m.z])
                dists[k - 1] = float(np.linalg.norm(pos - positions[k]))
            if k >= steps:
                break
        else:
            raise GcsError("timeout while tracking")
        self.send_setpoint(positions[-1])
        if before == "AUTO.LOITER":  # back to holding (where the stream ended), as it was
            self.set_mode(before)
        vals = dists[np.isfinite(dists)]
        return {"steps": steps, "samples": len(vals), "setpoints": len(sent_at),
                "mean_distance_m": float(vals.mean()) if len(vals) else math.nan,
                "max_distance_m": float(vals.max()) if len(vals) else math.nan,
                "distances_m": [None if math.isnan(d) else d for d in dists.tolist()]}

    # ------------------------------------------------------------------ missions
    def upload_mission(self, items: list[PlanItem], timeout_s: float = 15.0) -> None:
        """The mission protocol's upload: MISSION_COUNT, then each item the vehicle asks for
        (MISSION_ITEM_INT, or MISSION_ITEM for a legacy MISSION_REQUEST) until its MISSION_ACK; a
        refusal raises with the vehicle's reason (the item and the limit)."""
        n_text = len(self.snap.statustexts)
        mav = self.conn.mav

        def for_us(m) -> bool:
            return m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") and \
                getattr(m, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION

        def send_item(seq: int, legacy: bool) -> None:
            it = items[seq]
            head = (*VEHICLE, seq, it.frame, it.command, int(seq == 0), it.autocontinue, *it.params)
            if legacy:
                mav.mission_item_send(*head, it.x, it.y, it.z, mavlink.MAV_MISSION_TYPE_MISSION)
            else:
                mav.mission_item_int_send(*head, *it.wire_xy(), it.z, mavlink.MAV_MISSION_TYPE_MISSION)

        mav.mission_count_send(*VEHICLE, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
        deadline = time.monotonic() + timeout_s
        last_heard, last_sent = time.monotonic(), None
        while time.monotonic() < deadline:
            m = self.pump(0.2, until=for_us)
            if m is None:  # silence: the count, or the last item (its ACK may be lost: ACKed again), once more
                if time.monotonic() - last_heard > MISSION_COUNT_RETRY_S:
                    if last_sent is None:
                        mav.mission_count_send(*VEHICLE, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
                    else:
                        send_item(*last_sent)
                    last_heard = time.monotonic()
                continue
            last_heard = time.monotonic()
            if m.get_type() == "MISSION_ACK":
                if m.type == mavlink.MAV_MISSION_ACCEPTED:
                    return
                self.pump(0.2)  # the reason, in a STATUSTEXT, may follow the ACK
                reason = "; ".join(self.snap.statustexts[n_text:]) or "no reason given"
                raise GcsError(f"mission upload refused ({MISSION_RESULT_NAMES.get(m.type, m.type)}): {reason}")
            if not 0 <= m.seq < len(items):
                continue
            last_sent = (m.seq, m.get_type() == "MISSION_REQUEST")
            send_item(*last_sent)
        raise GcsError(f"mission upload: no MISSION_ACK within {timeout_s:.0f} s")

    def download_mission(self, timeout_s: float = 10.0, retries: int = 9) -> list[PlanItem]:
        """The mission on the vehicle (MISSION_REQUEST_LIST, then each item by MISSION_REQUEST_INT)."""
        mav = self.conn.mav
        count = None
        for _ in range(retries + 1):
            mav.mission_request_list_send(*VEHICLE, mavlink.MAV_MISSION_TYPE_MISSION)
            count = self.pump(timeout_s / (retries + 1), until=lambda m: m.get_type() == "MISSION_COUNT" and
                              getattr(m, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION)
            if count is not None:
                break
        if count is None:
            raise GcsError("mission download: no MISSION_COUNT")
        items = []
        for seq in range(count.count):
            for _ in range(retries + 1):
                mav.mission_request_int_send(*VEHICLE, seq, mavlink.MAV_MISSION_TYPE_MISSION)
                m = self.pump(timeout_s / (retries + 1),
                              until=lambda m, seq=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq)
                if m is not None:
                    items.append(PlanItem.from_wire(m))
                    break
            else:
                raise GcsError(f"mission download: item {seq} never came")
        mav.mission_ack_send(*VEHICLE, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items

    def clear_mission(self, timeout_s: float = 3.0) -> None:
        self.conn.mav.mission_clear_all_send(*VEHICLE, mavlink.MAV_MISSION_TYPE_MISSION)
        ack = self.pump(timeout_s, until=lambda m: m.get_type() == "MISSION_ACK")
        if ack is None or ack.type != mavlink.MAV_MISSION_ACCEPTED:
            raise GcsError(f"mission clear refused: {'; '.join(self.snap.statustexts[-2:]) or 'no answer'}")

    def fly_mission(self, count: int, on_reached=None, timeout_s: float = 600.0) -> dict:
        """Arm if needed, MAV_CMD_MISSION_START, then follow the mission to its end: landed and
        disarmed (a land item, or AUTO.RTL), or holding after the last item (AUTO.LOITER).
        ``on_reached(seq, vehicle_s, position_ned)`` is told of each MISSION_ITEM_REACHED."""
        if not self.armed():
            self.arm()
        n_text = len(self.snap.statustexts)
        reached: list[tuple[int, float]] = []

        def take(m) -> bool:
            if m.get_type() == "MISSION_ITEM_REACHED" and m.get_srcSystem() == VEHICLE_SYSID:
                t = self.sim_time_ms() / 1000.0
                reached.append((m.seq, t))
                if on_reached is not None:
                    on_reached(m.seq, t, self.position())
            return False

        start_ms = self.sim_time_ms()
        self.command(mavlink.MAV_CMD_MISSION_START, 0, max(count - 1, 0))
        deadline = time.monotonic() + timeout_s
        seen_mission = False
        while time.monotonic() < deadline:
            self.pump(0.05, until=take)
            mode = self.mode()
            seen_mission = seen_mission or mode == "AUTO.MISSION"
            if not self.armed():
                end = "landed"
                break
            done = bool(reached) and reached[-1][0] == count - 1
            if seen_mission and mode not in ("AUTO.MISSION", *MISSION_END_MODES) or \
                    (mode == "AUTO.LOITER" and seen_mission and not done):
                raise GcsError(f"mission interrupted: mode {mode} ("
                               + ("; ".join(self.snap.statustexts[n_text:][-3:]) or "no reason given") + ")")
            if mode == "AUTO.LOITER" and done:
                end = "holding"
                break
        else:
            raise GcsError(f"mission: not ended within {timeout_s:.0f} s (item {reached[-1][0] if reached else '-'} "
                           f"of {count} reached)")
        self.pump(0.3, until=take)  # the last positions and reports may trail the end
        return {"reached": reached, "end": end, "vehicle_s": (self.sim_time_ms() - start_ms) / 1000.0,
                "position": self.position().tolist()}

    # ------------------------------------------------------------------ parameters
    def params_list(self, timeout_s: float = 5.0) -> dict[str, float]:
        got: dict[str, float] = {}
        total = [None]

        def take(m):
            if m.get_type() == "PARAM_VALUE":
                got[m.param_id] = m.param_value
                total[0] = m.param_count
                return total[0] is not None and len(got) >= total[0]
            return False

        self.conn.mav.param_request_list_send(*VEHICLE)
        if self.pump(timeout_s, until=take) is None and (total[0] is None or len(got) < total[0]):
            raise GcsError(f"parameter list incomplete: {len(got)} of {total[0]}")
        return got

    def param_get(self, name: str, timeout_s: float = 3.0, retries: int = 2) -> float:
        m = None
        for _ in range(retries + 1):  # UDP: a request or its answer can be lost; ask again
            self.conn.mav.param_request_read_send(*VEHICLE, name.encode(), -1)
            m = self.pump(timeout_s / (retries + 1),
                          until=lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)
            if m is not None:
                break
        if m is None:
            reason = self.snap.statustexts[-1] if self.snap.statustexts else "no answer"
            raise GcsError(f"parameter {name}: {reason}")
        return float(m.param_value)

    def param_set(self, name: str, value: float, timeout_s: float = 3.0) -> float:
        n_text = len(self.snap.statustexts)
        self.conn.mav.param_set_send(*VEHICLE, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32)
        m = self.pump(timeout_s, until=lambda m: (m.get_type() == "PARAM_VALUE" and m.param_id == name) or
                      (m.get_type() == "STATUSTEXT" and name in m.text))
        if m is None:
            raise GcsError(f"parameter {name}: no answer")
        if m.get_type() == "STATUSTEXT" or abs(m.param_value - float(value)) > 1e-6 * max(1.0, abs(value)):
            self.pump(0.2)
            reason = "; ".join(t for t in self.snap.statustexts[n_text:] if name in t or "refused" in t)
            raise GcsError(f"parameter {name} refused: {reason or 'value not taken'}")
        return float(m.param_value)

    # ------------------------------------------------------------------ status
    def status_lines(self) -> list[str]:
        hb = self.latest("HEARTBEAT")
        lp = self.latest("LOCAL_POSITION_NED")
        tgt = self.target_in_force()
        act = self.latest("ACTUATOR_OUTPUT_STATUS")
        pos = self.position()
        lines = [
            f"mode      {self.mode()}   {'ARMED' if self.armed() else 'disarmed'}   "
            f"state {_state_name(hb.system_status) if hb else '?'}",
            f"position  N {pos[0]:+.3f}  E {pos[1]:+.3f}  D {pos[2]:+.3f} m   "
            f"(v {lp.vx:+.2f} {lp.vy:+.2f} {lp.vz:+.2f} m/s)   sim t {lp.time_boot_ms / 1000:.2f} s",
        ]
        if tgt is not None:
            lines.append(f"target    N {tgt[0]:+.3f}  E {tgt[1]:+.3f}  D {tgt[2]:+.3f} m   "
                         f"distance {np.linalg.norm(pos - tgt):.3f} m")
        if act is not None:
            lines.append("motor PWM " + "  ".join(f"{v:5.1f}" for v in act.actuator[:4]) +
                         f"   ({', '.join(MOTOR_NAMES)})")
        age = time.monotonic() - self.snap.heartbeat_wall
        lines.append(f"link      heartbeat {age:.1f} s ago, {sum(self.snap.counts.values())} messages")
        if self.snap.statustexts:
            lines.append("events    " + " | ".join(self.snap.statustexts[-4:]))
        return lines


def stream_points(positions: np.ndarray, velocities: np.ndarray, dt: float, period_s: float) -> list[int]:
    """The path points a stream sends: one per ``period_s``, and each point where extrapolating
    the last one sent (``p + v * t``, as the vehicle does) would miss it by more than
    ``TRACK_TOLERANCE_M`` (a corner, a curve): between them the vehicle's target stays within
    that of the path at every step."""
    every = max(1, int(round(period_s / dt)))
    out = [0]
    for i in range(1, len(positions)):
        j = out[-1]
        off = positions[j] + velocities[j] * ((i - j) * dt) - positions[i]
        if i - j >= every or float(np.sqrt(off @ off)) > TRACK_TOLERANCE_M:
            out.append(i)
    return out


def _state_name(s: int) -> str:
    e = mavlink.enums["MAV_STATE"]
    return e[s].name.replace("MAV_STATE_", "") if s in e else str(s)

