"""Validation against motion capture (chapter README: ``foamlab/validation/README.md``).

- :mod:`~foamlab.validation.compare`: the paper's protocol, measurements, simulation, Figs. 6-7
  (its names are this package's: ``foamlab.validation.Protocol``, ``...measure``, ...)
- :mod:`~foamlab.validation.mocap`: C3D / Vicon CSV trials in and out
- :mod:`~foamlab.validation.markers`: the marker model and the paper's fingertip estimate
- :mod:`~foamlab.validation.registration`: lab markers into the hand's frame (Kabsch, ICP)
- :mod:`~foamlab.validation.identify`: fit the simulator's parameters to measurements
- :mod:`~foamlab.validation.virtual_lab`: a SYNTHETIC capture of a simulated "physical" hand
"""
from foamlab._util import require_extra

require_extra("validation", ["ezc3d", "matplotlib", "tqdm"])

from foamlab.validation.compare import *  # noqa: F401,F403
from foamlab.validation import compare, identify, mocap, protocol, virtual_lab
from foamlab.validation.compare import __all__ as _compare_all

__all__ = list(_compare_all) + ["compare", "identify", "mocap", "protocol", "virtual_lab"]
