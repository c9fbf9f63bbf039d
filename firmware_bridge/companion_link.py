"""The companion's side of the API link: whose motor commands count, how late they come, and the
inputs of the companion-loss rule (:mod:`firmware_bridge.failsafe`).

A part (:mod:`firmware_bridge.status`): it reads the vehicle's state (vehicle time) and the
parameters; the loop hands it each SET_ACTUATOR_CONTROL_TARGET from the companion's identity
and decides, with what it answers, whether a pending state is flown.
"""

from __future__ import annotations

import math
import time

from firmware_bridge.failsafe import Clock, CompanionWatchdog, LossRule
from firmware_bridge.params import Params
from firmware_bridge.status import VehicleState
from mavlink_links import mavlink
from mavlink_links.stats import Window

PEER_SILENT_S = 1.0
"""A companion address silent this long may be replaced (the companion restarted)."""
SENT_STATES_KEPT = 64
"""States whose send time is kept to measure the command's latency (older answers are not timed)."""


class CompanionLink:
    def __init__(self, params: Params, state: VehicleState, lockstep: bool):
        self.params = params
        self.state = state
        self.lockstep = lockstep
        self.watchdog = CompanionWatchdog()
        self.addr: dict[str, tuple] = {}
        """API link name -> the companion's address (the first one flies)."""
        self._sent_wall: dict[int, float] = {}
        self.latency_s = Window()
        """State out -> its motor command in (wall clock), reported as LAT_P50_MS / LAT_P99_MS."""
        self.processing_s = Window()
        """The firmware's own processing per step (the state to the companion, its command to the
        simulator) in CPU time, apart from the host's scheduling: PRC_P50_MS / PRC_P99_MS."""
        self._refused_reported = 0
        self._last_refusal_report = -1e9

    # ------------------------------------------------------------------ the loss rule's inputs
    def clock(self, wall: float | None = None) -> Clock:
        return Clock(time.monotonic() if wall is None else wall, self.state.sim_time_s)

    def rule(self) -> LossRule:
        return LossRule(self.params["FS_TIMEOUT"], self.params["FS_LOCKSTEP_T"] if self.lockstep else None)

    def alive(self) -> bool:
        """May the companion be given control?"""
        return self.watchdog.alive(self.clock(), self.rule())

    def lost(self, now: float, in_control: bool) -> bool:
        """The rule, at wall time ``now``: the companion flies and nothing valid came in time."""
        clock = self.clock(now)
        self.watchdog.control(clock, in_control)
        return self.watchdog.expired(clock, self.rule())

    # ------------------------------------------------------------------ its commands
    def state_sent(self, time_usec: int, wall: float) -> None:
        self._sent_wall[time_usec] = wall
        if len(self._sent_wall) > SENT_STATES_KEPT:
            self._sent_wall.pop(next(iter(self._sent_wall)))

    def command(self, link_name: str, msg, now: float) -> list[float] | None:
        """A command from the companion's identity: its four controls if it counts (finite, from
        the address that flies), else None (a NaN command is counted and reported)."""
        addr = getattr(msg, "src_addr", None)
        known = self.addr.get(link_name)
        if known is not None and addr != known and now - self.watchdog.last_valid.wall_s < PEER_SILENT_S:
            return None  # a second sender claiming the companion's identity: the first one flies
        controls = list(msg.controls[:4])
        if not self.watchdog.command(self.clock(now), controls):
            return None  # NaN/inf: refused, counted, reported; no sign of life for the failsafe
        self.addr[link_name] = addr
        sent = self._sent_wall.pop(msg.time_usec, None)
        if sent is not None:
            self.latency_s.add(now - sent)
        return controls

    # ------------------------------------------------------------------ reports
    def reports(self, time_boot_ms: int) -> list:
        """NAMED_VALUE_FLOATs (names fit char[10]): latency and processing percentiles, and the
        longest wait for a command while in control."""
        out = []
        for prefix, window in (("LAT", self.latency_s), ("PRC", self.processing_s)):
            if len(window):
                for q in (50, 99):
                    out.append(mavlink.MAVLink_named_value_float_message(
                        time_boot_ms, f"{prefix}_P{q}_MS".encode(), window.percentile(q) * 1e3))
        if self.watchdog.longest_gap_s > 0:
            out.append(mavlink.MAVLink_named_value_float_message(time_boot_ms, b"GAP_MAX_MS",
                                                                 self.watchdog.longest_gap_s * 1e3))
        return out

    def refusals(self, now: float) -> str | None:
        """Refused (non-finite) commands since the last report, at most once a second."""
        w = self.watchdog
        new = w.refused - self._refused_reported
        if new <= 0 or now - self._last_refusal_report < 1.0:
            return None
        self._refused_reported = w.refused
        self._last_refusal_report = now
        return f"refused {new} NaN/inf motor cmds ({w.refused} total)"

    def summary(self) -> dict:
        def ms(window: Window, q: float) -> float | None:
            v = window.percentile(q)
            return None if v is None else round(v * 1e3, 3)

        return {"valid_commands": self.watchdog.valid, "refused_commands": self.watchdog.refused,
                "longest_command_gap_ms": round(self.watchdog.longest_gap_s * 1e3, 1),
                "latency_p50_ms": ms(self.latency_s, 50), "latency_p99_ms": ms(self.latency_s, 99)}


def finite_plan(controls) -> list[float] | None:
    """The plan in a command's controls[4:8] (the next step's action), or None if not finite."""
    plan = list(controls[4:8])
    return plan if all(map(math.isfinite, plan)) else None
