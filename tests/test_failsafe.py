"""The failsafe's one rule on a fake clock (the real-process tests are in test_faults.py)."""

from __future__ import annotations

import math

import pytest

from firmware_bridge.failsafe import Clock, CompanionWatchdog, LossRule

TIMEOUT = 0.25
LOCKSTEP_WALL = 2.0
REAL_TIME = LossRule(TIMEOUT)
LOCKSTEP = LossRule(TIMEOUT, LOCKSTEP_WALL)


def rt(t: float) -> Clock:
    """Real time: the vehicle's clock is the wall clock."""
    return Clock(t, t)


def test_no_command_since_taking_control_expires_after_the_timeout():
    w = CompanionWatchdog()
    w.control(rt(10.0), True)
    assert not w.expired(rt(10.2), REAL_TIME)
    assert w.expired(rt(10.26), REAL_TIME)


def test_valid_commands_keep_it_alive_and_their_absence_expires_it():
    w = CompanionWatchdog()
    w.control(rt(0.0), True)
    for k in range(1, 21):
        assert w.command(rt(k * 0.05), [0.1, 0.2, 0.3, 0.4])
        assert not w.expired(rt(k * 0.05 + 0.01), REAL_TIME)
    last = 20 * 0.05
    assert not w.expired(rt(last + 0.24), REAL_TIME)
    assert w.expired(rt(last + 0.26), REAL_TIME)


def test_repeated_states_do_not_restart_the_clock():
    """Nothing but a valid command (or taking control) restarts it: a held state re-published
    every 0.2 s, which restarted the old check, is not an input of this rule at all."""
    w = CompanionWatchdog()
    w.control(rt(0.0), True)
    for t in (0.1, 0.2, 0.3):
        w.control(rt(t), True)  # still in control: the clock is not restarted
    assert w.expired(rt(0.3), REAL_TIME)


def test_nan_and_inf_commands_are_refused_counted_and_no_sign_of_life():
    w = CompanionWatchdog()
    w.control(rt(0.0), True)
    assert w.command(rt(0.05), [0.0, 0.0, 0.0, 0.0])
    for k in range(2, 12):
        assert not w.command(rt(k * 0.05), [math.nan, 0, 0, 0] if k % 2 else [0, math.inf, 0, 0])
    assert w.refused == 10 and w.valid == 1
    assert w.expired(rt(0.05 + 0.26), REAL_TIME)


def test_taking_control_grants_a_whole_timeout_and_leaving_it_disarms_the_rule():
    w = CompanionWatchdog()
    assert w.command(rt(0.0), [0, 0, 0, 0])  # the companion answers while the baseline flies
    w.control(rt(5.0), True)  # handed over long after its last command: a whole timeout from now
    assert not w.expired(rt(5.2), REAL_TIME)
    assert w.expired(rt(5.3), REAL_TIME)
    w.control(rt(5.31), False)  # the baseline flies: nothing to expire
    assert not w.expired(rt(9.0), REAL_TIME)
    w.control(rt(9.0), True)
    assert not w.expired(rt(9.2), REAL_TIME) and w.expired(rt(9.3), REAL_TIME)


def test_alive_means_a_valid_command_within_the_timeout():
    w = CompanionWatchdog()
    assert not w.alive(rt(0.0), REAL_TIME)
    w.command(rt(1.0), [0, 0, 0, 0])
    assert w.alive(rt(1.2), REAL_TIME) and not w.alive(rt(1.3), REAL_TIME)


def test_lockstep_a_host_stall_with_the_vehicle_frozen_is_not_a_loss():
    """Issue 27: in lockstep the vehicle waits for the companion, so 0.5 s of wall clock with
    vehicle time standing still (a busy host) is no loss; the same 0.5 s in real time is."""
    for rule, expired in ((LOCKSTEP, False), (REAL_TIME, True)):
        w = CompanionWatchdog()
        w.control(Clock(100.0, 7.0), True)
        assert w.command(Clock(100.001, 7.0), [0, 0, 0, 0])
        vehicle = 7.0 if rule.lockstep else 7.5  # lockstep: frozen while it waits; real time: flying on
        assert w.expired(Clock(100.501, vehicle), rule) == expired, rule
        if rule.lockstep:  # the companion answers after the stall: the flight goes on
            assert w.command(Clock(100.502, 7.0), [0, 0, 0, 0])
            assert not w.expired(Clock(100.55, 7.05), rule)
            assert w.longest_gap_s == pytest.approx(0.501)


