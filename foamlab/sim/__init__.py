"""Simulation: the static equilibrium of a tendon-driven foam hand (chapter README: ``foamlab/sim/README.md``).

- :mod:`~foamlab.sim.fem`: compiled kernels (Neo-Hookean tets, tendons, sparse assembly)
- :mod:`~foamlab.sim.simulator`: :class:`Simulator`, Newton statics with factor reuse
- :mod:`~foamlab.sim.warmstart`: guesses for a new equilibrium from solved ones
- :mod:`~foamlab.sim.processes`: independent solves shared out to local processes
"""
from foamlab.sim import fem, processes, simulator, warmstart
from foamlab.sim.simulator import Simulator, SolveResult, SolverError

__all__ = ["Simulator", "SolveResult", "SolverError", "fem", "processes", "simulator", "warmstart"]
