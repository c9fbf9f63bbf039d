"""Missions flown by the whole stack (JSBSim simulator, firmware, SAC companion as processes),
uploaded by MAVSDK, MAVProxy and ``uav gcs mission``; judged from the truth: the states the
simulator sent, read on an API port of their own, and who flew each step (the vehicle puts the
previous step's HIL_ACTUATOR_CONTROLS in a state datagram when that step was not the companion's)."""

from __future__ import annotations

import importlib.util
import json
import math
import select
import socket
import threading
import time

import numpy as np
import pytest

from mavlink_links import free_udp_port, ned_to_latlon
from mavlink_links import mavlink as M
from tests.sitl import wait_until
from tests.test_interop import MavProxy, _mavproxy_exe, _require

GROUND_Z = -0.0428  # the airframe at rest, NED (flightsim.constants.GROUND_REST_Z_NED)
SPEED_FACTOR = "5"
"""Lockstep at 5x real time: MAVSDK and MAVProxy read the vehicle's 1 Hz heartbeat and progress
on the wall clock, which stays well inside their timeouts, and a 30 s mission takes ~6 s."""


class FlightTruth:
    """The true states (vehicle s, n, e, d) and, per state, whether the step before it was
    flown by someone other than the companion (a HIL_ACTUATOR_CONTROLS ahead of the ODOMETRY)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.samples: list[tuple[float, float, float, float, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from mavlink_links import fast_decode, split_frames

        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.1)[0]:
                continue
            data, _ = self.sock.recvfrom(65535)
            baseline = False
            for frame in split_frames(data) or []:
                m = fast_decode(frame)
                if m is None or (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
                    continue
                if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                    baseline = True
                elif m.get_type() == "ODOMETRY":
                    t = m.time_usec / 1e6
                    if not self.samples or t != self.samples[-1][0]:
                        self.samples.append((t, m.x, m.y, m.z, baseline))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()

    def airborne(self) -> np.ndarray:
        """(t, n, e, d, baseline) of the states above the ground (> 0.1 m)."""
        s = np.array(self.samples, dtype=np.float64)
        return s[GROUND_Z - s[:, 3] > 0.1]

    def companion_stretch(self) -> tuple[float, float]:
        """In the air the baseline flies first (takeoff), then the companion alone, then the
        baseline (landing): exactly three runs.  Returns the companion's (first, last) vehicle s."""
        air = self.airborne()
        flags = air[:, 4].astype(bool)
        runs = 1 + int(np.count_nonzero(flags[1:] != flags[:-1]))
        assert runs == 3 and flags[0] and flags[-1], (
            f"in the air: {runs} runs of baseline/companion steps (expected baseline, companion, baseline)"
        )
        idx = np.flatnonzero(~flags)
        return float(air[idx[0], 0]), float(air[idx[-1], 0])

    def closest(self, point) -> tuple[float, float]:
        """(closest distance m, at vehicle s) of the flight to a NED point."""
        s = np.array(self.samples, dtype=np.float64)
        d = np.linalg.norm(s[:, 1:4] - np.asarray(point), axis=1)
        i = int(np.argmin(d))
        return float(d[i]), float(s[i, 0])


def _listener(port: int):
    """A second ground station (pymavlink) that keeps every MISSION_ITEM_REACHED, in order."""
    from gcs.client import VehicleClient

    return VehicleClient(port, timeout_s=20)


def _reached(c, into: list[int]) -> None:
    c.pump(0.0, until=lambda m: into.append(m.seq) if m.get_type() == "MISSION_ITEM_REACHED" else False)


# the acceptance mission: takeoff, four waypoints (two held), land; (n, e, height, radius, hold s)
WAYPOINTS = [
    (1.0, 0.0, 1.5, 0.2, 0.0),
    (1.0, 1.0, 1.5, 0.2, 2.0),
    (0.0, 1.0, 2.0, 0.25, 0.0),
    (-0.5, 0.5, 1.5, 0.2, 1.5),
]
TAKEOFF_M = 1.5
LAND_AT = (0.0, 0.0)


