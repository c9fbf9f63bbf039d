"""The mission, as PX4's navigator has it: the MAVLink mission protocol that fills the store, and
AUTO.MISSION, which flies it.

**Protocol** (MAVLink's mission microservice, the vehicle's side):

- upload: MISSION_COUNT → the vehicle asks for each item in turn with MISSION_REQUEST_INT (or
  MISSION_REQUEST once the client has answered with a legacy MISSION_ITEM, as MAVProxy may) →
  MISSION_ITEM_INT / MISSION_ITEM → MISSION_ACK.  Each item is checked as it arrives (command,
  frame, finite values, the geofence); the first bad one ends the upload with its MISSION_ACK
  error and a STATUSTEXT naming the item and the limit.  An item not answered within
  ``REQUEST_RETRY_S`` of wall clock is asked for again, ``REQUEST_TRIES`` times, then the upload
  is cancelled (MISSION_ACK OPERATION_CANCELLED).  The stored mission changes only when an
  upload completes, so a lost packet loses nothing; a repeated last item (our ACK was lost) is
  acknowledged again.
- download: MISSION_REQUEST_LIST → MISSION_COUNT; MISSION_REQUEST_INT → MISSION_ITEM_INT
  (MISSION_REQUEST → MISSION_ITEM, its legacy pair); the items come back as they were sent.
- MISSION_CLEAR_ALL, MISSION_SET_CURRENT (answered with MISSION_CURRENT), MISSION_CURRENT with
  the telemetry (``TEL_RATE_SYS``) and at every change, MISSION_ITEM_REACHED as each item
  completes.  Only MAV_MISSION_TYPE_MISSION is stored: fence and rally lists read as empty, an
  empty upload of them is accepted and a non-empty one refused (MAV_MISSION_UNSUPPORTED), so
  MAVSDK and QGC do not wait on them.  Uploads and clears are refused while a mission flies.

**Items** (MISSION_ITEM_INT's fields: x, y are degE7 in the global frames, metres × 1e4 in
MAV_FRAME_LOCAL_NED; z metres): frames MAV_FRAME_LOCAL_NED (the world NED frame, z down) and
MAV_FRAME_GLOBAL(_INT) (altitude AMSL) / MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT) (above home), lat/lon
around the fixed home of :mod:`mavlink_links.ids`.  Commands: NAV_WAYPOINT (param1 hold s,
param2 acceptance radius m, 0 → ``NAV_ACC_RAD``; param4 yaw deg, NaN → keep), NAV_TAKEOFF
(straight up where the vehicle is, to z), NAV_LAND (at lat/lon, or where it is when they are
0), NAV_RETURN_TO_LAUNCH, NAV_DELAY (param1 s; MAVSDK's loiter time).  Anything else is refused.

**AUTO.MISSION** (PX4 main 4, sub 4): entered by DO_SET_MODE / SET_MODE or MAV_CMD_MISSION_START,
armed (on the ground only with a takeoff as the item in force).  Who flies is the baseline's
rule elsewhere too: the baseline climbs (a takeoff item from the ground) and lands (a land item),
the companion flies everything between — each leg a moving setpoint along the straight line,
speeding up and slowing down at ``MPC_ACC_HOR`` to and from ``MPC_XY_CRUISE``
(:meth:`~firmware_bridge.setpoints.Setpoints.fly_leg`: the companion sees the leg's velocity, as
on a streamed path, where a jump would ramp at TGT_SPEED_MAX with no velocity to follow; a target
that stopped at once had the default policy overshoot by 0.155 m, the ramp by 0.019 m), each hold
and the end.  A waypoint is reached within its acceptance radius (3D), then
held for its hold time, then MISSION_ITEM_REACHED and the next.  A mission that ends without a
land or RTL holds there in AUTO.LOITER (PX4's loiter); an RTL item hands over to AUTO.RTL.

A part (:mod:`firmware_bridge.status`): it owns the store and the flight through it, reads the
vehicle's state, status and parameters, moves the setpoints, configures the baseline's takeoff
and landing, writes ``status.mission_phase``, and answers in the outbox it is handed (``peer``:
the link a transfer began on, an opaque token it only hands back).  The commander decides the
modes and calls :meth:`Mission.begin` / :meth:`Mission.step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge.controller import CascadedController, LandingController
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints, geofence_breach
from firmware_bridge.status import Outbox, VehicleState, VehicleStatus
from mavlink_links import HOME_ALT_M, VEHICLE_SYSID, latlon_to_ned, mavlink

M = mavlink
KINDS = {
    M.MAV_CMD_NAV_WAYPOINT: "waypoint",
    M.MAV_CMD_NAV_TAKEOFF: "takeoff",
    M.MAV_CMD_NAV_LAND: "land",
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: "rtl",
    M.MAV_CMD_NAV_DELAY: "delay",
}
"""The commands a mission may hold, and what each is to the flight."""
GLOBAL_FRAMES = {
    M.MAV_FRAME_GLOBAL: False,
    M.MAV_FRAME_GLOBAL_INT: False,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT: True,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True,
}
"""Global frames -> whether the altitude is above home (else AMSL)."""
POSITION_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED, *GLOBAL_FRAMES})
REQUEST_RETRY_S = 0.5
"""Wall seconds without the item asked for before it is asked for again."""
REQUEST_TRIES = 8
"""Requests per item before an upload is cancelled (4 s of silence)."""
MAX_ITEMS = 256
TAKEOFF_DONE_M, TAKEOFF_DONE_MPS = 0.1, 0.3
"""A takeoff is done within this of its height and below this speed (AUTO.TAKEOFF's rule)."""


def takeoff_done(state: VehicleState, goal_z_ned: float) -> bool:
    """The baseline's takeoff has reached its height and settled (AUTO.TAKEOFF and a mission's)."""
    return abs(state.position[2] - goal_z_ned) < TAKEOFF_DONE_M and np.linalg.norm(state.velocity) < TAKEOFF_DONE_MPS


def command_name(command: int) -> str:
    e = M.enums["MAV_CMD"]
    return e[command].name.replace("MAV_CMD_", "") if command in e else f"command {command}"


@dataclass(frozen=True)
class MissionItem:
    """One item as MISSION_ITEM_INT carries it (x, y: degE7 in global frames, m × 1e4 in local)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @classmethod
    def from_msg(cls, msg) -> MissionItem:
        """From MISSION_ITEM_INT, or from the legacy MISSION_ITEM (floats: degrees, metres)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1e4 if msg.frame == M.MAV_FRAME_LOCAL_NED else 1.0
            x = int(round(x * scale)) if math.isfinite(x) else 0
            y = int(round(y * scale)) if math.isfinite(y) else 0
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            int(x),
            int(y),
            float(msg.z),
        )

    def message(self, target: tuple[int, int], legacy: bool = False):
        """MISSION_ITEM_INT for ``target`` (sysid, compid), or MISSION_ITEM with ``legacy``."""
        p = (self.param1, self.param2, self.param3, self.param4)
        head = (*target, self.seq, self.frame, self.command, self.current, self.autocontinue, *p)
        if not legacy:
            return M.MAVLink_mission_item_int_message(*head, self.x, self.y, self.z, M.MAV_MISSION_TYPE_MISSION)
        scale = 1e7 if self.frame in GLOBAL_FRAMES else 1e4 if self.frame == M.MAV_FRAME_LOCAL_NED else 1.0
        return M.MAVLink_mission_item_message(*head, self.x / scale, self.y / scale, self.z, M.MAV_MISSION_TYPE_MISSION)


@dataclass(frozen=True)
class Step:
    """An item as AUTO.MISSION flies it (checked at upload)."""

    seq: int
    kind: str
    """takeoff | waypoint | delay | land | rtl"""
    position: np.ndarray | None = None
    """NED (m); north/east NaN: where the vehicle is (a takeoff or land without coordinates)."""
    hold_s: float = 0.0
    radius_m: float | None = None
    """The acceptance radius; None: NAV_ACC_RAD."""
    yaw_rad: float | None = None


def _finite(v: float) -> bool:
    return math.isfinite(v)


def item_position(item: MissionItem, home: np.ndarray) -> np.ndarray:
    """The item's position, NED; north/east NaN when a global item's lat/lon are both 0 (unset)."""
    if item.frame == M.MAV_FRAME_LOCAL_NED:
        return np.array([item.x / 1e4, item.y / 1e4, item.z])
    relative = GLOBAL_FRAMES[item.frame]
    height = item.z if relative else item.z - HOME_ALT_M
    if item.x == 0 and item.y == 0:
        return np.array([math.nan, math.nan, home[2] - height])
    north, east = latlon_to_ned(item.x / 1e7, item.y / 1e7)
    return np.array([north, east, home[2] - height])


def plan_step(item: MissionItem, home: np.ndarray, params: Params) -> Step | tuple[int, str]:
    """The item as a flight step, or (MAV_MISSION_RESULT, why) it is refused."""
    seq, kind = item.seq, KINDS.get(item.command)
    if kind is None:
        return M.MAV_MISSION_UNSUPPORTED, f"mission item {seq}: {command_name(item.command)} unsupported"
    if kind == "rtl":
        return Step(seq, kind)
    if kind == "delay":
        if not (_finite(item.param1) and item.param1 >= 0):
            return M.MAV_MISSION_INVALID_PARAM1, f"mission item {seq}: delay {item.param1} s invalid"
        if any(_finite(p) and p != -1 for p in (item.param2, item.param3, item.param4)):
            return M.MAV_MISSION_UNSUPPORTED, f"mission item {seq}: NAV_DELAY to a time of day unsupported"
        return Step(seq, kind, hold_s=float(item.param1))
    if item.frame not in POSITION_FRAMES:
        return M.MAV_MISSION_UNSUPPORTED_FRAME, f"mission item {seq}: frame {item.frame} unsupported"
    pos = item_position(item, home)
    if not _finite(pos[2]) and kind != "land":
        return M.MAV_MISSION_INVALID_PARAM7, f"mission item {seq}: altitude NaN/inf"
    if kind == "waypoint" and not all(map(_finite, pos)):
        return M.MAV_MISSION_INVALID_PARAM5_X, f"mission item {seq}: waypoint needs a position"
    # the geofence: where the item goes (a takeoff climbs where the vehicle is; a landing is on the ground)
    check = pos.copy()
    if not _finite(check[0]):
        check[:2] = home[:2]
    if kind == "land":
        check[2] = home[2]
    breach = geofence_breach(params, home, check, floor=kind != "land")
    if breach is not None:
        return M.MAV_MISSION_INVALID, f"mission item {seq} outside geofence: {breach}"
    if kind == "land":
        return Step(seq, kind, position=np.array([pos[0], pos[1], math.nan]))
    if kind == "takeoff":
        return Step(seq, kind, position=pos)
    hold = float(item.param1) if _finite(item.param1) and item.param1 > 0 else 0.0
    radius = float(item.param2) if _finite(item.param2) and item.param2 > 0 else None
    yaw = math.radians(item.param4) if _finite(item.param4) else None
    return Step(seq, kind, position=pos, hold_s=hold, radius_m=radius, yaw_rad=yaw)


@dataclass
class Upload:
    """An upload under way: who sends it, how many items, what came so far."""

    peer: object
    target: tuple[int, int]
    count: int
    items: list[MissionItem] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    last_request_wall: float = 0.0
    tries: int = 0
    legacy: bool = False
    """The client answered with MISSION_ITEM: ask with MISSION_REQUEST from then on."""

    @property
    def expected(self) -> int:
        return len(self.items)


class Mission:
    def __init__(
        self,
        params: Params,
        state: VehicleState,
        status: VehicleStatus,
        setpoints: Setpoints,
        pid: CascadedController,
        lander: LandingController,
    ):
        self.params = params
        self.state = state
        self.status = status
        self.setpoints = setpoints
        self.pid = pid
        self.lander = lander
        self.items: list[MissionItem] = []
        self.steps: list[Step] = []
        self.current = 0
        """The item in force (== len(items) once the mission is complete)."""
        self.started = False
        """Begun since the last upload / clear (MISSION_CURRENT's NOT_STARTED otherwise)."""
        self.upload: Upload | None = None
        self._last_upload: tuple | None = None  # (peer, count): a repeated last item is ACKed again
        self._goal: np.ndarray | None = None  # where the item in force goes (None: holding)
        self._hold_since: float | None = None  # vehicle time the item's hold began
        self._land_after = False  # the goal is a land item's approach: land once there
        self._pending_mode: str | None = None  # a mode a jump (SET_CURRENT) asked for, taken at the next step

    # ------------------------------------------------------------------ protocol
    def handle(self, msg, out: Outbox, peer, now_wall: float) -> bool:
        """A mission-protocol message; False if it is not the mission's."""
        t = msg.get_type()
        if t not in PROTOCOL_MESSAGES:
            return False
        if t != "MISSION_ACK" and getattr(msg, "target_system", 0) not in (0, VEHICLE_SYSID):
            return True
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        if t == "MISSION_COUNT":
            self._count(msg, out, peer, target, mtype, now_wall)
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(msg, out, peer, target, now_wall)
        elif t == "MISSION_REQUEST_LIST":
            n = len(self.items) if mtype == M.MAV_MISSION_TYPE_MISSION else 0
            out.reply(M.MAVLink_mission_count_message(*target, n, mtype))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mtype != M.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self.items):
                out.reply(M.MAVLink_mission_ack_message(*target, M.MAV_MISSION_INVALID_SEQUENCE, mtype))
            else:
                out.reply(self.items[msg.seq].message(target, legacy=t == "MISSION_REQUEST"))
        elif t == "MISSION_CLEAR_ALL":
            self._clear(out, target, mtype)
        elif t == "MISSION_SET_CURRENT":
            self.set_current(msg.seq, out)
        return True  # MISSION_ACK: a download finished (nothing to do)

    def _count(self, msg, out: Outbox, peer, target, mtype: int, now_wall: float) -> None:
        def ack(result: int) -> None:
            out.reply(M.MAVLink_mission_ack_message(*target, result, mtype))

        if mtype != M.MAV_MISSION_TYPE_MISSION:  # fence / rally: nothing stored, an empty list is fine
            ack(M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED)
            return
        if self.flying():
            ack(M.MAV_MISSION_DENIED)
            out.warn("mission upload refused: flying it")
            return
        if msg.count > MAX_ITEMS:
            ack(M.MAV_MISSION_NO_SPACE)
            out.warn(f"mission upload refused: {msg.count} items > {MAX_ITEMS}")
            return
        self._last_upload = None
        if msg.count == 0:
            self.upload = None
            self._store([], [])
            ack(M.MAV_MISSION_ACCEPTED)
            return
        self.upload = Upload(peer, target, msg.count)
        self._request(out, now_wall, peer)

    def _request(self, out: Outbox, now_wall: float, peer=None) -> None:
        """Ask for the next item (to the link the upload came on)."""
        up = self.upload
        up.last_request_wall = now_wall
        up.tries += 1
        kind = M.MAVLink_mission_request_message if up.legacy else M.MAVLink_mission_request_int_message
        out.to(up.peer if peer is None else peer, kind(*up.target, up.expected, M.MAV_MISSION_TYPE_MISSION))

    def _item(self, msg, out: Outbox, peer, target, now_wall: float) -> None:
        if getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            return
        up = self.upload
        if up is None or up.peer is not peer:
            last = self._last_upload
            if last is not None and last[0] is peer and msg.seq == last[1] - 1:  # our ACK was lost
                out.reply(M.MAVLink_mission_ack_message(*target, M.MAV_MISSION_ACCEPTED, 0))
            return
        if msg.get_type() == "MISSION_ITEM":
            up.legacy = True
        if msg.seq != up.expected:  # a repeat, or ahead of one lost: ask for the one due
            self._request(out, now_wall)
            up.tries = 0
            return
        item = MissionItem.from_msg(msg)
        step = plan_step(item, self.status.home, self.params)
        if isinstance(step, tuple):
            result, why = step
            self.upload = None
            out.reply(M.MAVLink_mission_ack_message(*target, result, 0))
            out.warn(why)
            return
        up.items.append(item)
        up.steps.append(step)
        up.tries = 0
        if up.expected < up.count:
            self._request(out, now_wall)
            return
        self.upload = None
        self._last_upload = (peer, up.count)
        self._store(up.items, up.steps)
        out.reply(M.MAVLink_mission_ack_message(*target, M.MAV_MISSION_ACCEPTED, 0))
        out.text(f"mission: {up.count} items")
        out.broadcast(self.mission_current_msg())

    def tick(self, now_wall: float, out: Outbox) -> None:
        """A stalled upload: ask again, or give up (the stored mission stays as it was)."""
        up = self.upload
        if up is None or now_wall - up.last_request_wall < REQUEST_RETRY_S:
            return
        if up.tries >= REQUEST_TRIES:
            self.upload = None
            out.to(up.peer, M.MAVLink_mission_ack_message(*up.target, M.MAV_MISSION_OPERATION_CANCELLED, 0))
            out.warn(f"mission upload timed out at item {up.expected} of {up.count}")
            return
        self._request(out, now_wall)

    def _store(self, items: list[MissionItem], steps: list[Step]) -> None:
        self.items, self.steps = list(items), list(steps)
        self.current = 0
        self.started = False

    def _clear(self, out: Outbox, target, mtype: int) -> None:
        if mtype in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            if self.flying():
                out.reply(M.MAVLink_mission_ack_message(*target, M.MAV_MISSION_DENIED, mtype))
                out.warn("mission clear refused: flying it")
                return
            self.upload = None
            self._store([], [])
            out.broadcast(self.mission_current_msg())
        out.reply(M.MAVLink_mission_ack_message(*target, M.MAV_MISSION_ACCEPTED, mtype))

    def set_current(self, seq: int, out: Outbox) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: the item to fly next (at once, when flying)."""
        if not 0 <= seq < len(self.items):
            out.warn(f"mission item {seq}: no such item ({len(self.items)} items)")
            return False
        if self.flying():
            self._pending_mode = self._start(seq, out)
        else:
            self.current = seq
            out.broadcast(self.mission_current_msg())
        return True

    def mission_current_msg(self):
        n = len(self.items)
        if not n:
            state = M.MISSION_STATE_NO_MISSION
        elif self.current >= n:
            state = M.MISSION_STATE_COMPLETE
        elif self.flying():
            state = M.MISSION_STATE_ACTIVE
        else:
            state = M.MISSION_STATE_PAUSED if self.started else M.MISSION_STATE_NOT_STARTED
        mode = 1 if self.status.mode == "AUTO.MISSION" else 2
        return M.MAVLink_mission_current_message(min(self.current, 65535), n if n else 65535, state, mode)

    # ------------------------------------------------------------------ flight
    def flying(self) -> bool:
        return self.status.mode == "AUTO.MISSION" and self.status.armed

    def refusal(self, companion_alive: bool) -> str | None:
        """Why AUTO.MISSION cannot begin now (None: it can).  The items are checked again against
        the geofence and home in force now (a parameter may have changed since the upload)."""
        st = self.status
        if not self.steps:
            return "AUTO.MISSION refused: no mission"
        if not st.armed:
            return "AUTO.MISSION refused: disarmed (arm first)"
        if self.params["CTRL_SRC"] == 0 and not companion_alive:
            return "AUTO.MISSION refused: no companion"
        fresh = [plan_step(item, st.home, self.params) for item in self.items]  # the fence and home now
        for step in fresh:
            if isinstance(step, tuple):
                return f"AUTO.MISSION refused: {step[1]}"
        self.steps = fresh
        first = 0 if self.current >= len(self.steps) else self.current
        if st.landed and self.steps[first].kind != "takeoff":
            return f"AUTO.MISSION refused: landed, item {first} no takeoff"
        return None

    def begin(self, out: Outbox) -> str | None:
        """AUTO.MISSION has begun (the commander checked :meth:`refusal`): fly the item in force
        (from the first again when the last one is done).  Returns a mode to switch to, if any."""
        self.started = True
        return self._start(0 if self.current >= len(self.steps) else self.current, out)

    def leave(self, out: Outbox) -> None:
        """Another mode took over: the item in force stays, to resume from."""
        self.status.mission_phase = ""
        self._goal = None
        self._hold_since = None
        self._pending_mode = None
        out.broadcast(self.mission_current_msg())

    def _phase(self, phase: str) -> None:
        self.status.mission_phase = phase

    def _start(self, i: int, out: Outbox) -> str | None:
        """Fly item ``i``; a mode to switch to (an RTL item, the end of the mission) or None."""
        self.current = i
        self._goal, self._hold_since, self._land_after = None, None, False
        out.broadcast(self.mission_current_msg())
        if i >= len(self.steps):
            self._phase("")
            out.text("mission complete: holding")
            return "AUTO.LOITER"
        step, s, sp = self.steps[i], self.state, self.setpoints
        if step.yaw_rad is not None:
            sp.yaw, sp.has_yaw = math.atan2(math.sin(step.yaw_rad), math.cos(step.yaw_rad)), True
        if step.kind == "rtl":
            self._reached(out)
            self.current = len(self.steps)
            self._phase("")
            out.broadcast(self.mission_current_msg())
            return "AUTO.RTL"
        if step.kind == "takeoff":
            goal = np.array([s.position[0], s.position[1], step.position[2]])
            if self.status.landed:  # the baseline climbs, as AUTO.TAKEOFF
                self._phase("takeoff")
                sp.hold_at(goal)
                self.pid.reset()
                return None
            self._fly_to(goal)
        elif step.kind == "waypoint":
            self._fly_to(step.position)
        elif step.kind == "delay":
            self._phase("fly")
            self._hold_since = s.sim_time_s
        elif step.kind == "land":
            north, east = step.position[:2]
            if math.isfinite(north) and math.hypot(north - s.position[0], east - s.position[1]) > self._radius(step):
                self._fly_to(np.array([north, east, sp.target[2]]))  # there first, at the height it flies
                self._land_after = True
            else:
                self._land(step)
        return None

    def _fly_to(self, goal: np.ndarray) -> None:
        self._phase("fly")
        self._goal = np.asarray(goal, dtype=np.float64)
        self.setpoints.fly_leg(self._goal, self.params["MPC_XY_CRUISE"], self.params["MPC_ACC_HOR"])

    def _land(self, step: Step) -> None:
        """The baseline lands, as AUTO.LAND: over the item's point when it has one, else where it is."""
        self._phase("land")
        self._goal = None
        north, east = step.position[:2]
        self.lander.begin(
            self.status.home[2], self.params["LND_SPEED"], (north, east) if math.isfinite(north) else None
        )

    def _radius(self, step: Step) -> float:
        return step.radius_m if step.radius_m is not None else self.params["NAV_ACC_RAD"]

    def _reached(self, out: Outbox) -> None:
        out.broadcast(M.MAVLink_mission_item_reached_message(self.current))
        out.text(f"mission item {self.current} reached")

    def step(self, companion_alive: bool, out: Outbox) -> str | None:
        """A new vehicle step in AUTO.MISSION, armed: is the item in force done?  Returns a mode to
        switch to (AUTO.LOITER at the end, AUTO.RTL, POSCTL when the companion is missing) or None."""
        phase, s = self.status.mission_phase, self.state
        if self._pending_mode is not None:
            mode, self._pending_mode = self._pending_mode, None
            return mode
        if self.current >= len(self.steps):
            return None
        step = self.steps[self.current]
        if phase == "takeoff":
            if not takeoff_done(s, self.setpoints.setpoint[2]):
                return None
            out.text("takeoff complete")
            self.setpoints.hold_at(self.setpoints.target.copy())
            if self.params["CTRL_SRC"] == 0 and not companion_alive:
                out.warn("mission paused: no companion")
                return "POSCTL"
            self._phase("fly")
            self._reached(out)
            return self._start(self.current + 1, out)
        if phase != "fly":
            return None
        if self._goal is not None:
            if np.linalg.norm(s.position - self._goal) > self._radius(step):
                return None
            self._goal = None
            if self._land_after:
                self._land(step)
                return None
            self._hold_since = s.sim_time_s
        if self._hold_since is not None and s.sim_time_s - self._hold_since >= step.hold_s - 1e-9:
            self._reached(out)
            return self._start(self.current + 1, out)
        return None

    def disarmed(self, out: Outbox) -> None:
        """The vehicle disarmed in AUTO.MISSION: a land item is done when it has landed (the items
        after it are not flown: the mission is complete)."""
        if self.status.mission_phase == "land" and self.status.landed and self.current < len(self.steps):
            self._reached(out)
            self.current = len(self.steps)
        self._phase("")
        self._goal = None
        out.broadcast(self.mission_current_msg())


PROTOCOL_MESSAGES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "MISSION_ACK",
    }
)
