"""Where a flight's recording comes from and where it goes: the vehicle's live MAVLink
telemetry (:class:`LiveRecorder`, which also writes a tlog in vehicle time), a tlog replayed
(:func:`tlog_to_recording`), the recording stream and its sinks (:func:`new_recording`: a file, a
spawned native viewer, the web viewer's gRPC server) and the web viewer process
(:class:`WebViewer`).  What is drawn, and how it is laid out: :mod:`gcs.recording`.
"""

from __future__ import annotations

import re
import socket
import struct
import threading
import time
from datetime import timedelta
from pathlib import Path

from gcs.recording import FlightRecorder
from mavlink_links import VEHICLE_SYSID

LIVE_BATCHING = {"flush_tick": timedelta(milliseconds=150), "flush_num_bytes": 1 << 20, "flush_num_rows": 10_000}
"""Rerun's micro-batching: a chunk per entity every 150 ms at most.  The tick is the data's
latency to a live viewer (0-150 ms); software-rendered at ~3 frames/s with the plots in a
window (:data:`gcs.recording.PLOT_WINDOW_S`) the web viewer keeps up with it
(tests/test_viewer_live.py: the data reached the viewer 0.06-0.23 s after the vehicle sent it,
against 0.04-0.43 s at 350 ms; at 75 ms it did not catch up with the history it receives on
connecting)."""


def rerun_executable() -> str:
    """The rerun viewer binary beside this interpreter (a venv's bin/ need not be on PATH)."""
    import shutil
    import sys

    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


VIEWER_MEMORY_LIMIT = "1GiB"
"""A live viewer's memory (the native viewer's and the web viewer's gRPC server): past it, Rerun
drops the oldest data, so a long live view stays bounded (Rerun's own default is 75 % of the
host's memory, which a flight of hours reaches).  ``uav view --memory-limit``."""
MEMORY_LIMIT_RE = re.compile(r"^\d+(\.\d+)?(%|B|kB|KB|MB|GB|TB|KiB|MiB|GiB|TiB)$")
"""What Rerun takes as a memory limit ('16GiB', '500MB', '75%')."""


def check_memory_limit(text: str) -> str:
    """``text`` if Rerun reads it as a memory limit, else ValueError (before a viewer starts)."""
    if not MEMORY_LIMIT_RE.match(text.strip()):
        raise ValueError(f"memory limit must look like '1GiB', '500MB' or '75%', got {text!r}")
    return text.strip()


def new_recording(spawn: bool = False, save: Path | None = None, grpc_url: str | None = None,
                  memory_limit: str = VIEWER_MEMORY_LIMIT, footer: bool = True):
    """A recording that tees to a file, a spawned native viewer (holding at most ``memory_limit``)
    and/or a gRPC server (the web viewer's, see :class:`WebViewer`), with live micro-batching.

    ``footer``: the file ends with Rerun's footer, a manifest of every chunk (random access for
    Rerun's readers), which the sink keeps in memory until it closes: ~0.9 KB a chunk, and a live
    recording makes a chunk per entity every micro-batch, so a soak's recorder grew ~55 MB per
    vehicle hour with it.  A live view of unknown length goes without (``footer=False``: the file
    is still a valid .rrd the viewer reads; ``rerun rrd optimize`` adds a footer afterwards)."""
    import rerun as rr

    rec = rr.RecordingStream("uav_sac_flight", batcher_config=rr.ChunkBatcherConfig(**LIVE_BATCHING))
    sinks = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save), write_footer=footer))
    if spawn:
        rr.spawn(recording=rec, connect=False, executable_path=rerun_executable(),
                 memory_limit=check_memory_limit(memory_limit), server_memory_limit=memory_limit)
        sinks.append(rr.GrpcSink())
    if grpc_url is not None:
        sinks.append(rr.GrpcSink(grpc_url))
    if sinks:
        rec.set_sinks(*sinks)
    return rec


class WebViewer:
    """The Rerun web viewer and its gRPC proxy as one child process bound to 127.0.0.1
    (``rerun --serve-web``), so a recording can tee to it and to a file at once.  The server keeps
    what it was sent for viewers that connect later: at most ``memory_limit`` (the oldest goes)."""

    def __init__(self, web_port: int, grpc_port: int, group, memory_limit: str = VIEWER_MEMORY_LIMIT) -> None:
        self.web_port, self.grpc_port = web_port, grpc_port
        self.grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{web_port}/?url={self.grpc_url.replace('+', '%2B')}"
        group.start("rerun-web", [rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                                  "--web-viewer-port", str(web_port), "--hide-welcome-screen",
                                  "--server-memory-limit", check_memory_limit(memory_limit)])
        _wait_tcp(web_port, 30.0)
        _wait_tcp(grpc_port, 30.0)


