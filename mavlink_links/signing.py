"""MAVLink 2 signing: keys, and a signature check that a forged packet cannot poison."""

from __future__ import annotations

import hashlib
import struct
import time
import types

from pymavlink.dialects.v20 import common as mavlink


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


def enable_signing(mav: mavlink.MAVLink, key: bytes, link_id: int = 0, sign_outgoing: bool = True) -> None:
    """Sign outgoing packets and reject unsigned / wrongly signed / replayed incoming ones (no
    message is accepted unsigned)."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.timestamp = _now_signing_timestamp()
    mav.signing.allow_unsigned_callback = None
    mav.check_signature = types.MethodType(_safe_check_signature, mav)


def new_mav(source_system: int, source_component: int, key: bytes | None = None) -> mavlink.MAVLink:
    """A MAVLink 2 encoder/decoder that never raises on bad input (robust parsing)."""
    mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    if key is not None:
        enable_signing(mav, key)
    return mav
