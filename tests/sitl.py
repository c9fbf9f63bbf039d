"""Real processes on free loopback ports for the SITL tests: the sim vehicle, the companion."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mavlink_links import free_udp_port
from mavlink_links.launch import UAV, ProcessGroup

ROOT = Path(__file__).resolve().parents[1]
__all__ = ["ROOT", "UAV", "Stack", "env_rollout", "holds", "offboard_flight", "wait_until"]

PARITY_STEPS = 250
"""The parity flights' length: 12.5 s of vehicle time from a tilted start to the target."""


def wait_until(cond: Callable, timeout_s: float, what: str | Callable[[], str], poll_s: float = 0.05):
    """Poll ``cond`` until it returns something true, and return that; after ``timeout_s`` an
    AssertionError naming ``what`` was awaited (a callable ``what`` is read then, with the state
    it timed out in)."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for "
                                 f"{what() if callable(what) else what}")
        time.sleep(poll_s)


def holds(cond: Callable, duration_s: float, what: str, poll_s: float = 0.05) -> None:
    """``cond`` stays true for ``duration_s`` (a survival check, not a wait): an AssertionError
    naming ``what`` the moment it is false."""
    deadline = time.monotonic() + duration_s
    while True:
        if not cond():
            raise AssertionError(f"no longer true after {duration_s - (deadline - time.monotonic()):.2f} s: {what}")
        if time.monotonic() >= deadline:
            return
        time.sleep(poll_s)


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
        return self._start("sim", UAV + ["sim", "--hil-port", str(self.hil), *self.vehicle_args(extra_api),
                                         *_as_fast_as_it_answers(args)])

    def start_firmware(self, *args: str, extra_api: list[int] | None = None) -> subprocess.Popen:
        """The firmware alone (with :meth:`start_simulator`: each can be killed and restarted)."""
        return self._start("firmware", UAV + ["firmware", "--hil-port", str(self.hil),
                                              *self.vehicle_args(extra_api), *args])

    def start_simulator(self, *args: str) -> subprocess.Popen:
        return self._start("simulator", UAV + ["simulator", "--firmware-port", str(self.hil),
                                               *_as_fast_as_it_answers(args)])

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


class Truth:
    """The vehicle's true state as the simulator sent it, read on a second API port (a thread).

    ``samples``: (wall s, sim s, north, east, down, v_down) per state.
    """

    def __init__(self, port: int):
        import socket
        import threading

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.samples: list[tuple[float, float, float, float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        from mavlink_links import fast_decode, split_frames

        while not self._stop.is_set():
            r, _, _ = select.select([self.sock], [], [], 0.1)
            if not r:
                continue
            data, _ = self.sock.recvfrom(65535)
            now = time.monotonic()
            for frame in split_frames(data) or []:
                m = fast_decode(frame)
                if m is None or m.get_type() != "ODOMETRY" or (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
                    continue
                if not self.samples or m.time_usec != round(self.samples[-1][1] * 1e6):
                    self.samples.append((now, m.time_usec / 1e6, m.x, m.y, m.z, m.vz))

    def height(self, ground_z: float = -0.043) -> float:
        return ground_z - self.samples[-1][4] if self.samples else float("nan")

    def since(self, wall: float) -> list:
        return [s for s in self.samples if s[0] >= wall]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


class LossyRelay:
    """A UDP relay that drops datagrams with probability ``loss`` both ways, in its own process
    (``tests.lossy_relay``: a pause of the test process does not stall the links, and the seed
    pins which state and command messages are dropped).

    Clients send to ``port``; the relay forwards to ``dest_port`` from its own socket and sends
    what comes back to the last client (``client``: for a relay in front of the companion, the
    address of the firmware's API link).  ``close`` stops it; so does the end of this process.
    """

    def __init__(self, dest_port: int, loss: float, seed: int = 0, timeout_s: float = 10.0):
        import select
        import sys

        self._proc = subprocess.Popen([sys.executable, "-m", "tests.lossy_relay", "--dest", str(dest_port),
                                       "--loss", str(loss), "--seed", str(seed)], cwd=ROOT, text=True,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
        line = self._proc.stdout.readline() if ready else ""
        if not line.startswith("ready "):
            if self._proc.poll() is None:
                self._proc.kill()
            _, err = self._proc.communicate(timeout=5)
            raise RuntimeError(f"the lossy relay did not start in {timeout_s:g} s: {line!r} {err[-2000:]!r}")
        self.port = int(line.split()[1])
        self._last = {"passed": 0, "dropped": 0, "client": None}

    def stats(self) -> dict:
        """{"passed", "dropped", "client"}: the relay's counts so far and its last client (once
        closed, as they were then)."""
        import json

        if self._proc.poll() is None and not self._proc.stdin.closed:
            self._proc.stdin.write("stats\n")
            self._proc.stdin.flush()
            self._last = json.loads(self._proc.stdout.readline())
        return self._last

    @property
    def passed(self) -> int:
        return self.stats()["passed"]

    @property
    def dropped(self) -> int:
        return self.stats()["dropped"]

    @property
    def client(self) -> tuple[str, int] | None:
        c = self.stats()["client"]
        return None if c is None else (c[0], c[1])

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self.stats()  # the counts as they are now, for after
                self._proc.stdin.close()  # its end of file: it exits
                self._proc.wait(timeout=2)
            except (OSError, ValueError, subprocess.TimeoutExpired):  # it died meanwhile, or hangs
                self._proc.kill()
                self._proc.wait()
        for pipe in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
            if not pipe.closed:
                pipe.close()


def fuzz_datagram(rng, frames: list[bytes], intact_share: float) -> bytes:
    """Random bytes (30 %), an intact well-formed frame from a stranger (``intact_share``), or a
    frame with a few bytes flipped, truncated half of the time."""
    kind = rng.random()
    if kind < 0.3:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
    if kind > 1.0 - intact_share:
        return rng.choice(frames)
    frame = bytearray(rng.choice(frames))
    for _ in range(rng.randint(1, 6)):
        frame[rng.randrange(len(frame))] = rng.getrandbits(8)
    return bytes(frame[: rng.randint(1, len(frame))]) if kind < 0.5 else bytes(frame)


def _as_fast_as_it_answers(args) -> list[str]:
    """Lockstep tests fly at --speed-factor max unless they say otherwise (the CLI's default is
    real time, for flying by hand)."""
    args = list(args)
    if "--realtime" not in args and "--speed-factor" not in args:
        args += ["--speed-factor", "max"]
    return args


def env_rollout(actor, start, target, steps: int = PARITY_STEPS):
    """(steps, 3) NED positions of ``actor`` flying ArDroneGoToTarget-v0 in process from ``start``
    (x, y, z, roll, pitch, yaw) to ``target``: the reference a MAVLink parity flight must match."""
    import numpy as np

    from flightsim.model import state_at
    from training.env import ArDroneGoToTargetEnv

    env = ArDroneGoToTargetEnv(observation=actor.observation)
    obs, _ = env.reset(options={"start_state": state_at(start[:3], euler=start[3:]), "target_ned": target})
    ref = []
    for _ in range(steps):
        obs, _, term, _, _ = env.step(actor.act(obs))
        ref.append(env.model.raw_state()[0:3])
        assert not term
    return np.array(ref)


def offboard_flight(stack: Stack, policy: str, start, target, steps: int = PARITY_STEPS):
    """The same flight over MAVLink: the lockstep simulator held at ``start``, the companion flying
    ``policy`` in OFFBOARD to ``target``; its (steps, 3) positions, one per control step of vehicle
    time, and the ground-station client (still connected)."""
    import numpy as np

    from gcs.client import VehicleClient
    from mavlink_links import mavlink

    stack.start_sim("--start", ",".join(str(v) for v in start))
    stack.start_companion(policy)
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)  # every control step
    c.send_setpoint(target)
    c.pump(1.5)  # the companion is up and answering the held start state
    c.set_mode("OFFBOARD")
    samples: dict = {}

    def take(m):
        if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 0:
            samples[int(round(m.time_boot_ms / 50))] = np.array([m.x, m.y, m.z])
        return len(samples) >= steps and max(samples) >= steps

    c.arm()
    c.pump(60.0, until=take)
    return np.array([samples[k] for k in range(1, steps + 1)]), c