def test_lockstep_a_dead_companion_lands_after_the_wall_limit():
    w = CompanionWatchdog()
    w.control(Clock(0.0, 3.0), True)
    w.command(Clock(0.01, 3.0), [0, 0, 0, 0])
    assert not w.expired(Clock(0.01 + LOCKSTEP_WALL - 0.01, 3.0), LOCKSTEP)
    assert w.expired(Clock(0.01 + LOCKSTEP_WALL + 0.01, 3.0), LOCKSTEP)


def test_lockstep_vehicle_time_without_a_valid_command_is_a_loss():
    """If the loop runs on (vehicle time advances) while nothing valid comes, FS_TIMEOUT of
    vehicle time is the limit, however fast the lockstep runs on the wall clock."""
    w = CompanionWatchdog()
    w.control(Clock(0.0, 3.0), True)
    w.command(Clock(0.001, 3.0), [0, 0, 0, 0])
    assert not w.expired(Clock(0.006, 3.0 + TIMEOUT - 0.01), LOCKSTEP)
    assert w.expired(Clock(0.007, 3.0 + TIMEOUT + 0.01), LOCKSTEP)


def test_lockstep_alive_reads_the_wall_limit():
    """While the baseline flies, lockstep does not wait for the companion's answers: they may
    trail vehicle time by many steps at full speed, which is no sign of death."""
    w = CompanionWatchdog()
    w.command(Clock(0.0, 1.0), [0, 0, 0, 0])
    assert w.alive(Clock(1.0, 21.0), LOCKSTEP)
    assert not w.alive(Clock(LOCKSTEP_WALL + 0.01, 21.0), LOCKSTEP)
    assert not w.alive(Clock(1.0, 21.0), REAL_TIME)


@pytest.mark.parametrize("lockstep", [False, True])
def test_firmware_refuses_nan_commands_reports_them_and_lands_on_the_rule(lockstep):
    """The firmware in-process, driven by hand: NaN commands from the companion are refused,
    counted and reported, and the failsafe lands when nothing valid follows: after FS_TIMEOUT
    of wall clock in real time, FS_LOCKSTEP_T in lockstep (vehicle time stands still here)."""
    import time

    from firmware_bridge.vehicle import Firmware, FirmwareConfig
    from mavlink_links import free_udp_port, mavlink, new_mav

    M = mavlink
    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()],
                                 lockstep=lockstep))
    try:
        sim = new_mav(1, 25)
        odo = M.MAVLink_odometry_message(50_000, 1, 1, 0, 0, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21,
                                         [math.nan] * 21, 0, 0, 0)
        fw.on_hil(sim.decode(bytearray(odo.pack(sim))))  # airborne, held
        comp = new_mav(1, 191)

        def command(controls):
            m = comp.decode(bytearray(M.MAVLink_set_actuator_control_target_message(
                50_000, 0, 1, 1, controls + [0.0] * 4).pack(comp)))
            m.src_addr = ("127.0.0.1", 9)
            fw.msg_set_actuator_control_target(fw.api[0], m)

        command([0.0, 0.0, 0.0, 0.0])  # alive: it may be given control
        ok, _ = fw.arm()
        offboard_setpoint(fw, (0.0, 0.0, -1.5))
        assert ok and fw.set_mode("OFFBOARD", announce=True)
        now = time.monotonic()
        fw.housekeeping(now)
        assert fw.status.mode == "OFFBOARD"
        for _ in range(3):
            command([math.nan, 0.0, 0.0, 0.0])
        assert fw.companion.watchdog.refused == 3
        fw.report_refusals(now + 1.0)
        assert any("refused 3 NaN/inf" in e for e in fw.events)
        fw.housekeeping(now + 0.3)  # 0.3 s of wall clock with nothing valid
        if lockstep:
            assert fw.status.mode == "OFFBOARD" and not fw.status.failsafe  # the vehicle waits, frozen
            fw.housekeeping(now + fw.params["FS_LOCKSTEP_T"] + 0.05)
        assert fw.status.mode == "AUTO.LAND" and fw.status.failsafe
        assert any("failsafe" in e for e in fw.events)
        stranger = new_mav(1, 190)  # not the companion's identity: ignored, whatever it says
        m = stranger.decode(bytearray(M.MAVLink_set_actuator_control_target_message(
            50_000, 0, 1, 1, [0.0] * 8).pack(stranger)))
        m.src_addr = ("127.0.0.1", 9)
        valid_before = fw.companion.watchdog.valid
        fw.msg_set_actuator_control_target(fw.api[0], m)
        assert fw.companion.watchdog.valid == valid_before
    finally:
        for link in [fw.hil, *fw.clients]:
            link.close()


