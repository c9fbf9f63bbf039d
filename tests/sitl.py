"""Real processes on free loopback ports for the SITL tests: the sim vehicle, the companion."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mavlink_links import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
UAV = [sys.executable, "-m", "uav_cli"]


@dataclass
class Stack:
    hil: int = field(default_factory=free_udp_port)
    gcs: int = field(default_factory=free_udp_port)
    api: int = field(default_factory=free_udp_port)
    procs: dict = field(default_factory=dict)
    logs: dict = field(default_factory=dict)
    tmp: Path | None = None

    def start_sim(self, *args: str, extra_api: list[int] | None = None) -> subprocess.Popen:
        cmd = UAV + ["sim", "--hil-port", str(self.hil), "--gcs-port", str(self.gcs), "--api-port", str(self.api)]
        for p in extra_api or []:
            cmd += ["--api-port", str(p)]
        return self._start("sim", cmd + list(args))

    def start_companion(self, policy: str = "default", *args: str) -> subprocess.Popen:
        return self._start("companion", UAV + ["companion", "--policy", policy, "--port", str(self.api),
                                               "--report-every", "0", *args])

    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = (self.tmp or Path("/tmp")) / f"{name}-{os.getpid()}-{self.gcs}.log"
        fh = log.open("w")
        self.logs[name] = log
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = p
        return p

    def gcs_cli(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        return subprocess.run(UAV + ["gcs", "--port", str(self.gcs), *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p and p.poll() is None:
            p.send_signal(sig)
            p.wait(timeout=10)

    def stop(self) -> None:
        for p in list(self.procs.values()):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

    def log(self, name: str) -> str:
        path = self.logs.get(name)
        return path.read_text() if path and path.exists() else ""
