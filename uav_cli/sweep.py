"""``uav sweep``: seed studies and hyper-parameter sweeps on Ray Tune (local, or a cluster by flag)."""

from __future__ import annotations

from pathlib import Path

import typer

from uav_cli.common import refuse, usage_error, write_json

app = typer.Typer()


@app.command("sweep")
def sweep_cmd(
    spec: Path = typer.Argument(None, help="the sweep file (YAML: recipe, config, search, searcher, metric, ...)"),
    out: Path = typer.Option(Path("sweeps_out"), help="storage folder: each sweep's trials, table and best recipe "
                                                      "go to OUT/NAME (a shared path on a cluster)"),
    address: str = typer.Option(None, help="an existing Ray cluster: auto, HOST:PORT or ray://HOST:PORT "
                                           "(default: a local Ray sized to this machine)"),
    resume: Path = typer.Option(None, "--resume", help="finish the sweep in this folder (OUT/NAME): finished "
                                                       "trials are kept, unfinished ones run"),
    json_path: Path = typer.Option(None, "--json", help="also write the summary to this JSON file"),
) -> None:
    """Train many SAC runs at once; each trial is `uav train`'s loop, reporting every evaluation."""
    from training.sweep import SweepError, SweepUnavailable, run_sweep

    if (spec is None) == (resume is None):
        usage_error("give a sweep file, or --resume DIR (not both)")
    try:
        summary = run_sweep(spec, out, address=address, resume=resume)
    except SweepUnavailable as exc:
        refuse(str(exc))
    except SweepError as exc:
        usage_error(str(exc))
    typer.echo(summary.pop("table"))
    for key in ("best_recipe", "results_csv", "learning_curves"):
        if key in summary:
            typer.echo(f"{key.replace('_', ' ')}: {summary[key]}")
    write_json(json_path, summary)
    if summary["errored"]:
        refuse(f"{len(summary['errored'])} of {summary['trials']} trials reported nothing (errors under "
               f"{summary['experiment']})")
