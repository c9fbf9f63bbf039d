"""The companion-loss failsafe: one rule, one clock.

The rule: the companion is in control and no valid motor command has arrived for
``FS_TIMEOUT`` seconds of wall clock -> the firmware lands with its baseline controller.

Wall clock, not sim time: in lockstep, sim time stops while the firmware waits for the
companion, so a dead companion would freeze sim time forever.  What restarts the clock is a
valid command (finite, from the companion) or the companion taking control (it gets a whole
timeout to send its first command); a re-published state, a command for another state or a
refused NaN command does not.  Pure logic on an injected ``now``: unit-tested on a fake clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class CompanionWatchdog:
    last_valid_s: float = -math.inf
    """Wall time of the last valid motor command from the companion."""
    in_control_since_s: float | None = None
    """Wall time the companion took control (None: it is not in control)."""
    valid: int = 0
    refused: int = 0
    """Commands refused as non-finite (NaN/inf): counted, reported, and no sign of life."""

    def command(self, now: float, controls) -> bool:
        """A motor command arrived; True if it is valid (all finite).  Only a valid one counts."""
        if not all(math.isfinite(c) for c in controls):
            self.refused += 1
            return False
        self.valid += 1
        self.last_valid_s = now
        return True

    def control(self, now: float, in_control: bool) -> None:
        """Tell the watchdog who flies; the companion's clock starts when it takes control."""
        if not in_control:
            self.in_control_since_s = None
        elif self.in_control_since_s is None:
            self.in_control_since_s = now

    def alive(self, now: float, timeout_s: float) -> bool:
        """A valid command within the timeout (may the companion be given control?)."""
        return now - self.last_valid_s < timeout_s

    def expired(self, now: float, timeout_s: float) -> bool:
        """The rule: in control, and no valid command for ``timeout_s`` (since taking control)."""
        if self.in_control_since_s is None:
            return False
        return now - max(self.last_valid_s, self.in_control_since_s) > timeout_s
