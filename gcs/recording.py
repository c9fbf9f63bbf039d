"""The Rerun recording of a flight: the vehicle's MAVLink telemetry on a sim-time timeline, and
its layout.  Where the telemetry comes from and where the recording goes: :mod:`gcs.sources`.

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

import numpy as np

from flightsim import constants as C
from flightsim.frames import rotation_rows_from_quaternion
from mavlink_links import FIRMWARE_COMPID, mavlink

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


class Segments:
    """A path logged in segments of ``TRAIL_SEGMENT`` points that keeps only the last one (and the
    point before it, where it joins the previous): a recorder of hours of flight holds one
    segment, not every point flown (a list of them grew ~6 MB per vehicle hour of a soak)."""

    def __init__(self) -> None:
        self.count = 0
        self.last: list[list[float]] = []
        """The segment the latest point belongs to, after the previous segment's last point."""

    def append(self, point: list[float]) -> None:
        self.count += 1
        if self.count > 1 and (self.count - 1) % TRAIL_SEGMENT == 0:  # a new segment begins
            del self.last[:-1]
        self.last.append(point)

    def __len__(self) -> int:
        return self.count


class FlightRecorder:
    """Turns MAVLink telemetry messages into Rerun log calls (live or from a tlog)."""

    def __init__(self, recording, plot_window_s: float | None = None):
        import rerun as rr

        self.rr = rr
        self.rec = recording
        self.position: np.ndarray | None = None
        self.quat_xyzw = [0.0, 0.0, 0.0, 1.0]
        self.target: np.ndarray | None = None
        self.trail = Segments()
        """The path flown: only its last segment is kept (the earlier ones are logged and left)."""
        self.targets = Segments()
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

    def _segmented(self, prefix: str, points: Segments, colour, radius: float) -> None:
        """Log the segment that ``points``' last point belongs to (with the previous point, so the
        segments join)."""
        k = (len(points) - 1) // TRAIL_SEGMENT
        self.rr.log(f"{prefix}/{k:04d}", self.rr.LineStrips3D([points.last], colors=[colour], radii=radius),
                    recording=self.rec)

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
