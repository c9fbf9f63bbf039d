"""``uav view``: Rerun recordings of the vehicle's telemetry (live, from a tlog, in a browser)."""

from __future__ import annotations

from pathlib import Path

import typer

from mavlink_links.ids import DEFAULT_GCS_PORT
from uav_cli.common import check_tcp_ports_free, refuse, usage_error

app = typer.Typer()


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
    ulog: Path = typer.Option(None, "--ulog", help="also write the flight as a PX4 ULog FILE.ulg (Flight Review, "
                                                   "PlotJuggler, pyulog); with --tlog alone, only that"),
    duration: float = typer.Option(None, help="stop after N seconds (default: until Ctrl-C); with --tlog --web, "
                                             "how long to keep serving"),
    plot_window: float = typer.Option(None, "--plot-window", help="live: the plots scroll, showing the last S "
                                                                  "seconds of sim time (default: gcs.recording."
                                                                  "PLOT_WINDOW_S, 20 s; 0: the whole flight)"),
    memory_limit: str = typer.Option("1GiB", "--memory-limit",
                                     help="--spawn/--web: the most the live viewer holds (Rerun drops the oldest "
                                          "data past it): e.g. 1GiB, 500MB, 75% of the host's memory"),
    signing_key: str = typer.Option(None, "--signing-key", help="MAVLink 2 signing passphrase of the vehicle's "
                                                                 "links (as given to `uav sim`)"),
) -> None:
    """Rerun telemetry: the drone, target, trail, motor PWM, rates, position, distance, events on sim time."""
    import os
    import signal
    import time

    from gcs import recording, sources
    from mavlink_links import signing_key as derive
    from mavlink_links.launch import ProcessGroup

    if not (spawn or web or save or ulog):
        usage_error("choose at least one of --spawn, --web, --save FILE.rrd, --ulog FILE.ulg")
    if plot_window is not None and not (plot_window >= 0.0):
        usage_error(f"--plot-window must be >= 0 s, got {plot_window}")
    try:
        memory_limit = sources.check_memory_limit(memory_limit)
    except ValueError as exc:
        usage_error(f"--memory-limit: {exc}")
    if tlog is not None and not tlog.is_file():
        usage_error(f"tlog not found: {tlog}")  # before any .rrd is created
    if tlog is not None and not (spawn or web or save):  # a tlog to a .ulg: no Rerun recording
        _write_ulog(tlog, ulog)
        return
    if web:
        check_tcp_ports_free([web_port, grpc_port])
    group = ProcessGroup(new_session=False)  # in our process group: whoever kills `uav view` kills the viewer too
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        server = sources.WebViewer(web_port, grpc_port, group, memory_limit) if web else None
        # --ulog alone: the Rerun recording goes nowhere (not into memory for the whole flight)
        sink = save if (save or spawn or web) else Path(os.devnull)
        # live: no footer (its chunk manifest grows with the flight in memory); a tlog's is bounded
        rec = sources.new_recording(spawn=spawn, save=sink, grpc_url=server.grpc_url if server else None,
                                    memory_limit=memory_limit, footer=tlog is not None)
        if server is not None:
            typer.echo(f"Rerun web viewer: {server.url}", err=True)
        if tlog is not None:
            try:
                n = sources.tlog_to_recording(tlog, rec)
            except Exception as exc:
                if save is not None:
                    save.unlink(missing_ok=True)
                usage_error(f"cannot read tlog {tlog}: {exc}")
            rec.flush()
            typer.echo(f"{n} messages from {tlog}" + (f" -> {save}" if save else ""))
            if ulog is not None:
                _write_ulog(tlog, ulog)
            if server is not None:  # keep serving what was converted
                deadline = None if duration is None else time.monotonic() + duration
                while not stop and (deadline is None or time.monotonic() < deadline) and group.alive("rerun-web"):
                    time.sleep(0.2)
            return
        window_s = recording.PLOT_WINDOW_S if plot_window is None else plot_window or None
        raw = tlog_out
        if ulog is not None and raw is None:  # the .ulg is written from a tlog: record one beside it, then drop it
            raw = ulog.with_name(ulog.name + ".tlog")
        live = sources.LiveRecorder(port, rec, raw, derive(signing_key) if signing_key else None,
                                    plot_window_s=window_s)
        signal.signal(signal.SIGTERM, lambda *_: live._stop.set())
        try:
            live.run(duration)
        finally:
            live.stop()
            rec.flush()
            if ulog is not None:  # also after Ctrl-C, the usual end of a live view
                _write_ulog(raw, ulog)
                if tlog_out is None:
                    raw.unlink(missing_ok=True)
        typer.echo(f"recorded {live.recorder.rows} positions" + (f" -> {save}" if save else ""))
    except KeyboardInterrupt:
        pass
    except RuntimeError as exc:
        refuse(str(exc))
    finally:
        group.stop()


def _write_ulog(tlog: Path, ulg: Path) -> None:
    """The tlog's flight as a ULog (:func:`gcs.ulog.tlog_to_ulog`), one line saying what it holds."""
    from gcs.ulog import tlog_to_ulog

    try:
        counts = tlog_to_ulog(tlog, ulg)
    except Exception as exc:
        ulg.unlink(missing_ok=True)
        usage_error(f"cannot convert tlog {tlog} to ULog: {exc}")
    typer.echo(f"{tlog} -> {ulg}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
