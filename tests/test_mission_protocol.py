"""The mission protocol's state machine (firmware_bridge/mission.py) on a fake link and a fake
clock: upload, download, clear, a lost item asked for again, a stalled upload cancelled, the
geofence and an unsupported command refused at upload, fence/rally answered empty; and the flight
through a mission's items (who flies each phase) on a scripted vehicle state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_bridge.commands import Commander, baseline_lands, baseline_takes_off, companion_flies
from firmware_bridge.controller import CascadedController, LandingController
from firmware_bridge.mission import REQUEST_RETRY_S, REQUEST_TRIES, Mission
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints
from firmware_bridge.status import Outbox, VehicleState, VehicleStatus
from mavlink_links import HOME_ALT_M, ned_to_latlon
from mavlink_links import mavlink as M

GCS = (255, 190)


class FakeLink:
    """A ground station's end of one link: what it sends is decoded (so the vehicle sees its
    identity), handed to the mission, and the mission's answers for it are collected."""

    def __init__(self, mission: Mission, clock: list[float]):
        self.mission = mission
        self.clock = clock
        self.mav = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self.inbox: list = []
        self.texts: list[str] = []
        self.broadcasts: list = []

    def send(self, msg) -> None:
        decoded = self.mav.decode(bytearray(msg.pack(self.mav)))
        out = Outbox()
        assert self.mission.handle(decoded, out, self, self.clock[0])
        self.take(out)

    def take(self, out: Outbox) -> None:
        for entry in out.entries:
            if entry[0] == "reply":
                self.inbox.append(entry[1])
            elif entry[0] == "to":
                assert entry[1] is self
                self.inbox.append(entry[2])
            elif entry[0] == "text":
                self.texts.append(entry[1])
            elif entry[0] == "broadcast":
                self.broadcasts.append(entry[1])
        out.entries.clear()

    def tick(self, dt: float) -> None:
        self.clock[0] += dt
        out = Outbox()
        self.mission.tick(self.clock[0], out)
        self.take(out)

    def pop(self):
        return self.inbox.pop(0)


def make(params: dict | None = None):
    p = Params(params)
    state, status = VehicleState(), VehicleStatus()
    state.time_usec = 0
    sp = Setpoints(p, state, status)
    pid = CascadedController()
    lander = LandingController(controller=CascadedController())
    mission = Mission(p, state, status, sp, pid, lander)
    commander = Commander(p, state, status, sp, pid, lander, mission)
    return mission, commander, state, status, sp


def item(
    seq: int,
    command: int,
    x: int,
    y: int,
    z: float,
    frame: int = M.MAV_FRAME_LOCAL_NED,
    params=(0.0, 0.0, 0.0, math.nan),
    legacy: bool = False,
):
    if legacy:
        scale = 1e7 if frame != M.MAV_FRAME_LOCAL_NED else 1e4
        return M.MAVLink_mission_item_message(
            1, 1, seq, frame, command, int(seq == 0), 1, *params, x / scale, y / scale, z, 0
        )
    return M.MAVLink_mission_item_int_message(1, 1, seq, frame, command, int(seq == 0), 1, *params, x, y, z, 0)


def local(seq: int, command: int, n: float, e: float, d: float, **kw):
    """An item in MAV_FRAME_LOCAL_NED (x, y in m × 1e4, as MISSION_ITEM_INT carries them)."""
    return item(seq, command, round(n * 1e4), round(e * 1e4), d, **kw)


SQUARE = [  # takeoff to 1.5 m, three waypoints (one held 2 s, one with its own radius), land
    (M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, -1.5, (0, 0, 0, math.nan)),
    (M.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, -1.5, (2.0, 0, 0, math.nan)),
    (M.MAV_CMD_NAV_WAYPOINT, 1.0, 1.0, -1.5, (0, 0.3, 0, math.nan)),
    (M.MAV_CMD_NAV_WAYPOINT, 0.0, 1.0, -1.5, (0, 0, 0, 90.0)),
    (M.MAV_CMD_NAV_LAND, 0.0, 1.0, 0.0, (0, 0, 0, math.nan)),
]


def upload(link: FakeLink, items: list, lose: set[int] = frozenset()) -> int:
    """The ground station's side of an upload: answer each request (dropping the items in
    ``lose`` once each); returns the MISSION_ACK's result."""
    lost = set()
    link.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    for _ in range(10 * len(items) + 20):
        if not link.inbox:
            link.tick(REQUEST_RETRY_S + 0.01)
            continue
        m = link.pop()
        if m.get_type() == "MISSION_ACK":
            return m.type
        assert m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")
        assert (m.target_system, m.target_component) == GCS
        if m.seq in lose and m.seq not in lost:
            lost.add(m.seq)
            continue
        link.send(items[m.seq])
    raise AssertionError("upload never ended")


def test_upload_download_and_clear_round_trip():
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    assert [s.kind for s in mission.steps] == ["takeoff", "waypoint", "waypoint", "waypoint", "land"]
    assert mission.steps[1].hold_s == 2.0 and mission.steps[1].radius_m is None  # 0 -> NAV_ACC_RAD
    assert mission.steps[2].radius_m == pytest.approx(0.3)
    assert mission.steps[3].yaw_rad == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(mission.steps[2].position, [1.0, 1.0, -1.5])
    # the stored mission comes back as it was sent: INT items, and the legacy pair
    link.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert link.pop().count == 5
    for i, sent in enumerate(items):
        link.send(M.MAVLink_mission_request_int_message(1, 1, i, 0))
        got = link.pop()
        assert got.get_type() == "MISSION_ITEM_INT"
        assert (got.seq, got.command, got.x, got.y, got.z) == (i, sent.command, sent.x, sent.y, sent.z)
    link.send(M.MAVLink_mission_request_message(1, 1, 2, 0))
    legacy = link.pop()
    assert legacy.get_type() == "MISSION_ITEM" and (legacy.x, legacy.y) == pytest.approx((1.0, 1.0))
    link.send(M.MAVLink_mission_request_int_message(1, 1, 9, 0))
    assert link.pop().type == M.MAV_MISSION_INVALID_SEQUENCE
    # MISSION_SET_CURRENT is answered with MISSION_CURRENT
    link.send(M.MAVLink_mission_set_current_message(1, 1, 3))
    cur = [b for b in link.broadcasts if b.get_type() == "MISSION_CURRENT"][-1]
    assert (cur.seq, cur.total, cur.mission_state) == (3, 5, M.MISSION_STATE_NOT_STARTED)
    # clear: nothing left
    link.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert link.pop().type == M.MAV_MISSION_ACCEPTED
    link.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert link.pop().count == 0 and mission.steps == []


def test_global_frames_and_legacy_items():
    """GLOBAL_RELATIVE_ALT_INT (degE7, above home), GLOBAL (AMSL) and the legacy MISSION_ITEM
    (degrees): each lands on the NED point it names; a client that answers with MISSION_ITEM is
    asked with MISSION_REQUEST from then on (as MAVProxy may)."""
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    lat, lon = ned_to_latlon(2.0, -1.0)
    e7 = (round(lat * 1e7), round(lon * 1e7))
    items = [
        item(0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 1.2, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT),
        item(1, M.MAV_CMD_NAV_WAYPOINT, *e7, 1.5, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT),
        item(2, M.MAV_CMD_NAV_WAYPOINT, *e7, HOME_ALT_M + 2.0, frame=M.MAV_FRAME_GLOBAL, legacy=True),
        item(3, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, frame=M.MAV_FRAME_MISSION),
    ]
    link.send(M.MAVLink_mission_count_message(1, 1, 4, 0))
    kinds = []
    while link.inbox:
        m = link.pop()
        if m.get_type() == "MISSION_ACK":
            assert m.type == M.MAV_MISSION_ACCEPTED
            break
        kinds.append(m.get_type())
        link.send(items[m.seq])
    assert kinds == ["MISSION_REQUEST_INT"] * 3 + ["MISSION_REQUEST"]
    home = mission.status.home
    np.testing.assert_allclose(mission.steps[0].position[2], home[2] - 1.2)
    assert math.isnan(mission.steps[0].position[0])  # lat/lon 0: climb where the vehicle is
    np.testing.assert_allclose(mission.steps[1].position, [2.0, -1.0, home[2] - 1.5], atol=0.01)
    # MISSION_ITEM's float32 degrees resolve ~0.4 m here (why MISSION_ITEM_INT exists)
    np.testing.assert_allclose(mission.steps[2].position, [2.0, -1.0, home[2] - 2.0], atol=0.5)
    assert mission.steps[3].kind == "rtl"


