"""One launcher for the stack's processes (``uav sim``, ``uav demo``, the benchmarks, the tests).

Each child runs in its own session (process group), so stopping it stops whatever it started
(the venv's entry points are wrappers: killing only the wrapper's PID orphans the real
process).  A group stops all of its children on exit, also on errors: nothing it started
outlives it.  A launcher that is itself a child (``uav sim``) keeps its children in its own
process group instead (``new_session=False``), so whoever stops it stops them too.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

UAV = [sys.executable, "-m", "uav_cli"]
"""The ``uav`` command as a child process of this interpreter (no PATH look-up)."""


class ProcessGroup:
    """Named child processes: start, wait until ready, check, kill one, stop all."""

    def __init__(self, log_dir: Path | None = None, cwd: Path | None = None, new_session: bool = True):
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.cwd = cwd
        self.new_session = new_session
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self._handles: list = []

    def start(self, name: str, cmd: list[str], cpu: int | None = None, env: dict | None = None) -> subprocess.Popen:
        """Start ``cmd`` as ``name`` (output to ``log_dir/name.log``, else inherited)."""
        if name in self.procs and self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is already running (pid {self.procs[name].pid})")
        out = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            self.logs[name] = self.log_dir / f"{name}.log"
            out = self.logs[name].open("a")
            self._handles.append(out)
        proc = subprocess.Popen(cmd, cwd=self.cwd, stdout=out, stderr=subprocess.STDOUT if out else None,
                                start_new_session=self.new_session, env=env)
        if cpu is not None:
            os.sched_setaffinity(proc.pid, {cpu})
        self.procs[name] = proc
        return proc

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def dead(self) -> list[tuple[str, int]]:
        """(name, exit code) of every child that has exited."""
        return [(n, p.returncode) for n, p in self.procs.items() if p.poll() is not None]

    def log(self, name: str) -> str:
        path = self.logs.get(name)
        return path.read_text(errors="replace") if path is not None and path.exists() else ""

    def last_error(self, name: str) -> str:
        """The last non-empty line of a child's log: its own error message."""
        lines = [ln.strip() for ln in self.log(name).splitlines() if ln.strip()]
        return lines[-1] if lines else f"{name} printed nothing"

    def wait_ready(self, ready: Callable[[], bool], timeout_s: float, what: str = "ready") -> None:
        """Poll ``ready`` until true; a child that dies meanwhile is an error naming it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for name, rc in self.dead():
                raise RuntimeError(f"{name} exited with code {rc} before {what}: {self.last_error(name)}")
            if ready():
                return
            time.sleep(0.05)
        raise TimeoutError(f"not {what} after {timeout_s:.0f} s")

    def child_pids(self) -> list[int]:
        """PIDs of every live descendant of the children (grandchildren too), from /proc."""
        parents: dict[int, int] = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat", "rb") as fh:
                        stat = fh.read()
                    parents[int(entry)] = int(stat[stat.rindex(b")") + 2:].split()[1])
                except (OSError, ValueError, IndexError):
                    pass
        found = {p.pid for p in self.procs.values() if p.poll() is None}
        grew = True
        while grew:
            more = {pid for pid, ppid in parents.items() if ppid in found} - found
            found |= more
            grew = bool(more)
        return sorted(found)

    def _signal(self, p: subprocess.Popen, sig: int) -> None:
        try:
            if self.new_session:
                os.killpg(p.pid, sig)
            elif p.poll() is None:
                p.send_signal(sig)
        except ProcessLookupError:
            pass

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 10.0) -> None:
        """Signal one child's whole process group and wait for the child."""
        p = self.procs.get(name)
        if p is None:
            return
        self._signal(p, sig)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._signal(p, signal.SIGKILL)
            p.wait()

    def signal_all(self, sig: int = signal.SIGTERM) -> None:
        for p in self.procs.values():
            if p.poll() is None or self.new_session:
                self._signal(p, sig)

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM every child's group, then SIGKILL what is left after ``timeout_s``.  Children
        in our own process group (``new_session=False``) have their descendants signalled too: a
        venv entry point is a wrapper whose real process would outlive it."""
        descendants = [] if self.new_session else [pid for pid in self.child_pids()
                                                   if pid not in {p.pid for p in self.procs.values()}]
        self.signal_all(signal.SIGTERM)
        for pid in descendants:
            _signal_pid(pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs.values():  # a group may hold a grandchild after the child exited
            self._signal(p, signal.SIGKILL)
            if p.poll() is None:
                p.wait()
        for pid in descendants:
            _signal_pid(pid, signal.SIGKILL)
        for h in self._handles:
            h.close()
        self._handles.clear()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def udp_port_bound(port: int) -> bool:
    """Some process on this host has bound UDP ``port`` (IPv4), read from /proc/net/udp: a
    readiness check that does not bind the port itself (which would race the owner)."""
    try:
        with open("/proc/net/udp") as fh:
            next(fh)
            return any(int(line.split()[1].rsplit(":", 1)[1], 16) == port for line in fh)
    except (OSError, ValueError, IndexError, StopIteration):
        return False


def supervise(group: ProcessGroup, poll_s: float = 0.1) -> tuple[str, int] | None:
    """Wait until SIGTERM/SIGINT arrives or a child exits; (name, exit code) of the child that
    exited, None on a signal.  The caller stops the group (``with group:``)."""
    stopping: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, _frame: stopping.append(signum))
                for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stopping:
            dead = group.dead()
            if dead:
                return dead[0]
            time.sleep(poll_s)
        return None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _signal_pid(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
