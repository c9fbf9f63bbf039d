"""``uav export``: a policy as an ONNX graph or a C99 file, to fly it outside this repository."""

from __future__ import annotations

from pathlib import Path

import typer

from uav_cli.common import SHIPPED_NAMES, refuse, usage_error

app = typer.Typer()


@app.command("export")
def export_cmd(
    out: Path = typer.Argument(..., help="the file to write: FILE.onnx, or FILE.c (FILE.h is written beside it)"),
    policy: str = typer.Option("default", "--policy", help=f"a shipped policy ({SHIPPED_NAMES}) or "
                                                          "a weights/checkpoint path"),
    fmt: str = typer.Option(None, "--format", help="onnx or c (default: from OUT's suffix)"),
) -> None:
    """Export a policy: the network, its observation layout and version, the action map, the motor
    order and its provenance, in one file another runtime or a flight controller reads."""
    from policy.actor import load_actor
    from policy.export import FORMATS, source_of, write_c, write_onnx

    if fmt is None:
        fmt = next((name for name, suffix in FORMATS.items() if out.suffix == suffix), None)
        if fmt is None:
            usage_error(f"cannot tell the format from {out.name!r}: give --format ({' or '.join(FORMATS)})")
    if fmt not in FORMATS:
        usage_error(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    if out.suffix != FORMATS[fmt]:
        usage_error(f"--format {fmt} writes a {FORMATS[fmt]} file (load_actor knows an export by it), got {out.name!r}")
    try:
        actor = load_actor(policy)
    except (FileNotFoundError, ValueError) as exc:
        usage_error(str(exc))
    try:
        if fmt == "onnx":
            write_onnx(actor, out, source=source_of(policy))
            written = [out]
        else:
            written = list(write_c(actor, out, source=source_of(policy)))
    except ModuleNotFoundError as exc:
        refuse(f"--format onnx needs the {exc.name} package: pip install 'uav-sac[export]'")
    except OSError as exc:
        usage_error(f"cannot write {exc.filename or out}: {exc.strerror or exc}")
    typer.echo(f"policy {policy} (observation {actor.observation!r}, {actor.obs_size} values) -> "
               + ", ".join(str(p) for p in written), err=True)
