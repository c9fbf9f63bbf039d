"""The real-time loops' rehearsal (mavlink_links.rehearsal_due): just before a state is due the
companion and the firmware run their step's code on copies, so the state meets warm caches.
It must change nothing they send or keep, and run only in real time.  Its effect on latency is
measured by `uav bench loop` (benchmarks/bench_loop.py), not here."""

from __future__ import annotations

import math
import select
import socket
import time

import numpy as np
import pytest

from mavlink_links import (
    UdpLink,
    free_udp_port,
    mavlink,
    new_mav,
    rehearsal_due,
)
from mavlink_links.udp import REHEARSAL_LEAD_S
from tests.test_plan import _odometry, _target

M = mavlink


def test_the_rehearsal_is_due_only_between_periodic_states():
    assert rehearsal_due(None, 0.05) is None and rehearsal_due(10.0, None) is None  # fewer than two states
    assert rehearsal_due(10.0, 0.0004) is None  # lockstep: back to back, already warm
    assert rehearsal_due(10.0, 0.05) == pytest.approx(10.05 - REHEARSAL_LEAD_S)


def _companion(warm_up: bool):
    from policy.actor import load_actor
    from policy.companion import Companion

    comp = Companion(load_actor("default"), free_udp_port(), warm_up=warm_up)
    sent = []
    comp._send = lambda t, answer: sent.append((t, list(answer)))
    return comp, sent


def test_the_companions_rehearsal_changes_nothing_it_sends_or_keeps():
    """Two companions fed the same 40 states 50 ms apart, one rehearsing before each: the same
    commands (plans included) bit for bit, the same builder state, the link untouched."""
    rehearsing, sent_r = _companion(True)
    plain, sent_p = _companion(False)
    rng = np.random.default_rng(0)
    try:
        for comp in (rehearsing, plain):
            comp.on_message(_target(velocity=(0.3, 0.0, 0.0)))
        assert rehearsing.warm_due() is None  # no period yet
        for k in range(40):
            wall = 100.0 + 0.05 * k
            odo = _odometry(50_000 * (k + 1))
            odo.x, odo.vz = float(rng.uniform(-1, 1)), float(rng.uniform(-0.5, 0.5))
            for comp in (rehearsing, plain):
                comp._rx_t = wall
                comp.on_message(odo)
            if k == 0:
                assert rehearsing.warm_due() is None  # one state: no period
                continue
            assert rehearsing.warm_due() == pytest.approx(wall + 0.05 - REHEARSAL_LEAD_S)
            assert plain.warm_due() is None  # --no-warm-up
            before = (rehearsing.builder.state(), rehearsing.link.mav.seq, rehearsing.stats.answered,
                      rehearsing.link.received)
            rehearsing.warm()
            assert rehearsing.warm_due() is None  # once a step
            after = (rehearsing.builder.state(), rehearsing.link.mav.seq, rehearsing.stats.answered,
                     rehearsing.link.received)
            assert all(np.array_equal(a, b) for a, b in zip(before[0], after[0], strict=True))
            assert before[1:] == after[1:]
        assert sent_r == sent_p and len(sent_r) == 40
        assert rehearsing.stats.summary()["warm_ups"] == 39
    finally:
        rehearsing.link.close()
        plain.link.close()


def test_a_links_warm_decode_decodes_its_latest_datagram_again_and_counts_nothing():
    link = UdpLink.listen("rx", free_udp_port(), new_mav(1, 191), trusted=(1, 1))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle = new_mav(1, 1)
    try:
        assert link.warm_decode() == 0  # nothing yet
        datagram = _target().pack(vehicle) + _odometry(50_000).pack(vehicle)
        tx.sendto(bytes(datagram), ("127.0.0.1", link.port))
        select.select([link.sock], [], [], 1.0)
        assert [m.get_type() for m in link.receive()] == ["POSITION_TARGET_LOCAL_NED", "ODOMETRY"]
        counters = (link.received, link.bad, link.foreign, link.peer, link.last_rx_wall)
        assert link.warm_decode() == 2
        assert (link.received, link.bad, link.foreign, link.peer, link.last_rx_wall) == counters
    finally:
        tx.close()
        link.close()


