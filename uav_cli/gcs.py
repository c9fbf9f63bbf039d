"""``uav gcs``: the ground station's commands (each waits for the ACK or the effect)."""

from __future__ import annotations

import functools
import inspect
import math
from pathlib import Path

import typer

from mavlink_links.ids import DEFAULT_GCS_PORT
from uav_cli.common import fmt_ned, refuse, usage_error, write_json

app = typer.Typer(help="Ground station: command the vehicle (waits for the ACK or the effect).", no_args_is_help=True)
params_app = typer.Typer(help="The vehicle's parameters (value, unit, range, meaning).", no_args_is_help=True)
app.add_typer(params_app, name="params")
_GCS: dict = {}
LINK_OPTIONS = (
    ("port", int, typer.Option(None, help="UDP port the vehicle sends ground-station traffic to "
                                         f"(default {DEFAULT_GCS_PORT})")),
    ("signing_key", str, typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase")),
    ("connect_timeout", float, typer.Option(None, help="s to wait for the vehicle to be heard (default 10)")),
)
"""The ground station's link options: accepted before the subcommand (``uav gcs --port P status``)
and after it (``uav gcs status --port P``)."""


@app.callback()
def gcs_options(port: int = typer.Option(DEFAULT_GCS_PORT, help="UDP port the vehicle sends ground-station traffic to"),
                signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase"),
                connect_timeout: float = typer.Option(10.0, help="s to wait for the vehicle to be heard")) -> None:
    _GCS.update(port=port, signing_key=signing_key, connect_timeout=connect_timeout)


def command(name: str, on: typer.Typer | None = None, **settings):
    """A ground-station subcommand that also takes the link options after its name."""
    def decorate(fn):
        sig = inspect.signature(fn)
        extra = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=opt, annotation=ann)
                 for n, ann, opt in LINK_OPTIONS]

        @functools.wraps(fn)
        def with_link_options(*args, port=None, signing_key=None, connect_timeout=None, **kwargs):
            given = {"port": port, "signing_key": signing_key, "connect_timeout": connect_timeout}
            _GCS.update({k: v for k, v in given.items() if v is not None})
            return fn(*args, **kwargs)

        with_link_options.__signature__ = sig.replace(parameters=[*sig.parameters.values(), *extra])
        return (on or app).command(name, **settings)(with_link_options)
    return decorate


def _client():
    from gcs.client import GcsError, VehicleClient
    from mavlink_links import signing_key as derive

    key = derive(_GCS["signing_key"]) if _GCS.get("signing_key") else None
    try:
        return VehicleClient(_GCS.get("port", DEFAULT_GCS_PORT), key, _GCS.get("connect_timeout", 10.0))
    except GcsError as exc:
        refuse(str(exc))


def _run(fn) -> None:
    """Connect, run ``fn(client)``, print what it returns; a refusal or timeout exits 1."""
    from gcs.client import GcsError

    c = _client()
    try:
        out = fn(c)
        if out:
            typer.echo(out)
    except GcsError as exc:
        refuse(str(exc))
    finally:
        c.close()


@command("arm")
def gcs_arm() -> None:
    """Arm (refused without a fresh state or when tilted on the ground)."""
    _run(lambda c: (c.arm(), "armed")[1])


@command("disarm")
def gcs_disarm() -> None:
    """Disarm (refused in the air)."""
    _run(lambda c: (c.disarm(), "disarmed")[1])


@command("takeoff")
def gcs_takeoff(alt: float = typer.Argument(None, help="height above home in m (default MIS_TAKEOFF_ALT)")) -> None:
    """Take off (the firmware climbs), then hold (AUTO.LOITER, flown by the companion)."""
    def go(c):
        if not c.armed():
            c.arm()
        c.takeoff(alt)
        return f"airborne at {-c.position()[2]:.2f} m, mode {c.mode()}"
    _run(go)


