"""Lab hardware: the CyberGlove, tendon servos, and emulators of all three.

Drivers open a serial device path (``/dev/ttyUSB0``) or any pyserial URL; the emulators
serve the same protocols on pseudo-terminals, so the same code runs with and without
hardware (the tests and CI always use the emulators). Protocol notes (byte layouts,
timeouts, safety): ``foamlab/hardware/PROTOCOLS.md``.
"""
from foamlab.lab.hardware.glove import CALIBRATION_POSES, SENSOR_NAMES, CyberGlove, CyberGloveEmulator, GloveCalibration, GloveDisconnected, GloveError, GloveRecord, GloveTimeout, GloveUnplugged, guided_calibration, sensor_names
from foamlab.lab.hardware.servos import DYNAMIXEL_LIMITS, MAESTRO_LIMITS, DynamixelServos, MaestroServos, ServoError, TendonCalibration
from foamlab.lab.hardware.emulators import DynamixelEmulator, MaestroEmulator, dynamixel_crc

__all__ = ["CyberGlove", "CyberGloveEmulator", "GloveCalibration", "GloveRecord", "GloveError",
           "GloveUnplugged", "GloveTimeout", "GloveDisconnected", "guided_calibration", "sensor_names",
           "SENSOR_NAMES", "CALIBRATION_POSES", "TendonCalibration", "MaestroServos", "DynamixelServos",
           "ServoError", "MAESTRO_LIMITS", "DYNAMIXEL_LIMITS", "MaestroEmulator", "DynamixelEmulator",
           "dynamixel_crc"]
