"""The one module the processes share: MAVLink set-up, ids, ports, UDP links and signing.

Processes (simulator, firmware, companion, ground station) meet only over MAVLink; this is
where their common wire conventions live, one job a module:

- :mod:`mavlink_links.ids`: ports, identities, modes, the home, the wire's units;
- :mod:`mavlink_links.signing`: keys and a signature check a forged packet cannot poison;
- :mod:`mavlink_links.udp`: UDP links (who may speak, ports in use refused) and pymavlink
  connections for clients;
- :mod:`mavlink_links.codec`: the control loop's struct codec, byte-identical to pymavlink.

This file only re-exports.
"""

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_links.codec import (  # noqa: E402
    FAST_TYPES,
    Encoded,
    FastMessage,
    fast_decode,
    frame_message,
    frame_msgid,
    mavlink_crc,
    pack_fast,
    split_frames,
)
from mavlink_links.ids import (  # noqa: E402
    COMPANION_COMPID,
    DEFAULT_API_PORT,
    DEFAULT_GCS_PORT,
    DEFAULT_HIL_PORT,
    EARTH_RADIUS_M,
    FIRMWARE_COMPID,
    GCS_COMPID,
    GCS_SYSID,
    HIL_ARMED_FLAG,
    HOME_ALT_M,
    HOME_LAT_DEG,
    HOME_LON_DEG,
    NO_PLAN,
    PX4_MAIN_AUTO,
    PX4_MODES,
    SIM_COMPID,
    VEHICLE_SYSID,
    finite_odometry,
    hil_plan_to_pwm,
    hil_to_pwm,
    latlon_to_ned,
    mode_name,
    motor_command_fields,
    ned_to_latlon,
    pwm_to_hil,
    px4_custom_mode,
)
from mavlink_links.signing import enable_signing, new_mav, signing_key  # noqa: E402
from mavlink_links.udp import (  # noqa: E402
    PortInUseError,
    UdpLink,
    connect,
    free_udp_port,
    quiet_gc,
    rehearsal_due,
)

__all__ = [
    "mavlink", "mavutil", "PX4_MODES", "PX4_MAIN_AUTO", "px4_custom_mode", "mode_name", "pwm_to_hil",
    "hil_to_pwm", "hil_plan_to_pwm", "motor_command_fields", "finite_odometry", "NO_PLAN",
    "HOME_LAT_DEG", "HOME_LON_DEG", "HOME_ALT_M", "EARTH_RADIUS_M",
    "ned_to_latlon", "latlon_to_ned",
    "DEFAULT_HIL_PORT", "DEFAULT_GCS_PORT", "DEFAULT_API_PORT", "VEHICLE_SYSID",
    "FIRMWARE_COMPID", "SIM_COMPID", "COMPANION_COMPID", "GCS_SYSID", "GCS_COMPID", "HIL_ARMED_FLAG",
    "free_udp_port", "quiet_gc", "Encoded", "FastMessage", "FAST_TYPES", "pack_fast", "fast_decode", "frame_message",
    "frame_msgid",
    "split_frames", "mavlink_crc", "signing_key", "enable_signing", "new_mav", "UdpLink", "PortInUseError",
    "connect", "rehearsal_due",
]
