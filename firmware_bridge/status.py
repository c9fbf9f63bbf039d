"""What the firmware's parts share: the data they read, and the outbox they answer in.

As PX4's modules meet over uORB topics, the parts (:mod:`~firmware_bridge.commands`,
:mod:`~firmware_bridge.setpoints`, :mod:`~firmware_bridge.telemetry`,
:mod:`~firmware_bridge.failsafe`) never call each other's owner: each reads the topics it is
given — the vehicle's state (written by the loop from the simulator), the vehicle's status
(written by the commander) — and says what it wants sent in an :class:`Outbox`, which the loop
(:mod:`~firmware_bridge.vehicle`) routes to the links.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flightsim.constants import GROUND_REST_Z_NED
from mavlink_links import mavlink


@dataclass
class VehicleState:
    """The latest state from the simulator (ODOMETRY), NED/FRD."""

    time_usec: int = -1
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    euler: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rates: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wall: float = -1e9
    """Wall time it arrived (monotonic)."""

    @property
    def sim_time_s(self) -> float:
        return max(self.time_usec, 0) / 1e6

    def time_boot_ms(self) -> int:
        return int(self.sim_time_s * 1000)


@dataclass
class VehicleStatus:
    """Arming, mode and flight phase (written by the commander), and the simulator link's health
    (written by the loop)."""

    armed: bool = False
    mode: str = "POSCTL"
    landed: bool = True
    failsafe: bool = False
    """The companion-loss failsafe is flying the vehicle (until a ground station takes over)."""
    home: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, GROUND_REST_Z_NED]))
    mission_phase: str = ""
    """In AUTO.MISSION, who flies the item in force (written by the mission,
    :mod:`firmware_bridge.mission`): "takeoff" and "land" the baseline, "fly" the companion; ""
    outside a mission."""
    sim_ever: bool = False
    sim_lost: bool = False
    pwm: np.ndarray = field(default_factory=lambda: np.zeros(4))
    """The motor command of the last answered step (PWM %)."""

    def height(self, state: VehicleState) -> float:
        return float(self.home[2] - state.position[2])


@dataclass
class Outbox:
    """What a part wants done, in order; the loop carries it out (:meth:`Firmware.route`).

    Entries: ``("reply", msg)`` to the link the request came on, ``("text", text, severity)``
    a STATUSTEXT to every client, ``("broadcast", msg)`` to every client, ``("status",)`` the
    status changed (a heartbeat now, and a state the companion no longer flies is answered),
    ``("param", name)`` a parameter changed (the parts that read it are told), ``("to", peer, msg)``
    to one client (``peer``: the link a transfer began on, an opaque token to the part).
    """

    entries: list[tuple] = field(default_factory=list)

    def reply(self, msg) -> None:
        self.entries.append(("reply", msg))

    def to(self, peer, msg) -> None:
        self.entries.append(("to", peer, msg))

    def text(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.entries.append(("text", text, severity))

    def warn(self, text: str) -> None:
        self.text(text, mavlink.MAV_SEVERITY_WARNING)

    def broadcast(self, msg) -> None:
        self.entries.append(("broadcast", msg))

    def status_changed(self) -> None:
        self.entries.append(("status",))

    def param_changed(self, name: str) -> None:
        self.entries.append(("param", name))
