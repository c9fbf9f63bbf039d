"""What every sub-app shares: errors with the right exit code, argument parsers, port checks."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NoReturn

import typer

from policy.actor import shipped_names


def usage_error(msg: str) -> NoReturn:
    """A wrong argument: one line on stderr, exit 2 (as click's own usage errors)."""
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def refuse(msg: str) -> NoReturn:
    """A refusal, a timeout or a failure at run time: one line on stderr, exit 1."""
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)


def write_json(path: Path | None, payload: dict) -> None:
    """``--json PATH`` everywhere: the command's result as a JSON file ("-" = stdout)."""
    if path is None:
        return
    text = json.dumps(payload, indent=2)
    if str(path) == "-":
        typer.echo(text)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    typer.echo(f"json: {path}", err=True)


def fmt_ned(p) -> str:
    """A NED position for people: three signed values in m."""
    return "(" + ", ".join(f"{float(v):+.3f}" for v in p) + ")"


def parse_start(text: str | None):
    if not text:
        return None
    from flightsim.model import state_at

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        usage_error(f"--start must be 'n,e,d[,roll,pitch,yaw]' in m and rad (NED), got {text!r}")
    if len(vals) not in (3, 6):
        usage_error(f"--start needs 3 or 6 values, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        usage_error(f"--start values must be finite, got {text!r}")
    euler = vals[3:6] if len(vals) == 6 else (0.0, 0.0, 0.0)
    return state_at(vals[0:3], euler=euler)


def parse_model_options(text: str | None):
    if not text:
        return None
    from flightsim.model import ModelOptions

    try:
        return ModelOptions.from_dict(json.loads(text))
    except (json.JSONDecodeError, ValueError, TypeError) as exc:
        usage_error(f"bad --model-options: {exc}")


SHIPPED_NAMES = shipped_names()
"""The shipped policies' names for a --policy help (policy.actor.SHIPPED)."""

SPEED_FACTOR_HELP = ("lockstep pace: N times real time (PX4's PX4_SIM_SPEED_FACTOR; 1 = real time, for flying "
                     "by hand) or 'max' (as fast as the loop answers: the demo, tests and benchmarks)")


def parse_speed_factor(text: str) -> float | None:
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        usage_error(f"--speed-factor must be a number > 0 or 'max', got {text!r}")
    return value


def parse_params(items: list[str]) -> dict[str, float]:
    from firmware_bridge.params import Params

    params: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            params[name] = float(value)
        except ValueError:
            usage_error(f"--param wants NAME=VALUE, got {item!r}")
        if not sep:
            usage_error(f"--param wants NAME=VALUE, got {item!r}")
    try:
        Params(params)
    except (KeyError, ValueError) as exc:
        usage_error(f"--param: {exc.args[0]}")
    return params


def check_udp_ports_free(ports: list[int]) -> None:
    """A port in use is a one-line error before anything starts."""
    import socket

    for port in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                refuse(f"UDP port {port} is in use (another vehicle running?)")


def check_tcp_ports_free(ports: list[int]) -> None:
    import socket

    for p in ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                refuse(f"TCP port {p} is in use (choose another with --web-port/--grpc-port)")
