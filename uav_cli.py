"""The one console command, ``uav``: each subcommand lives in its room and is imported lazily."""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path

import typer

from mavlink_links.ids import DEFAULT_API_PORT, DEFAULT_GCS_PORT, DEFAULT_HIL_PORT

app = typer.Typer(help="SAC low-level control of a JSBSim AR.Drone 2.0 over MAVLink.", no_args_is_help=True,
                  add_completion=False)
bench_app = typer.Typer(help="Benchmarks (each prints one JSON line).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
gcs_app = typer.Typer(help="Ground station: command the vehicle (waits for the ACK or the effect).",
                      no_args_is_help=True)
app.add_typer(gcs_app, name="gcs")
params_app = typer.Typer(help="The vehicle's parameters.", no_args_is_help=True)
gcs_app.add_typer(params_app, name="params")
_GCS: dict = {}


@gcs_app.callback()
def gcs_options(port: int = typer.Option(DEFAULT_GCS_PORT, help="UDP port the vehicle sends ground-station traffic to"),
                signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase"),
                timeout: float = typer.Option(10.0, help="seconds to wait for the vehicle")) -> None:
    _GCS.update(port=port, signing_key=signing_key, timeout=timeout)


def _client():
    from gcs.client import GcsError, VehicleClient
    from mavlink_links import signing_key as derive

    key = derive(_GCS["signing_key"]) if _GCS.get("signing_key") else None
    try:
        return VehicleClient(_GCS.get("port", DEFAULT_GCS_PORT), key, _GCS.get("timeout", 10.0))
    except GcsError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None


def _fmt_ned(p) -> str:
    return "(" + ", ".join(f"{float(v):+.3f}" for v in p) + ")"


def _run(fn) -> None:
    from gcs.client import GcsError

    c = _client()
    try:
        out = fn(c)
        if out:
            typer.echo(out)
    except GcsError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    finally:
        c.close()


@gcs_app.command("arm")
def gcs_arm() -> None:
    """Arm (refused without a fresh state or when tilted on the ground)."""
    _run(lambda c: (c.arm(), "armed")[1])


@gcs_app.command("disarm")
def gcs_disarm() -> None:
    """Disarm (refused in the air)."""
    _run(lambda c: (c.disarm(), "disarmed")[1])


@gcs_app.command("takeoff")
def gcs_takeoff(alt: float = typer.Argument(None, help="height above home in m (default MIS_TAKEOFF_ALT)")) -> None:
    """Take off (the firmware climbs), then hold (AUTO.LOITER, flown by the companion)."""
    def go(c):
        if not c.armed():
            c.arm()
        c.takeoff(alt)
        return f"airborne at {-c.position()[2]:.2f} m, mode {c.mode()}"
    _run(go)


@gcs_app.command("goto", context_settings={"ignore_unknown_options": True})
def gcs_goto(x: float, y: float, z: float,
             up: bool = typer.Option(False, "--up", help="x, y, z in the paper's z-up frame (z = height)"),
             tolerance: float = typer.Option(0.1, help="m: success radius"),
             timeout: float = typer.Option(60.0, help="s (wall clock)"),
             yaw: float = typer.Option(None, "--yaw", help="heading, degrees from north (default: hold)")) -> None:
    """Fly to a position (NED, or --up for the paper's z-up) and wait until there."""
    from flightsim.constants import zup_to_ned

    if yaw is not None and not math.isfinite(yaw):
        _fail(f"--yaw must be finite, got {yaw}")
    target = zup_to_ned((x, y, z)) if up else (x, y, z)
    def go(c):
        d = c.goto(target, tolerance, timeout_s=timeout, yaw_rad=None if yaw is None else math.radians(yaw))
        heading = f", heading {math.degrees(c.heading()):.1f} deg" if yaw is not None else ""
        return f"reached {_fmt_ned(c.position())} NED ({d:.3f} m from the target{heading})"
    _run(go)


@gcs_app.command("track")
def gcs_track(path: str = typer.Argument(..., help="line | square | sine (the paper's paths)"),
              speed: float = typer.Option(0.2, help="m/s"),
              json_path: Path = typer.Option(None, "--json", help="write the tracking figures here")) -> None:
    """Stream a paper path as a moving target in the vehicle's time; print the tracking error."""
    from training.protocols import PATHS, TRAJECTORY_STEPS, path_length_m, trajectory

    if path not in PATHS:
        _fail(f"unknown path {path!r}; valid: {list(PATHS)}")
    if not (math.isfinite(speed) and speed > 0):
        _fail(f"--speed must be a finite number > 0 m/s, got {speed}")
    # the paper's horizon at its two speeds, else one pass along the path
    steps = TRAJECTORY_STEPS.get((path, speed)) or int(path_length_m(path) / (speed * 0.05))
    traj = trajectory(path, speed, steps)

    def go(c):
        res = c.track(traj.positions_ned, traj.velocities_ned)
        res.update(path=path, speed_mps=speed)
        if json_path:
            json_path.write_text(json.dumps(res, indent=2))
        return (f"{path} at {speed} m/s: mean distance {res['mean_distance_m']:.3f} m, max "
                f"{res['max_distance_m']:.3f} m over {res['samples']} samples")
    _run(go)


@gcs_app.command("land")
def gcs_land(timeout: float = typer.Option(60.0)) -> None:
    """Land (the firmware descends, detects touchdown, disarms)."""
    _run(lambda c: (c.land(timeout), f"landed at {_fmt_ned(c.position())} NED")[1])


@gcs_app.command("mode")
def gcs_mode(name: str = typer.Argument(..., help="POSCTL|OFFBOARD|AUTO.LOITER|AUTO.TAKEOFF|AUTO.LAND")) -> None:
    """Change flight mode (e.g. give control back to the companion after a failsafe)."""
    _run(lambda c: (c.set_mode(name), f"mode {name}")[1])


@gcs_app.command("status")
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


@params_app.command("list")
def params_list() -> None:
    _run(lambda c: "\n".join(f"{k:<16} {v:g}" for k, v in sorted(c.params_list().items())))


@params_app.command("get")
def params_get(name: str) -> None:
    _run(lambda c: f"{name} = {c.param_get(name):g}")


@params_app.command("set")
def params_set(name: str, value: float) -> None:
    _run(lambda c: f"{name} = {c.param_set(name, value):g}")


class Protocol(str, Enum):
    robustness = "robustness"
    trajectories = "trajectories"
    recovery = "recovery"
    envelope = "envelope"
    model_error = "model-error"


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@bench_app.command("env")
def bench_env(json_out: bool = typer.Option(False, "--json", help="print only the JSON line"),
              steps: int = typer.Option(20000, help="steps per timed repeat"),
              repeats: int = typer.Option(3, help="timed repeats (median reported)")) -> None:
    """Environment steps/s: one env, the best vectorised layout, the bare JSBSim FDM."""
    from benchmarks.bench_env import run

    result = run(steps=steps, repeats=repeats)
    print(json.dumps(result))
    if not json_out:
        typer.echo(f"single env {result['env_steps_per_s']:.0f} steps/s, vectorised "
                   f"{result['vector_env_steps_per_s']:.0f} ({result['vector_env_layout']}), raw JSBSim "
                   f"{result['raw_jsbsim_steps_per_s']:.0f} control periods/s", err=True)


@bench_app.command("train")
def bench_train(json_out: bool = typer.Option(False, "--json", help="print only the JSON line"),
                updates: int = typer.Option(100, help="updates per timed block"),
                repeats: int = typer.Option(5, help="timed blocks (median reported)")) -> None:
    """Gradient updates/s of our SAC vs SB3's (same sizes, batch, run); time-to-bar of the shipped recipe."""
    from benchmarks.bench_train import run

    print(json.dumps(run(updates, repeats)))


@bench_app.command("loop")
def bench_loop(json_out: bool = typer.Option(False, "--json", help="print only the JSON line"),
               window: float = typer.Option(3.0, help="seconds per timed window"),
               repeats: int = typer.Option(3, help="timed windows (median reported)")) -> None:
    """The MAVLink loop: lockstep steps/s (minimal and SAC companion), real-time latency, inference."""
    from benchmarks.bench_loop import run

    print(json.dumps(run(window, repeats)))


@app.command("eval")
def eval_cmd(
    protocol: Protocol = typer.Argument(..., help="which of the paper's protocols"),
    policy: str = typer.Option(None, "--policy", help="'default' (shipped) or a checkpoint/weights path"),
    controller: str = typer.Option(None, "--controller", help="'pid' for the classical baseline"),
    json_path: Path = typer.Option(None, "--json", help="write the results as JSON here"),
    plots: Path = typer.Option(Path("eval_plots"), "--plots", help="folder for the PNG figures"),
    compare: bool = typer.Option(True, help="also run the PID baseline (and, beside another policy, the paper's "
                                            "policy) beside a policy"),
    episodes: int = typer.Option(1000, help="envelope: seeded random starts"),
) -> None:
    """Run a protocol: the paper's three, or envelope / model-error; ours beside the PID and the
    paper's numbers (or the paper's policy); write JSON and PNGs."""
    from training import evaluate as E
    from training import report as R

    agents = {}
    if policy is None and controller is None:
        _fail("give --policy default|PATH or --controller pid")
    if controller is not None:
        if controller != "pid":
            _fail(f"unknown controller {controller!r}; valid: pid")
        agents["pid"] = E.PidAgent()
    if policy is not None:
        from policy.actor import load_actor

        try:
            actor = load_actor(policy)
        except (FileNotFoundError, ValueError) as exc:
            _fail(str(exc))
        agents = {"sac": E.PolicyAgent(actor), **agents}
        if compare and "pid" not in agents:
            agents["pid"] = E.PidAgent()
        if compare and protocol in (Protocol.envelope, Protocol.model_error) and policy != "paper":
            agents["paper policy"] = E.PolicyAgent(load_actor("paper"))
    primary = next(iter(agents))
    results = {}
    for name, agent in agents.items():
        if protocol is Protocol.robustness:
            summary, res = E.robustness(agent, record=True)
            R.plot_robustness(res, f"{name}: 216 robustness starts", plots / f"robustness_{name}.png")
            worst = max(range(len(res)), key=lambda i: res[i].mean_distance_m)
            R.plot_episode(res[0].trace, f"{name}: robustness start 0", plots / f"robustness_{name}_ep0.png")
            R.plot_episode(res[worst].trace, f"{name}: worst start {worst}", plots / f"robustness_{name}_worst.png")
        elif protocol is Protocol.trajectories:
            summary, res = E.trajectories(agent, record=True)
            for t, r in zip(summary, res, strict=True):
                R.plot_episode(r.trace, f"{name}: {t['path']} at {t['speed_mps']} m/s",
                               plots / f"trajectory_{name}_{t['path']}_{t['speed_mps']}.png")
        elif protocol is Protocol.recovery:
            summary, res = E.recovery(agent, record=True)
            R.plot_episode(res[0].trace, f"{name}: recovery", plots / f"recovery_{name}.png")
        elif protocol is Protocol.envelope:
            summary, _ = E.envelope(agent, n=episodes)
        else:
            summary = E.model_error(agent)
        results[name] = summary
    if protocol is Protocol.envelope:
        R.plot_envelope(results, plots / "envelope.png")
    elif protocol is Protocol.model_error:
        R.plot_model_error(results, plots / "model_error.png")
    table = {Protocol.robustness: R.robustness_table, Protocol.trajectories: R.trajectories_table,
             Protocol.recovery: R.recovery_table, Protocol.envelope: R.envelope_table,
             Protocol.model_error: R.model_error_table}[protocol](results)
    typer.echo(table)
    typer.echo(f"figures: {plots}/")
    if json_path is not None:
        payload = {protocol.value: results[primary], "agent": primary,
                   "others": {k: v for k, v in results.items() if k != primary}}
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(payload, indent=2))
        typer.echo(f"json: {json_path}")


