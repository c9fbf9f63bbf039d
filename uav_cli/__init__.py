"""The one console command, ``uav``: one short module per sub-app, each only parsing arguments
and calling into the room that does the work (imported lazily, so ``uav --help`` is quick)."""

from __future__ import annotations

import typer

from uav_cli import bench, demo, evaluation, export, gcs, sweep, train, vehicle, view

app = typer.Typer(help="SAC low-level control of a JSBSim AR.Drone 2.0 over MAVLink.", no_args_is_help=True,
                  add_completion=False)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"uav {version('uav-sac')}")
        except PackageNotFoundError:
            typer.echo("uav (not installed: run scripts/setup.sh)")
        raise typer.Exit()


@app.callback()
def main_options(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                              help="print the version and exit")) -> None:
    """SAC low-level control of a JSBSim AR.Drone 2.0 over MAVLink."""


for sub in (vehicle, train, sweep, view, demo, export):
    app.registered_commands.extend(sub.app.registered_commands)
app.add_typer(gcs.app, name="gcs")
app.add_typer(evaluation.app, name="eval")
app.add_typer(bench.app, name="bench")


def main() -> None:  # pragma: no cover
    app()
