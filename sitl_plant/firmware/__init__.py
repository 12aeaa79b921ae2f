"""Real ArduCopter and PX4 firmware in the loop, the plant as their physics.

* :mod:`.processes`: where the SITL builds are, starting and stopping one instance;
* :mod:`.ardupilot_json`: ArduPilot's JSON physics interface (servo packets in, state out);
* :mod:`.px4_simulator`: PX4's ``simulator_mavlink`` (HIL_SENSOR/HIL_GPS out, HIL_ACTUATOR_CONTROLS in);
* :mod:`.tuning`: the parameters that fit a firmware to a vehicle of the system description;
* :mod:`.fleets`: the firmware vehicles as the plant schedules them (one clock, the MAVLink relay);
* ``files/``: the parameter and start-up files the plant fills in and passes to every instance.
"""

from .processes import ARDUCOPTER, COPTER_PARM, KINDS, PX4_DIR, SHARED, FirmwareNotFound, FirmwareSpec, parse_firmware

__all__ = ["ARDUCOPTER", "COPTER_PARM", "KINDS", "PX4_DIR", "SHARED", "FirmwareNotFound", "FirmwareSpec", "parse_firmware"]
