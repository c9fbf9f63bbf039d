"""The companion-loss failsafe: one rule, right in both timing modes.

The companion is in control and no valid motor command has arrived:

- **real time**: for ``FS_TIMEOUT`` seconds of wall clock.  The vehicle flies on the wall
  clock, so a quarter second without commands is a quarter second of flight without them.
- **lockstep**: for ``FS_TIMEOUT`` seconds of *vehicle* time while the loop runs, or for
  ``FS_LOCKSTEP_T`` seconds of wall clock.  In lockstep the simulator advances only when the
  firmware answers, and the firmware answers the companion's state only with the companion's
  command: while it waits the vehicle is frozen, not falling, so a host that stalls the
  companion for a scheduling slice is no hazard.  A wall-clock rule at ``FS_TIMEOUT`` (0.25 s)
  tripped on a busy 2-core host (issue 27); vehicle time alone would never trip, because a dead
  companion freezes it.  The wall limit is long enough that no stall of a live companion
  reaches it, and short enough that a dead one still lands promptly.

-> the firmware lands (or returns) with its baseline controller.

What restarts the clocks is a valid command (finite, from the companion) or the companion taking
control (it gets a whole timeout to send its first command); a re-published state or a refused
NaN command does not.  Pure logic on injected clocks: unit-tested on fake ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    """The two times the rule reads: wall seconds (monotonic) and vehicle seconds (sim time)."""

    wall_s: float
    vehicle_s: float


@dataclass(frozen=True)
class LossRule:
    """The limits in force: ``FS_TIMEOUT`` and, in lockstep only, ``FS_LOCKSTEP_T``."""

    timeout_s: float
    """``FS_TIMEOUT``: wall seconds in real time, vehicle seconds in lockstep."""
    lockstep_wall_s: float | None = None
    """``FS_LOCKSTEP_T`` in lockstep; None in real time (the wall clock is the vehicle's)."""

    @property
    def lockstep(self) -> bool:
        return self.lockstep_wall_s is not None


NEVER = Clock(-math.inf, -math.inf)


@dataclass
class CompanionWatchdog:
    last_valid: Clock = NEVER
    """When the last valid motor command from the companion arrived."""
    in_control_since: Clock | None = None
    """When the companion took control (None: it is not in control)."""
    valid: int = 0
    refused: int = 0
    """Commands refused as non-finite (NaN/inf): counted, reported, and no sign of life."""
    longest_gap_s: float = 0.0
    """The longest wall-clock wait for a valid command while in control: what a live companion on
    this host needs from the lockstep wall limit (reported as GAP_MAX_MS)."""

    def command(self, now: Clock, controls) -> bool:
        """A motor command arrived; True if it is valid (all finite).  Only a valid one counts."""
        if not all(math.isfinite(c) for c in controls):
            self.refused += 1
            return False
        if self.in_control_since is not None:
            self.longest_gap_s = max(self.longest_gap_s, now.wall_s - self._since().wall_s)
        self.valid += 1
        self.last_valid = now
        return True

    def control(self, now: Clock, in_control: bool) -> None:
        """Tell the watchdog who flies; the companion's clocks start when it takes control."""
        if not in_control:
            self.in_control_since = None
        elif self.in_control_since is None:
            self.in_control_since = now

    def alive(self, now: Clock, rule: LossRule) -> bool:
        """A valid command recently enough to give the companion control: within ``FS_TIMEOUT`` of
        wall clock in real time, ``FS_LOCKSTEP_T`` in lockstep (where the baseline flying does not
        wait for the companion's answers, so they may trail vehicle time without a sign of death)."""
        limit = rule.lockstep_wall_s if rule.lockstep else rule.timeout_s
        return now.wall_s - self.last_valid.wall_s < limit

    def expired(self, now: Clock, rule: LossRule) -> bool:
        """The rule: in control, and no valid command (since taking control) for too long."""
        if self.in_control_since is None:
            return False
        since = self._since()
        if not rule.lockstep:
            return now.wall_s - since.wall_s > rule.timeout_s
        return (now.vehicle_s - since.vehicle_s > rule.timeout_s
                or now.wall_s - since.wall_s > rule.lockstep_wall_s)

    def _since(self) -> Clock:
        """The later of the last valid command and taking control, on each clock."""
        held = self.in_control_since or NEVER
        return Clock(max(self.last_valid.wall_s, held.wall_s), max(self.last_valid.vehicle_s, held.vehicle_s))