@command("goto", context_settings={"ignore_unknown_options": True})
def gcs_goto(x: float, y: float, z: float,
             up: bool = typer.Option(False, "--up", help="x, y, z in the paper's z-up frame (z = height)"),
             tolerance: float = typer.Option(0.1, help="m: success radius"),
             timeout: float = typer.Option(60.0, help="s (wall clock)"),
             yaw: float = typer.Option(None, "--yaw", help="heading, degrees from north (default: hold)")) -> None:
    """Fly to a position (NED, or --up for the paper's z-up) and wait until there."""
    from flightsim.constants import zup_to_ned

    if yaw is not None and not math.isfinite(yaw):
        usage_error(f"--yaw must be finite, got {yaw}")
    target = zup_to_ned((x, y, z)) if up else (x, y, z)
    def go(c):
        d = c.goto(target, tolerance, timeout_s=timeout, yaw_rad=None if yaw is None else math.radians(yaw))
        heading = f", heading {math.degrees(c.heading()):.1f} deg" if yaw is not None else ""
        return f"reached {fmt_ned(c.position())} NED ({d:.3f} m from the target{heading})"
    _run(go)


@command("track")
def gcs_track(path: str = typer.Argument(..., help="line | square | sine (the paper's paths)"),
              speed: float = typer.Option(0.2, help="m/s"),
              period: float = typer.Option(None, "--period", help="s of vehicle time between streamed setpoints "
                                                                   "(default: every control step; the vehicle "
                                                                   "extrapolates between them, corners are "
                                                                   "always sent)"),
              json_path: Path = typer.Option(None, "--json", help="write the tracking figures here")) -> None:
    """Stream a paper path as a moving target in the vehicle's time; print the tracking error."""
    from flightsim.constants import CONTROL_DT_S
    from flightsim.paper import PATHS, TRAJECTORY_STEPS, path_length_m, trajectory

    if path not in PATHS:
        usage_error(f"unknown path {path!r}; valid: {list(PATHS)}")
    if not (math.isfinite(speed) and speed > 0):
        usage_error(f"--speed must be a finite number > 0 m/s, got {speed}")
    if period is not None and not (math.isfinite(period) and period > 0):
        usage_error(f"--period must be a finite number > 0 s, got {period}")
    # the paper's horizon at its two speeds, else one pass along the path
    steps = TRAJECTORY_STEPS.get((path, speed)) or int(path_length_m(path) / (speed * CONTROL_DT_S))
    traj = trajectory(path, speed, steps)

    def go(c):
        res = c.track(traj.positions_ned, traj.velocities_ned, period_s=period)
        res.update(path=path, speed_mps=speed)
        write_json(json_path, res)
        return (f"{path} at {speed} m/s: mean distance {res['mean_distance_m']:.3f} m, max "
                f"{res['max_distance_m']:.3f} m over {res['samples']} samples")
    _run(go)


@command("land")
def gcs_land(timeout: float = typer.Option(60.0, help="s (wall clock) to wait for touchdown and disarm")) -> None:
    """Land (the firmware descends, detects touchdown, disarms)."""
    _run(lambda c: (c.land(timeout), f"landed at {fmt_ned(c.position())} NED")[1])


@command("mission")
def gcs_mission(plan: Path = typer.Argument(None, help="a QGroundControl .plan file: uploaded, then flown"),
                download: Path = typer.Option(None, "--download", help="instead: write the vehicle's mission to "
                                                                       "this .plan file"),
                start: bool = typer.Option(True, "--start/--no-start", help="fly it after the upload (arms; "
                                                                             "the first item must be a takeoff "
                                                                             "on the ground)"),
                timeout: float = typer.Option(600.0, help="s (wall clock) for the whole mission")) -> None:
    """Upload a mission (.plan) and fly it in AUTO.MISSION, printing each item reached, until it
    lands or holds at the end; or --download the vehicle's mission as a .plan."""
    from gcs.plan import PlanError, read_plan, write_plan

    if (plan is None) == (download is None):
        usage_error("give a .plan file to fly, or --download OUT.plan")
    if not (math.isfinite(timeout) and timeout > 0):
        usage_error(f"--timeout must be a finite number > 0 s, got {timeout}")
    if download is not None:
        def fetch(c):
            items = c.download_mission()
            write_plan(download, items, _vehicle_home(c))
            return f"downloaded {len(items)} items to {download}"
        _run(fetch)
        return
    try:
        mission = read_plan(plan)
    except PlanError as exc:
        usage_error(str(exc))
    items = mission.items

    def fly(c):
        note = _home_note(mission.planned_home, _vehicle_home(c))
        if note:
            typer.echo(note)
        c.upload_mission(items)
        typer.echo(f"uploaded {len(items)} items")
        if not start:
            return None

        def reached(seq: int, t: float, pos) -> None:
            what = items[seq].name() if 0 <= seq < len(items) else "?"
            typer.echo(f"item {seq} reached ({what}) at t={t:.1f} s, {fmt_ned(pos)} NED")

        res = c.fly_mission(len(items), on_reached=reached, timeout_s=timeout)
        end = "landed" if res["end"] == "landed" else "holding (AUTO.LOITER)"
        return (f"mission complete: {end} at {fmt_ned(res['position'])} NED, {len(res['reached'])} of "
                f"{len(items)} items reached in {res['vehicle_s']:.1f} s of vehicle time")
    _run(fly)