def test_mavsdk_flies_a_mission_the_companion_flying_between_takeoff_and_landing(stack):
    _require(importlib.util.find_spec("mavsdk") is not None, "MAVSDK")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
    from mavsdk.plugins.telemetry import Telemetry

    truth_port, second_gcs = free_udp_port(), free_udp_port()
    stack.start_sim("--speed-factor", SPEED_FACTOR, "--gcs-port", str(second_gcs), extra_api=[truth_port])
    stack.start_companion()
    truth = FlightTruth(truth_port)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    listener = None
    try:
        m.add_any_connection(f"udpin://127.0.0.1:{stack.gcs}")
        system = m.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, act, mis = Telemetry(system), Action(system), Mission(system)
        listener = _listener(second_gcs)
        wait_until(lambda: tel.health_all_ok(), 15, lambda: f"health all ok ({tel.health()})")

        def at(n, e, height, **kw) -> MissionItem:
            lat, lon = ned_to_latlon(n, e)
            return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=height, **kw)

        items = [at(0.0, 0.0, TAKEOFF_M, vehicle_action=MissionItem.VehicleAction.TAKEOFF)]
        for n, e, h, r, hold in WAYPOINTS:  # a held one: MAVSDK adds a NAV_DELAY after it
            items.append(
                at(n, e, h, acceptance_radius_m=r, is_fly_through=hold == 0, loiter_time_s=hold if hold else None)
            )
        # a land item with a position: MAVSDK sends a waypoint there (at this height: 0 m would be
        # below GF_FLOOR, refused), then NAV_LAND
        items.append(
            at(
                *LAND_AT,
                1.5,
                acceptance_radius_m=0.2,
                is_fly_through=True,
                vehicle_action=MissionItem.VehicleAction.LAND,
            )
        )
        t_upload = time.monotonic()
        mis.upload_mission(MissionPlan(items))
        upload_s = time.monotonic() - t_upload
        progress: list[tuple[int, int]] = []
        mis.subscribe_mission_progress(lambda p, _ud: progress.append((p.current, p.total)))
        reached: list[int] = []
        act.arm()
        wait_until(lambda: tel.armed(), 5, "armed")
        t0 = time.monotonic()
        mis.start_mission()
        wait_until(lambda: tel.flight_mode().name == "MISSION", 5, lambda: f"MISSION (is {tel.flight_mode().name})")

        def landed() -> bool:
            _reached(listener, reached)
            return not tel.armed()

        wait_until(landed, 50, lambda: f"the mission's landing (reached {reached}, progress {progress[-3:]})")
        flight_s = time.monotonic() - t0
        listener.pump(0.5)
        _reached(listener, reached)
        assert mis.is_mission_finished()
        wait_until(lambda: not tel.in_air(), 5, "in_air false after the landing")
    finally:
        m.destroy()
        if listener is not None:
            listener.close()
        truth.close()
    # every item reached, in order (9 MAVLink items: NAV_DELAYs after the held waypoints, a waypoint
    # before the landing)
    assert reached == list(range(9)), reached
    currents = [c for c, _ in progress]
    assert currents == sorted(currents) and currents[-1] == len(items) == progress[-1][1], progress
    # the truth: each waypoint within its radius, reached while the companion flew; held ones held
    first, last = truth.companion_stretch()
    figures = []
    for n, e, h, r, _hold in WAYPOINTS:
        d, t = truth.closest((n, e, GROUND_Z - h))
        figures.append(f"({n:+.1f}, {e:+.1f}, {h:.1f} m): {d:.3f} m of {r} m at t={t:.2f} s")
        assert d <= r, figures[-1]
        assert first < t < last, f"waypoint reached at {t:.2f} s outside the companion's {first:.2f}-{last:.2f} s"
    s = np.array(truth.samples)
    for n, e, h, r, hold in WAYPOINTS:  # a held waypoint: inside its radius for at least the hold
        if hold:
            inside = s[np.linalg.norm(s[:, 1:4] - (n, e, GROUND_Z - h), axis=1) <= r + 0.1, 0]
            assert inside.max() - inside.min() >= hold, (n, e, inside.min(), inside.max())
    end = s[-1]
    assert math.hypot(end[1] - LAND_AT[0], end[2] - LAND_AT[1]) < 0.15 and end[3] > GROUND_Z - 0.05
    print(
        f"MAVSDK mission: upload {upload_s:.2f} s, flown in {flight_s:.1f} s wall / {s[-1, 0] - s[0, 0]:.1f} s "
        f"of vehicle time; companion flew {first:.2f}-{last:.2f} s; landed {math.hypot(end[1], end[2]):.3f} m "
        f"from its point; closest approaches: " + "; ".join(figures)
    )


def _wpl(rows) -> str:
    """A QGC WPL 110 file (what MAVProxy's ``wp load`` reads): seq, current, frame, command,
    param1..4, lat, lon, alt, autocontinue."""
    lines = ["QGC WPL 110"]
    for i, (frame, cmd, p1, p2, lat, lon, alt) in enumerate(rows):
        lines.append(
            "\t".join(str(v) for v in (i, int(i == 0), frame, cmd, p1, p2, 0, 0, f"{lat:.7f}", f"{lon:.7f}", alt, 1))
        )
    return "\n".join(lines) + "\n"