@app.command("train")
def train_cmd(
    run_dir: Path = typer.Option(Path("runs/sac"), "--run-dir", help="folder for checkpoints, metrics, plots"),
    recipe: str = typer.Option(None, help="named recipe: fast (shipped, the default), wide or paper"),
    config: Path = typer.Option(None, "--config", help="JSON file of config overrides"),
    seed: int = typer.Option(None, help="seed (overrides the recipe's)"),
    total_env_steps: int = typer.Option(None, help="env steps (overrides the recipe's)"),
    resume: bool = typer.Option(False, "--resume", help="continue from run-dir/checkpoint.pt"),
    progress: bool = typer.Option(True, help="show the progress bar"),
) -> None:
    """Train SAC; periodic evaluation on the 216 set keeps the best actor."""
    from training.sac import RECIPES, SACConfig, train

    if recipe is not None and recipe not in RECIPES:
        _fail(f"unknown recipe {recipe!r}; valid: {sorted(RECIPES)}")
    overrides: dict = {} if recipe is None else {"recipe": recipe}
    if config is not None:
        try:
            loaded = json.loads(config.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            _fail(f"cannot read config {config}: {exc}")
        if not isinstance(loaded, dict):
            _fail(f"config {config} must be a JSON object of field: value, got {type(loaded).__name__}")
        overrides.update(loaded)
    if seed is not None:
        overrides["seed"] = seed
    if total_env_steps is not None:
        overrides["total_env_steps"] = total_env_steps
    values: dict = {"recipe": "fast"}
    if resume:  # the saved run's config, with any option given here (which must not change it)
        saved = run_dir / "config.json"
        if not saved.exists():
            _fail(f"--resume: no run to resume in {run_dir} ({saved.name} missing)")
        values = json.loads(saved.read_text())
    values.update(overrides)
    try:
        cfg = SACConfig.from_dict(values)
    except ValueError as exc:
        _fail(str(exc))
    try:
        state = train(cfg, run_dir, resume=resume, progress=progress)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(f"done: {state.env_steps} env steps, {state.wallclock_s:.0f} s; best actor: {run_dir}/best_actor.npz")
    if state.bar_env_steps is not None:
        typer.echo(f"bar met at {state.bar_env_steps} env steps, {state.bar_wallclock_s:.0f} s")


def _parse_start(text: str | None):
    if not text:
        return None
    from flightsim.model import state_at

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        _fail(f"--start must be 'n,e,d[,roll,pitch,yaw]' in m and rad (NED), got {text!r}")
    if len(vals) not in (3, 6):
        _fail(f"--start needs 3 or 6 values, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        _fail(f"--start values must be finite, got {text!r}")
    euler = vals[3:6] if len(vals) == 6 else (0.0, 0.0, 0.0)
    return state_at(vals[0:3], euler=euler)


def _parse_model_options(text: str | None):
    if not text:
        return None
    from flightsim.model import ModelOptions

    try:
        return ModelOptions.from_dict(json.loads(text))
    except (json.JSONDecodeError, ValueError, TypeError) as exc:
        _fail(f"bad --model-options: {exc}")


SPEED_FACTOR_HELP = ("lockstep pace: N times real time (PX4's PX4_SIM_SPEED_FACTOR; 1 = real time, for flying "
                     "by hand) or 'max' (as fast as the loop answers: the demo, tests and benchmarks)")


def _parse_speed_factor(text: str) -> float | None:
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        _fail(f"--speed-factor must be a number > 0 or 'max', got {text!r}")
    return value


@app.command("simulator", hidden=True)
def simulator_cmd(firmware_port: int = typer.Option(DEFAULT_HIL_PORT, help="the firmware's HIL port"),
                  lockstep: bool = typer.Option(True, "--lockstep/--realtime"),
                  speed_factor: str = typer.Option("1", help=SPEED_FACTOR_HELP),
                  start: str = typer.Option(None, help="start state n,e,d[,roll,pitch,yaw] (NED, rad)"),
                  model_options: str = typer.Option(None, help="JSON model options")) -> None:
    """The simulator process alone (HIL link to the firmware)."""
    from flightsim.sim_process import main

    factor = _parse_speed_factor(speed_factor)
    try:
        main(firmware_port, lockstep, _parse_start(start), _parse_model_options(model_options), factor)
    except ValueError as exc:
        _fail(str(exc))


@app.command("firmware", hidden=True)
def firmware_cmd(hil_port: int = typer.Option(DEFAULT_HIL_PORT), gcs_port: list[int] = typer.Option([DEFAULT_GCS_PORT]),
                 api_port: list[int] = typer.Option([DEFAULT_API_PORT]), signing_key: str = typer.Option(None),
                 param: list[str] = typer.Option([], help="NAME=VALUE initial parameter")) -> None:
    """The firmware process alone."""
    from firmware_bridge.vehicle import FirmwareConfig, main
    from mavlink_links import PortInUseError
    from mavlink_links import signing_key as derive

    params = _parse_params(list(param))
    try:
        cfg = FirmwareConfig(hil_port=hil_port, gcs_ports=list(gcs_port), api_ports=list(api_port),
                             signing_key=derive(signing_key) if signing_key else None, params=params)
        main(cfg)
    except PortInUseError as exc:
        typer.secho(f"error: {exc.strerror}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None
    except (KeyError, ValueError) as exc:
        _fail(str(exc))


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
) -> None:
    """Start the sim vehicle: the simulator and the firmware, two processes over the HIL link.

    If either exits, the other is stopped and ``uav sim`` exits non-zero with its message."""
    import signal
    import time

    from mavlink_links.launch import UAV, ProcessGroup

    if controller not in ("companion", "pid"):
        _fail("--controller must be companion or pid")
    _parse_start(start)
    _parse_model_options(model_options)
    params = _parse_params(list(param) + ([] if controller == "companion" else ["CTRL_SRC=1"]))
    _check_ports_free([hil_port])
    fw = UAV + ["firmware", "--hil-port", str(hil_port)]
    for p in gcs_port:
        fw += ["--gcs-port", str(p)]
    for p in api_port:
        fw += ["--api-port", str(p)]
    if signing_key:
        fw += ["--signing-key", signing_key]
    for name, value in params.items():
        fw += ["--param", f"{name}={value!r}"]
    factor = _parse_speed_factor(speed_factor)
    if not lockstep and factor != 1.0:
        _fail("--speed-factor paces lockstep; --realtime runs at the wall clock")
    sim = UAV + ["simulator", "--firmware-port", str(hil_port), "--lockstep" if lockstep else "--realtime",
                 "--speed-factor", speed_factor]
    if start:
        sim += ["--start", start]
    if model_options:
        sim += ["--model-options", model_options]
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    group = ProcessGroup(new_session=False)  # stopping `uav sim` (its group) stops both
    rc = 0
    try:
        group.start("firmware", fw, cpu=cpu)
        time.sleep(0.2)  # the firmware binds the HIL port before the simulator sends to it
        group.start("simulator", sim, cpu=cpu)
        pace = ("as fast as the loop" if factor is None else f"{factor:g}x real time") if lockstep else "wall clock"
        typer.echo(f"sim vehicle: {'lockstep' if lockstep else 'real time'} ({pace}), HIL {hil_port}, "
                   f"GCS {list(gcs_port)}, API {list(api_port)}", err=True)
        while not stopping:
            dead = group.dead()
            if dead:
                name, code = dead[0]
                typer.secho(f"error: the {name} exited with code {code}; stopping the sim vehicle", err=True,
                            fg=typer.colors.RED)
                rc = 1
                break
            time.sleep(0.1)
    finally:
        group.stop()
    raise typer.Exit(rc)


def _parse_params(items: list[str]) -> dict[str, float]:
    from firmware_bridge.params import Params

    params: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            params[name] = float(value)
        except ValueError:
            _fail(f"--param wants NAME=VALUE, got {item!r}")
        if not sep:
            _fail(f"--param wants NAME=VALUE, got {item!r}")
    try:
        Params(params)
    except (KeyError, ValueError) as exc:
        _fail(f"--param: {exc.args[0]}")
    return params


def _check_ports_free(ports: list[int]) -> None:
    """A port in use is a one-line error before anything starts."""
    import socket

    for port in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                typer.secho(f"error: UDP port {port} is in use (another vehicle running?)", err=True,
                            fg=typer.colors.RED)
                raise typer.Exit(1) from None


@app.command("companion")
def companion_cmd(
    policy: str = typer.Option("default", "--policy", help="'default' (shipped) or a weights/checkpoint path"),
    port: int = typer.Option(DEFAULT_API_PORT, help="the API port the vehicle sends to (the companion listens)"),
    signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase"),
    report_every: float = typer.Option(10.0, help="print latency stats every N s (0 = only at exit)"),
    cpu: int = typer.Option(None, help="pin the companion to this CPU"),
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
        _fail(str(exc))
    try:
        main(actor, port, derive(signing_key) if signing_key else None, report_every,
             on_ready=lambda: typer.echo(f"companion: policy {policy}, listening on UDP {port}", err=True))
    except PortInUseError as exc:
        typer.secho(f"error: {exc.strerror}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None


@app.command("view")
def view_cmd(
    port: int = typer.Option(DEFAULT_GCS_PORT, help="UDP port the vehicle sends ground-station telemetry to"),
    spawn: bool = typer.Option(False, "--spawn", help="open the native Rerun viewer"),
    web: bool = typer.Option(False, "--web", help="serve the Rerun web viewer on 127.0.0.1 and print its address"),
    web_port: int = typer.Option(9090, help="--web: the web viewer's HTTP port"),
    grpc_port: int = typer.Option(9876, help="--web: the gRPC port the viewer reads the recording from"),
    save: Path = typer.Option(None, "--save", help="write the recording to FILE.rrd (also with --web/--spawn)"),
    tlog: Path = typer.Option(None, "--tlog", help="convert this recorded tlog instead of listening"),
    tlog_out: Path = typer.Option(None, "--tlog-out", help="also record the raw telemetry as a tlog"),
    duration: float = typer.Option(None, help="stop after N seconds (default: until Ctrl-C); with --tlog --web, "
                                             "how long to keep serving"),
    signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase of the vehicle's "
                                                                 "links (as given to `uav sim`)"),
) -> None:
    """Rerun telemetry: the drone, target, trail, motor PWM, rates, position, distance, events on sim time."""
    import signal
    import time

    from gcs import viewer
    from mavlink_links import signing_key as derive
    from mavlink_links.launch import ProcessGroup

    if not (spawn or web or save):
        _fail("choose at least one of --spawn, --web, --save FILE.rrd")
    if tlog is not None and not tlog.is_file():
        _fail(f"tlog not found: {tlog}")  # before any .rrd is created
    if web:
        _check_tcp_ports_free([web_port, grpc_port])
    group = ProcessGroup()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        server = viewer.WebViewer(web_port, grpc_port, group) if web else None
        rec = viewer.new_recording(spawn=spawn, save=save, grpc_url=server.grpc_url if server else None)
        if server is not None:
            typer.echo(f"Rerun web viewer: {server.url}", err=True)
        if tlog is not None:
            try:
                n = viewer.tlog_to_recording(tlog, rec)
            except Exception as exc:
                if save is not None:
                    save.unlink(missing_ok=True)
                _fail(f"cannot read tlog {tlog}: {exc}")
            rec.flush()
            typer.echo(f"{n} messages from {tlog}" + (f" -> {save}" if save else ""))
            if server is not None:  # keep serving what was converted
                deadline = None if duration is None else time.monotonic() + duration
                while not stop and (deadline is None or time.monotonic() < deadline) and group.alive("rerun-web"):
                    time.sleep(0.2)
            return
        live = viewer.LiveRecorder(port, rec, tlog_out, derive(signing_key) if signing_key else None)
        signal.signal(signal.SIGTERM, lambda *_: live._stop.set())
        try:
            live.run(duration)
        finally:
            live.stop()
            rec.flush()
        typer.echo(f"recorded {live.recorder.rows} positions" + (f" -> {save}" if save else ""))
    except KeyboardInterrupt:
        pass
    except RuntimeError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None
    finally:
        group.stop()


def _check_tcp_ports_free(ports: list[int]) -> None:
    import socket

    for p in ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                typer.secho(f"error: TCP port {p} is in use (choose another with --web-port/--grpc-port)", err=True,
                            fg=typer.colors.RED)
                raise typer.Exit(1) from None


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("demo_out"), help="folder for flight.rrd, flight.tlog, flight.png"),
    spawn: bool = typer.Option(False, "--spawn", help="watch live in the native Rerun viewer"),
    policy: str = typer.Option("default", help="the companion's policy"),
    lockstep: bool = typer.Option(True, "--lockstep/--realtime"),
) -> None:
    """The main job: sim vehicle + SAC companion; arm, take off, goto, the square at 0.2 m/s, land."""
    from gcs.demo import run_demo

    try:
        result = run_demo(out, policy=policy, spawn=spawn, lockstep=lockstep, echo=typer.echo)
    except RuntimeError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(result))


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
