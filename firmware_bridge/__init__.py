"""The vehicle's firmware: MAVLink identity, telemetry, arming, modes, parameters, setpoint
checks, signing, failsafe, routing; and its own classical controller (the baseline).

Identity: sysid 1, compid 1, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 (MAVProxy and MAVSDK decode
flight modes only for PX4 and ArduPilot; PX4's custom-mode encoding is the one MAVSDK's
offboard/takeoff/land need).  Modes (PX4 main/sub mode, see ``MODES``):

============ ================================ ==========================================
mode         who flies                        what
============ ================================ ==========================================
POSCTL       firmware baseline (cascaded PID) hold / fly to the setpoint in force (our
                                              setpoint-driven position mode: no sticks)
OFFBOARD     companion (SAC) [CTRL_SRC=0]     fly the setpoint stream; needs a setpoint
                                              within COM_OF_LOSS_T to start, holds
                                              (AUTO.LOITER) when the stream stops
AUTO.LOITER  companion (SAC) [CTRL_SRC=0]     hold; MAV_CMD_DO_REPOSITION moves the hold
                                              point (setpoints are not flown here, as PX4)
AUTO.TAKEOFF firmware baseline                climb to MIS_TAKEOFF_ALT (or the command's),
                                              then AUTO.LOITER
AUTO.MISSION baseline (takeoff, landing),      the uploaded mission: the legs (a moving
             companion between [CTRL_SRC=0]   setpoint) and holds; :mod:`~.mission`
AUTO.RTL     firmware baseline                climb to RTL_RETURN_ALT, fly home, land
AUTO.LAND    firmware baseline                descend at LND_SPEED, touchdown, disarm
============ ================================ ==========================================

The loop and its parts: :mod:`firmware_bridge.vehicle`.
"""
