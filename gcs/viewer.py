"""Rerun telemetry viewer/recorder: the vehicle's MAVLink telemetry on a sim-time timeline.

Entities (NED world, ``world`` has RIGHT_HAND_Z_DOWN view coordinates):
  world/drone            Transform3D (position, attitude; Rerun quaternions are xyzw, MAVLink's wxyz)
  world/drone/arms       the X frame;  world/drone/rotors  the four rotors (motor order colours)
  world/target           the target in force;  world/trail  the path flown
  motors/<name>          per-motor PWM;  rates/p|q|r  body rates;  distance  to the target
  events                 STATUSTEXT, mode and arming changes
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path

import numpy as np

from flightsim import constants as C

MOTOR_COLOURS = [(230, 60, 60), (60, 200, 60), (60, 120, 230), (230, 180, 40)]
TRAIL_EVERY = 5


class FlightRecorder:
    """Turns MAVLink telemetry messages into Rerun log calls (live or from a tlog)."""

    def __init__(self, recording):
        import rerun as rr

        self.rr = rr
        self.rec = recording
        self.position: np.ndarray | None = None
        self.quat_xyzw = [0.0, 0.0, 0.0, 1.0]
        self.target: np.ndarray | None = None
        self.trail: list[list[float]] = []
        self.rows = 0
        self._mode = None
        self._armed = None
        self._log_static()

    def _log_static(self) -> None:
        rr = self.rr
        rec = self.rec
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True, recording=rec)
        p = C.MOTOR_POSITIONS_FRD_M
        rr.log("world/drone/arms", rr.LineStrips3D([[p[0], p[2]], [p[1], p[3]]], colors=[(40, 40, 40)],
                                                   radii=0.008), static=True, recording=rec)
        rr.log("world/drone/rotors", rr.Points3D(p, colors=MOTOR_COLOURS, radii=0.05,
                                                 labels=list(C.MOTOR_NAMES)), static=True, recording=rec)
        rr.log("world/ground", rr.Boxes3D(centers=[[0, 0, 0.005]], half_sizes=[[4, 4, 0.005]],
                                          colors=[(200, 200, 200)]), static=True, recording=rec)
        for i, name in enumerate(C.MOTOR_NAMES):
            rr.log(f"motors/{name}", rr.SeriesLines(colors=[MOTOR_COLOURS[i]], names=[name]), static=True,
                   recording=rec)

    def _time(self, seconds: float) -> None:
        self.rr.set_time("sim_time", duration=float(seconds), recording=self.rec)

    def on_message(self, msg) -> None:
        rr = self.rr
        rec = self.rec
        t = msg.get_type()
        if t == "LOCAL_POSITION_NED":
            self._time(msg.time_boot_ms / 1000.0)
            self.position = np.array([msg.x, msg.y, msg.z])
            rr.log("world/drone", rr.Transform3D(translation=self.position,
                                                 quaternion=rr.Quaternion(xyzw=self.quat_xyzw)), recording=rec)
            self.trail.append(self.position.tolist())
            if len(self.trail) % TRAIL_EVERY == 0:
                rr.log("world/trail", rr.LineStrips3D([self.trail], colors=[(255, 140, 0)], radii=0.01),
                       recording=rec)
            if self.target is not None:
                rr.log("distance", rr.Scalars(float(np.linalg.norm(self.position - self.target))), recording=rec)
            self.rows += 1
        elif t == "ATTITUDE_QUATERNION":
            self._time(msg.time_boot_ms / 1000.0)
            self.quat_xyzw = [msg.q2, msg.q3, msg.q4, msg.q1]  # MAVLink w, x, y, z -> Rerun x, y, z, w
        elif t == "ATTITUDE":
            self._time(msg.time_boot_ms / 1000.0)
            for name, v in (("p", msg.rollspeed), ("q", msg.pitchspeed), ("r", msg.yawspeed)):
                rr.log(f"rates/{name}", rr.Scalars(float(v)), recording=rec)
        elif t == "POSITION_TARGET_LOCAL_NED":
            self._time(msg.time_boot_ms / 1000.0)
            self.target = np.array([msg.x, msg.y, msg.z])
            rr.log("world/target", rr.Points3D([self.target], colors=[(220, 0, 220)], radii=0.04), recording=rec)
        elif t == "ACTUATOR_OUTPUT_STATUS":
            self._time(msg.time_usec / 1e6)
            for i, name in enumerate(C.MOTOR_NAMES):
                rr.log(f"motors/{name}", rr.Scalars(float(msg.actuator[i])), recording=rec)
        elif t == "STATUSTEXT":
            rr.log("events", rr.TextLog(msg.text, level=_level(msg.severity)), recording=rec)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            from mavlink_links import mode_name

            mode = mode_name(msg.custom_mode)
            armed = bool(msg.base_mode & 128)
            if (mode, armed) != (self._mode, self._armed):
                self._mode, self._armed = mode, armed
                rr.log("events", rr.TextLog(f"{mode} {'ARMED' if armed else 'disarmed'}", level="INFO"),
                       recording=rec)


def _level(severity: int) -> str:
    return "ERROR" if severity <= 3 else "WARN" if severity == 4 else "INFO"


def new_recording(spawn: bool = False, save: Path | None = None, web: bool = False, web_port: int = 9090):
    import rerun as rr

    rec = rr.RecordingStream("uav_sac_flight")
    sinks = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if spawn:
        rr.spawn(recording=rec, connect=False)
        sinks.append(rr.GrpcSink())
    if sinks:
        rec.set_sinks(*sinks)
    if web:
        uri = rr.serve_grpc(recording=rec)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    return rec


class VehicleClock:
    """tlog timestamps in vehicle time: the wall clock at the first message plus the vehicle's
    own clock (time_boot_ms / time_usec of the messages that carry one), so a lockstep flight
    of 52 s reads as 52 s in the log tools however fast it ran.  Messages without a time field
    take the latest; a vehicle whose clock starts again is anchored anew."""

    def __init__(self) -> None:
        self.anchor_usec: int | None = None
        self.vehicle_usec = 0
        self.last_usec = 0

    def stamp_usec(self, msg) -> int:
        t = getattr(msg, "time_boot_ms", None)
        t = t * 1000 if t is not None else getattr(msg, "time_usec", None)
        if t is not None and t > 0:
            if self.anchor_usec is None or t + 5_000_000 < self.vehicle_usec:  # first, or a restarted vehicle
                self.anchor_usec = int(time.time() * 1e6) - int(t)
            self.vehicle_usec = int(t)
        if self.anchor_usec is None:
            self.anchor_usec = int(time.time() * 1e6)
        self.last_usec = max(self.last_usec, self.anchor_usec + self.vehicle_usec)
        return self.last_usec


class LiveRecorder:
    """Listens where the vehicle sends ground-station telemetry, records it (and a tlog)."""

    def __init__(self, port: int, recording, tlog: Path | None = None, signing_key: bytes | None = None):
        from mavlink_links import connect

        self.conn = connect(f"udpin:127.0.0.1:{port}", key=signing_key)
        self.tlog = None
        if tlog is not None:  # pymavlink's tlog: 8-byte big-endian usec (here vehicle time), then the frame
            Path(tlog).parent.mkdir(parents=True, exist_ok=True)
            self.tlog = open(tlog, "wb")  # noqa: SIM115
        self.recorder = FlightRecorder(recording)
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None

    def run(self, duration_s: float | None = None) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        clock = VehicleClock()
        while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1:
                if self.tlog is not None:
                    self.tlog.write(struct.pack(">Q", clock.stamp_usec(m) & ~3) + m.get_msgbuf())
                self.recorder.on_message(m)

    def start(self) -> LiveRecorder:
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
        if self.tlog is not None:
            self.tlog.close()
        self.conn.close()


def tlog_to_recording(tlog: Path, recording) -> int:
    """Replay a tlog (pymavlink's format) into a recording; returns the number of messages."""
    from mavlink_links import mavutil

    if not Path(tlog).exists():
        raise FileNotFoundError(f"tlog not found: {tlog}")
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    rec = FlightRecorder(recording)
    n = 0
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1:
            rec.on_message(m)
            n += 1
    return n


def rrd_row_counts(path: Path) -> dict[str, int]:
    """Rows per entity path of an .rrd file (read back through rerun's chunk reader)."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0)
            continue
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts
