"""The vehicle's firmware: MAVLink identity, telemetry, arming, modes, parameters, setpoint
checks, signing, failsafe, routing; and its own classical controller (the baseline)."""
