"""The one module the processes share: MAVLink set-up, ids, ports, UDP links and signing.

Processes (simulator, firmware, companion, ground station) meet only over MAVLink; this is
where their common wire conventions live.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import struct
import time
import types
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator.mavcrc import mcrf4xx, x25crc  # noqa: E402

# Ports (PX4 SITL defaults; all configurable, tests use free ones)
DEFAULT_HIL_PORT = 4560
"""The firmware listens here; the simulator sends its state here."""
DEFAULT_GCS_PORT = 14550
"""The vehicle sends to the ground station here (MAVProxy, QGC, ``uav gcs``)."""
DEFAULT_API_PORT = 14540
"""The vehicle sends to the companion / API here (``uav companion``, MAVSDK)."""

# The fixed home of the local NED frame (PX4 SITL's), for the integer-degree messages
# (HIL_STATE_QUATERNION, GLOBAL_POSITION_INT, HOME_POSITION); flat-earth around it.
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6378137.0


def ned_to_latlon(north: float, east: float) -> tuple[float, float]:
    """Local NED (m from home) -> latitude, longitude (deg), flat earth around home."""
    lat = HOME_LAT_DEG + math.degrees(north / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon

# Flight modes, PX4's encoding (MAVProxy and MAVSDK decode modes only for PX4 and ArduPilot):
# custom_mode = main mode << 16 | sub mode << 24.  The one table for firmware and clients.
PX4_MODES = {
    "POSCTL": (3, 0), "OFFBOARD": (6, 0), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.LAND": (4, 6),
}
PX4_MAIN_AUTO = 4


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(custom_mode: int) -> str:
    """PX4 custom mode -> our name (or 'PX4 main/sub' for one this vehicle does not have)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for name, (m, s) in PX4_MODES.items():
        if (m, s) == (main, sub):
            return name
    return f"PX4 {main}/{sub}"


def pwm_to_hil(pwm) -> list[float]:
    """HIL_ACTUATOR_CONTROLS.controls[0:4] = PWM / 100 in [0, 1] (the HIL wire's normalisation)."""
    return [float(p) / 100.0 for p in pwm]


def hil_to_pwm(controls) -> list[float]:
    """Inverse of :func:`pwm_to_hil`, clipped; non-finite values give 0 (motor idle)."""
    return [min(max(float(c), 0.0), 1.0) * 100.0 if math.isfinite(c) else 0.0 for c in controls[:4]]


# Identities
VEHICLE_SYSID = 1
FIRMWARE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
SIM_COMPID = mavlink.MAV_COMP_ID_USER1  # the simulator's HIL link
COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190