def _vehicle_home(c) -> tuple[float, float, float] | None:
    """The vehicle's home as a .plan's [lat, lon, alt AMSL] (HOME_POSITION, sent at 1 Hz)."""
    c.pump(2.0, until=lambda m: m.get_type() == "HOME_POSITION")
    h = c.latest("HOME_POSITION")
    return None if h is None else (h.latitude / 1e7, h.longitude / 1e7, h.altitude / 1000.0)


def _home_note(planned, home) -> str | None:
    """A line when the plan was made around another home than the vehicle's (items keep their
    coordinates; relative altitudes are above the vehicle's home)."""
    if planned is None or home is None or not all(map(math.isfinite, planned)):
        return None
    from mavlink_links import latlon_to_ned

    n0, e0 = latlon_to_ned(home[0], home[1])
    n1, e1 = latlon_to_ned(planned[0], planned[1])
    d = math.hypot(n1 - n0, e1 - e0)
    if d <= 1.0:
        return None
    return (f"note: the plan's home is {d:.1f} m from the vehicle's; items fly at their own coordinates, "
            "relative altitudes above the vehicle's home")


@command("mode")
def gcs_mode(name: str = typer.Argument(..., help="POSCTL|OFFBOARD|AUTO.LOITER|AUTO.MISSION|AUTO.TAKEOFF|"
                                                   "AUTO.LAND")) -> None:
    """Change flight mode (e.g. give control back to the companion after a failsafe)."""
    _run(lambda c: (c.set_mode(name), f"mode {name}")[1])


@command("status")
def gcs_status(watch: bool = typer.Option(False, help="refresh every second until Ctrl-C")) -> None:
    """One screen: mode, armed, position, target, distance, motor PWM, link health."""
    def go(c):
        while True:
            c.pump(1.0 if watch else 0.3)
            text = "\n".join(c.status_lines())
            if not watch:
                return text
            typer.echo("\x1b[2J\x1b[H" + text)
    _run(go)


@command("list", on=params_app)
def params_list() -> None:
    """Every parameter: value, unit, range and what it does (the firmware's one table)."""
    from firmware_bridge.params import PARAM_SPECS

    specs = {p.name: p for p in PARAM_SPECS}

    def table(c) -> str:
        rows = []
        for name, value in sorted(c.params_list().items()):
            spec = specs.get(name)
            if spec is None:
                rows.append(f"{name:<15} {value:>9g}")
                continue
            limits = f"[{spec.minimum:g}, {spec.maximum:g}]"
            rows.append(f"{name:<15} {value:>9g} {spec.unit:<4} {limits:<14} {spec.description}")
        return "\n".join(rows)
    _run(table)


@command("get", on=params_app)
def params_get(name: str = typer.Argument(..., help="parameter name, e.g. GF_RADIUS")) -> None:
    """One parameter's value."""
    _run(lambda c: f"{name} = {c.param_get(name):g}")


@command("set", on=params_app, context_settings={"ignore_unknown_options": True})
def params_set(name: str = typer.Argument(..., help="parameter name, e.g. GF_RADIUS"),
               value: float = typer.Argument(..., help="new value (negative values too: GF_RADIUS -5 is "
                                                       "refused by the vehicle's range, not by the parser)")) -> None:
    """Set a parameter; the vehicle checks its range and says why it refuses."""
    _run(lambda c: f"{name} = {c.param_set(name, value):g}")
