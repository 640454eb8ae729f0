"""The builders' shared step: a procedural hand from its surface (mesh, pins, fingertips,
finger frames and a routing designed on the skin).

:func:`assemble` is how the anthropomorphic hand, the gripper, the three-finger hand and a
scanned hand (:mod:`foamlab.hands.scans`) are made.
"""
from __future__ import annotations

import warnings

import numpy as np

from foamlab.hands.meshing import tetrahedralize
from foamlab.model.hand import Hand, boundary_faces
from foamlab.model.routing import Routing

__all__ = ["assemble", "surface_nodes"]


def surface_nodes(nodes, tets) -> np.ndarray:
    """The nodes on the mesh's boundary (sorted)."""
    return np.unique(boundary_faces(tets))


def assemble(name, surface, fingers, route, *, max_volume, min_ratio=1.5, min_dihedral=12.0,
             tip_radius=None, tip_points=None, description="", built_by="", patch_model="affine",
             **metadata) -> Hand:
    """A procedural hand from its surface: TetGen mesh, the wrist or base face (z = 0)
    pinned, fingertips, and a routing designed on the skin.

    ``fingers`` is {name: (base, axis, palm side, length)} (m, unit vectors): each
    fingertip is the set of surface nodes within 4 mm of base + length * axis along the
    axis and within 15 mm of it (or, with ``tip_radius``, within that distance of that
    point, or of ``tip_points[name]``); the axes and palm sides go into the hand file as its
    finger frames (:mod:`foamlab.model.anatomy`). ``route(routing)`` adds the tendons to an
    empty :class:`foamlab.model.routing.Routing` of the mesh (with ``patch_model``, see
    :mod:`foamlab.model.routing`). How the anthropomorphic hand, the gripper and the three-finger
    hand are built."""
    with warnings.catch_warnings(record=True) as caught:
        # slivers on the curved skin that cannot be opened: recorded in the hand file instead
        warnings.simplefilter("always", UserWarning)
        nodes, tets, quality = tetrahedralize(surface, max_volume=max_volume, min_ratio=min_ratio,
                                              min_dihedral=min_dihedral)
    on_skin = surface_nodes(nodes, tets)
    pins = np.nonzero(nodes[:, 2] < 1e-6)[0]
    if pins.size < 3:
        raise ValueError(f"the {name} surface has no flat face at z = 0 to pin")
    tips = {}
    for finger, (base, axis, _palm, length) in fingers.items():
        rel = nodes[on_skin] - base
        if tip_radius is not None:
            point = (tip_points or {}).get(finger, np.asarray(base) + length * np.asarray(axis))
            tips[finger] = on_skin[np.linalg.norm(nodes[on_skin] - point, axis=1) <= tip_radius]
        else:
            along = rel @ axis
            off_axis = np.linalg.norm(rel - along[:, None] * axis, axis=1)
            tips[finger] = on_skin[(along > length - 0.004) & (off_axis < 0.015)]
        if tips[finger].size == 0:
            raise ValueError(f"no surface node near the tip of {finger} (check its base, axis and length)")
    bare = Hand.from_arrays(nodes, tets, pins=pins, tendons={"_": pins[:2]}, fingertips=tips)
    routing = Routing(bare.nodes, bare.faces, bare.tets, patch_model=patch_model)
    route(routing)
    frames = {f: {"axis": [float(v) for v in axis], "palm": [float(v) for v in palm]}
              for f, (_base, axis, palm, _length) in fingers.items()}
    info = {"name": name, "description": description, "units": "m", "built_by": built_by,
            "max_volume": max_volume, "min_ratio": min_ratio, **metadata,
            "mesh_quality": str(quality), "finger_frames": frames}
    if caught:
        info["mesh_warnings"] = [str(w.message) for w in caught]
    hand = Hand.from_arrays(nodes, tets, pins=pins, tendons={"_": pins[:2]}, fingertips=tips, metadata=info)
    return hand.with_routing(routing)
