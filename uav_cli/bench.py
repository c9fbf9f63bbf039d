"""``uav bench``: the benchmarks, each printing one JSON line on stdout (``--json PATH`` also
writes it to a file)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from uav_cli.common import usage_error, write_json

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
                twin_recipe: list[str] = typer.Option(["fast"], "--twin-recipe",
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
               policy: str = typer.Option("default", "--policy", help="the SAC companion's policy: a shipped one "
                                          "(default = general, paper, wide) or a weights/checkpoint path")) -> None:
    """The MAVLink loop: lockstep steps/s (minimal and SAC companion), real-time latency, inference."""
    from benchmarks.bench_loop import run

    result = run(window, repeats, policy=policy)
    typer.echo(json.dumps(result))
    write_json(json_path, result)
