"""The hands: the shipped catalogue and how hands are made (chapter README: ``foamlab/hands/README.md``).

``foamlab.hands.four_finger()``, ``anthropomorphic()``, ``gripper()``, ``three_finger()``,
``get(spec)`` and ``from_surface(...)`` are the catalogue (:mod:`~foamlab.hands.catalogue`);
:mod:`~foamlab.hands.meshing` turns surfaces into tet meshes, :mod:`~foamlab.hands.surfaces`
makes smooth procedural surfaces, :mod:`~foamlab.hands.scans` brings in your own scan,
:mod:`~foamlab.hands.builders` holds one module per shipped hand and
:mod:`~foamlab.hands.build` rebuilds their files.
"""
from foamlab.hands.catalogue import *  # noqa: F401,F403  (the catalogue is the chapter's face)
from foamlab.hands.catalogue import __all__ as _catalogue_all
from foamlab.hands import assembly, build, builders, catalogue, meshing, scans, surfaces

__all__ = list(_catalogue_all) + ["assembly", "build", "builders", "catalogue", "meshing", "scans", "surfaces"]
