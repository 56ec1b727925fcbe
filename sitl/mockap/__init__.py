"""mockap: a pymavlink stand-in for a PX4 or ArduPilot Copter flight controller.

Modules (each owns one concern; only ``link`` and ``cli`` touch sockets):

* ``mav``        -- the pymavlink dialect (MAVLink 2, ardupilotmega) and constants.
* ``kinematics`` -- the pure vehicle model (velocity/attitude/body-rate responses, ground).
* ``modes``      -- the PX4 and ArduPilot flavours: mode names, custom-mode encoding.
* ``params``     -- the parameter table and the parameter protocol encoding.
* ``setpoints``  -- decoding SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET by each
                    autopilot's rules.
* ``autopilot``  -- the flight controller: mode machine, commands, failsafes, telemetry.
* ``link``       -- UDP links, message routing and the I/O fault injection.
* ``faults``     -- parsing and timing of the command-line fault schedule.
* ``records``    -- the ground-truth CSV and the received-command JSON log.
* ``cli``        -- argument parsing and the single-threaded event loop.
"""
