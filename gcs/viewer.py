"""Rerun telemetry viewer/recorder: the vehicle's MAVLink telemetry on a sim-time timeline.

Entities (NED world, ``world`` has RIGHT_HAND_Z_DOWN view coordinates):
  world/drone              Transform3D (position, attitude; Rerun quaternions are xyzw, MAVLink's wxyz)
                           and the velocity arrow (m/s drawn as m x VELOCITY_ARROW_S, body FRD)
  world/drone/arms|nose    the X frame and the nose (static, body FRD)
  world/drone/rotors       the four rotor discs, coloured by their PWM (blue 0 % -> red 100 %, in
                           PWM_COLOUR_STEP steps, logged when a colour changes)
  world/trail/NNNN         the path flown, in segments of TRAIL_SEGMENT points (each logged
                           while it grows, then left: the data grows linearly with the flight)
  world/target, world/target_path/NNNN   the target in force (logged when it moves) and the
                           targets it has been
  world/ground, world/ground/grid   the 5 m ground square and its lines every metre (static)
  motors                   the four motors' PWM % (one entity, a series per motor: few chunks)
  rates                    body rates p, q, r, rad/s
  position/<axis>          NED position flown and the target's, per axis, m
  distance                 to the target, m;  events  STATUSTEXT, mode and arming changes

:func:`blueprint` lays them out (sent with every recording, so each load looks the same); a
live view's plots scroll (the last :data:`PLOT_WINDOW_S` of sim time), a tlog's show the flight.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from datetime import timedelta
from pathlib import Path

import numpy as np

from flightsim import constants as C
from flightsim.frames import rotation_rows_from_quaternion
from mavlink_links import FIRMWARE_COMPID, VEHICLE_SYSID, mavlink

MOTOR_COLOURS = [(230, 60, 60), (60, 200, 60), (60, 120, 230), (230, 180, 40)]
TRAIL_EVERY = 5
"""Positions between re-logs of the growing trail segment."""
TRAIL_SEGMENT = 100
"""Positions per trail segment entity."""
ROTOR_RADIUS_M = 0.1
"""The AR.Drone 2.0's propellers are ~20 cm across."""
VELOCITY_ARROW_S = 0.5
PWM_COLOUR_STEP = 5.0
"""Rotor colours change in steps of this many PWM %: a hovering drone's rotors keep one colour
instead of a new one at every report (a live web viewer ingests each one)."""
AXES = ("north", "east", "down")
VIEW_NAMES = ("3D: drone, trail, target (NED, m)", "motors [PWM %]", "body rates [rad/s]", "north [m]", "east [m]",
              "down [m]", "distance to target [m]", "events")
"""The blueprint's view names (a browser test looks for each)."""
LIVE_BATCHING = {"flush_tick": timedelta(milliseconds=150), "flush_num_bytes": 1 << 20, "flush_num_rows": 10_000}
"""Rerun's micro-batching: a chunk per entity every 150 ms at most.  The tick is the data's
latency to a live viewer (0-150 ms); software-rendered at ~3 frames/s with the plots in a
window (:data:`PLOT_WINDOW_S`) the web viewer keeps up with it (tests/test_viewer_live.py: the
data reached the viewer 0.06-0.23 s after the vehicle sent it, against 0.04-0.43 s at 350 ms;
at 75 ms it did not catch up with the history it receives on connecting)."""
PLOT_WINDOW_S = 20.0
"""A live view's plots show this many seconds up to the time cursor (``uav view --plot-window``)."""
GROUND_HALF_SIZE_M = 2.5
VIEW_BACKGROUND = (235, 235, 235)


