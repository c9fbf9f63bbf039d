"""Real processes on free loopback ports for the SITL tests: the sim vehicle, the companion."""

from __future__ import annotations

import signal
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from mavlink_links import free_udp_port
from mavlink_links.launch import UAV, ProcessGroup

ROOT = Path(__file__).resolve().parents[1]
__all__ = ["ROOT", "UAV", "Stack"]


@dataclass
class Stack:
    hil: int = field(default_factory=free_udp_port)
    gcs: int = field(default_factory=free_udp_port)
    api: int = field(default_factory=free_udp_port)
    tmp: Path | None = None
    group: ProcessGroup = field(init=False)

    def __post_init__(self) -> None:
        self.group = ProcessGroup(log_dir=self.tmp or Path("/tmp"), cwd=ROOT)

    @property
    def procs(self) -> dict[str, subprocess.Popen]:
        return self.group.procs

    def vehicle_args(self, extra_api: list[int] | None = None) -> list[str]:
        args = ["--gcs-port", str(self.gcs), "--api-port", str(self.api)]
        for p in extra_api or []:
            args += ["--api-port", str(p)]
        return args

    def start_sim(self, *args: str, extra_api: list[int] | None = None) -> subprocess.Popen:
        return self._start("sim", UAV + ["sim", "--hil-port", str(self.hil), *self.vehicle_args(extra_api), *args])

    def start_firmware(self, *args: str, extra_api: list[int] | None = None) -> subprocess.Popen:
        """The firmware alone (with :meth:`start_simulator`: each can be killed and restarted)."""
        return self._start("firmware", UAV + ["firmware", "--hil-port", str(self.hil),
                                              *self.vehicle_args(extra_api), *args])

    def start_simulator(self, *args: str) -> subprocess.Popen:
        return self._start("simulator", UAV + ["simulator", "--firmware-port", str(self.hil), *args])

    def start_companion(self, policy: str = "default", *args: str, port: int | None = None) -> subprocess.Popen:
        return self._start("companion", UAV + ["companion", "--policy", policy, "--port", str(port or self.api),
                                               "--report-every", "0", *args])

    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        return self.group.start(name, cmd)

    def alive(self, name: str) -> bool:
        return self.group.alive(name)

    def gcs_cli(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        return subprocess.run(UAV + ["gcs", "--port", str(self.gcs), *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.group.kill(name, sig)

    def stop(self) -> None:
        self.group.stop()

    def log(self, name: str) -> str:
        return self.group.log(name)