def _wait_tcp(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"the Rerun web viewer did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


DRAIN_QUIET_S = 0.3
"""A stopping recorder stops after this long with nothing more to read."""
RECEIVE_BUFFER_BYTES = 8 << 20
"""The recorder's socket buffer: room for a lockstep flight's telemetry while it catches up."""


class VehicleClock:
    """tlog timestamps in vehicle time: the wall clock at the first message plus the vehicle's
    own clock (time_boot_ms / time_usec of the messages that carry one), so a lockstep flight
    of 52 s reads as 52 s in the log tools however fast it ran.  Messages without a time field
    take the latest; a vehicle whose clock starts again is anchored anew."""

    def __init__(self) -> None:
        self.anchor_usec: int | None = None
        self.vehicle_usec = 0
        self.last_usec = 0

    def stamp_usec(self, msg) -> int:
        t = getattr(msg, "time_boot_ms", None)
        t = t * 1000 if t is not None else getattr(msg, "time_usec", None)
        if t is not None and t > 0:
            if self.anchor_usec is None or t + 5_000_000 < self.vehicle_usec:  # first, or a restarted vehicle
                self.anchor_usec = int(time.time() * 1e6) - int(t)
            self.vehicle_usec = int(t)
        if self.anchor_usec is None:
            self.anchor_usec = int(time.time() * 1e6)
        self.last_usec = max(self.last_usec, self.anchor_usec + self.vehicle_usec)
        return self.last_usec


class LiveRecorder:
    """Listens where the vehicle sends ground-station telemetry, records it (and a tlog)."""

    def __init__(self, port: int, recording, tlog: Path | None = None, signing_key: bytes | None = None,
                 plot_window_s: float | None = None):
        from mavlink_links import connect

        self.conn = connect(f"udpin:127.0.0.1:{port}", key=signing_key)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.tlog = None
        if tlog is not None:  # pymavlink's tlog: 8-byte big-endian usec (here vehicle time), then the frame
            Path(tlog).parent.mkdir(parents=True, exist_ok=True)
            self.tlog = open(tlog, "wb")  # noqa: SIM115
        self.recorder = FlightRecorder(recording, plot_window_s)
        self._stop = threading.Event()
        self._drain_deadline = 0.0
        self.thread: threading.Thread | None = None

    def run(self, duration_s: float | None = None) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        clock = VehicleClock()
        quiet_since = None
        while deadline is None or time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if self._stop.is_set() and time.monotonic() > self._drain_deadline:
                return  # the sender is still talking: a live view stops here
            if m is None:
                if self._stop.is_set():  # stopping: done once nothing more is waiting
                    quiet_since = quiet_since or time.monotonic()
                    if time.monotonic() - quiet_since >= DRAIN_QUIET_S:
                        return
                continue
            quiet_since = None
            if m.get_type() != "BAD_DATA" and m.get_srcSystem() == VEHICLE_SYSID:
                if self.tlog is not None:
                    self.tlog.write(struct.pack(">Q", clock.stamp_usec(m) & ~3) + m.get_msgbuf())
                self.recorder.on_message(m)

    def start(self) -> LiveRecorder:
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()
        return self

    def stop(self, drain_s: float = 30.0) -> None:
        """Stop after recording what has arrived (at most ``drain_s`` more): a lockstep flight
        outruns the recorder, and the end of the flight waits in the socket buffer.  Stop the
        sender first, or the recorder reads on until ``drain_s``."""
        self._drain_deadline = time.monotonic() + drain_s
        self._stop.set()
        if self.thread is not None:
            self.thread.join()
        if self.tlog is not None:
            self.tlog.close()
        self.conn.close()


def tlog_to_recording(tlog: Path, recording) -> int:
    """Replay a tlog (pymavlink's format) into a recording; returns the number of messages."""
    from mavlink_links import mavutil

    if not Path(tlog).exists():
        raise FileNotFoundError(f"tlog not found: {tlog}")
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    rec = FlightRecorder(recording)
    n = 0
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA" and m.get_srcSystem() == VEHICLE_SYSID:
            rec.on_message(m)
            n += 1
    return n
