"""The plan on a lossy link (packetized predictive control), piece by piece: the companion
sends the next step's action computed from the predicted state, the firmware passes it to the
simulator, the simulator flies it for a step whose command is lost or late (real time).  The
flight under loss is in tests/test_faults.py::test_lossy_links_in_real_time."""

from __future__ import annotations

import math
import select
import socket

import numpy as np
import pytest

from flightsim import constants as C
from flightsim.frames import quaternion_to_euler, rotation_rows_from_quaternion
from flightsim.rigid_body import predict
from mavlink_links import free_udp_port, mavlink, motor_command_fields, new_mav, pwm_to_hil
from policy.actor import load_actor
from policy.observation import ObservationBuilder

M = mavlink
VEHICLE = new_mav(1, 1)
STATE = dict(position=(0.2, -0.1, -1.6), velocity=(0.3, -0.2, 0.1), quaternion=(0.995, 0.05, -0.03, 0.08),
             rates=(0.2, -0.3, 0.1))
TARGET = (0.0, 0.0, -1.7)


def _odometry(t_usec: int):
    q = np.asarray(STATE["quaternion"]) / np.linalg.norm(STATE["quaternion"])
    msg = M.MAVLink_odometry_message(t_usec, 1, 1, *STATE["position"], list(q), *STATE["velocity"], *STATE["rates"],
                                     [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
    return VEHICLE.decode(bytearray(msg.pack(VEHICLE)))


def _target(velocity=(0.0, 0.0, 0.0), position=TARGET):
    ignored = (M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
               | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
               | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # position and velocity
    msg = M.MAVLink_position_target_local_ned_message(0, M.MAV_FRAME_LOCAL_NED, ignored, *position, *velocity,
                                                      0, 0, 0, 0.0, 0)
    return VEHICLE.decode(bytearray(msg.pack(VEHICLE)))


def _companion(policy: str, plan: bool = True):
    from policy.companion import Companion

    comp = Companion(load_actor(policy), free_udp_port(), plan=plan)
    sent = []
    comp._send = lambda t, answer: sent.append((t, list(answer)))
    return comp, sent


@pytest.mark.parametrize("policy", ["default", "paper"])
def test_the_companion_plans_the_next_step_from_the_predicted_state(policy):
    comp, sent = _companion(policy)
    try:
        comp.on_message(_target(velocity=(0.5, 0.0, 0.0)))
        odo = _odometry(50_000)
        comp.on_message(odo)
        (t, answer), = sent
        assert t == 50_000 and len(answer) == 8
        # the same two steps by hand, with the builder's public API: this step, then the predicted one
        actor = load_actor(policy)
        b = ObservationBuilder(actor.observation)
        q = tuple(odo.q)
        obs = b.observe(STATE["position"], TARGET, rotation_rows_from_quaternion(q), STATE["rates"],
                        STATE["velocity"], quaternion_to_euler(q)[2], (0.5, 0.0, 0.0), None)
        action = actor.act(obs)
        assert np.allclose(answer[:4], action, atol=1e-6)
        b.applied(action)
        pos, vel, quat, rates = predict(STATE["position"], STATE["velocity"], q, STATE["rates"],
                                        C.action_to_pwm(np.asarray(answer[:4], dtype=np.float64)))
        moved_target = (TARGET[0] + 0.5 * C.CONTROL_DT_S, TARGET[1], TARGET[2])
        nxt = actor.act(b.observe(pos, moved_target, rotation_rows_from_quaternion(quat), rates, vel,
                                  quaternion_to_euler(quat)[2], (0.5, 0.0, 0.0), None))
        assert np.allclose(answer[4:], nxt, atol=1e-5)
        assert not np.allclose(answer[4:], answer[:4], atol=1e-3)  # a plan, not a copy of this command
        comp.on_message(odo)  # the same state again: the same answer, plan included
        assert sent[1] == sent[0]
        assert np.allclose(comp.builder.previous_action, action)  # the plan left the builder alone
    finally:
        comp.link.close()


def test_without_a_plan_the_companion_sends_nan_in_its_place():
    comp, sent = _companion("default", plan=False)
    try:
        comp.on_message(_target())
        comp.on_message(_odometry(50_000))
        answer = sent[0][1]
        assert all(math.isfinite(a) for a in answer[:4]) and all(math.isnan(a) for a in answer[4:])
    finally:
        comp.link.close()


def test_the_firmware_passes_the_companions_plan_and_the_baseline_sends_none():
    from firmware_bridge.vehicle import Firmware, FirmwareConfig
    from tests.test_failsafe import offboard_setpoint

    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()]))
    sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim_sock.bind(("127.0.0.1", 0))
    sim, comp = new_mav(1, 25), new_mav(1, 191)
    try:
        fw.hil.peer = sim_sock.getsockname()

        def state(t_usec: int) -> None:
            odo = M.MAVLink_odometry_message(t_usec, 1, 1, 0, 0, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                             [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
            fw.on_hil(sim.decode(bytearray(odo.pack(sim))))

        def command(t_usec: int, controls: list[float]) -> None:
            m = comp.decode(bytearray(M.MAVLink_set_actuator_control_target_message(t_usec, 0, 1, 1, controls)
                                      .pack(comp)))
            m.src_addr = ("127.0.0.1", 9)
            fw.msg_set_actuator_control_target(fw.api[0], m)

        def hil_controls() -> list[list[float]]:
            out = []
            while select.select([sim_sock], [], [], 0.05)[0]:
                out += [list(m.controls) for m in new_mav(1, 25).parse_buffer(sim_sock.recv(65535)) or []
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
            return out

        state(50_000)
        command(50_000, [0.0] * 8)
        assert fw.arm()[0]
        offboard_setpoint(fw, (0.0, 0.0, -1.5))
        assert fw.set_mode("OFFBOARD", announce=True)
        hil_controls()
        state(100_000)
        command(100_000, [0.1, 0.1, 0.1, 0.1, 0.3, -0.2, 0.0, 1.5])
        (controls,) = hil_controls()
        assert controls[0:4] == pytest.approx([0.55] * 4)
        assert controls[4:8] == pytest.approx(pwm_to_hil(C.action_to_pwm(np.array([0.3, -0.2, 0.0, 1.5]))))
        state(150_000)
        command(150_000, [0.1] * 4 + [math.nan] * 4)  # no plan: none passed on
        (controls,) = hil_controls()
        assert all(math.isnan(c) for c in controls[4:8])
        fw.set_mode("POSCTL", announce=True)  # the baseline flies: its commands carry no plan
        state(200_000)
        (controls,) = hil_controls()
        assert all(math.isfinite(c) for c in controls[0:4]) and all(math.isnan(c) for c in controls[4:8])
    finally:
        sim_sock.close()
        for link in [fw.hil, *fw.clients]:
            link.close()


def _hil(t_usec: int, pwm01: float, plan01: float | None):
    plan = None if plan01 is None else [plan01 * 100] * 4
    msg = M.MAVLink_hil_actuator_controls_message(*motor_command_fields(t_usec, [pwm01 * 100] * 4, plan))
    return VEHICLE.decode(bytearray(msg.pack(VEHICLE)))


def test_the_real_time_simulator_flies_the_plan_for_a_lost_step_then_holds():
    from flightsim.sim_process import SimConfig, Simulator

    sim = Simulator(SimConfig(free_udp_port(), lockstep=False))
    flown = []
    step = sim.model.step_unchecked
    sim.model.step_unchecked = lambda pwm, **kw: (flown.append(list(pwm)), step(pwm, **kw))[1]
    try:
        sim._apply(_hil(sim.time_usec(), 0.5, 0.6))
        sim.step()  # its own command
        sim.step()  # lost: the plan
        sim.step()  # lost again: the plan held
        sim._apply(_hil(sim.time_usec(), 0.55, None))
        sim.step()  # a command without a plan...
        sim.step()  # ...lost next step: held
        assert flown == [pytest.approx([v] * 4) for v in (50, 60, 60, 55, 55)]
        assert (sim.planned, sim.held) == (1, 2)
        sim._apply(_hil(sim.time_usec() - 3 * sim.step_usec, 0.9, 0.9))  # older than the one in force
        assert sim.pwm == pytest.approx([55.0] * 4)
    finally:
        sim.link.close()


def test_in_lockstep_every_step_flies_its_own_answer():
    from flightsim.sim_process import SimConfig, Simulator

    sim = Simulator(SimConfig(free_udp_port(), lockstep=True))
    try:
        for k in range(3):
            assert sim._apply(_hil(sim.time_usec(), 0.5 + 0.01 * k, 0.9))
            sim.step()
            assert sim.pwm == pytest.approx([50.0 + k] * 4)
        assert (sim.planned, sim.held) == (0, 0)
    finally:
        sim.link.close()


def _lossy_hover(plan: bool, leg_loss: float, seed: int, steps: int = 250, policy: str = "paper") -> tuple[float, int]:
    """From the baseline's takeoff handover (as in the SITL flight: 1.3 cm above the target,
    climbing at 25 cm/s, motors at the baseline's last command), the largest distance to the
    target after 2 s and the steps flown without their own command."""
    from flightsim.model import state_at
    from tests.lossy_link import lossy_flight

    target = (0.0, 0.0, -1.543)
    handover_pwm = 44.35
    start = state_at((target[0], target[1], target[2] - 0.013), velocity_ned=(0, 0, -0.25),
                     motor_pwm=np.full(4, handover_pwm))
    distances, lost, _ = lossy_flight(load_actor(policy), start, target, plan=plan, leg_loss=leg_loss, seed=seed,
                                   steps=steps, first_pwm=handover_pwm, handover=True)
    return max(distances[40:]), lost


def test_with_a_fifth_of_the_commands_lost_the_plan_holds_the_hover_in_every_pattern():
    """5 % loss on each of the four legs (~19 % of the steps without their command), 12 drop
    patterns: the plan keeps every hover within 0.1 m (holding the last command instead let the
    paper's policy fall into a period-2 oscillation in some: tests/test_faults.py's CI failure)."""
    results = [_lossy_hover(plan=True, leg_loss=0.05, seed=s) for s in range(12)]
    worst = [w for w, _ in results]
    lost = sum(n for _, n in results) / (12 * 250)
    print(f"plan: worst hover error per pattern {np.round(worst, 3).tolist()}, {lost:.0%} of the steps lost")
    assert 0.12 < lost < 0.26
    assert max(worst) < 0.1, worst


def test_with_a_third_of_the_commands_lost_the_plan_still_holds_most_hovers():
    """10 % loss per leg (~33 % of the steps without their command): holding the last command
    lost every one of these 12 hovers (0.18-2.4 m) when measured; the plan keeps most within 0.1 m."""
    worst = np.array([_lossy_hover(plan=True, leg_loss=0.10, seed=s)[0] for s in range(12)])
    print(f"plan, a third lost: worst hover error per pattern {np.round(worst, 3).tolist()}")
    assert (worst < 0.1).sum() >= 10 and np.median(worst) < 0.03, worst


def test_the_default_policy_with_the_plan_loses_little_to_lost_commands():
    """The default (general) policy settles more slowly from this handover than the paper's
    (0.046 m from the target at 2 s with nothing lost, the paper's 0.022 m), so the bars above,
    measured on the paper's policy, are not its bars: here, at 10 % loss per leg, every one of
    12 drop patterns must stay within 2 cm of the same flight with nothing lost (holding the
    last command instead: 0.125 m in one pattern, measured)."""
    leg_loss = 0.10
    lossless = _lossy_hover(plan=True, leg_loss=0.0, seed=0, policy="default")[0]
    worst = np.array([_lossy_hover(plan=True, leg_loss=leg_loss, seed=s, policy="default")[0] for s in range(12)])
    print(f"default policy, {leg_loss:.0%} per leg: worst hover error per pattern {np.round(worst, 3).tolist()}, "
          f"nothing lost {lossless:.3f} m")
    assert worst.max() < lossless + 0.02, (lossless, worst)
