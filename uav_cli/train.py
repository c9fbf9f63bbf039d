"""``uav train``: SAC training runs (recipes, configs, resume)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from uav_cli.common import usage_error

app = typer.Typer()


@app.command("train")
def train_cmd(
    run_dir: Path = typer.Option(Path("runs/sac"), "--run-dir", help="folder for checkpoints, metrics, plots"),
    recipe: str = typer.Option(None, help="named recipe: fast (the default; the paper-observation policy), fast-twin "
                                          "(fast on the training twin, 8x the vehicles), wide, paper, or general "
                                          "(the default policy's)"),
    config: Path = typer.Option(None, "--config", help="JSON file of config overrides"),
    seed: int = typer.Option(None, help="seed (overrides the recipe's)"),
    total_env_steps: int = typer.Option(None, help="env steps (overrides the recipe's)"),
    simulator: str = typer.Option(None, help="where episodes fly: jsbsim (the reference) or twin (its vectorised "
                                             "twin; the best actor is judged on JSBSim at the end)"),
    resume: bool = typer.Option(False, "--resume", help="continue from run-dir/checkpoint.pt"),
    progress: bool = typer.Option(True, help="show the progress bar"),
) -> None:
    """Train SAC; periodic evaluation on the 216 set keeps the best actor."""
    from training.sac_config import RECIPES, SACConfig
    from training.trainer import train

    if recipe is not None and recipe not in RECIPES:
        usage_error(f"unknown recipe {recipe!r}; valid: {sorted(RECIPES)}")
    overrides: dict = {} if recipe is None else {"recipe": recipe}
    if config is not None:
        try:
            loaded = json.loads(config.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            usage_error(f"cannot read config {config}: {exc}")
        if not isinstance(loaded, dict):
            usage_error(f"config {config} must be a JSON object of field: value, got {type(loaded).__name__}")
        overrides.update(loaded)
    if seed is not None:
        overrides["seed"] = seed
    if total_env_steps is not None:
        overrides["total_env_steps"] = total_env_steps
    if simulator is not None:
        overrides["simulator"] = simulator
    values: dict = {"recipe": "fast"}
    if resume:  # the saved run's config, with any option given here (which must not change it)
        saved = run_dir / "config.json"
        if not saved.exists():
            usage_error(f"--resume: no run to resume in {run_dir} ({saved.name} missing)")
        values = json.loads(saved.read_text())
    try:
        cfg = SACConfig.from_dict(values, overrides)
    except ValueError as exc:
        usage_error(str(exc))
    try:
        state = train(cfg, run_dir, resume=resume, progress=progress)
    except (FileNotFoundError, ValueError) as exc:
        usage_error(str(exc))
    typer.echo(f"done: {state.env_steps} env steps, {state.wallclock_s:.0f} s; best actor: {run_dir}/best_actor.npz, "
               f"last actor: {run_dir}/final_actor.npz")
    if state.bar_env_steps is not None:
        typer.echo(f"bar met at {state.bar_env_steps} env steps, {state.bar_wallclock_s:.0f} s")
