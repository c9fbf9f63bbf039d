"""``uav demo``: the main job, the demo flight."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from uav_cli.common import refuse, write_json

app = typer.Typer()


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("demo_out"), help="folder for flight.rrd, flight.tlog, flight.png"),
    spawn: bool = typer.Option(False, "--spawn", help="watch live in the native Rerun viewer"),
    policy: str = typer.Option("default", help="the companion's policy"),
    lockstep: bool = typer.Option(True, "--lockstep/--realtime",
                                  help="lockstep as fast as the loop answers (seconds), or real time (minutes)"),
    json_path: Path = typer.Option(None, "--json", help="also write the result to this JSON file"),
) -> None:
    """The main job: sim vehicle + the policy's companion; arm, take off, goto, the square at 0.2 m/s, land."""
    from gcs.demo import run_demo

    try:
        result = run_demo(out, policy=policy, spawn=spawn, lockstep=lockstep, echo=typer.echo)
    except RuntimeError as exc:
        refuse(str(exc))
    typer.echo(json.dumps(result))
    write_json(json_path, result)
