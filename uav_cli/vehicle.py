"""The vehicle's processes: ``uav sim`` (simulator + firmware), each alone, and the companion."""

from __future__ import annotations

import typer

from mavlink_links.ids import DEFAULT_API_PORT, DEFAULT_GCS_PORT, DEFAULT_HIL_PORT
from uav_cli.common import (
    SHIPPED_NAMES,
    SPEED_FACTOR_HELP,
    check_udp_ports_free,
    parse_model_options,
    parse_params,
    parse_speed_factor,
    parse_start,
    refuse,
    usage_error,
)

app = typer.Typer()


@app.command("simulator", hidden=True)
def simulator_cmd(firmware_port: int = typer.Option(DEFAULT_HIL_PORT, help="the firmware's HIL port"),
                  lockstep: bool = typer.Option(True, "--lockstep/--realtime"),
                  speed_factor: str = typer.Option("1", help=SPEED_FACTOR_HELP),
                  start: str = typer.Option(None, help="start state n,e,d[,roll,pitch,yaw] (NED, rad)"),
                  model_options: str = typer.Option(None, help="JSON model options")) -> None:
    """The simulator process alone (HIL link to the firmware)."""
    from flightsim.sim_process import main

    factor = parse_speed_factor(speed_factor)
    try:
        main(firmware_port, lockstep, parse_start(start), parse_model_options(model_options), factor)
    except ValueError as exc:
        usage_error(str(exc))


WARM_UP_HELP = "in real time, rehearse a step (nothing sent) just before each state is due, so it meets warm CPU caches"


@app.command("firmware", hidden=True)
def firmware_cmd(hil_port: int = typer.Option(DEFAULT_HIL_PORT), gcs_port: list[int] = typer.Option([DEFAULT_GCS_PORT]),
                 api_port: list[int] = typer.Option([DEFAULT_API_PORT]), signing_key: str = typer.Option(None),
                 param: list[str] = typer.Option([], help="NAME=VALUE initial parameter"),
                 lockstep: bool = typer.Option(True, "--lockstep/--realtime",
                                               help="the simulator's timing (the companion-loss rule's clocks)"),
                 warm_up: bool = typer.Option(True, "--warm-up/--no-warm-up", help=WARM_UP_HELP),
                 ) -> None:
    """The firmware process alone."""
    from firmware_bridge.vehicle import FirmwareConfig, main
    from mavlink_links import PortInUseError
    from mavlink_links import signing_key as derive

    params = parse_params(list(param))
    try:
        cfg = FirmwareConfig(hil_port=hil_port, gcs_ports=list(gcs_port), api_ports=list(api_port),
                             signing_key=derive(signing_key) if signing_key else None, params=params,
                             lockstep=lockstep, warm_up=warm_up)
        main(cfg)
    except PortInUseError as exc:
        refuse(exc.strerror)
    except (KeyError, ValueError) as exc:
        usage_error(str(exc))


