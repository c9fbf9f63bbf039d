"""The hot-loop codec: struct framing and decoding of the control loop's few messages.

pymavlink builds a Python object per field per message; the control loop's messages
(ODOMETRY, POSITION_TARGET_LOCAL_NED, SET_ACTUATOR_CONTROL_TARGET, HIL_ACTUATOR_CONTROLS)
are framed and read here with one struct call each, byte-identical to pymavlink
(tests/test_codec.py pins every message).  Signed links always go through pymavlink.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import mcrf4xx, x25crc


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
        return _signed_or_framed(mav, self._cls, self._payload, self.to_pymavlink)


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
        return _signed_or_framed(mav, self.cls, self.payload, lambda: self.cls(*self.fields))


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


def frame_message(mav: mavlink.MAVLink, msg) -> bytes:
    """``msg`` framed for ``mav``'s link with that link's next sequence number.

    pymavlink's ``msg.pack(mav)`` leaves the sequence to ``mav.send``, so packing its messages
    by hand repeats a number (ground stations count each repeat as lost frames); every frame
    of ours goes through here, whatever its kind, so each link counts its own sequence.
    """
    seq = mav.seq
    buf = msg.pack(mav)
    if mav.seq == seq:
        mav.seq = (seq + 1) % 256
    return buf


def pack_fast(mav: mavlink.MAVLink, cls, *fields) -> bytes:
    """Encode a message straight from its field values (pymavlink's ``fieldnames`` order),
    skipping the message object; signed links go through pymavlink."""
    return frame_message(mav, Encoded(cls, *fields))


def _signed_or_framed(mav: mavlink.MAVLink, cls, payload: bytes, as_pymavlink) -> bytes:
    """Signed links go through pymavlink (it signs); unsigned ones get our frame of the payload."""
    return as_pymavlink().pack(mav) if mav.signing.sign_outgoing else _frame(mav, cls, payload)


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
