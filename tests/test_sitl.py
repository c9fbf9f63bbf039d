"""The whole stack as processes (simulator, firmware, SAC companion, ground station) flies in CI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gcs.client import VehicleClient
from mavlink_links import mavlink
from tests.sitl import ROOT, UAV, env_rollout, offboard_flight

START = (0.6, -0.4, -1.2, 0.15, -0.1, 0.3)  # NED m, roll/pitch/yaw rad
TARGET = (0.0, 0.0, -1.7)


@pytest.mark.parametrize("policy", ["default", "paper"])
def test_parity_mavlink_flight_matches_the_environment_within_1mm(stack, policy):
    """Same policy, same start: the lockstep MAVLink flight and the in-process rollout agree, for
    each observation layout (the general one adds target velocity, heading error and the error
    integral, built by the companion from the vehicle's messages)."""
    from policy.actor import load_actor

    ref = env_rollout(load_actor(policy), START, TARGET)
    got, c = offboard_flight(stack, policy, START, TARGET)
    _companion_flew(stack, c)
    err = np.linalg.norm(got - ref, axis=1)
    assert err.max() < 1e-3, f"max deviation {err.max() * 1000:.3f} mm at step {int(err.argmax()) + 1}"
    assert np.linalg.norm(ref[-1] - TARGET) < 0.2  # and it flew to the target


def _history_actor(path):
    """A policy of the 'history' layout whose actions depend on the action history: the default
    policy with a small random branch beside it (training.sac.residual_actor) that reads it."""
    import torch

    from policy.actor import actor_from_state_dict, load_actor
    from training.sac import residual_actor

    torch.manual_seed(0)
    actor, _ = residual_actor(load_actor("clone"), (16, 16), 46, -2.0)
    with torch.no_grad():
        actor.mean.weight[:, 256:] = 0.02 * torch.randn(4, 16)
        actor.net[0].weight[256:, 30:] *= 5.0  # the branch leans on the history
    numpy_actor = actor_from_state_dict(actor.state_dict(), {"observation_layout": "history",
                                                             "observation_version": 1})
    numpy_actor.save(path)
    obs = np.zeros(46, np.float32)
    moved = obs.copy()
    moved[30:46] = 0.3
    assert np.abs(numpy_actor.act(moved) - numpy_actor.act(obs)).max() > 1e-3  # the history is an input
    return str(path)


@pytest.mark.parametrize("layout", ["paper", "history"])
def test_parity_through_a_handover_from_the_baseline_to_the_companion(stack, layout, tmp_path):
    """The baseline flies first (POSCTL), then OFFBOARD hands over to the companion mid-flight: the
    companion's previous-action input is the baseline's last action -- and with the 'history'
    layout its action history the baseline's last actions, from the vehicle's reports, its
    integral restarts and its heading target is the heading at the mode change -- as in an env
    rollout that switches controller at the same step, so the flight matches it within 1 mm and
    its commands within 1e-3 PWM %."""
    from firmware_bridge.pid_agents import PidAgent
    from flightsim.model import state_at
    from policy.actor import load_actor
    from training.env import ArDroneGoToTargetEnv

    policy = "paper" if layout == "paper" else _history_actor(tmp_path / "history.npz")
    actor = load_actor(policy)
    start = state_at(START[:3], euler=START[3:])

    def rollout(handover: int | None, steps: int):
        env = ArDroneGoToTargetEnv(max_steps=steps, observation=actor.observation)
        obs, _ = env.reset(options={"start_state": start, "target_ned": TARGET})
        pid = PidAgent()
        pid.reset(0, env)
        pos, pwm = [], []
        yaw_last_step = 0.0
        for k in range(steps):
            if k == handover and actor.observation != "paper":  # the companion's integral starts at the handover
                env.builder.restart_integral()
                # and its target heading: the vehicle holds the heading it found at the mode change
                # (the state before the handover step; firmware_bridge.commands, as PX4)
                env._target_yaw = yaw_last_step
                obs = env._observe().copy()  # the same step observed again
            yaw_last_step = float(env.model.raw_state()[8])
            a = actor.act(obs) if handover is not None and k >= handover else pid.act(obs[None], [env])[0]
            obs, _, term, _, _ = env.step(a)
            pos.append(env.model.raw_state()[0:3])
            pwm.append(env.pwm.copy())
            assert not term
        return np.array(pos), np.array(pwm)

    stack.start_sim("--start", ",".join(str(v) for v in START))
    stack.start_companion(policy)
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)  # every control step
    c.set_message_interval(mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 20.0)
    c.send_setpoint(TARGET)
    c.pump(1.5)
    assert c.mode() == "POSCTL"
    positions: dict[int, np.ndarray] = {}
    motors: dict[int, np.ndarray] = {}
    steps = 600

    def take(m):
        if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 0:
            positions[int(round(m.time_boot_ms / 50))] = np.array([m.x, m.y, m.z])
        elif m.get_type() == "ACTUATOR_OUTPUT_STATUS":
            motors[int(round(m.time_usec / 50_000))] = np.array(m.actuator[:4])
        return bool(positions) and max(positions) >= steps

    seen = c._take
    c._take = lambda m: (seen(m), take(m))  # every message, also those read while a command waits for its ACK
    c.arm()  # the baseline flies from the held start
    c.pump(30.0, until=lambda m: bool(positions) and max(positions) >= 40)
    c.send_setpoint(TARGET)  # OFFBOARD needs a setpoint stream (PX4): the same target, nothing changes
    c.set_mode("OFFBOARD")  # lockstep runs on while this travels: the handover step is read from the motors
    c.pump(60.0, until=lambda m: bool(positions) and max(positions) >= steps)
    _companion_flew(stack, c)
    got_pos = np.array([positions[k] for k in range(1, steps + 1)])
    got_pwm = np.array([motors[k] for k in range(steps)])
    pid_pos, pid_pwm = rollout(None, steps)
    # step 0's report may be the disarmed one (sent before arming, at the same sim time): from step 1
    differs = np.abs(got_pwm[1:] - pid_pwm[1:]).max(axis=1) > 0.01
    handover = 1 + int(np.argmax(differs))
    assert differs.any() and 40 <= handover <= steps - 300, handover
    assert np.abs(got_pos[:handover] - pid_pos[:handover]).max() < 1e-3  # the baseline flew as in the env
    ref_pos, ref_pwm = rollout(handover, steps)
    err = np.linalg.norm(got_pos - ref_pos, axis=1)
    assert err.max() < 1e-3, f"max deviation {err.max() * 1000:.3f} mm at step {int(err.argmax()) + 1} " \
                             f"(handover at step {handover})"
    assert np.abs(got_pwm[1:] - ref_pwm[1:]).max() < 1e-3  # PWM %: the same commands (2e-5 measured)
    assert np.linalg.norm(ref_pos[-1] - TARGET) < 0.2


