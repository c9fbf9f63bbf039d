"""A path streamed by the ground station (SITL, lockstep, real processes) is flown as the
training environment flies it: each setpoint is a position and velocity stamped in vehicle
time, sent ahead, and the vehicle's target moves on at every control step without a jump when
the next one arrives (issue #26 item 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.client import VehicleClient
from tests.sitl import Stack


@pytest.fixture
def stack(tmp_path):
    s = Stack(tmp=tmp_path)
    yield s
    s.stop()


def _amplitude(distances: list[float | None], period_s: float, dt: float = 0.05) -> float:
    """The amplitude (m) of the distance's component at the stream's frequency."""
    d = np.array([np.nan if v is None else v for v in distances])
    t = np.arange(len(d)) * dt
    ok = np.isfinite(d)
    x = d[ok] - d[ok].mean()
    return float(2 * abs(np.sum(x * np.exp(-2j * math.pi * t[ok] / period_s))) / len(x))


def test_a_streamed_square_is_flown_as_the_environment_flies_it(stack):
    from flightsim.paper import trajectory
    from policy.actor import load_actor
    from training.evaluate import PolicyAgent, trajectories

    env, _ = trajectories(PolicyAgent(load_actor("default")), paths=("square",), speeds=(0.2,))
    expected = env[0]["mean_distance_m"]  # 0.011 m
    square = trajectory("square", 0.2)
    stack.start_sim("--speed-factor", "20")
    stack.start_companion("default")
    c = VehicleClient(stack.gcs, timeout_s=30)
    c.arm()
    c.takeoff(1.7)
    for period_s in (None, 0.5):  # a setpoint every control step; every half second (and the corners)
        res = c.track(square.positions_ned, square.velocities_ned, period_s=period_s)
        assert res["samples"] >= 0.95 * res["steps"], res["samples"]
        # the old stream (late setpoints, the target extrapolated past each corner then pulled
        # back): 0.019 m against the environment's 0.011 m
        assert res["mean_distance_m"] <= expected + 0.005, (period_s, res["mean_distance_m"], expected)
        # no saw-tooth at the stream's period: before, 0.026 m at the demo's 2 Hz
        assert _amplitude(res["distances_m"], period_s or 0.5) < 0.002, period_s
        if period_s:
            assert res["setpoints"] < 0.2 * res["steps"]  # it streamed at its period, not every step
    assert stack.alive("companion") and c.armed() and c.mode() == "AUTO.LOITER"
    assert not any("failsafe" in t for t in c.snap.statustexts)
    c.close()
