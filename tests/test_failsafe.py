"""The failsafe's one rule on a fake clock (the real-process tests are in test_faults.py)."""

from __future__ import annotations

import math

from firmware_bridge.failsafe import CompanionWatchdog

TIMEOUT = 0.25


def test_no_command_since_taking_control_expires_after_the_timeout():
    w = CompanionWatchdog()
    w.control(10.0, True)
    assert not w.expired(10.2, TIMEOUT)
    assert w.expired(10.26, TIMEOUT)


def test_valid_commands_keep_it_alive_and_their_absence_expires_it():
    w = CompanionWatchdog()
    w.control(0.0, True)
    for k in range(1, 21):
        assert w.command(k * 0.05, [0.1, 0.2, 0.3, 0.4])
        assert not w.expired(k * 0.05 + 0.01, TIMEOUT)
    last = 20 * 0.05
    assert not w.expired(last + 0.24, TIMEOUT)
    assert w.expired(last + 0.26, TIMEOUT)


def test_repeated_states_do_not_restart_the_clock():
    """Nothing but a valid command (or taking control) restarts it: a held state re-published
    every 0.2 s, which restarted the old check, is not an input of this rule at all."""
    w = CompanionWatchdog()
    w.control(0.0, True)
    for t in (0.1, 0.2, 0.3):
        w.control(t, True)  # still in control: the clock is not restarted
    assert w.expired(0.3, TIMEOUT)


def test_nan_and_inf_commands_are_refused_counted_and_no_sign_of_life():
    w = CompanionWatchdog()
    w.control(0.0, True)
    assert w.command(0.05, [0.0, 0.0, 0.0, 0.0])
    for k in range(2, 12):
        assert not w.command(k * 0.05, [math.nan, 0, 0, 0] if k % 2 else [0, math.inf, 0, 0])
    assert w.refused == 10 and w.valid == 1
    assert w.expired(0.05 + 0.26, TIMEOUT)


def test_taking_control_grants_a_whole_timeout_and_leaving_it_disarms_the_rule():
    w = CompanionWatchdog()
    assert w.command(0.0, [0, 0, 0, 0])  # the companion answers while the baseline flies
    w.control(5.0, True)  # handed over long after its last command: a whole timeout from now
    assert not w.expired(5.2, TIMEOUT)
    assert w.expired(5.3, TIMEOUT)
    w.control(5.31, False)  # the baseline flies: nothing to expire
    assert not w.expired(9.0, TIMEOUT)
    w.control(9.0, True)
    assert not w.expired(9.2, TIMEOUT) and w.expired(9.3, TIMEOUT)


def test_alive_means_a_valid_command_within_the_timeout():
    w = CompanionWatchdog()
    assert not w.alive(0.0, TIMEOUT)
    w.command(1.0, [0, 0, 0, 0])
    assert w.alive(1.2, TIMEOUT) and not w.alive(1.3, TIMEOUT)


def test_firmware_refuses_nan_commands_reports_them_and_lands_on_the_rule():
    """The firmware in-process, driven by hand: NaN commands from the companion are refused,
    counted and reported, and the failsafe lands when nothing valid follows."""
    import time

    from firmware_bridge.vehicle import Firmware, FirmwareConfig
    from mavlink_links import free_udp_port, mavlink, new_mav

    M = mavlink
    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()]))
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
        assert ok and fw.set_mode("OFFBOARD", announce=True)
        now = time.monotonic()
        fw.housekeeping(now)
        assert fw.mode == "OFFBOARD"
        for _ in range(3):
            command([math.nan, 0.0, 0.0, 0.0])
        assert fw.watchdog.refused == 3
        fw.report_refusals(now + 1.0)
        assert any("refused 3 NaN/inf" in e for e in fw.events)
        fw.housekeeping(now + 0.3)  # 0.3 s of wall clock with nothing valid
        assert fw.mode == "AUTO.LAND" and fw.failsafe_active
        assert any("failsafe" in e for e in fw.events)
        stranger = new_mav(1, 190)  # not the companion's identity: ignored, whatever it says
        m = stranger.decode(bytearray(M.MAVLink_set_actuator_control_target_message(
            50_000, 0, 1, 1, [0.0] * 8).pack(stranger)))
        m.src_addr = ("127.0.0.1", 9)
        valid_before = fw.watchdog.valid
        fw.msg_set_actuator_control_target(fw.api[0], m)
        assert fw.watchdog.valid == valid_before
    finally:
        for link in [fw.hil, *fw.clients]:
            link.close()
