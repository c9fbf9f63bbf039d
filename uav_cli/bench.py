"""``uav bench``: the benchmarks, each printing one JSON line on stdout (``--json PATH`` also
writes it to a file)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from uav_cli.common import SHIPPED_NAMES, SPEED_FACTOR_HELP, parse_speed_factor, usage_error, write_json

app = typer.Typer(help="Benchmarks (each prints one JSON line on stdout).", no_args_is_help=True)
JSON_HELP = "also write the result to this JSON file"


@app.command("env")
def bench_env(json_path: Path = typer.Option(None, "--json", help=JSON_HELP),
              steps: int = typer.Option(20000, min=1, help="steps per timed repeat"),
              repeats: int = typer.Option(3, min=1, help="timed repeats (median reported)")) -> None:
    """Environment steps/s: one env, the best vectorised layout, the bare JSBSim FDM, the twin."""
    from benchmarks.bench_env import run

    result = run(steps=steps, repeats=repeats)
    typer.echo(json.dumps(result))
    write_json(json_path, result)
    typer.echo(f"single env {result['env_steps_per_s']:.0f} steps/s, vectorised "
               f"{result['vector_env_steps_per_s']:.0f} ({result['vector_env_layout']}), raw JSBSim "
               f"{result['raw_jsbsim_steps_per_s']:.0f} control periods/s, twin "
               f"{result['twin_steps_per_s']:.0f} vehicle steps/s at N={result['twin_n']}", err=True)


@app.command("train")
def bench_train(json_path: Path = typer.Option(None, "--json", help=JSON_HELP),
                updates: int = typer.Option(100, min=1, help="updates per timed block"),
                repeats: int = typer.Option(5, min=1, help="timed blocks (median reported)"),
                transitions: int = typer.Option(20_000, min=1, help="environment transitions in the replay buffer"),
                threads: int = typer.Option(2, min=1, help="torch threads"),
                compile: bool = typer.Option(True, help="our update compiled, as the recipes run it "
                                                        "(--no-compile: eager, no compile time; a smoke run)"),
                contention: bool = typer.Option(True, help="also the contention table (8 fresh processes: "
                                                           "minutes)"),
                twin_recipe: list[str] = typer.Option(["fast", "fast-twin"], "--twin-recipe",
                                                      help="a named recipe to train on the twin to its bar, "
                                                           "timed (repeatable; 'none' for none)"),
                twin_steps: int = typer.Option(None, min=2, help="shorten the twin recipes to this many env steps "
                                                                 "(a smoke run)")) -> None:
    """Gradient updates/s of our SAC vs SB3's (same sizes, batch, run); the shipped recipe's
    time to the bar as its training log recorded it (labelled so: not measured here); the named
    recipes trained on the twin to their bar, timed here."""
    from benchmarks.bench_train import run
    from training.sac_config import RECIPES

    recipes = tuple(r for r in twin_recipe if r != "none")
    unknown = [r for r in recipes if r not in RECIPES]
    if unknown:
        usage_error(f"unknown recipe(s) {unknown}; valid: {sorted(RECIPES)} or none")
    result = run(updates, repeats, threads=threads, with_contention=contention, transitions=transitions,
                 compile=compile, twin_recipes=recipes, twin_steps=twin_steps)
    typer.echo(json.dumps(result))
    write_json(json_path, result)


@app.command("loop")
def bench_loop(json_path: Path = typer.Option(None, "--json", help=JSON_HELP),
               window: float = typer.Option(3.0, min=0.01, help="seconds per timed window"),
               repeats: int = typer.Option(3, min=1, help="timed windows (median reported)"),
               policy: str = typer.Option("default", "--policy", help="the learned companion's policy: a shipped one "
                                          f"({SHIPPED_NAMES}) or a .npz/.pt file")) -> None:
    """The MAVLink loop: lockstep steps/s (minimal and policy companion), real-time latency, inference."""
    from benchmarks.bench_loop import run

    result = run(window, repeats, policy=policy)
    typer.echo(json.dumps(result))
    write_json(json_path, result)


@app.command("soak")
def bench_soak(json_path: Path = typer.Option(None, "--json", help=JSON_HELP),
               vehicle_hours: float = typer.Option(None, "--vehicle-hours", min=0.0,
                                                   help="fly this long in vehicle time"),
               wall_minutes: float = typer.Option(None, "--wall-minutes", min=0.0,
                                                  help="... or this long in wall clock (whichever ends first)"),
               speed_factor: str = typer.Option("max", help=SPEED_FACTOR_HELP),
               sample_every: float = typer.Option(60.0, min=0.1, help="wall seconds between samples (and one at "
                                                                      "the start and the end)"),
               warmup: float = typer.Option(120.0, min=0.0, help="runs under two vehicle hours: growth is measured "
                                                                 "from the first sample this many wall s in (longer "
                                                                 "runs: from vehicle hour 1)"),
               view: str = typer.Option("record", help="record: the recorder writes soak.rrd/.tlog/.ulg; web: and "
                                                       "serves the Rerun web viewer; none: no recorder"),
               memory_limit: str = typer.Option("1GiB", "--memory-limit", help="--view web: the viewer's server "
                                                                               "holds at most this"),
               policy: str = typer.Option("default", "--policy", help="the companion's policy"),
               out: Path = typer.Option(Path("soak_out"), "--out", help="recordings, soak.csv and the processes' logs"),
               hil_port: int = typer.Option(0, help="0: a free port (as every port here)"),
               gcs_port: int = typer.Option(0, help="the ground station's (this process)"),
               view_port: int = typer.Option(0, help="the recorder's"),
               api_port: int = typer.Option(0, help="the companion's")) -> None:
    """Long flights, measured: the whole stack flies a looping square mission; RSS per process, file
    sizes, rates, lockstep speed and tracking error are sampled (soak.csv) and summed up in one
    JSON line (exit 1 if the flight failed, 130 if interrupted: the JSON line still comes)."""
    from benchmarks.soak import VIEWS, run
    from gcs.sources import check_memory_limit

    if vehicle_hours is None and wall_minutes is None:
        usage_error("give --vehicle-hours and/or --wall-minutes")
    if vehicle_hours == 0 or wall_minutes == 0:
        usage_error("a duration must be > 0")
    parse_speed_factor(speed_factor)
    if view not in VIEWS:
        usage_error(f"--view must be one of {', '.join(VIEWS)}")
    try:
        check_memory_limit(memory_limit)
    except ValueError as exc:
        usage_error(f"--memory-limit: {exc}")
    ports = {k: v for k, v in (("hil", hil_port), ("gcs", gcs_port), ("view", view_port), ("api", api_port)) if v}
    result = run(vehicle_hours, wall_minutes, out=out, speed_factor=speed_factor, sample_every_s=sample_every,
                 warmup_s=warmup, view=view, memory_limit=memory_limit, policy=policy, ports=ports,
                 echo=lambda text: typer.echo(text, err=True))
    typer.echo(json.dumps(result))
    write_json(json_path, result)
    if result["end"] != "done":
        typer.secho(f"error: soak {result['end']}: {result['error'] or 'Ctrl-C/SIGTERM'}", err=True,
                    fg=typer.colors.RED)
        raise typer.Exit(130 if result["end"] == "interrupted" else 1)
