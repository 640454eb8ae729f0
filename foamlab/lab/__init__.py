"""The lab bench: glove, servos, data collection and teleoperation (chapter README: ``foamlab/lab/README.md``).

- :mod:`~foamlab.lab.hardware`: CyberGlove, Dynamixel / Maestro servos, and their emulators
- :mod:`~foamlab.lab.poses`: :class:`~foamlab.lab.poses.PoseSet`, the robot poses an operator imitates
- :mod:`~foamlab.lab.session`: :class:`~foamlab.lab.session.Session` (SQLite, loses nothing) and
  :func:`~foamlab.lab.session.collect`
- :mod:`~foamlab.lab.mapping`: :class:`~foamlab.lab.mapping.GloveMapping` (glove angles -> activations)
  and :func:`~foamlab.lab.mapping.evaluate_mapping`
- :mod:`~foamlab.lab.operator`: :class:`~foamlab.lab.operator.VirtualOperator`, a SYNTHETIC operator,
  :func:`~foamlab.lab.operator.synthetic_session` and :func:`~foamlab.lab.operator.compare_pose_sets`
- :mod:`~foamlab.lab.teleop`: :func:`~foamlab.lab.teleop.teleoperate`, the loop (and the command line)
- :mod:`~foamlab.lab.widgets`: notebook widgets for calibration, keyframes and loop rate

A motion's keyframes (:mod:`foamlab.model.keyframes`) are the model's: the design studio
records them and the bench plays them.
"""
from foamlab._util import require_extra

require_extra("lab", ["sklearn", "serial", "pandas", "ipywidgets", "anywidget"])

from foamlab.lab import hardware, teleop, widgets

__all__ = ["hardware", "teleop", "widgets"]