def blueprint(plot_window_s: float | None = None):
    """The layout: a large 3D view beside the plots and the event log, units in the names.  With
    ``plot_window_s`` the plots scroll: they show that many seconds up to the time cursor, so a
    live view's cost per frame stays bounded however long the flight (else the whole flight)."""
    import rerun.blueprint as rrb

    names = dict(zip(("3d", "motors", "rates", "north", "east", "down", "distance", "events"), VIEW_NAMES,
                     strict=True))
    window = None if plot_window_s is None else rrb.VisibleTimeRange(
        "sim_time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(plot_window_s)),
        end=rrb.TimeRangeBoundary.cursor_relative())

    def plot(origin: str, name: str, **kwargs):
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=window, **kwargs)

    plots = rrb.Vertical(
        plot("/motors", names["motors"], axis_y=rrb.ScalarAxis(range=(0.0, 100.0))),
        plot("/rates", names["rates"]),
        rrb.Horizontal(*(plot(f"/position/{a}", names[a]) for a in AXES)),
        plot("/distance", names["distance"]),
        rrb.TextLogView(origin="/events", name=names["events"]),
        row_shares=[2, 2, 2, 2, 1.5],
    )
    # Rerun's infinite grid and gradient background are full-view shader passes, ~15 % of a frame
    # software-rendered (tests/test_viewer_live.py); the ground's own grid of lines shows the metres.
    world = rrb.Spatial3DView(origin="/world", name=names["3d"], line_grid=False, background=VIEW_BACKGROUND)
    return rrb.Blueprint(
        rrb.Horizontal(world, plots, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),
        auto_views=False,
    )


def ground_grid_lines(half_size_m: float = GROUND_HALF_SIZE_M) -> list[list[list[float]]]:
    """Lines every metre across the ground square (NED, on the ground)."""
    ticks = np.arange(-np.floor(half_size_m), np.floor(half_size_m) + 0.5)
    return ([[[float(x), -half_size_m, 0.0], [float(x), half_size_m, 0.0]] for x in ticks]
            + [[[-half_size_m, float(y), 0.0], [half_size_m, float(y), 0.0]] for y in ticks])


def _pwm_colours(pwm) -> list[tuple[int, int, int]]:
    out = []
    for v in pwm:
        f = min(max(float(v) / 100.0, 0.0), 1.0)
        out.append((int(40 + 200 * f), int(90 * (1 - abs(2 * f - 1))), int(230 * (1 - f) + 20)))
    return out


