"""foamlab: design, simulate and control tendon-driven soft foam robot hands.

A workbook reproducing and extending Schlagenhauf et al., "Control of Tendon-Driven
Soft Foam Robot Hands" (Humanoids 2018).

>>> import foamlab
>>> hand = foamlab.hands.four_finger()
>>> sim = foamlab.Simulator(hand)
"""
from .material import Material
from .hand import Hand
from .simulator import Simulator, SolveResult, SolverError
from . import hands, meshing, viz

__all__ = ["Material", "Hand", "Simulator", "SolveResult", "SolverError", "hands", "meshing", "viz"]
__version__ = "0.1.0"