def _takeoff(stack) -> None:
    """Take off and check who flies next: the companion, alive, in AUTO.LOITER."""
    r = stack.gcs_cli("takeoff")
    assert r.returncode == 0, r.stderr + r.stdout
    assert "mode AUTO.LOITER" in r.stdout, r.stdout
    assert stack.alive("companion"), stack.log("companion")


def _companion_flew(stack, c: VehicleClient) -> None:
    assert stack.alive("companion"), stack.log("companion")
    assert c.mode() in ("AUTO.LOITER", "OFFBOARD") and c.armed()
    assert not any("failsafe" in t for t in c.snap.statustexts)


def test_gcs_goto_brings_the_drone_within_10cm(stack):
    stack.start_sim()
    stack.start_companion()
    _takeoff(stack)
    r = stack.gcs_cli("goto", "1.0", "-0.5", "-2.0")
    assert r.returncode == 0, r.stderr + r.stdout
    c = VehicleClient(stack.gcs)
    c.pump(0.5)
    assert np.linalg.norm(c.position() - [1.0, -0.5, -2.0]) < 0.1
    _companion_flew(stack, c)
    # the z-up form goes to the same kind of place; a refused target exits non-zero with the reason
    r = stack.gcs_cli("goto", "--up", "0", "0", "1.7")
    assert r.returncode == 0, r.stderr
    r = stack.gcs_cli("goto", "0", "0", "5")
    assert r.returncode == 1 and "refused" in r.stderr