class FlightRecorder:
    """Turns MAVLink telemetry messages into Rerun log calls (live or from a tlog)."""

    def __init__(self, recording, plot_window_s: float | None = None):
        import rerun as rr

        self.rr = rr
        self.rec = recording
        self.position: np.ndarray | None = None
        self.quat_xyzw = [0.0, 0.0, 0.0, 1.0]
        self.target: np.ndarray | None = None
        self.trail: list[list[float]] = []
        self.targets: list[list[float]] = []
        self.rows = 0
        self._mode = None
        self._armed = None
        self._rotor_steps: tuple[int, ...] | None = None
        rr.send_blueprint(blueprint(plot_window_s), recording=recording)
        self._log_static()

    def _log_static(self) -> None:
        rr = self.rr
        rec = self.rec
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True, recording=rec)
        p = C.MOTOR_POSITIONS_FRD_M
        rr.log("world/drone/arms", rr.LineStrips3D([[p[0], p[2]], [p[1], p[3]]], colors=[(40, 40, 40)],
                                                   radii=0.012), static=True, recording=rec)
        rr.log("world/drone/nose", rr.Arrows3D(origins=[[0, 0, 0]], vectors=[[0.25, 0, 0]], colors=[(20, 20, 20)],
                                               radii=0.01), static=True, recording=rec)
        self._log_rotors(np.zeros(4))
        g = GROUND_HALF_SIZE_M
        rr.log("world/ground", rr.Boxes3D(centers=[[0, 0, 0.005]], half_sizes=[[g, g, 0.005]],
                                          colors=[(200, 200, 200)]), static=True, recording=rec)
        rr.log("world/ground/grid", rr.LineStrips3D(ground_grid_lines(), colors=[(150, 150, 150)], radii=0.004),
               static=True, recording=rec)
        rr.log("motors", rr.SeriesLines(colors=MOTOR_COLOURS, names=[f"{n} [%]" for n in C.MOTOR_NAMES]),
               static=True, recording=rec)
        rr.log("rates", rr.SeriesLines(colors=MOTOR_COLOURS[:3], names=["p [rad/s]", "q [rad/s]", "r [rad/s]"]),
               static=True, recording=rec)
        for axis in AXES:
            rr.log(f"position/{axis}", rr.SeriesLines(colors=[(30, 110, 220), (220, 0, 220)],
                                                      names=[f"{axis} flown [m]", f"{axis} target [m]"]),
                   static=True, recording=rec)
        rr.log("distance", rr.SeriesLines(colors=[(255, 140, 0)], names=["distance [m]"]), static=True, recording=rec)

    def _log_rotors(self, pwm) -> None:
        steps = tuple(round(float(v) / PWM_COLOUR_STEP) for v in pwm)
        if steps == self._rotor_steps:
            return
        self._rotor_steps = steps
        rr = self.rr
        n = len(C.MOTOR_POSITIONS_FRD_M)
        self.rr.log("world/drone/rotors", rr.Ellipsoids3D(
            centers=C.MOTOR_POSITIONS_FRD_M, half_sizes=[[ROTOR_RADIUS_M, ROTOR_RADIUS_M, 0.008]] * n,
            colors=_pwm_colours([k * PWM_COLOUR_STEP for k in steps]), fill_mode="solid"), recording=self.rec)

    def _time(self, seconds: float) -> None:
        self.rr.set_time("sim_time", duration=float(seconds), recording=self.rec)

    def _segmented(self, prefix: str, points: list[list[float]], colour, radius: float) -> None:
        """Log the segment that ``points``' last point belongs to (with the previous point, so the
        segments join)."""
        k = (len(points) - 1) // TRAIL_SEGMENT
        seg = points[max(0, k * TRAIL_SEGMENT - 1):]
        self.rr.log(f"{prefix}/{k:04d}", self.rr.LineStrips3D([seg], colors=[colour], radii=radius), recording=self.rec)

    def on_message(self, msg) -> None:
        rr = self.rr
        rec = self.rec
        t = msg.get_type()
        if t == "LOCAL_POSITION_NED":
            self._time(msg.time_boot_ms / 1000.0)
            self.position = np.array([msg.x, msg.y, msg.z])
            x, y, z, w = self.quat_xyzw
            body_to_ned = np.array(rotation_rows_from_quaternion((w, x, y, z))).reshape(3, 3)
            velocity_frd = body_to_ned.T @ np.array([msg.vx, msg.vy, msg.vz])
            pose = rr.Transform3D(translation=self.position, quaternion=rr.Quaternion(xyzw=self.quat_xyzw))
            arrow = rr.Arrows3D(origins=[[0.0, 0.0, 0.0]], vectors=[velocity_frd * VELOCITY_ARROW_S],
                                colors=[(0, 160, 90)], radii=0.012)
            rr.log("world/drone", pose, arrow, recording=rec)
            self.trail.append(self.position.tolist())
            if len(self.trail) % TRAIL_EVERY == 0 or len(self.trail) % TRAIL_SEGMENT == 1:
                self._segmented("world/trail", self.trail, (255, 140, 0), 0.01)
            if self.target is not None:
                rr.log("distance", rr.Scalars(float(np.linalg.norm(self.position - self.target))), recording=rec)
                for axis, flown, target in zip(AXES, self.position, self.target, strict=True):
                    rr.log(f"position/{axis}", rr.Scalars([float(flown), float(target)]), recording=rec)
            self.rows += 1
        elif t == "ATTITUDE_QUATERNION":
            self._time(msg.time_boot_ms / 1000.0)
            self.quat_xyzw = [msg.q2, msg.q3, msg.q4, msg.q1]  # MAVLink w, x, y, z -> Rerun x, y, z, w
        elif t == "ATTITUDE":
            self._time(msg.time_boot_ms / 1000.0)
            rr.log("rates", rr.Scalars([float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)]),
                   recording=rec)
        elif t == "POSITION_TARGET_LOCAL_NED":
            self._time(msg.time_boot_ms / 1000.0)
            target = np.array([msg.x, msg.y, msg.z])
            moved = self.target is None or float(np.linalg.norm(target - self.target)) > 0.005
            self.target = target
            if moved:
                rr.log("world/target", rr.Points3D([target], colors=[(220, 0, 220)], radii=0.04), recording=rec)
                self.targets.append(target.tolist())
                self._segmented("world/target_path", self.targets, (220, 0, 220), 0.006)
        elif t == "ACTUATOR_OUTPUT_STATUS":
            self._time(msg.time_usec / 1e6)
            rr.log("motors", rr.Scalars([float(v) for v in msg.actuator[:4]]), recording=rec)
            self._log_rotors(msg.actuator[:4])
        elif t == "STATUSTEXT":
            rr.log("events", rr.TextLog(msg.text, level=_level(msg.severity)), recording=rec)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == FIRMWARE_COMPID:
            from mavlink_links import mode_name

            mode = mode_name(msg.custom_mode)
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if (mode, armed) != (self._mode, self._armed):
                self._mode, self._armed = mode, armed
                rr.log("events", rr.TextLog(f"{mode} {'ARMED' if armed else 'disarmed'}", level="INFO"),
                       recording=rec)