@app.command("sim")
def sim_cmd(
    lockstep: bool = typer.Option(True, "--lockstep/--realtime",
                                  help="lockstep (simulator and firmware in step, paced by --speed-factor) or "
                                       "free-running on the wall clock"),
    speed_factor: str = typer.Option("1", help=SPEED_FACTOR_HELP),
    hil_port: int = typer.Option(DEFAULT_HIL_PORT, help="HIL port (simulator -> firmware)"),
    gcs_port: list[int] = typer.Option([DEFAULT_GCS_PORT], help="ground-station port(s) the vehicle sends to"),
    api_port: list[int] = typer.Option([DEFAULT_API_PORT], help="companion/API port(s) the vehicle sends to"),
    signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase"),
    start: str = typer.Option(None, help="start state n,e,d[,roll,pitch,yaw] (NED m, rad); default on the ground"),
    model_options: str = typer.Option(None, help='JSON model options, e.g. {"motor_time_constant_s": 0.02}'),
    param: list[str] = typer.Option([], help="NAME=VALUE initial firmware parameter (repeatable)"),
    controller: str = typer.Option("companion", help="who flies OFFBOARD/LOITER: companion or pid"),
    cpu: int = typer.Option(None, help="pin both processes to this CPU (lockstep is a strictly sequential "
                                       "ping-pong; one core saves the cross-core wake-ups)"),
    warm_up: bool = typer.Option(True, "--warm-up/--no-warm-up", help="the firmware's: " + WARM_UP_HELP),
) -> None:
    """Start the sim vehicle: the simulator and the firmware, two processes over the HIL link.

    If either exits, the other is stopped and ``uav sim`` exits non-zero with its message."""
    from mavlink_links.launch import UAV, ProcessGroup, supervise, udp_port_bound

    if controller not in ("companion", "pid"):
        usage_error("--controller must be companion or pid")
    parse_start(start)
    parse_model_options(model_options)
    params = parse_params(list(param) + ([] if controller == "companion" else ["CTRL_SRC=1"]))
    check_udp_ports_free([hil_port])
    fw = UAV + ["firmware", "--hil-port", str(hil_port), "--lockstep" if lockstep else "--realtime",
                "--warm-up" if warm_up else "--no-warm-up"]
    for p in gcs_port:
        fw += ["--gcs-port", str(p)]
    for p in api_port:
        fw += ["--api-port", str(p)]
    if signing_key:
        fw += ["--signing-key", signing_key]
    for name, value in params.items():
        fw += ["--param", f"{name}={value!r}"]
    factor = parse_speed_factor(speed_factor)
    if not lockstep and factor != 1.0:
        usage_error("--speed-factor paces lockstep; --realtime runs at the wall clock")
    sim = UAV + ["simulator", "--firmware-port", str(hil_port), "--lockstep" if lockstep else "--realtime",
                 "--speed-factor", speed_factor]
    if start:
        sim += ["--start", start]
    if model_options:
        sim += ["--model-options", model_options]
    group = ProcessGroup(new_session=False)  # stopping `uav sim` (its group) stops both
    with group:
        group.start("firmware", fw, cpu=cpu)
        try:
            group.wait_ready(lambda: udp_port_bound(hil_port), 10, "the firmware's HIL port bound")
        except (RuntimeError, TimeoutError) as exc:
            typer.secho(f"error: {exc}; stopping the sim vehicle", err=True, fg=typer.colors.RED)
            raise typer.Exit(1) from None
        group.start("simulator", sim, cpu=cpu)
        pace = ("as fast as the loop" if factor is None else f"{factor:g}x real time") if lockstep else "wall clock"
        typer.echo(f"sim vehicle: {'lockstep' if lockstep else 'real time'} ({pace}), HIL {hil_port}, "
                   f"GCS {list(gcs_port)}, API {list(api_port)}", err=True)
        dead = supervise(group)
    if dead is not None:
        name, code = dead
        typer.secho(f"error: the {name} exited with code {code}; stopping the sim vehicle", err=True,
                    fg=typer.colors.RED)
        raise typer.Exit(1)


@app.command("companion")
def companion_cmd(
    policy: str = typer.Option("default", "--policy",
                               help=f"a shipped policy ({SHIPPED_NAMES}), a weights/checkpoint "
                                    "path, or an actor exported by `uav export` (FILE.onnx)"),
    port: int = typer.Option(DEFAULT_API_PORT, help="the API port the vehicle sends to (the companion listens)"),
    signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase"),
    report_every: float = typer.Option(10.0, help="print latency stats every N s (0 = only at exit)"),
    cpu: int = typer.Option(None, help="pin the companion to this CPU"),
    plan: bool = typer.Option(True, "--plan/--no-plan",
                              help="send the next step's action with each command: the vehicle flies it when a "
                                   "command is lost or late (real time), instead of holding the last one"),
    warm_up: bool = typer.Option(True, "--warm-up/--no-warm-up", help=WARM_UP_HELP),
) -> None:
    """Run the SAC policy onboard: answer every vehicle state with four motor commands."""
    if cpu is not None:
        import os

        os.sched_setaffinity(0, {cpu})
    from mavlink_links import PortInUseError
    from mavlink_links import signing_key as derive
    from policy.actor import load_actor
    from policy.companion import main

    try:
        actor = load_actor(policy)
    except (FileNotFoundError, ValueError) as exc:
        usage_error(str(exc))
    except ModuleNotFoundError as exc:  # an exported .onnx policy without onnxruntime installed
        refuse(str(exc))
    try:
        main(actor, port, derive(signing_key) if signing_key else None, report_every,
             on_ready=lambda: typer.echo(f"companion: policy {policy} (trained by: {actor.trained_by}), "
                                               f"listening on UDP {port}", err=True), plan=plan, warm_up=warm_up)
    except PortInUseError as exc:
        refuse(exc.strerror)
