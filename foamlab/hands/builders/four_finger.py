"""The paper's four-finger validation hand (Sec. V-B), built from scratch: a square palm
with a tapered finger rising from the middle of each edge (manifold3d), TetGen's tets, and
ten tendons snapped to surface nodes (the paper's node-bound tendons).

    foamlab hands build --hand four_finger

rebuilds the shipped ``data/four_finger.json`` exactly (:func:`build`).
"""
from __future__ import annotations

import numpy as np
import trimesh
import manifold3d as mf

from foamlab.hands.assembly import surface_nodes
from foamlab.hands.meshing import tetrahedralize
from foamlab.model.hand import Hand

__all__ = ["surface", "build", "route_tendon", "EDGE_LENGTH", "SHIPS_SURFACE"]

#: default surface edge length of :func:`build` (m)
EDGE_LENGTH = 0.03
#: the shipped hand was meshed from this module's own surface (no ``_surface.npz`` in data/)
SHIPS_SURFACE = False

# Geometry of the validation hand (metres): a square palm with one finger rising from
# the middle of each edge, all four curling toward the centre when their flexors pull.
PALM_HALF = 0.035
PALM_HEIGHT = 0.020
FINGER_LENGTH = 0.080
FINGER_BASE = (0.016, 0.018)   # radial depth, tangential width at the base
FINGER_TIP = (0.012, 0.014)    # ... at the tip (the fingers taper)
FINGER_DIRECTIONS = {"finger1": (1, 0), "finger2": (0, 1), "finger3": (-1, 0), "finger4": (0, -1)}


def _finger_hull_points(direction):
    """Corner points of one tapered finger with a chamfered tip (convex). The outer
    face stays flush with the palm's side; the finger tapers on its inner face."""
    d = np.array([direction[0], direction[1], 0.0])
    t = np.array([-direction[1], direction[0], 0.0])
    z0, z1 = PALM_HEIGHT - 0.002, PALM_HEIGHT + FINGER_LENGTH
    pts = []
    for (depth, width), z, inset in [(FINGER_BASE, z0, 0.0), (FINGER_TIP, z1 - 0.006, 0.0),
                                     ((0.008, 0.010), z1, 0.002)]:
        for radial in (PALM_HALF - inset, PALM_HALF - inset - depth):
            for st in (-1, 1):
                pts.append(radial * d + st * width / 2 * t + [0, 0, z])
    return np.array(pts)


def surface(edge_length: float = 0.006) -> trimesh.Trimesh:
    """Watertight surface of the four-finger hand (palm + four tapered fingers).

    Example
    -------
    >>> surface().is_watertight
    True
    """
    palm = mf.Manifold.cube((2 * PALM_HALF, 2 * PALM_HALF, PALM_HEIGHT), center=False) \
        .translate((-PALM_HALF, -PALM_HALF, 0.0))
    solid = palm
    for direction in FINGER_DIRECTIONS.values():
        solid = solid + mf.Manifold.hull_points(_finger_hull_points(direction))
    solid = solid.refine_to_length(edge_length)
    mesh = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                           process=True)


def route_tendon(nodes, candidates, waypoints, spacing=0.005):
    """Snap a polyline through ``waypoints`` to mesh nodes, about every ``spacing`` m.

    Returns the ordered node path (no node twice in a row).

    Example
    -------
    >>> X = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0.]])
    >>> route_tendon(X, np.arange(3), [[0, 0, 0], [0.02, 0, 0]]).tolist()
    [0, 1, 2]
    """
    waypoints = np.asarray(waypoints, float)
    samples = [waypoints[0]]
    for p, q in zip(waypoints[:-1], waypoints[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(q - p) / spacing)))
        samples += [p + (q - p) * s for s in np.linspace(0, 1, n + 1)[1:]]
    cand = np.asarray(candidates)
    path = []
    for s in samples:
        node = int(cand[np.argmin(np.linalg.norm(nodes[cand] - s, axis=1))])
        if node not in path:
            path.append(node)
    return np.array(path)


