"""The hot-loop codec against pymavlink, message by message: every message the processes frame
with ``Encoded``/``pack_fast`` is byte-identical to pymavlink's, and every message the codec
decodes reads back exactly what pymavlink reads."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from mavlink_links import FAST_TYPES, Encoded, fast_decode, mavlink, new_mav, pack_fast

M = mavlink
FRAMED = [M.MAVLink_actuator_output_status_message, M.MAVLink_attitude_message, M.MAVLink_attitude_quaternion_message,
          M.MAVLink_extended_sys_state_message, M.MAVLink_global_position_int_message,
          M.MAVLink_hil_actuator_controls_message, M.MAVLink_hil_state_quaternion_message,
          M.MAVLink_home_position_message, M.MAVLink_local_position_ned_message, M.MAVLink_odometry_message,
          M.MAVLink_position_target_local_ned_message, M.MAVLink_servo_output_raw_message,
          M.MAVLink_set_actuator_control_target_message, M.MAVLink_sys_status_message]
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}


def sample_fields(cls, rng: random.Random, zeros: bool = False) -> list:
    """Field values in constructor order: random (float32-exact) or all zero (the truncation case)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))

    def one(kind: str):
        if zeros:
            return 0.0 if kind in ("float", "double") else 0
        if kind == "float":
            return float(np.float32(rng.uniform(-1e3, 1e3)))
        if kind == "double":
            return rng.uniform(-1e3, 1e3)
        lo, hi = INT_RANGES[kind]
        return rng.randint(lo, hi)

    out = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[name]
        out.append([one(kind) for _ in range(n)] if n else one(kind))
    return out


@pytest.mark.parametrize("cls", FRAMED, ids=lambda c: c.msgname)
@pytest.mark.parametrize("zeros", [False, True], ids=["random", "zeros"])
def test_framing_is_byte_identical_to_pymavlink(cls, zeros):
    rng = random.Random(cls.id)
    for _ in range(1 if zeros else 20):
        fields = sample_fields(cls, rng, zeros)
        ours, theirs = new_mav(1, 1), new_mav(1, 1)
        for k in range(3):  # each frame takes the link's next sequence number (pymavlink's send() does)
            theirs.seq = k
            assert Encoded(cls, *fields).pack(ours) == cls(*fields).pack(theirs)
            assert ours.seq == k + 1
        theirs.seq = 3
        assert pack_fast(ours, cls, *fields) == cls(*fields).pack(theirs)


def test_omitted_extension_fields_are_zero_as_in_pymavlink():
    fields = (5, 1, 2.0, 3.0)  # CAMERA_SETTINGS without its extensions
    full = (*fields, *([0] * (len(M.MAVLink_camera_settings_message.fieldnames) - len(fields))))
    assert Encoded(M.MAVLink_camera_settings_message, *fields).pack(new_mav(1, 1)) == \
        M.MAVLink_camera_settings_message(*full).pack(new_mav(1, 1))


@pytest.mark.parametrize("cls", list(FAST_TYPES.values()), ids=lambda c: c.msgname)
def test_decoding_reads_what_pymavlink_reads(cls):
    rng = random.Random(cls.id + 1)
    sender, reader = new_mav(1, 25), new_mav(1, 1)
    for _ in range(20):
        fields = sample_fields(cls, rng)
        if cls is M.MAVLink_odometry_message:
            fields[13] = [math.nan] * 21  # the simulator's covariances: NaN survives the codec
        frame = cls(*fields).pack(sender)
        fast, ref = fast_decode(frame), reader.decode(bytearray(frame))
        assert fast is not None and fast.get_type() == ref.get_type()
        assert (fast.get_srcSystem(), fast.get_srcComponent()) == (1, 25)
        for name in cls.fieldnames:
            a, b = getattr(fast, name), getattr(ref, name)
            assert np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True), name
        again = reader.decode(bytearray(fast.pack(new_mav(1, 1))))  # re-framed for another link
        assert again.get_srcComponent() == 1 and again.get_type() == ref.get_type()
        bad = bytearray(frame)
        bad[12] ^= 0xFF
        assert fast_decode(bytes(bad)) is None  # the CRC is checked
        assert fast_decode(frame[:-1]) is None  # and the length
