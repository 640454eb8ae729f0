"""The lab bench: glove, servos, data collection and teleoperation (chapter README: ``foamlab/lab/README.md``).

- :mod:`~foamlab.lab.hardware`: CyberGlove, Dynamixel / Maestro servos, and their emulators
- :mod:`~foamlab.lab.teleop`: pose sets, sessions, the glove mapping, teleoperation
- :mod:`~foamlab.lab.widgets`: notebook widgets for calibration, keyframes and loop rate

A motion's keyframes (:mod:`foamlab.model.keyframes`) are the model's: the design studio
records them and the bench plays them.
"""
from foamlab.lab import hardware, teleop, widgets

__all__ = ["hardware", "teleop", "widgets"]