def test_a_mode_change_or_disarm_answers_the_pending_state_at_once():
    """The companion holds the state; a ground station takes control back: the firmware answers
    that state itself now, instead of leaving the simulator to re-publish it 0.2 s later."""
    import select
    import socket

    from firmware_bridge.vehicle import Firmware, FirmwareConfig
    from mavlink_links import free_udp_port, mavlink, new_mav

    M = mavlink
    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()]))
    sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim_sock.bind(("127.0.0.1", 0))
    try:
        fw.hil.peer = sim_sock.getsockname()
        sim, comp = new_mav(1, 25), new_mav(1, 191)

        def state(t_usec: int):
            odo = M.MAVLink_odometry_message(t_usec, 1, 1, 0, 0, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                             [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
            fw.on_hil(sim.decode(bytearray(odo.pack(sim))))

        def answers() -> list[int]:
            out = []
            while select.select([sim_sock], [], [], 0.05)[0]:
                data = sim_sock.recv(65535)
                out += [m.time_usec for m in new_mav(1, 25).parse_buffer(data) or []
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
            return out

        def companion_answers(t_usec: int) -> None:
            m = comp.decode(bytearray(M.MAVLink_set_actuator_control_target_message(t_usec, 0, 1, 1, [0.0] * 8)
                                      .pack(comp)))
            m.src_addr = ("127.0.0.1", 9)
            fw.msg_set_actuator_control_target(fw.api[0], m)

        state(50_000)
        companion_answers(50_000)
        assert fw.arm()[0]
        offboard_setpoint(fw, (0.0, 0.0, -1.5))
        assert fw.set_mode("OFFBOARD", announce=True)
        answers()
        state(100_000)
        assert fw.pending_time_usec == 100_000 and answers() == []  # the companion's to answer
        fw.set_mode("POSCTL", announce=True)
        assert fw.pending_time_usec is None and answers() == [100_000]  # answered by the baseline, now
        # the companion is alive (it answers, late): OFFBOARD is refused without a sign of life in
        # FS_TIMEOUT (0.25 s of wall clock), which the waits above took on a loaded CI machine
        companion_answers(100_000)
        offboard_setpoint(fw, (0.0, 0.0, -1.5))
        assert fw.set_mode("OFFBOARD", announce=True)
        state(150_000)
        assert answers() == []
        fw.disarm("by command")
        assert answers() == [150_000]
    finally:
        sim_sock.close()
        for link in [fw.hil, *fw.clients]:
            link.close()


def test_the_simulator_applies_only_the_answer_to_its_state():
    from flightsim.sim_process import SimConfig, Simulator
    from mavlink_links import free_udp_port, mavlink, motor_command_fields, new_mav

    M = mavlink
    fw = new_mav(1, 1)

    def command(t_usec: int, pwm01: float):
        msg = M.MAVLink_hil_actuator_controls_message(*motor_command_fields(t_usec, [pwm01 * 100] * 4))
        return fw.decode(bytearray(msg.pack(fw)))

    for lockstep in (True, False):
        sim = Simulator(SimConfig(free_udp_port(), lockstep=lockstep))
        try:
            first = sim.time_usec()
            assert sim._apply(command(first, 0.5)) and sim.pwm == pytest.approx([50.0] * 4)
            sim.step()
            assert sim._apply(command(sim.time_usec(), 0.6)) and sim.pwm == pytest.approx([60.0] * 4)
            assert not sim._apply(command(first, 0.9))  # a late answer to the previous state
            assert sim.pwm == pytest.approx([60.0] * 4) and sim.stale == 1
            if lockstep:  # in lockstep nothing but the answer to the current state is applied
                assert not sim._apply(command(sim.time_usec() + 50_000, 0.9)) and sim.stale == 2
        finally:
            sim.link.close()


def offboard_setpoint(fw, position_ned) -> None:
    """One SET_POSITION_TARGET_LOCAL_NED through the firmware's handler (OFFBOARD needs a stream)."""
    from mavlink_links import mavlink as M
    from mavlink_links import new_mav

    gcs = new_mav(255, 190)
    msg = gcs.decode(bytearray(M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, *position_ned, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)))
    fw.on_client(fw.gcs_links[0], msg)
