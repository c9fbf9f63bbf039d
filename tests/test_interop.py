"""Third-party clients fly the vehicle unchanged: MAVProxy (driven through stdin) and MAVSDK 4."""

from __future__ import annotations

import importlib.util
import os
import queue
import shutil
import subprocess
import sys
import threading
import time

import pytest


def _mavproxy_exe() -> str | None:
    exe = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    return exe if os.path.exists(exe) else None


class MavProxy:
    """MAVProxy as a person uses it: commands typed on stdin, its output lines read back."""

    def __init__(self, port: int, home):
        env = dict(os.environ, HOME=str(home), PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(
            [sys.executable, _mavproxy_exe(), f"--master=udpin:127.0.0.1:{port}", "--no-state",
             "--default-modules=arm,mode,cmdlong,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=home)
        self.lines: list[str] = []
        self.q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.q.put(line.rstrip("\n"))

    def send(self, cmd: str) -> None:
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def expect(self, text: str, timeout: float = 20.0) -> str:
        for line in self.lines:
            if text in line:
                self.lines.remove(line)
                return line
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            if text in line:  # the prompt is glued to the front of lines when stdin is a pipe
                return line
            self.lines.append(line)
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n" + "\n".join(self.lines[-25:]))

    def close(self) -> None:
        try:
            self.p.stdin.close()  # EOF ends MAVProxy cleanly
            self.p.wait(timeout=10)
        except (subprocess.TimeoutExpired, BrokenPipeError, OSError):
            self.p.kill()
            self.p.wait()


def _require(available: bool, what: str) -> None:
    """A missing client skips on a developer's machine and fails in CI (CI=true): the interop
    tests must run where the submission is judged."""
    if available:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{what} is missing in CI: install the dev extras (bash scripts/test.sh does)")
    pytest.skip(f"{what} (dev extra) not installed")


def test_mavproxy_detects_arms_changes_mode_takes_off_and_lands(stack, tmp_path):
    _require(_mavproxy_exe() is not None, "MAVProxy")
    stack.start_sim("--realtime", "--controller", "pid")
    mp = MavProxy(stack.gcs, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1", 30)
        mp.expect("online system 1", 10)
        time.sleep(1.0)
        mp.send("arm throttle")
        mp.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        mp.expect("ARMED")
        mp.send("long DO_SET_MODE 1 3 0")  # PX4 POSCTL (MAVProxy's `mode NAME` is broken for PX4)
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.send("takeoff 1.2")
        mp.expect("NAV_TAKEOFF: ACCEPTED")
        mp.expect("takeoff complete", 30)  # the vehicle's STATUSTEXT, as MAVProxy prints it
        mp.send("long DO_SET_MODE 1 4 3")  # AUTO.LOITER
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.send("position 0.5 0 0")  # BODY_NED offset: 0.5 m forward
        mp.send("land")  # DO_LAND_START
        mp.expect("DO_LAND_START: ACCEPTED")
        mp.expect("disarmed (landed)", 40)
        mp.expect("DISARMED", 10)
    finally:
        mp.close()


def test_mavsdk_connects_reads_arms_takes_off_offboard_and_lands(stack):
    _require(importlib.util.find_spec("mavsdk") is not None, "MAVSDK")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    stack.start_sim("--realtime")
    stack.start_companion()  # OFFBOARD is flown by the SAC companion
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpin://127.0.0.1:{stack.gcs}")
        system = m.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, act, off = Telemetry(system), Action(system), Offboard(system)

        def wait(cond, timeout, what):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if cond():
                    return
                time.sleep(0.1)
            raise AssertionError(f"timeout: {what}")

        wait(lambda: abs(tel.position_velocity_ned().position.down_m) < 0.2, 10, "no position")
        q = tel.attitude_quaternion()
        assert abs(q.w) == pytest.approx(1.0, abs=1e-3)
        assert abs(tel.attitude_euler().roll_deg) < 1.0
        act.set_takeoff_altitude(1.5)
        act.arm()
        wait(lambda: tel.armed(), 5, "not armed")
        act.takeoff()
        wait(lambda: tel.in_air() and tel.position_velocity_ned().position.down_m < -1.4, 30, "no takeoff")
        wait(lambda: tel.flight_mode().name == "HOLD", 10, "not holding after takeoff")
        off.set_position_ned(PositionNedYaw(1.0, 0.5, -1.8, 0.0))
        off.start()
        wait(lambda: tel.flight_mode().name == "OFFBOARD", 5, "not in offboard")

        def dist():
            p = tel.position_velocity_ned().position
            return ((p.north_m - 1.0) ** 2 + (p.east_m - 0.5) ** 2 + (p.down_m + 1.8) ** 2) ** 0.5

        wait(lambda: dist() < 0.15, 30, f"offboard setpoint not reached ({dist():.2f} m)")
        off.stop()
        act.land()
        wait(lambda: not tel.armed(), 60, "did not land and disarm")
        assert tel.position_velocity_ned().position.down_m > -0.1
    finally:
        m.destroy()
