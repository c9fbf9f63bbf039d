"""Third-party clients fly the vehicle unchanged: MAVProxy (driven through stdin) and MAVSDK 4."""

from __future__ import annotations

import importlib.util
import math
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mavlink_links import mavlink
from tests.sitl import wait_until


def _mavproxy_exe() -> str | None:
    exe = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    return exe if os.path.exists(exe) else None


class MavProxy:
    """MAVProxy as a person uses it: commands typed on stdin, its output lines read back."""

    def __init__(self, port: int, home):
        env = dict(os.environ, HOME=str(home), PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(
            [sys.executable, _mavproxy_exe(), f"--master=udpin:127.0.0.1:{port}", "--logfile", str(home / "mav.tlog"),
             "--default-modules=link,arm,mode,cmdlong,misc"],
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

    def status(self, kind: str, timeout: float = 10.0) -> str:
        """The latest ``kind`` message MAVProxy holds, as its ``status KIND`` prints it (asked
        again every second until it holds one: it prints nothing before)."""
        def ask() -> str | None:
            self.send(f"status {kind}")
            try:
                return self.expect(f"{kind} {{", 1.0)
            except AssertionError:
                return None

        return wait_until(ask, timeout, f"MAVProxy to hold a {kind}", poll_s=0.0)

    def field(self, kind: str, name: str) -> int:
        """An integer field of the latest ``kind`` message MAVProxy holds."""
        line = self.status(kind)
        found = re.search(rf"\b{name} : (\d+)", line)
        assert found, f"no {name} in {line!r}"
        return int(found.group(1))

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


def test_mavproxy_flies_30_s_with_no_link_loss_modes_by_number_and_rtl(stack, tmp_path):
    _require(_mavproxy_exe() is not None, "MAVProxy")
    stack.start_sim("--speed-factor", "3", "--controller", "pid")  # lockstep at 3x real time: 30 s in 10 s
    mp = MavProxy(stack.gcs, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1", 30)
        mp.expect("online system 1", 10)
        health = mp.field("SYS_STATUS", "onboard_control_sensors_health")  # as MAVProxy read it
        assert health & mavlink.MAV_SYS_STATUS_GEOFENCE, f"outside the fence: health {health:#x}"
        mp.send("arm throttle")
        mp.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        mp.expect("ARMED")
        mp.send("long DO_SET_MODE 1 3 0")  # PX4 POSCTL by number (MAVProxy's `mode NAME` is broken for PX4)
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.send("takeoff 1.2")
        mp.expect("NAV_TAKEOFF: ACCEPTED")
        mp.expect("takeoff complete", 30)  # the vehicle's STATUSTEXT, as MAVProxy prints it
        mp.send("long DO_SET_MODE 1 4 3")  # AUTO.LOITER
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.send("position 0.5 0 0")  # a setpoint in LOITER: kept for OFFBOARD, not flown (PX4's rule)
        mp.expect("setpoint kept for OFFBOARD", 10)
        wait_until(lambda: mp.field("ATTITUDE", "time_boot_ms") >= 30_000, 60, "30 s of vehicle time")
        mp.send("link")
        line = mp.expect("% loss", 10)
        assert "0 lost" in line and " 0.0% loss" in line, line
        mp.send("long NAV_RETURN_TO_LAUNCH")  # what MAVSDK's return_to_launch sends
        mp.expect("RETURN_TO_LAUNCH: ACCEPTED")
        mp.expect("home reached: landing", 40)
        mp.expect("disarmed (landed)", 40)
        mp.expect("DISARMED", 10)
    finally:
        mp.close()
    # MAVProxy's own tlog, read by pymavlink's mavloss: no frame lost, none repeated
    out = subprocess.run([sys.executable, os.path.join(os.path.dirname(sys.executable), "mavloss.py"),
                          str(tmp_path / "mav.tlog")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert re.search(r"\d+ packets, 0 lost 0\.0%", out.stdout), out.stdout


def test_mavsdk_health_in_air_goto_location_offboard_and_return_to_launch(stack):
    _require(importlib.util.find_spec("mavsdk") is not None, "MAVSDK")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    stack.start_sim("--realtime")
    stack.start_companion()  # OFFBOARD and HOLD are flown by the SAC companion
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpin://127.0.0.1:{stack.gcs}")
        system = m.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, act, off = Telemetry(system), Action(system), Offboard(system)
        wait_until(lambda: abs(tel.position_velocity_ned().position.down_m) < 0.2, 10, "a position on the ground")
        wait_until(lambda: tel.health_all_ok(), 10, lambda: f"health all ok before arming ({tel.health()})")
        assert tel.health().is_armable and not tel.in_air()
        q = tel.attitude_quaternion()
        assert abs(q.w) == pytest.approx(1.0, abs=1e-3)
        assert abs(tel.attitude_euler().roll_deg) < 1.0
        home = tel.position()
        home_down = tel.position_velocity_ned().position.down_m  # the airframe at rest, NED
        act.set_takeoff_altitude(1.5)
        act.arm()
        wait_until(lambda: tel.armed(), 5, "armed")
        act.takeoff()
        wait_until(lambda: tel.in_air() and tel.position_velocity_ned().position.down_m < -1.4, 30, "the takeoff")
        wait_until(lambda: tel.flight_mode().name == "HOLD", 10, "HOLD after the takeoff")

        def dist_ned(n, e, d):
            p = tel.position_velocity_ned().position
            return ((p.north_m - n) ** 2 + (p.east_m - e) ** 2 + (p.down_m - d) ** 2) ** 0.5

        # goto_location: DO_REPOSITION, flown in HOLD; 0.8 m north of home, 1.6 m up
        lat = home.latitude_deg + math.degrees(0.8 / 6_378_137.0)
        act.goto_location(lat, home.longitude_deg, home.absolute_altitude_m + 1.6, float("nan"))
        wait_until(lambda: dist_ned(0.8, 0.0, home_down - 1.6) < 0.15, 30,
                   lambda: f"the goto_location target ({dist_ned(0.8, 0.0, home_down - 1.6):.2f} m from it)")
        assert tel.flight_mode().name == "HOLD"
        off.set_position_ned(PositionNedYaw(1.0, 0.5, -1.8, 0.0))  # MAVSDK streams it from here on
        off.start()
        wait_until(lambda: tel.flight_mode().name == "OFFBOARD", 5, "OFFBOARD")
        wait_until(lambda: dist_ned(1.0, 0.5, -1.8) < 0.15, 30,
                   lambda: f"the offboard setpoint ({dist_ned(1.0, 0.5, -1.8):.2f} m from it)")
        off.stop()
        act.return_to_launch()
        wait_until(lambda: tel.flight_mode().name == "RETURN_TO_LAUNCH", 5, "RETURN_TO_LAUNCH")
        wait_until(lambda: not tel.armed(), 60, "the return, landing and disarm")
        p = tel.position_velocity_ned().position
        assert math.hypot(p.north_m, p.east_m) < 0.2 and p.down_m > -0.1  # landed at home
        wait_until(lambda: not tel.in_air(), 5, "in_air false after the landing")
    finally:
        m.destroy()


def test_offboard_is_refused_without_a_setpoint_stream_and_holds_when_it_stops(stack):
    from gcs.client import GcsError, VehicleClient

    stack.start_sim("--controller", "pid")
    c = VehicleClient(stack.gcs)
    c.arm()
    c.takeoff(1.5)
    with pytest.raises(GcsError, match="OFFBOARD refused: no setpoint stream"):
        c.set_mode("OFFBOARD")
    c.send_setpoint((0.3, 0.0, -1.6))  # in LOITER: kept, not flown
    c.pump(0.3)
    assert any("setpoint kept for OFFBOARD" in t for t in c.snap.statustexts)
    assert abs(c.target_in_force()[0]) < 0.05
    c.set_mode("OFFBOARD")  # the stream's latest is flown from now
    c.pump(0.3)
    assert c.target_in_force()[0] > 0.05
    c.wait(lambda: c.mode() == "AUTO.LOITER", 5.0, "OFFBOARD did not hold when the stream stopped")
    assert any("offboard setpoints lost" in t for t in c.snap.statustexts)
    c.land()
    c.pump(0.5)
    landed_at = c.position()
    assert np.linalg.norm(c.target_in_force()[:2] - landed_at[:2]) < 0.05  # the target is where it landed