def _firmware(warm_up: bool):
    from firmware_bridge.vehicle import Firmware, FirmwareConfig

    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()],
                                 warm_up=warm_up))
    sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim_sock.bind(("127.0.0.1", 0))
    fw.hil.peer = sim_sock.getsockname()
    return fw, sim_sock


def test_the_firmwares_rehearsal_changes_nothing_it_sends_or_keeps():
    """Two firmwares flying the same companion commands over 30 states 50 ms apart, one
    rehearsing before each state: the same motor commands to the simulator, the same state and
    target, every link's sequence and counters as they were."""
    from tests.test_failsafe import offboard_setpoint

    sim, comp = new_mav(1, 25), new_mav(1, 191)
    pair = [_firmware(True), _firmware(False)]
    try:
        def state(fw, t_usec: int, z: float) -> None:
            odo = M.MAVLink_odometry_message(t_usec, 1, 1, 0.1, -0.2, z, [1, 0, 0, 0], 0, 0, 0.05, 0, 0, 0,
                                             [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
            fw.on_hil(sim.decode(bytearray(odo.pack(sim))))

        def command(fw, t_usec: int, controls: list[float]) -> None:
            m = comp.decode(bytearray(M.MAVLink_set_actuator_control_target_message(t_usec, 0, 1, 1, controls)
                                      .pack(comp)))
            m.src_addr = ("127.0.0.1", 9)
            fw.msg_set_actuator_control_target(fw.api[0], m)

        def hil_controls(sock) -> list[list[float]]:
            out = []
            while select.select([sock], [], [], 0.05)[0]:
                out += [list(m.controls) for m in new_mav(1, 25).parse_buffer(sock.recv(65535)) or []
                        if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
            return out

        for fw, _ in pair:
            state(fw, 50_000, -1.5)
            command(fw, 50_000, [0.0] * 8)
            assert fw.arm()[0]
            offboard_setpoint(fw, (0.0, 0.0, -1.5))
            assert fw.set_mode("OFFBOARD", announce=True)
        flown = {0: [], 1: []}
        for k in range(2, 32):
            for i, (fw, sock) in enumerate(pair):
                hil_controls(sock)
                if k > 2:
                    fw._last_step_wall = time.monotonic() - 0.05  # as if the last state came 50 ms ago
                state(fw, 50_000 * k, -1.5 - 0.01 * k)
                command(fw, 50_000 * k, [0.01 * k, 0.0, -0.01 * k, 0.02] + [math.nan] * 4)
                flown[i] += hil_controls(sock)
            rehearsing = pair[0][0]
            if k > 2:
                assert 0.05 <= rehearsing._step_period_s < 0.06
                assert rehearsing.warm_due() == pytest.approx(rehearsing._last_step_wall + rehearsing._step_period_s
                                                              - REHEARSAL_LEAD_S)
                assert pair[1][0].warm_due() is None
                links = [rehearsing.hil, *rehearsing.clients]
                before = [(li.mav.seq, li.sent, li.received, li.bad) for li in links]
                snapshot = (rehearsing.state.position.copy(), rehearsing.setpoints.target.copy(),
                            rehearsing.status.pwm.copy())
                rehearsing.warm()
                assert rehearsing.warm_due() is None
                assert [(li.mav.seq, li.sent, li.received, li.bad) for li in links] == before
                assert all(np.array_equal(a, b) for a, b in zip(snapshot, (
                    rehearsing.state.position, rehearsing.setpoints.target, rehearsing.status.pwm), strict=True))
        assert len(flown[0]) == 30 and np.array_equal(flown[0], flown[1], equal_nan=True)  # NaN: no plan
        assert rehearsing.summary()["warm_ups"] == 29
    finally:
        for fw, sock in pair:
            sock.close()
            for link in [fw.hil, *fw.clients]:
                link.close()