def build(max_volume: float = 2e-7, edge_length: float = EDGE_LENGTH, open_slivers: bool = False,
          shape=None) -> Hand:
    """Mesh and rig the paper's validation hand (Section V-B) from scratch.

    With the defaults this rebuilds the shipped ``data/four_finger.json`` exactly:
    TetGen's nodes as they are, with a few slivers (smallest dihedral angle 2.2
    degrees). ``open_slivers=True`` moves 89 nodes by up to 2.5 mm to open them (15.1
    degrees, same tets). Measured at 20 random activations, that moves the fingertips
    by 0.7 mm on average (2.2 mm at most), against 8.3 mm between this mesh and one
    with three times the nodes: the slivers are not what limits the model's accuracy,
    so the shipped hand (and every result recorded with it) is kept.

    Ten tendons: a flexor (inner face) and an extensor (outer face) along each finger,
    plus ``finger1_left`` / ``finger1_right`` on the sides of finger 1 for
    abduction/adduction. The palm's bottom face is pinned; each fingertip is the set
    of surface nodes within 4 mm of its finger's top. ``shape`` meshes another surface
    instead of :func:`surface` (the builder protocol's argument; the shipped hand uses its own).
    """
    nodes, tets, quality = tetrahedralize(surface(edge_length) if shape is None else shape,
                                          max_volume=max_volume,
                                          min_ratio=1.5, min_dihedral=15.0, open_slivers=open_slivers)
    skin = surface_nodes(nodes, tets)
    z_top = PALM_HEIGHT + FINGER_LENGTH
    pins = np.nonzero(nodes[:, 2] < 1e-6)[0]
    tendons, fingertips = {}, {}
    for name, (dx, dy) in FINGER_DIRECTIONS.items():
        d = np.array([dx, dy, 0.0])
        t = np.array([-dy, dx, 0.0])
        c = PALM_HALF - FINGER_BASE[0] / 2
        inner_base = (PALM_HALF - FINGER_BASE[0]) * d
        inner_tip = (PALM_HALF - FINGER_TIP[0]) * d
        outer = PALM_HALF * d
        tip_z = z_top - 0.007
        tendons[f"{name}_flexor"] = route_tendon(nodes, skin, [
            inner_tip + [0, 0, tip_z], inner_base + [0, 0, PALM_HEIGHT + 0.002],
            inner_base - 0.010 * d + [0, 0, PALM_HEIGHT]])
        tendons[f"{name}_extensor"] = route_tendon(nodes, skin, [
            outer + [0, 0, tip_z], outer + [0, 0, 0.006]])
        if name == "finger1":
            for side, sign in (("left", 1), ("right", -1)):
                half_tip = FINGER_TIP[1] / 2
                half_base = FINGER_BASE[1] / 2
                tendons[f"{name}_{side}"] = route_tendon(nodes, skin, [
                    c * d + sign * half_tip * t + [0, 0, tip_z],
                    c * d + sign * half_base * t + [0, 0, PALM_HEIGHT + 0.002],
                    c * d + sign * (half_base + 0.008) * t + [0, 0, PALM_HEIGHT]])
        in_finger = (nodes[skin] @ d > c - FINGER_BASE[0]) & (nodes[skin, 2] > z_top - 0.004)
        fingertips[name] = skin[in_finger]
    order = [f"finger{i}_{k}" for i in range(1, 5) for k in ("flexor", "extensor")] + \
        ["finger1_left", "finger1_right"]
    tendons = {k: tendons[k] for k in order}
    return Hand.from_arrays(nodes, tets, pins=pins, tendons=tendons, fingertips=fingertips,
                            metadata={"name": "four_finger",
                                      "description": "Non-anthropomorphic four-finger foam hand of "
                                                     "Schlagenhauf et al. 2018, Sec. V-B (procedural)",
                                      "units": "m",
                                      "built_by": "foamlab.hands.build_four_finger",
                                      "max_volume": max_volume, "edge_length": edge_length,
                                      "open_slivers": open_slivers,
                                      "mesh_quality": str(quality),
                                      # each finger rises along z and curls toward the palm's centre
                                      "finger_frames": {n: {"axis": [0.0, 0.0, 1.0],
                                                            "palm": [float(-dx) or 0.0, float(-dy) or 0.0, 0.0]}
                                                        for n, (dx, dy) in FINGER_DIRECTIONS.items()}})
