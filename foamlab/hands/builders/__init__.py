"""The shipped hands' builders, one module per hand, behind one registry (:data:`BUILDERS`).

A builder is a module with

- ``EDGE_LENGTH``: the surface edge length (m) the shipped hand was built with;
- ``SHIPS_SURFACE``: whether ``data/`` holds the exact surface it was meshed from
  (``NAME_surface.npz``, read back by :func:`foamlab.hands.reproducible_surface`, so that a
  rebuild on another machine meshes the same float64 surface);
- ``surface(edge_length) -> trimesh.Trimesh``: its watertight surface;
- ``build(*, max_volume=..., edge_length=..., shape=None) -> Hand``: mesh (``shape``, or its
  own surface), pins, fingertips, finger frames and routing.

``foamlab hands build`` rebuilds a hand from here; :func:`~foamlab.hands.assembly.assemble` is the step the
procedural builders share (:mod:`foamlab.hands.assembly`).

>>> sorted(BUILDERS)
['anthropomorphic', 'four_finger', 'gripper', 'three_finger']
>>> BUILDERS["gripper"].SHIPS_SURFACE
True
"""
from foamlab.hands.builders import anthropomorphic, four_finger, gripper, three_finger

__all__ = ["BUILDERS"]

#: every shipped hand's builder, by the hand's name (the catalogue's names)
BUILDERS = {"four_finger": four_finger, "anthropomorphic": anthropomorphic, "gripper": gripper,
            "three_finger": three_finger}