# Normalised actuator range on the wire: SET_ACTUATOR_CONTROL_TARGET.controls[0:4] carry the
# policy's action a in [-1, 1] (PWM = (a + 1) * 50, flightsim.constants.action_to_pwm);
# HIL_ACTUATOR_CONTROLS.controls[0:4] carry PWM / 100 in [0, 1].
HIL_ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def quiet_gc() -> None:
    """Keep the cyclic garbage collector out of a real-time loop: freeze what start-up built and
    collect rarely (reference counting frees the per-message objects); its full passes were
    the multi-millisecond outliers of the state-to-command latency."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(100_000, 50, 1000)


def free_udp_port() -> int:
    """A UDP port on loopback that is free right now (for tests and ``--port 0``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def signing_key(passphrase: str | bytes) -> bytes:
    """32-byte key from a passphrase, as MAVProxy's ``signing setup`` derives it (SHA-256)."""
    if isinstance(passphrase, bytes) and len(passphrase) == 32:
        return passphrase
    text = passphrase.decode() if isinstance(passphrase, bytes) else passphrase
    if not text:
        raise ValueError("empty signing passphrase")
    return hashlib.sha256(text.encode()).digest()


_SIGN_UNPACK = struct.Struct("<IH")


def _safe_check_signature(self, msgbuf, src_system: int, src_component: int) -> bool:
    """pymavlink's check with the HMAC verified BEFORE the stream timestamp is stored.

    pymavlink records a stream's timestamp before it verifies the signature, so one forged
    packet with a far-future timestamp locks the genuine sender out.  Here a packet that
    fails the HMAC changes no replay state.
    """
    signing = self.signing
    h = hashlib.new("sha256")
    h.update(signing.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = _SIGN_UNPACK.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    key = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(key)
    if last is not None:
        if timestamp <= last:
            return False  # replay
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False  # a new stream more than a minute in the past
    signing.stream_timestamps[key] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _now_signing_timestamp() -> int:
    """MAVLink signing time: 10 us units since 2015-01-01."""
    return int((time.time() - 1420070400) * 100_000)


def enable_signing(mav: mavlink.MAVLink, key: bytes, link_id: int = 0, sign_outgoing: bool = True,
                   allow_unsigned: tuple[int, ...] = ()) -> None:
    """Sign outgoing packets and reject unsigned / wrongly signed / replayed incoming ones.

    ``allow_unsigned``: message ids accepted unsigned (e.g. RADIO_STATUS); empty by default.
    """
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.timestamp = _now_signing_timestamp()
    allowed = frozenset(allow_unsigned)
    mav.signing.allow_unsigned_callback = (lambda _mav, msgid: msgid in allowed) if allowed else None
    mav.check_signature = types.MethodType(_safe_check_signature, mav)


def new_mav(source_system: int, source_component: int, key: bytes | None = None) -> mavlink.MAVLink:
    """A MAVLink 2 encoder/decoder that never raises on bad input (robust parsing)."""
    mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    if key is not None:
        enable_signing(mav, key)
    return mav


@dataclass
class UdpLink:
    """One UDP socket and one MAVLink parser: bound (listen) or aimed at a peer (send-to).

    A bound link answers whoever last sent to it; a send-to link also receives the replies
    that come back to its ephemeral port (like pymavlink's udpout / PX4's GCS link).
    """

    name: str
    mav: mavlink.MAVLink
    sock: socket.socket
    peer: tuple[str, int] | None = None
    learn_peer: bool = False
    """Bound links answer whoever last sent them a valid message..."""
    lock_peer: bool = False
    """...unless locked: then only the first peer is heard until :meth:`unlock` (a HIL link must
    not be taken over by whoever sends a well-formed packet)."""
    foreign: int = 0
    sent: int = 0
    received: int = 0
    bad: int = 0
    last_rx_wall: float = 0.0

    @classmethod
    def listen(cls, name: str, port: int, mav: mavlink.MAVLink, host: str = "127.0.0.1") -> UdpLink:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind((host, port))
        sock.setblocking(False)
        return cls(name, mav, sock, learn_peer=True)

    @classmethod
    def send_to(cls, name: str, port: int, mav: mavlink.MAVLink, host: str = "127.0.0.1") -> UdpLink:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        return cls(name, mav, sock, peer=(host, port))

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg) -> None:
        if self.peer is None:
            return
        buf = msg.pack(self.mav)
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
        buf = b"".join(m.pack(self.mav) for m in msgs)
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

    def receive(self, max_datagrams: int = 64, only: frozenset[int] | None = None) -> list:
        """Every complete, valid message waiting (bad bytes are counted and dropped).

        ``only``: message ids worth decoding; other well-formed MAVLink 2 frames are skipped
        before anything decodes them (the hot loop's telemetry it does not need); a datagram
        that is not a clean run of MAVLink 2 frames goes whole to pymavlink, which judges it.
        """
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if self.lock_peer and self.peer is not None and addr != self.peer:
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
                    out.extend(fast)
                    self.received += len(fast)
                    self.last_rx_wall = time.monotonic()
                    if self.learn_peer:
                        self.peer = addr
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
            good = False
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                good = True
                out.append(m)
            if good and self.learn_peer:
                self.peer = addr
            self.received += len(msgs)
            self.last_rx_wall = time.monotonic()
        return out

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


class FastMessage:
    """A decoded hot-loop message without pymavlink's per-message machinery (~10x cheaper).

    Only for unsigned MAVLink 2 frames on links without a signing key, and only for the few
    message types of the control loop (``FAST_TYPES``); the CRC (with CRC_EXTRA) is checked
    like pymavlink does.  ``pack`` re-frames the payload for another link.
    """

    __slots__ = ("_type", "_cls", "_payload", "_src", "__dict__")

    def __init__(self, cls, payload: bytes, src_system: int, src_component: int):
        self._cls = cls
        self._type = cls.msgname
        self._payload = payload
        self._src = (src_system, src_component)
        vals = cls.unpacker.unpack(payload)
        fields = self.__dict__
        for name, i, n in _decoding_plan(cls):
            fields[name] = list(vals[i:i + n]) if n else vals[i]

    def get_type(self) -> str:
        return self._type

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._src[0]

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._src[1]

    def to_pymavlink(self):
        return self._cls(*(getattr(self, f) for f in self._cls.fieldnames))

    def pack(self, mav) -> bytes:
        if mav.signing.sign_outgoing:
            return self.to_pymavlink().pack(mav)
        return _frame(mav, self._cls, self._payload)


_DECODING_PLANS: dict[type, tuple] = {}


def _decoding_plan(cls) -> tuple:
    """(field name, index in the unpacked tuple, array length or 0) in wire order."""
    plan = _DECODING_PLANS.get(cls)
    if plan is None:
        plan, i = [], 0
        for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
            plan.append((name, i, n))
            i += n or 1
        plan = _DECODING_PLANS[cls] = tuple(plan)
    return plan


FAST_TYPES = {cls.id: cls for cls in (mavlink.MAVLink_odometry_message,
                                      mavlink.MAVLink_position_target_local_ned_message,
                                      mavlink.MAVLink_set_actuator_control_target_message,
                                      mavlink.MAVLink_hil_actuator_controls_message)}


class Encoded:
    """An outgoing message as its encoded payload (struct-packed once from its field values,
    pymavlink's ``fieldnames`` order), framed per link with that link's sequence number:
    telemetry going to several links costs one encoding.  Signed links go through pymavlink."""

    __slots__ = ("cls", "fields", "payload")

    def __init__(self, cls, *fields):
        if len(fields) > len(cls.fieldnames):
            raise TypeError(f"{cls.msgname} takes {len(cls.fieldnames)} fields, got {len(fields)}")
        self.cls = cls
        self.fields = fields
        in_order, plan = _encoding_plan(cls)
        if in_order and len(fields) == len(cls.fieldnames):
            self.payload = cls.unpacker.pack(*fields)
            return
        flat = []
        n_given = len(fields)
        for i, n in plan:  # omitted trailing (extension) fields are 0
            if n:
                flat.extend(fields[i] if i < n_given else (0,) * n)
            else:
                flat.append(fields[i] if i < n_given else 0)
        self.payload = cls.unpacker.pack(*flat)

    def get_type(self) -> str:
        return self.cls.msgname

    def pack(self, mav: mavlink.MAVLink) -> bytes:
        if mav.signing.sign_outgoing:
            return self.cls(*self.fields).pack(mav)
        return _frame(mav, self.cls, self.payload)


_ENCODING_PLANS: dict[type, tuple[bool, tuple]] = {}


def _encoding_plan(cls) -> tuple[bool, tuple]:
    """(in order, plan): the plan is (index in ``fieldnames``, array length) per wire field;
    in order when the wire order is the constructor's and nothing is an array (a full set of
    fields is then one struct.pack)."""
    cached = _ENCODING_PLANS.get(cls)
    if cached is None:
        pos = {name: i for i, name in enumerate(cls.fieldnames)}
        plan = tuple((pos[name], n) for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        in_order = all(n == 0 for _, n in plan) and [i for i, _ in plan] == list(range(len(plan)))
        cached = _ENCODING_PLANS[cls] = (in_order, plan)
    return cached


def pack_fast(mav: mavlink.MAVLink, cls, *fields) -> bytes:
    """Encode a message straight from its field values (pymavlink's ``fieldnames`` order),
    skipping the message object; signed links go through pymavlink."""
    return Encoded(cls, *fields).pack(mav)


def _frame(mav: mavlink.MAVLink, cls, payload: bytes) -> bytes:
    """An unsigned MAVLink 2 frame from ``mav``'s identity and sequence (payload zero-truncated)."""
    payload = payload.rstrip(b"\x00") or b"\x00"
    msgid = cls.id
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                         msgid & 0xFFFF, msgid >> 16)
    body = header + payload
    crc = mavlink_crc(body[1:] + _CRC_EXTRA_BYTE[cls.crc_extra])
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(body) + 2
    return body + struct.pack("<H", crc)


_CRC_EXTRA_BYTE = [bytes([i]) for i in range(256)]

if mcrf4xx is not None:
    def mavlink_crc(data: bytes) -> int:
        """MAVLink's CRC-16/MCRF4XX of ``data`` (fastcrc's C routine, which pymavlink found)."""
        return mcrf4xx(data, 0xFFFF)
else:
    def mavlink_crc(data: bytes) -> int:
        """MAVLink's CRC-16/MCRF4XX of ``data`` (pymavlink's Python routine)."""
        return x25crc(data).crc


def frame_msgid(frame: bytes) -> int:
    """The 24-bit message id of a MAVLink 2 frame."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def fast_decode(frame: bytes):
    """A FastMessage for an unsigned v2 frame of a FAST_TYPES id with a good CRC; else None."""
    if len(frame) < 12 or frame[0] != 0xFD or frame[2] & 0x01:
        return None
    cls = FAST_TYPES.get(frame_msgid(frame))
    if cls is None:
        return None
    length = frame[1]
    if len(frame) != 12 + length:
        return None
    crc = frame[10 + length] | (frame[11 + length] << 8)
    if mavlink_crc(frame[1:10 + length] + _CRC_EXTRA_BYTE[cls.crc_extra]) != crc:
        return None
    payload = frame[10:10 + length]
    size = cls.unpacker.size
    if length > size:
        return None
    return FastMessage(cls, payload + b"\x00" * (size - length), frame[5], frame[6])


def split_frames(data: bytes) -> list[bytes] | None:
    """The MAVLink 2 frames of a datagram, or None if it is not a clean run of them."""
    frames = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != 0xFD or i + 10 > n:
            return None
        size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        if i + size > n:
            return None
        frames.append(data[i:i + size])
        i += size
    return frames


def connect(url: str, source_system: int = GCS_SYSID, source_component: int = GCS_COMPID,
            key: bytes | None = None, **kwargs):
    """pymavlink connection (``udpin:127.0.0.1:14550`` listens where the vehicle sends)."""
    conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component,
                                      dialect="common", **kwargs)
    conn.mav.robust_parsing = True
    if key is not None:
        enable_signing(conn.mav, key)
    return conn


__all__ = [
    "mavlink", "mavutil", "PX4_MODES", "PX4_MAIN_AUTO", "px4_custom_mode", "mode_name", "pwm_to_hil",
    "hil_to_pwm", "HOME_LAT_DEG", "HOME_LON_DEG", "HOME_ALT_M", "EARTH_RADIUS_M", "ned_to_latlon",
    "DEFAULT_HIL_PORT", "DEFAULT_GCS_PORT", "DEFAULT_API_PORT", "VEHICLE_SYSID",
    "FIRMWARE_COMPID", "SIM_COMPID", "COMPANION_COMPID", "GCS_SYSID", "GCS_COMPID", "HIL_ARMED_FLAG",
    "free_udp_port", "quiet_gc", "Encoded", "pack_fast",
    "signing_key", "enable_signing", "new_mav", "UdpLink", "connect",
]