def test_a_lost_item_is_asked_for_again_and_a_repeat_is_ignored():
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items, lose={0, 2, 4}) == M.MAV_MISSION_ACCEPTED
    assert len(mission.steps) == 5
    # the ground station repeats the last item (our ACK was lost): ACKed again, nothing changes
    link.send(items[4])
    assert link.pop().type == M.MAV_MISSION_ACCEPTED
    assert len(mission.steps) == 5


def test_a_stalled_upload_is_cancelled_and_the_old_mission_kept():
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    link.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    link.send(items[0])
    requests = 0
    for _ in range(20):
        while link.inbox:
            m = link.pop()
            if m.get_type() == "MISSION_ACK":
                assert m.type == M.MAV_MISSION_OPERATION_CANCELLED
                assert requests == REQUEST_TRIES
                assert any("timed out at item 1 of 3" in t for t in link.texts)
                assert len(mission.steps) == 5  # the stored mission is the old one
                return
            if m.get_type() == "MISSION_REQUEST_INT" and m.seq == 1:
                requests += 1
        link.tick(REQUEST_RETRY_S + 0.01)
    raise AssertionError("the stalled upload was never cancelled")


def test_geofence_refused_at_upload_with_the_limit_named():
    mission, *_ = make({"GF_MAX_ALT": 10.0, "GF_RADIUS": 10.0})
    link = FakeLink(mission, [0.0])
    good = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, good) == M.MAV_MISSION_ACCEPTED
    too_high = [*good[:3], local(3, M.MAV_CMD_NAV_WAYPOINT, 0.0, 1.0, -12.0), good[4]]
    assert upload(link, too_high) == M.MAV_MISSION_INVALID
    assert any("mission item 3 outside geofence: 12.0 m > GF_MAX_ALT 10 m" in t for t in link.texts), link.texts
    too_far = [*good[:2], local(2, M.MAV_CMD_NAV_WAYPOINT, 11.0, 0.0, -1.5), *good[3:]]
    assert upload(link, too_far) == M.MAV_MISSION_INVALID
    assert any("mission item 2 outside geofence: 11.0 m > GF_RADIUS 10 m" in t for t in link.texts), link.texts
    too_low = [*good[:1], local(1, M.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, -0.1), *good[2:]]
    assert upload(link, too_low) == M.MAV_MISSION_INVALID
    assert any("mission item 1 outside geofence: 0.06 m below GF_FLOOR 0.3 m" in t for t in link.texts), link.texts
    assert len(mission.steps) == 5 and mission.steps[3].position[2] == -1.5  # the good mission stays


def test_unsupported_command_and_frame_refused_with_the_name():
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    items = [local(0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, -1.5), local(1, M.MAV_CMD_DO_SET_SERVO, 0, 0, 0)]
    assert upload(link, items) == M.MAV_MISSION_UNSUPPORTED
    assert any("mission item 1: DO_SET_SERVO unsupported" in t for t in link.texts), link.texts
    body = [local(0, M.MAV_CMD_NAV_WAYPOINT, 1, 0, -1.5, frame=M.MAV_FRAME_BODY_NED)]
    assert upload(link, body) == M.MAV_MISSION_UNSUPPORTED_FRAME
    assert mission.steps == []