def _level(severity: int) -> str:
    return "ERROR" if severity <= 3 else "WARN" if severity == 4 else "INFO"


def rerun_executable() -> str:
    """The rerun viewer binary beside this interpreter (a venv's bin/ need not be on PATH)."""
    import shutil
    import sys

    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


def new_recording(spawn: bool = False, save: Path | None = None, grpc_url: str | None = None):
    """A recording that tees to a file, a spawned native viewer and/or a gRPC server (the web
    viewer's, see :class:`WebViewer`), with live micro-batching."""
    import rerun as rr

    rec = rr.RecordingStream("uav_sac_flight", batcher_config=rr.ChunkBatcherConfig(**LIVE_BATCHING))
    sinks = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if spawn:
        rr.spawn(recording=rec, connect=False, executable_path=rerun_executable())
        sinks.append(rr.GrpcSink())
    if grpc_url is not None:
        sinks.append(rr.GrpcSink(grpc_url))
    if sinks:
        rec.set_sinks(*sinks)
    return rec


class WebViewer:
    """The Rerun web viewer and its gRPC proxy as one child process bound to 127.0.0.1
    (``rerun --serve-web``), so a recording can tee to it and to a file at once."""

    def __init__(self, web_port: int, grpc_port: int, group) -> None:
        self.web_port, self.grpc_port = web_port, grpc_port
        self.grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{web_port}/?url={self.grpc_url.replace('+', '%2B')}"
        group.start("rerun-web", [rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                                  "--web-viewer-port", str(web_port), "--hide-welcome-screen"])
        _wait_tcp(web_port, 30.0)
        _wait_tcp(grpc_port, 30.0)


def _wait_tcp(port: int, timeout_s: float) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun web viewer did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


DRAIN_QUIET_S = 0.3
"""A stopping recorder stops after this long with nothing more to read."""
RECEIVE_BUFFER_BYTES = 8 << 20
"""The recorder's socket buffer: room for a lockstep flight's telemetry while it catches up."""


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

    def __init__(self, port: int, recording, tlog: Path | None = None, signing_key: bytes | None = None,
                 plot_window_s: float | None = None):
        from mavlink_links import connect

        self.conn = connect(f"udpin:127.0.0.1:{port}", key=signing_key)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.tlog = None
        if tlog is not None:  # pymavlink's tlog: 8-byte big-endian usec (here vehicle time), then the frame
            Path(tlog).parent.mkdir(parents=True, exist_ok=True)
            self.tlog = open(tlog, "wb")  # noqa: SIM115
        self.recorder = FlightRecorder(recording, plot_window_s)
        self._stop = threading.Event()
        self._drain_deadline = 0.0
        self.thread: threading.Thread | None = None

    def run(self, duration_s: float | None = None) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        clock = VehicleClock()
        quiet_since = None
        while deadline is None or time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if self._stop.is_set() and time.monotonic() > self._drain_deadline:
                return  # the sender is still talking: a live view stops here
            if m is None:
                if self._stop.is_set():  # stopping: done once nothing more is waiting
                    quiet_since = quiet_since or time.monotonic()
                    if time.monotonic() - quiet_since >= DRAIN_QUIET_S:
                        return
                continue
            quiet_since = None
            if m.get_type() != "BAD_DATA" and m.get_srcSystem() == VEHICLE_SYSID:
                if self.tlog is not None:
                    self.tlog.write(struct.pack(">Q", clock.stamp_usec(m) & ~3) + m.get_msgbuf())
                self.recorder.on_message(m)

    def start(self) -> LiveRecorder:
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()
        return self

    def stop(self, drain_s: float = 30.0) -> None:
        """Stop after recording what has arrived (at most ``drain_s`` more): a lockstep flight
        outruns the recorder, and the end of the flight waits in the socket buffer.  Stop the
        sender first, or the recorder reads on until ``drain_s``."""
        self._drain_deadline = time.monotonic() + drain_s
        self._stop.set()
        if self.thread is not None:
            self.thread.join()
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
        if m.get_type() != "BAD_DATA" and m.get_srcSystem() == VEHICLE_SYSID:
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
