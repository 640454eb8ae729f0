"""A soft foam gripper: two opposing fingers on a base; pulling both flexors closes them.

The paper's fabrication makes "planar grippers" as well as hands (Sec. II). This one is
a rounded base block (64 x 30 x 16 mm, glued down by its bottom face, z = 0, pinned) with
two tapered fingers of 72 mm rising from it 44 mm apart, each narrowing at two joints.
Four tendons: a flexor on each finger's inner face (toward the other finger) and an
extensor on its outer face, each leaving the skin on the base's top face beside its
finger, where a tube takes it to its servo. A grasp is both flexors pulled together: the tips meet in the middle.

    foamlab hands build --hand gripper
"""
from __future__ import annotations

import numpy as np

from foamlab.hands import surfaces
from foamlab.hands.assembly import assemble
from foamlab.hands.catalogue import reproducible_surface

__all__ = ["FINGERS", "surface", "sdf", "build"]

BASE_CENTER, BASE_HALF, BASE_ROUNDING = (0.0, 0.0, 0.004), (0.032, 0.015, 0.012), 0.006
#: name: (base, axis, phalanx lengths, (radius at base, at tip)), metres; palm side: toward x = 0
FINGERS = {
    "left": ((-0.022, 0.0, 0.012), (0.0, 0.0, 1.0), (0.030, 0.024, 0.018), (0.0085, 0.0068)),
    "right": ((0.022, 0.0, 0.012), (0.0, 0.0, 1.0), (0.030, 0.024, 0.018), (0.0085, 0.0068)),
}
#: the surface's edge length (m) of the shipped hand
EDGE_LENGTH = 0.005
#: data/ holds the exact surface the shipped hand was meshed from (NAME_surface.npz)
SHIPS_SURFACE = True
BOUNDS = ((-0.045, -0.025, -0.001), (0.045, 0.025, 0.095))
MAX_CONTRACTION = {"flexor": 0.3, "extensor": 0.15}


def _palm_side(name):
    return np.array([1.0, 0.0, 0.0]) if name == "left" else np.array([-1.0, 0.0, 0.0])


def sdf():
    """The gripper's signed distance function (m; negative inside), cut flat at z = 0."""
    parts = [surfaces.rounded_box(BASE_CENTER, BASE_HALF, BASE_ROUNDING)]
    for name, (base, axis, lengths, radii) in FINGERS.items():
        parts.append(surfaces.finger(base, axis, lengths, radii, palm=_palm_side(name)))
    return surfaces.cut_below(surfaces.smooth_union(parts, 0.005), 0.0)


def surface(edge_length: float = EDGE_LENGTH):
    """Watertight surface of the gripper (trimesh, metres).

    Example
    -------
    >>> surface().is_watertight
    True
    """
    return surfaces.surface_from_sdf(sdf(), BOUNDS, edge_length)


def _frames():
    out = {}
    for name, (base, axis, lengths, _radii) in FINGERS.items():
        out[name] = (np.asarray(base, float), np.asarray(axis, float) / np.linalg.norm(axis),
                     _palm_side(name), float(sum(lengths)))
    return out


def _route(routing):
    for name, (b, u, palm, length) in _frames().items():
        tip, root = b + (length - 0.006) * u, b + 0.010 * u
        up = np.array([0.0, 0.0, 1.0])
        for kind, side in (("flexor", palm), ("extensor", -palm)):
            on_base = b + 0.007 * side - 0.004 * u            # on the base's top face beside the finger
            routing.add_skin_tendon(f"{name}_{kind}", [tip, root, on_base], side=[side, side, up],
                                    max_contraction=MAX_CONTRACTION[kind])
    return routing


def build(edge_length: float = EDGE_LENGTH, max_volume: float = 3e-7, shape=None):
    """Mesh and route the gripper (see the module's text); with the defaults this
    rebuilds the shipped ``data/gripper.json``. ``shape``: the surface to mesh, if already
    made (by ``surface(edge_length)``, through :func:`foamlab.hands.reproducible_surface`)."""
    if shape is None:
        shape = reproducible_surface("gripper", surface(edge_length))   # the shipped bits, if the same
    return assemble("gripper", shape, _frames(), _route, max_volume=max_volume,
                    built_by="foamlab.hands.builders.gripper.build", edge_length=edge_length,
                    description="Two-finger soft foam gripper (procedural; Schlagenhauf et al. 2018, "
                                "Sec. II: planar grippers)")
