"""The lossy relay the fault tests fly through (tests.lossy_relay, tests.sitl.LossyRelay): what it
drops is the seed's, per message, and it is a process that starts, counts and stops."""

import os
import socket
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as M

from tests.lossy_relay import BACK, FORWARD, Drops, message_id
from tests.sitl import ROOT, LossyRelay

MAV = M.MAVLink(None, 1, 1)


def _heartbeat() -> bytes:
    return M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(MAV)


def _actuators(i: int) -> bytes:
    return M.MAVLink_hil_actuator_controls_message(i, [0.5] * 16, 1, 0).pack(MAV)


def test_message_id_reads_v2_and_v1_frames():
    assert message_id(_heartbeat()) == 0
    assert message_id(_actuators(1)) == M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
    assert message_id(bytes([0xFE, 9, 0, 1, 1, 0]) + bytes(11)) == 0  # a v1 heartbeat's header
    assert message_id(b"garbage") == -1 and message_id(b"") == -1


def test_the_seed_pins_which_commands_drop_whatever_comes_between():
    """The Nth motor command is dropped or not by the seed alone: heartbeats interleaved at other
    moments (wall-clock timing in a real flight) do not shift the pattern."""
    def pattern(seed: int, heartbeats_every: int) -> list[bool]:
        drop, out = Drops(0.2, seed), []
        for i in range(500):
            if heartbeats_every and i % heartbeats_every == 0:
                drop(FORWARD, _heartbeat())
                drop(BACK, _heartbeat())
            out.append(drop(FORWARD, _actuators(i)))
        return out

    a = pattern(1, 0)
    assert a == pattern(1, 7) == pattern(1, 3)
    assert a != pattern(2, 0)
    assert 0.15 < sum(a) / len(a) < 0.25


def _drain(sock: socket.socket) -> list[tuple[bytes, tuple]]:
    """Every datagram until 0.3 s pass without one."""
    sock.settimeout(0.3)
    got = []
    while True:
        try:
            got.append(sock.recvfrom(65535))
        except TimeoutError:
            return got


def test_the_relay_process_forwards_both_ways_counts_and_stops():
    """400 motor commands through it and back at 25 % loss: what arrives is exactly what the
    seed's streams let through, the counts say so, and it stops when closed."""
    dest = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest.bind(("127.0.0.1", 0))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    relay = LossyRelay(dest.getsockname()[1], 0.25, seed=4)
    try:
        assert relay._proc.pid != os.getpid()
        sent, arrived, returned = [_actuators(i) for i in range(400)], [], []
        for batch in range(0, len(sent), 40):  # batches: no socket buffer overflows
            for data in sent[batch:batch + 40]:
                client.sendto(data, ("127.0.0.1", relay.port))
            there = _drain(dest)
            for data, relay_back in there:
                dest.sendto(data, relay_back)
            arrived += there
            returned += _drain(client)
        stats = relay.stats()
        assert relay.client == client.getsockname()
    finally:
        relay.close()
        dest.close()
        client.close()
    drop = Drops(0.25, 4)
    expect_there = [d for d in sent if not drop(FORWARD, d)]
    expect_back = [d for d in expect_there if not drop(BACK, d)]
    assert [d for d, _ in arrived] == expect_there and [d for d, _ in returned] == expect_back
    assert 0.65 * 400 < len(arrived) < 0.85 * 400
    assert stats["passed"] == len(arrived) + len(returned)
    assert stats["dropped"] == 400 - len(returned)
    assert relay._proc.returncode == 0
    assert relay.stats() == stats  # the counts as they were when it stopped


def test_the_relay_refuses_a_loss_outside_0_1():
    out = subprocess.run([sys.executable, "-m", "tests.lossy_relay", "--dest", "9", "--loss", "1.5"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--loss must be within 0..1" in out.stderr
    with pytest.raises(RuntimeError, match="did not start"):
        LossyRelay(9, -0.1)
