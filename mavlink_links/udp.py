"""UDP links: one socket and one MAVLink parser each, with who may speak on it."""

from __future__ import annotations

import errno
import socket
import time
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from mavlink_links.codec import fast_decode, frame_message, frame_msgid, split_frames
from mavlink_links.ids import GCS_COMPID, GCS_SYSID
from mavlink_links.signing import enable_signing


def quiet_gc() -> None:
    """Keep the cyclic garbage collector out of a real-time loop: freeze what start-up built and
    collect rarely (reference counting frees the per-message objects); its full passes were
    the multi-millisecond outliers of the state-to-command latency."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(100_000, 50, 1000)


REHEARSAL_LEAD_S = 0.0015
"""A real-time loop rehearses its step this long before the next datagram is due."""
REHEARSAL_MIN_PERIOD_S = 0.005
"""Datagrams further apart than this are real time; lockstep ones come back to back, already warm."""


def rehearsal_due(last_arrival: float | None, period_s: float | None) -> float | None:
    """When (``last_arrival``'s clock) a loop that sleeps between periodic datagrams should
    rehearse its next step, so the datagram meets its code and data in the CPU's caches: the
    rehearsal lead before the next is due; None before two have come or in lockstep.

    Measured on the 2-core host in real time (20 Hz): the companion's step took 300-370 us of
    CPU from cold against 225-240 us after a rehearsal (its inference alone 45 against 22 us),
    and the state-to-command latency p50 fell from 0.51 to 0.37-0.39 ms."""
    if last_arrival is None or period_s is None or period_s < REHEARSAL_MIN_PERIOD_S:
        return None
    return last_arrival + period_s - REHEARSAL_LEAD_S


def free_udp_port() -> int:
    """A UDP port on loopback that is free right now (for tests and ``--port 0``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PortInUseError(OSError):
    """A UDP port another process already holds: an error, never a silently shared port."""


def _bind(sock: socket.socket, host: str, port: int, name: str) -> None:
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(errno.EADDRINUSE, f"{name}: UDP port {port} on {host} is in use "
                                                   "(another vehicle, companion or ground station?)") from None
        raise


@dataclass
class UdpLink:
    """One UDP socket and one MAVLink parser: bound (listen) or aimed at a peer (send-to).

    A bound link answers whoever last sent to it a message it trusts; a send-to link also
    receives the replies that come back to its ephemeral port (like pymavlink's udpout / PX4's
    GCS link).  Each received message carries ``src_addr``, the datagram's sender.
    """

    name: str
    mav: mavlink.MAVLink
    sock: socket.socket
    peer: tuple[str, int] | None = None
    learn_peer: bool = False
    """Bound links answer whoever last sent them a trusted, valid message..."""
    lock_peer: bool = False
    """...unless locked: then only the first such peer is heard, until it has been silent for
    ``unlock_after_s`` (it restarted: a new process speaks from a new port) or :meth:`unlock`."""
    unlock_after_s: float | None = None
    trusted: tuple[int, int] | None = None
    """(sysid, compid) of the only sender whose messages are accepted; others are dropped
    (counted in ``foreign``).  None: anyone (ground-station links)."""
    foreign: int = 0
    sent: int = 0
    received: int = 0
    bad: int = 0
    last_rx_wall: float = 0.0
    last_peer_wall: float = 0.0
    last_datagram: bytes = b""
    """The latest datagram accepted: :meth:`warm_decode` decodes it again."""

    @classmethod
    def listen(cls, name: str, port: int, mav: mavlink.MAVLink, host: str = "127.0.0.1", **kw) -> UdpLink:
        """Bind ``port`` (a port in use is a :class:`PortInUseError`, not a shared socket)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        _bind(sock, host, port, name)
        sock.setblocking(False)
        return cls(name, mav, sock, learn_peer=True, **kw)

    @classmethod
    def send_to(cls, name: str, port: int, mav: mavlink.MAVLink, host: str = "127.0.0.1", **kw) -> UdpLink:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        return cls(name, mav, sock, peer=(host, port), **kw)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg) -> None:
        if self.peer is None:
            return
        buf = frame_message(self.mav, msg)
        try:
            self.sock.sendto(buf, self.peer)
            self.sent += 1
        except (BlockingIOError, ConnectionRefusedError, OSError):
            pass  # nobody listening, or the buffer is full: UDP drops it, as a radio would

    def send_batch(self, msgs) -> None:
        """Several messages in one datagram (one syscall, one wake-up at the peer); MAVLink parsers
        are stream parsers, so pymavlink, MAVProxy and MAVSDK all read them."""
        if self.peer is None or not msgs:
            return
        buf = b"".join(frame_message(self.mav, m) for m in msgs)
        try:
            self.sock.sendto(buf, self.peer)
            self.sent += len(msgs)
        except (BlockingIOError, ConnectionRefusedError, OSError):
            pass

    def send_raw(self, buf: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(buf, self.peer)
            except OSError:
                pass

    def _peer_locked(self, now: float) -> bool:
        if not (self.lock_peer and self.learn_peer and self.peer is not None):
            return False
        if self.unlock_after_s is not None and now - self.last_peer_wall > self.unlock_after_s:
            self.peer = None  # the peer went silent: whoever speaks next (trusted) takes over
            return False
        return True

    def _accept(self, msgs: list, addr, now: float, out: list) -> None:
        """Keep the trusted messages of one datagram; learn the peer from them."""
        good = False
        for m in msgs:
            if self.trusted is not None and (m.get_srcSystem(), m.get_srcComponent()) != self.trusted:
                self.foreign += 1
                continue
            m.src_addr = addr
            out.append(m)
            good = True
        if good:
            self.received += len(msgs)
            self.last_rx_wall = now
            if self.learn_peer:
                self.peer = addr
                self.last_peer_wall = now
            elif self.peer is not None and addr == self.peer:
                self.last_peer_wall = now

    def receive(self, max_datagrams: int = 64, only: frozenset[int] | None = None) -> list:
        """Every complete, valid, trusted message waiting (bad bytes are counted and dropped).

        ``only``: message ids worth decoding; other well-formed MAVLink 2 frames are skipped
        before anything decodes them (the hot loop's telemetry it does not need); a datagram
        that is not a clean run of MAVLink 2 frames goes whole to pymavlink, which judges it.
        """
        out: list = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            now = time.monotonic()
            if self._peer_locked(now) and addr != self.peer:
                self.foreign += 1
                continue
            frames = split_frames(data)
            if only is not None and frames is not None:
                frames = [f for f in frames if frame_msgid(f) in only]
                if not frames:
                    continue
            if frames is not None and self.mav.signing.secret_key is None:
                fast = [fast_decode(f) for f in frames]
                if all(m is not None for m in fast):  # the hot loop's datagrams: all fast
                    self.last_datagram = data
                    self._accept(fast, addr, now, out)
                    continue
            if frames is not None and only is not None:
                data = b"".join(frames)  # the frames worth decoding
            # over UDP a frame never spans datagrams: each one is parsed from a clean state, so a
            # truncated frame cannot swallow the next, valid datagram
            self._reset_parser()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises assorted errors on hostile input
                self.bad += 1
                self._reset_parser()
                continue
            valid = [m for m in msgs if m.get_type() != "BAD_DATA"]
            self.bad += len(msgs) - len(valid)
            self._accept(valid, addr, now, out)
        return out

    def warm_decode(self) -> int:
        """Decode the latest fast datagram again, changing nothing (no counters, no peer): a dry
        run of the receive path, so that the next state meets it in the CPU's caches (the
        real-time loops' warm-up, policy.companion / firmware_bridge.vehicle); how many frames."""
        frames = split_frames(self.last_datagram) or ()
        return sum(fast_decode(f) is not None for f in frames)

    def _reset_parser(self) -> None:
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    def unlock(self) -> None:
        """Forget the locked peer (e.g. the simulator was lost and may come back elsewhere)."""
        self.peer = None

    def close(self) -> None:
        self.sock.close()


def connect(url: str, source_system: int = GCS_SYSID, source_component: int = GCS_COMPID,
            key: bytes | None = None, **kwargs):
    """pymavlink connection (``udpin:127.0.0.1:14550`` listens where the vehicle sends)."""
    conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component,
                                      dialect="common", **kwargs)
    conn.mav.robust_parsing = True
    if key is not None:
        enable_signing(conn.mav, key)
    return conn