def test_mavproxy_wp_load_then_auto_mission_by_number_flies_it(stack, tmp_path):
    """MAVProxy: ``wp load FILE`` uploads (global, relative-altitude items), ``wp list`` reads it
    back, ``long DO_SET_MODE 1 4 4`` flies it (its ``mode AUTO``/``mode MISSION`` are broken for PX4 in
    1.8.75: "Unknown mode AUTO", "required argument is not a float")."""
    _require(_mavproxy_exe() is not None, "MAVProxy")
    truth_port = free_udp_port()
    stack.start_sim("--speed-factor", SPEED_FACTOR, extra_api=[truth_port])
    stack.start_companion()
    truth = FlightTruth(truth_port)
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    wp = ned_to_latlon(1.0, 0.5)
    back = ned_to_latlon(0.0, 0.0)
    path = tmp_path / "square.txt"
    path.write_text(
        _wpl(
            [
                (rel, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0.0, 0.0, 1.2),
                (rel, M.MAV_CMD_NAV_WAYPOINT, 0, 0.2, *wp, 1.2),
                (rel, M.MAV_CMD_NAV_WAYPOINT, 1.0, 0.2, *back, 1.5),
                (rel, M.MAV_CMD_NAV_LAND, 0, 0, 0.0, 0.0, 0.0),
            ]
        )
    )
    mp = MavProxy(stack.gcs, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1", 30)
        mp.expect("online system 1", 10)
        mp.send("module load wp")
        mp.send(f"wp load {path}")
        mp.expect("Loaded 4 waypoints", 20)
        mp.expect("mission: 4 items", 10)  # the vehicle's STATUSTEXT: stored
        mp.send("wp list")
        mp.expect("Saved 4 waypoints to", 20)

        def armed() -> bool:  # the simulator may connect after MAVProxy (a busy host starts JSBSim slowly)
            mp.send("arm throttle")
            try:
                return bool(mp.expect("COMPONENT_ARM_DISARM: ACCEPTED", 2.0))
            except AssertionError:
                return False

        wait_until(armed, 30, "MAVProxy's arm accepted", poll_s=0.0)
        mp.send("long DO_SET_MODE 1 4 4")  # PX4 AUTO.MISSION by number
        mp.expect("DO_SET_MODE: ACCEPTED")
        for seq in range(4):
            mp.expect(f"mission item {seq} reached", 40)
        mp.expect("disarmed (landed)", 20)
    finally:
        mp.close()
        truth.close()
    listed = (tmp_path / "way.txt").read_text().split("\n")[1:5]  # MAVProxy's download of it
    assert [int(line.split("\t")[3]) for line in listed] == [22, 16, 16, 21], listed
    d, _ = truth.closest((1.0, 0.5, GROUND_Z - 1.2))
    assert d <= 0.2, f"waypoint 1: closest {d:.3f} m"
    truth.companion_stretch()
    print(f"MAVProxy mission: waypoint 1 closest {d:.3f} m (radius 0.2 m)")


def _plan(items, home=None) -> dict:
    """A QGroundControl .plan document; items: (command, frame, params[7])."""
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": 12,
            "vehicleType": 2,
            "cruiseSpeed": 15,
            "hoverSpeed": 5,
            "plannedHomePosition": home or [*ned_to_latlon(0, 0), 488.0],
            "items": [
                {"type": "SimpleItem", "command": c, "frame": f, "params": p, "doJumpId": i + 1, "autoContinue": True}
                for i, (c, f, p) in enumerate(items)
            ],
        },
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def test_uav_gcs_mission_flies_a_plan_and_bad_plans_are_one_line_errors(stack, tmp_path):
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    wp = ned_to_latlon(0.8, -0.6)
    items = [
        (M.MAV_CMD_NAV_TAKEOFF, rel, [0, 0, 0, None, 0, 0, 1.3]),
        (M.MAV_CMD_NAV_WAYPOINT, rel, [1.0, 0.2, 0, None, *wp, 1.3]),
        (M.MAV_CMD_NAV_LAND, rel, [0, 0, 0, None, *wp, 0]),
    ]
    # bad files: one line on stderr, exit 2, before any vehicle is needed
    bad = {
        "not_json.plan": "{ mission: ",
        "empty.plan": json.dumps({"mission": {"items": []}}),
        "survey.plan": json.dumps(
            _plan([])  # a QGC survey: a ComplexItem
            | {"mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}
        ),
        "short.plan": json.dumps(_plan([(16, rel, [0, 0, 0])])),
    }
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
    for name, why in (
        ("not_json.plan", "is not JSON"),
        ("empty.plan", "no mission items"),
        ("survey.plan", "survey (ComplexItem) is not supported"),
        ("short.plan", "7 values"),
        ("missing.plan", "cannot read"),
    ):
        r = stack.gcs_cli("mission", str(tmp_path / name), timeout=30)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and why in lines[0], (name, r.returncode, r.stderr)
    truth_port = free_udp_port()
    stack.start_sim("--speed-factor", SPEED_FACTOR, extra_api=[truth_port])
    stack.start_companion()
    truth = FlightTruth(truth_port)
    try:
        # refused by the vehicle at upload (the geofence): exit 1 with the item and the limit
        high = tmp_path / "high.plan"
        high.write_text(json.dumps(_plan([items[0], (16, rel, [0, 0, 0, None, *wp, 12.0]), items[2]])))
        r = stack.gcs_cli("mission", str(high), timeout=60)
        assert r.returncode == 1 and "mission item 1 outside geofence: 12.0 m > GF_MAX_ALT 10 m" in r.stderr, r.stderr
        good = tmp_path / "good.plan"
        good.write_text(json.dumps(_plan(items)))
        t0 = time.monotonic()
        r = stack.gcs_cli("mission", str(good), timeout=90)
        wall = time.monotonic() - t0
        assert r.returncode == 0, r.stderr + r.stdout
        out = r.stdout.splitlines()
        assert out[0] == "uploaded 3 items", out
        assert [ln.split(" reached")[0] for ln in out if " reached (" in ln] == ["item 0", "item 1", "item 2"], out
        assert out[-1].startswith("mission complete: landed at"), out
        down = tmp_path / "down.plan"
        r = stack.gcs_cli("mission", "--download", str(down), timeout=30)
        assert r.returncode == 0 and "downloaded 3 items" in r.stdout, r.stderr
    finally:
        truth.close()
    from gcs.plan import read_plan

    back = read_plan(down).items
    assert [it.command for it in back] == [22, 16, 21]
    assert (back[1].x, back[1].y, back[1].z) == pytest.approx((wp[0], wp[1], 1.3), abs=1e-6)
    d, _ = truth.closest((0.8, -0.6, GROUND_Z - 1.3))
    end = truth.samples[-1]
    assert d <= 0.2 and math.hypot(end[1] - 0.8, end[2] + 0.6) < 0.15, (d, end)
    truth.companion_stretch()
    print(
        f"uav gcs mission: {wall:.1f} s wall; waypoint closest {d:.3f} m (radius 0.2 m); landed "
        f"{math.hypot(end[1] - 0.8, end[2] + 0.6):.3f} m from the land point"
    )


def test_uploads_and_downloads_through_a_lossy_link_lose_nothing(stack):
    """20 % of the ground station's datagrams dropped each way (seeded): each upload still
    completes (the vehicle asks again for what it is missing, the client sends its count or last
    item again when nothing comes: a lost ACK is answered again) and the download is what was sent."""
    from gcs.client import VehicleClient
    from gcs.plan import PlanItem
    from tests.sitl import LossyRelay

    listen = free_udp_port()
    relay = LossyRelay(listen, 0.2, seed=3)
    c = None
    try:
        stack.start_sim("--controller", "pid", "--gcs-port", str(relay.port))
        c = VehicleClient(listen, timeout_s=30)
        rel, nan = M.MAV_FRAME_GLOBAL_RELATIVE_ALT, math.nan
        t0 = time.monotonic()
        for k in range(3):
            pts = [ned_to_latlon(0.5 * i, 0.1 * k) for i in range(4)]
            items = [PlanItem(M.MAV_CMD_NAV_TAKEOFF, rel, (nan,) * 4, 0.0, 0.0, 1.5)]
            items += [
                PlanItem(M.MAV_CMD_NAV_WAYPOINT, rel, (0.0, 0.2, 0.0, nan), lat, lon, 1.5 + 0.1 * k) for lat, lon in pts
            ]
            items.append(PlanItem(M.MAV_CMD_NAV_LAND, rel, (nan,) * 4, 0.0, 0.0, 0.0))
            c.upload_mission(items, timeout_s=30)
            got = c.download_mission(timeout_s=5)
            assert [(i.command, i.frame, i.wire_xy(), round(i.z, 4)) for i in got] == [
                (i.command, i.frame, i.wire_xy(), round(i.z, 4)) for i in items
            ], k
        wall = time.monotonic() - t0
    finally:
        if c is not None:
            c.close()
        relay.close()
    assert relay.dropped > 0
    print(
        f"lossy link: 3 uploads + downloads of 6 items in {wall:.1f} s, {relay.dropped} of "
        f"{relay.dropped + relay.passed} datagrams dropped"
    )