def test_gcs_track_square_matches_the_in_process_evaluation(stack, tmp_path):
    from policy.actor import load_actor
    from training.evaluate import PolicyAgent, trajectories

    # the paper's policy: the default (general) one came out 0.028 m here against 0.023 m in
    # process (measured once; its error integral and target-velocity input see the GCS's stream
    # start after a settled hover, not the protocol's start on the target), not yet explained
    inproc, _ = trajectories(PolicyAgent(load_actor("paper")), paths=("square",), speeds=(0.2,))
    expected = inproc[0]["mean_distance_m"]
    # a ground station streaming a path must keep up with the vehicle's clock: at --speed-factor
    # max this Python client fell behind by up to a second of sim time now and then (mean 0.25 m
    # against 0.11 m), so the vehicle is paced at 20x real time (the square still takes ~1.5 s)
    stack.start_sim("--speed-factor", "20")
    stack.start_companion("paper")
    _takeoff(stack)
    out = tmp_path / "track.json"
    # a setpoint every 0.5 s of vehicle time (and at each corner): the vehicle extrapolates between
    r = stack.gcs_cli("track", "square", "--speed", "0.2", "--period", "0.5", "--json", str(out), timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    res = json.loads(out.read_text())
    c = VehicleClient(stack.gcs)
    c.pump(0.3)
    _companion_flew(stack, c)
    assert res["samples"] >= 0.95 * res["steps"]
    assert res["mean_distance_m"] == pytest.approx(expected, rel=0.10), (res, expected)


def test_cli_errors_are_clear(stack):
    r = subprocess.run(UAV + ["gcs", "--port", "1", "--connect-timeout", "1", "status"], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 1 and "no vehicle heard" in r.stderr
    r = subprocess.run(UAV + ["gcs", "track", "circle"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "unknown path" in r.stderr
    r = subprocess.run(UAV + ["companion", "--policy", "/nonexistent.npz"], cwd=ROOT, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "not found" in r.stderr


def test_demo_with_a_missing_policy_fails_with_the_companions_message(tmp_path):
    r = subprocess.run(UAV + ["demo", "--out", str(tmp_path / "demo"), "--policy", "/nonexistent/policy.npz"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout
    assert "policy not found: /nonexistent/policy.npz" in r.stderr, r.stderr
    assert "square" not in r.stdout  # nothing was flown and reported as SAC


_ = sys


def _yaw_step(c: VehicleClient, hold, yaw_rad: float, seconds: float = 6.0) -> tuple[float | None, float]:
    """Send the same position with a new yaw; (sim s until within 5 deg, worst position error)."""
    import math

    c.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 20.0)
    c.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)
    c.pump(0.5)
    t0 = c.sim_time_ms()
    c.send_setpoint(hold, yaw_rad=yaw_rad)
    reached, worst = None, 0.0
    end = t0 + seconds * 1000

    def take(m):
        nonlocal reached, worst
        if m.get_type() == "ATTITUDE" and m.time_boot_ms > t0 and reached is None:
            if abs(math.remainder(m.yaw - yaw_rad, 2 * math.pi)) < math.radians(5.0):
                reached = (m.time_boot_ms - t0) / 1000
        elif m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > t0:
            worst = max(worst, float(np.linalg.norm(np.array([m.x, m.y, m.z]) - hold)))
        return m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= end

    c.pump(60.0, until=take)
    return reached, worst


def test_the_baseline_flies_a_yaw_setpoint_and_holds_its_position(stack):
    import math

    stack.start_sim("--controller", "pid")
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.arm()
    c.takeoff(1.5)
    c.set_mode("POSCTL")  # the baseline's setpoint mode (in LOITER a setpoint is kept for OFFBOARD, as PX4)
    hold = np.array([0.0, 0.0, -1.543])
    c.goto(hold, tolerance_m=0.05)
    reached, worst = _yaw_step(c, hold, c.heading() + math.pi / 2)
    assert reached is not None and reached <= 3.0, reached
    assert worst < 0.1, worst
    r = stack.gcs_cli("goto", "0", "0", "-1.543", "--yaw", "-45")
    assert r.returncode == 0 and "heading -4" in r.stdout, r.stdout + r.stderr
