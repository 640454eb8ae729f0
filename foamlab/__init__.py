"""foamlab: design, simulate and control tendon-driven soft foam robot hands.

A workbook reproducing and extending Schlagenhauf et al., "Control of Tendon-Driven
Soft Foam Robot Hands" (Humanoids 2018). One subpackage per chapter, from the bottom up:

- :mod:`foamlab.model`: material, hand, tendon routing and its embedding, finger frames
- :mod:`foamlab.sim`: energy kernels, the equilibrium solver, warm starts, processes
- :mod:`foamlab.hands`: the shipped hands, meshing, surfaces, scans and their builders
- :mod:`foamlab.view`: the 3D view, its scene and live solving
- :mod:`foamlab.design`: the design studio, posing, workspaces, motions, routing optimisation
- :mod:`foamlab.lab`: the lab bench (hardware, pose sets, sessions, glove mapping, teleoperation)
- :mod:`foamlab.validation`: the validation against motion capture, identification
- :mod:`foamlab.ik`: datasets, inverse-kinematics learners and their evaluation
- :mod:`foamlab.fabrication`: moulds, foam, sewing guides, servo sizing

>>> import foamlab
>>> hand = foamlab.hands.four_finger()
>>> sim = foamlab.Simulator(hand)
"""
import importlib as _importlib

from foamlab import hands
from foamlab.model.hand import Hand
from foamlab.model.material import Material
from foamlab.sim.simulator import Simulator, SolveResult, SolverError

__version__ = "0.1.0"

__all__ = ["Material", "Hand", "Simulator", "SolveResult", "SolverError", "hands", "model", "sim", "view",
           "design", "lab", "validation", "ik", "fabrication", "bench", "__version__"]

# the chapters above the simulator (widgets, scikit-learn, torch, Dask, pyserial) load on first use
_LAZY = {"model", "sim", "view", "design", "lab", "validation", "ik", "fabrication", "bench", "cli"}


def __dir__():
    # the lazily loaded chapters too, so tab completion finds them
    return sorted(set(globals()) | set(__all__) | _LAZY)


def __getattr__(name):
    if name in _LAZY:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'foamlab' has no attribute {name!r}")