def test_fence_and_rally_lists_are_empty_not_a_hang():
    mission, *_ = make()
    link = FakeLink(mission, [0.0])
    for mtype in (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
        link.send(M.MAVLink_mission_request_list_message(1, 1, mtype))
        got = link.pop()
        assert (got.get_type(), got.count, got.mission_type) == ("MISSION_COUNT", 0, mtype)
        link.send(M.MAVLink_mission_count_message(1, 1, 0, mtype))
        assert link.pop().type == M.MAV_MISSION_ACCEPTED
        link.send(M.MAVLink_mission_count_message(1, 1, 3, mtype))
        assert link.pop().type == M.MAV_MISSION_UNSUPPORTED


def test_the_flight_through_the_items_and_who_flies_each():
    """A scripted vehicle goes where the target in force is: the baseline climbs, the companion
    flies the legs and holds (each waypoint reached within its radius, then held), the baseline
    lands; MISSION_ITEM_REACHED for every item in order."""
    mission, commander, state, status, sp = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    state.position = status.home.copy()
    state.wall = 0.0
    status.sim_ever = True
    out = Outbox()
    assert not commander.set_mode("AUTO.MISSION", True, True, out)  # disarmed
    status.armed, status.landed = True, True
    assert commander.set_mode("AUTO.MISSION", True, True, out)
    assert status.mission_phase == "takeoff" and baseline_takes_off(status)
    assert not companion_flies(status, commander.params)
    flown_by: dict[int, set] = {}
    t = 0.0
    for _ in range(4000):
        t += 0.05
        state.time_usec = int(t * 1e6)
        sp.advance()
        if baseline_lands(status):  # the lander descends at LND_SPEED, then the loop disarms
            state.position = state.position + np.array([0, 0, 0.025])
            if state.position[2] >= status.home[2]:
                status.landed = True
                commander.disarm("landed", out)
                break
        else:
            state.position = sp.target.copy()
        state.velocity = np.zeros(3)
        flown_by.setdefault(mission.current, set()).add(status.mission_phase)
        commander.step(True, out)
        link.take(out)
    link.take(out)
    reached = [b.seq for b in link.broadcasts if b.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2, 3, 4]
    assert flown_by[0] == {"takeoff"} and flown_by[1] == flown_by[2] == flown_by[3] == {"fly"}
    assert "land" in flown_by[4]
    assert not status.armed and status.mode == "POSCTL"
    assert mission.mission_current_msg().mission_state == M.MISSION_STATE_COMPLETE
    assert sp.yaw == pytest.approx(math.pi / 2)  # item 3's yaw


def test_a_mission_without_a_landing_ends_holding_in_loiter():
    mission, commander, state, status, sp = make()
    link = FakeLink(mission, [0.0])
    items = [
        local(0, M.MAV_CMD_NAV_WAYPOINT, 0.5, 0.0, -1.5),
        local(1, M.MAV_CMD_NAV_DELAY, 0, 0, 0, frame=M.MAV_FRAME_MISSION, params=(1.0, -1, -1, -1)),
    ]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    state.position = np.array([0.0, 0.0, -1.5])
    sp.hold_here(state.position)
    status.sim_ever, status.armed, status.landed = True, True, False
    out = Outbox()
    assert commander.set_mode("AUTO.MISSION", True, True, out)
    assert companion_flies(status, commander.params)
    t = 0.0
    for _ in range(400):
        t += 0.05
        state.time_usec = int(t * 1e6)
        sp.advance()
        state.position = sp.target.copy()
        commander.step(True, out)
        if status.mode != "AUTO.MISSION":
            break
    link.take(out)
    assert status.mode == "AUTO.LOITER" and status.mission_phase == ""
    assert [b.seq for b in link.broadcasts if b.get_type() == "MISSION_ITEM_REACHED"] == [0, 1]
    end = sp.queued[-1][1] if sp.queued else sp.setpoint  # the leg's target goes on to its end
    np.testing.assert_allclose(end, [0.5, 0.0, -1.5])
    assert t > 1.0  # the leg until within NAV_ACC_RAD, then the 1 s delay
    # a landed start needs a takeoff first
    status.landed = True
    mission.current = 0
    assert not commander.set_mode("AUTO.MISSION", True, True, out)
    link.take(out)
    assert any("no takeoff" in t for t in link.texts)


def test_a_fence_tightened_after_the_upload_refuses_the_start():
    mission, commander, state, status, sp = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    status.sim_ever, status.armed, status.landed = True, True, True
    commander.params.set("GF_RADIUS", 1.2)  # item 2 (1, 1) is 1.41 m out
    out = Outbox()
    assert not commander.set_mode("AUTO.MISSION", True, True, out)
    link.take(out)
    why = "AUTO.MISSION refused: mission item 2 outside geofence: 1.4 m > GF_RADIUS 1.2 m"
    assert why in link.texts, link.texts
    assert status.mode == "POSCTL"


def test_a_leg_speeds_up_cruises_and_slows_down_to_its_waypoint():
    """Setpoints.fly_leg: the target in force moves along the straight line at no more than the
    cruise speed, speeds up and slows down in small steps (no jump, no sudden stop), and ends at
    rest on the waypoint at the time it returns."""
    _, _, state, status, sp = make()
    status.armed = True
    state.position = np.array([0.0, 0.0, -1.5])
    sp.hold_here(state.position)
    end = np.array([2.0, 1.0, -2.0])
    duration = sp.fly_leg(end, 0.5, 0.25)
    length = float(np.linalg.norm(end - state.position))
    assert duration == pytest.approx(length / 0.5 + 0.5 / 0.25)  # cruise + one ramp's worth
    path, vel, t = [], [], 0.0
    while t < duration + 1.0:
        t += 0.05
        state.time_usec = int(round(t * 1e6))
        sp.advance()
        path.append(sp.target.copy())
        vel.append(float(np.linalg.norm(sp.target_velocity())))
    path = np.array(path)
    off_line = np.linalg.norm(np.cross(path - state.position, (end - state.position) / length), axis=1)
    assert off_line.max() < 1e-9
    speeds = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.05
    assert speeds.max() <= 0.5 + 1e-9 and np.abs(np.diff(speeds)).max() <= 0.5 / 5 + 1e-6
    assert speeds[0] < 0.1 and vel[-1] == 0.0
    np.testing.assert_allclose(path[-1], end)


def test_set_current_while_flying_jumps_to_that_item():
    mission, commander, state, status, sp = make()
    link = FakeLink(mission, [0.0])
    items = [local(i, c, n, e, d, params=p) for i, (c, n, e, d, p) in enumerate(SQUARE)]
    assert upload(link, items) == M.MAV_MISSION_ACCEPTED
    state.position = np.array([0.0, 0.0, -1.5])
    sp.hold_here(state.position)
    status.sim_ever, status.armed, status.landed = True, True, False
    out = Outbox()
    assert commander.set_mode("AUTO.MISSION", True, True, out)  # in the air: the takeoff item climbs in place
    link.send(M.MAVLink_mission_set_current_message(1, 1, 3))
    assert mission.current == 3 and status.mission_phase == "fly"
    end = sp.queued[-1][1]
    np.testing.assert_allclose(end, [0.0, 1.0, -1.5])  # the leg to item 3, from where the target is
    cur = [b for b in link.broadcasts if b.get_type() == "MISSION_CURRENT"][-1]
    assert (cur.seq, cur.mission_state, cur.mission_mode) == (3, M.MISSION_STATE_ACTIVE, 1)
    link.send(M.MAVLink_mission_set_current_message(1, 1, 7))  # no such item: refused, nothing changes
    assert mission.current == 3 and any("mission item 7: no such item" in t for t in link.texts)
