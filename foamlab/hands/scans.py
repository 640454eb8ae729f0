"""Your own hand from a scanned or CAD surface (paper Sec. VI-B: the anthropomorphic
hand's surface came from ~50 phone photos in Autodesk ReMake, then TetGen).

:func:`from_surface` takes an STL/OBJ/PLY file (or a trimesh) in any units and pose, and
makes a simulation-ready :class:`foamlab.Hand`:

1. **repair** what can safely be repaired: duplicate vertices merged, degenerate and
   duplicate faces dropped, winding and normals made consistent, holes of at most
   ``max_hole_edges`` boundary edges filled (a scan's small gaps). Anything else (large
   holes, several separate pieces, faces crossing each other) is refused with an error
   that says what is wrong and where;
2. **scale and orient**: the wrist plane (a point and the normal pointing into the hand)
   becomes z = 0 with the hand above it, the given finger direction becomes +z and the
   palm normal +y; anything below the wrist plane (a forearm) is cut off and the cut is
   capped;
3. **mesh** with TetGen, **pin** the wrist face, mark each fingertip (surface nodes within
   ``tip_radius`` of the point given), and
4. **route** a starting design from the presets: a flexor up the palm side and an
   extensor up the back of each finger (from its tip for 45 % of the tip's height above the
   wrist), for the design studio (notebook 07) to refine.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
import manifold3d as mf

from foamlab.hands.assembly import assemble
from foamlab.hands.meshing import as_trimesh, crossing_faces

__all__ = ["repair", "orient", "from_surface"]

SUFFIXES = (".stl", ".obj", ".ply", ".off")


def _load(surface) -> trimesh.Trimesh:
    if isinstance(surface, (str, Path)) and Path(surface).suffix.lower() not in SUFFIXES:
        raise ValueError(f"{Path(surface).name}: a surface is an STL, OBJ, PLY or OFF file, "
                         f"not {Path(surface).suffix or 'a file without a suffix'}")
    return as_trimesh(surface)


def repair(surface, max_hole_edges: int = 12):
    """(repaired trimesh, list of what was done). Refuses (ValueError) what it cannot
    safely repair.

    Example
    -------
    >>> ball = trimesh.creation.icosphere(2, radius=20.0)
    >>> holed = trimesh.Trimesh(ball.vertices, ball.faces[1:])          # one triangle missing
    >>> fixed, done = repair(holed)
    >>> fixed.is_watertight, done[-1]
    (True, 'filled 1 hole(s) (3 boundary edges)')
    """
    mesh = _load(surface)
    done = []
    n_vertices, n_faces = len(mesh.vertices), len(mesh.faces)
    mesh.merge_vertices()
    if len(mesh.vertices) < n_vertices:
        done.append(f"merged {n_vertices - len(mesh.vertices)} duplicate vertices")
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    if len(mesh.faces) < n_faces:
        done.append(f"dropped {n_faces - len(mesh.faces)} degenerate or duplicate faces")
    mesh.remove_unreferenced_vertices()
    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        sizes = sorted((len(p.faces) for p in pieces), reverse=True)
        raise ValueError(f"the surface has {len(pieces)} separate pieces (faces: {sizes[:5]}); a hand is one "
                         f"piece: delete the stray ones (scan debris) or union them before meshing")
    if not mesh.is_watertight:
        boundary = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
        loops = _boundary_loops(mesh.edges_sorted[boundary])
        big = [len(loop) for loop in loops if len(loop) > max_hole_edges]
        if big:
            raise ValueError(f"the surface has {len(loops)} hole(s), {len(big)} of them larger than "
                             f"max_hole_edges={max_hole_edges} boundary edges ({sorted(big, reverse=True)[:5]}); "
                             f"close them in the scanning or CAD software (or raise max_hole_edges if a fan "
                             f"fill is good enough there)")
        trimesh.repair.fill_holes(mesh, use_fan=True)
        if not mesh.is_watertight:
            raise ValueError(f"filling the surface's {len(loops)} small hole(s) did not close it; repair it in "
                             f"the scanning or CAD software")
        done.append(f"filled {len(loops)} hole(s) ({len(boundary)} boundary edges)")
    if not mesh.is_winding_consistent or mesh.volume < 0:
        trimesh.repair.fix_normals(mesh)
        done.append("made the winding consistent, normals outward")
    return mesh, done


def _boundary_loops(edges) -> list:
    """Connected groups of boundary edges (each group a hole), as lists of vertices."""

    verts, inverse = np.unique(edges, return_inverse=True)
    inverse = inverse.reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(len(edges)), (inverse[:, 0], inverse[:, 1])), shape=(len(verts),) * 2)
    n, labels = connected_components(graph, directed=False)
    return [verts[labels == k].tolist() for k in range(n)]


def _unit(v, what):
    v = np.asarray(v, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.linalg.norm(v) > 0:
        raise ValueError(f"{what} must be a non-zero direction (three numbers), got {v.tolist()!r}")
    return v / np.linalg.norm(v)


def _point(v, what):
    v = np.asarray(v, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be a point (three numbers, in the surface's units), got {v.tolist()!r}")
    return v


#: a finger's axis is fitted to the surface within this distance (m) of its tip
FINGER_REACH = 0.035
#: the preset tendons run from the tip down the finger's axis for this fraction of the tip's
#: height above the wrist (a human finger's knuckle is at about half its tip's height)
PRESET_FRACTION = 0.45


def _finger_axis(mesh, tip):
    """(the end of the finger's centre line, its axis): the principal direction of the
    piece of surface within FINGER_REACH of a fingertip that holds it (connected through
    the mesh, so a neighbouring finger's skin is not counted), pointing to the tip."""

    vertices = mesh.vertices
    near = np.linalg.norm(vertices - tip, axis=1) <= FINGER_REACH
    edges = mesh.edges_unique[near[mesh.edges_unique].all(axis=1)]
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2)
    _, labels = connected_components(graph, directed=False)
    closest = int(np.argmin(np.linalg.norm(vertices - tip, axis=1)))
    near &= labels == labels[closest]
    region = vertices[near]
    if len(region) < 6:
        raise ValueError(f"too few surface vertices near the fingertip at {np.round(tip * 1e3, 1).tolist()} mm "
                         f"to find its finger's axis; is the surface that coarse?")
    centre = region.mean(axis=0)
    axis = np.linalg.svd(region - centre, full_matrices=False)[2][0]
    axis = axis if (tip - centre) @ axis > 0 else -axis
    return centre + ((tip - centre) @ axis) * axis, axis


def orient(wrist_point, wrist_normal, palm_normal, scale=1.0) -> np.ndarray:
    """The 4 x 4 transform from the surface's coordinates to foamlab's hand frame: the
    wrist point to the origin, the wrist normal (into the hand, toward the fingers) to
    +z, the palm normal (its part across the wrist normal) to +y, lengths times
    ``scale`` (e.g. 1e-3 for a file in millimetres).

    Example
    -------
    >>> T = orient((0, 0, 5.0), (1, 0, 0), (0, 0, 1), scale=1e-3)
    >>> np.round(trimesh.transform_points([[10.0, 0, 5]], T), 6).tolist()
    [[0.0, 0.0, 0.01]]
    """
    z = _unit(wrist_normal, "wrist normal")
    y = _unit(palm_normal, "palm normal")
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-6:
        raise ValueError("the palm normal is parallel to the wrist normal: it cannot say which side is the palm")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.vstack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = -scale * R @ _point(wrist_point, "wrist point")
    return T


def _cut_below_wrist(mesh):
    """(the part of a closed surface above z = 0, closed by a flat cap; how far the cut
    plane was moved, m). A cut can leave faces that touch (slivers where the plane grazes
    a vertex, or a flat face retriangulated into overlapping triangles); each try is
    checked, with manifold3d's trim and then trimesh's slice capped by earcut, and the
    plane is moved by up to 0.5 mm until one is clean."""
    for shift in (0.0, 2e-4, -2e-4, 5e-4, -5e-4):
        moved = mesh.copy()
        moved.vertices[:, 2] -= shift
        solid = mf.Manifold(mf.Mesh64(vert_properties=np.asarray(moved.vertices, np.float64),
                                      tri_verts=np.asarray(moved.faces, np.uint64)))
        trimmed = solid.trim_by_plane((0.0, 0.0, 1.0), 0.0).to_mesh64()
        tries = [lambda: trimesh.Trimesh(np.asarray(trimmed.vert_properties)[:, :3], np.asarray(trimmed.tri_verts),
                                         process=True),
                 lambda: trimesh.intersections.slice_mesh_plane(moved, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), cap=True,
                                                                engine="earcut")]
        for make in tries:
            cut = make()
            cut.merge_vertices()
            if cut.is_watertight and len(crossing_faces(cut.vertices, cut.faces)[0]) == 0:
                cut.vertices[:, 2] = np.maximum(cut.vertices[:, 2], 0.0)
                return cut, shift
    raise ValueError("cutting the surface at the wrist plane leaves faces that touch, even with the plane moved "
                     "by up to 0.5 mm; cut it in the scanning or CAD software and give the wrist plane on the cut")


def from_surface(surface, *, wrist, fingertips, palm_normal, scale: float = 1.0, name: str = "my_hand",
                 max_volume: float | None = None, tip_radius: float = 0.005, max_hole_edges: int = 12,
                 max_contraction: float = 0.3):
    """A :class:`foamlab.Hand` from your own surface (see the module's text).

    Parameters
    ----------
    surface : STL/OBJ/PLY/OFF path or trimesh.Trimesh, in its own units and pose.
    wrist : (point, normal) of the wrist plane, in the surface's coordinates; the normal
        points into the hand (toward the fingers). The surface is cut there and its
        wrist face pinned.
    fingertips : {name: point} in the surface's coordinates (e.g. picked in a viewer).
    palm_normal : the direction the palm faces (its flexor side), surface coordinates.
    scale : to metres (1e-3 for millimetres).
    max_volume : TetGen's largest tet, m^3 (default: a few thousand tets).
    tip_radius : surface nodes within this distance (m) of a fingertip point form it.
    max_hole_edges : holes up to this many boundary edges are filled; larger ones refused.
    max_contraction : of the preset tendons (a flexor and an extensor per finger).

    Example (the worked example of foamlab/hands/README.md: the shipped anthropomorphic surface,
    rescaled to millimetres, turned and with a small hole, as a scan might come)
    -------
    >>> from foamlab import hands
    >>> scan = trimesh.load(hands.DATA_DIR / "anthropomorphic.stl")
    >>> _ = scan.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    >>> _ = scan.apply_scale(1000.0)                              # now in mm, fingers along -y
    >>> scan = trimesh.Trimesh(scan.vertices, scan.faces[1:])     # and a small hole
    >>> hand = from_surface(scan, wrist=((0, 0, 0), (0, -1, 0)), palm_normal=(0, 0, 1), scale=1e-3,
    ...                     fingertips={"index": (34, -156, -1), "middle": (12, -168, -1)})
    >>> hand.n_tendons, hand.fingertip_names, bool(hand.nodes[:, 2].min() > -1e-9)
    (4, ['index', 'middle'], True)
    """
    mesh, done = repair(surface, max_hole_edges)
    if not (isinstance(wrist, (tuple, list)) and len(wrist) == 2):
        raise ValueError("wrist must be (point, normal): a point on the wrist plane and the normal into the hand")
    if not isinstance(fingertips, dict) or not fingertips:
        raise ValueError("fingertips must be a non-empty dict {name: point in the surface's coordinates}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive factor to metres (1e-3 for mm), got {scale!r}")
    T = orient(wrist[0], wrist[1], palm_normal, scale)
    mesh.apply_transform(T)
    z = mesh.vertices[:, 2]
    if z.max() <= 0.05 * np.ptp(z):
        raise ValueError("nothing of the surface lies above the wrist plane: does its normal point into the hand?")
    if z.min() < -1e-9:
        mesh, shift = _cut_below_wrist(mesh)
        done.append("cut off everything below the wrist plane and capped the cut"
                    + (f" (the plane moved by {shift * 1e3:+.1f} mm to cut cleanly)" if shift else ""))
    tips = {n: trimesh.transform_points([_point(p, f"fingertip {n!r}")], T)[0] for n, p in fingertips.items()}
    reach = {n: float(mesh.nearest.on_surface([p])[1][0]) for n, p in tips.items()}
    off = {n: round(d * 1e3, 1) for n, d in reach.items() if d > 2 * tip_radius}
    if off:
        raise ValueError(f"fingertip points {off} (mm) are not on the surface (after scaling); give points on "
                         f"the fingertips, in the surface's own units")
    palm_y = np.array([0.0, 1.0, 0.0])
    fingers = {}
    for n, p in tips.items():
        end, axis = _finger_axis(mesh, p)
        palm = palm_y - (palm_y @ axis) * axis
        length = PRESET_FRACTION * float(end[2]) / max(float(axis[2]), 0.2)
        fingers[n] = (end - length * axis, axis, palm / np.linalg.norm(palm), length, p)

    def route(routing):
        for n, (base, axis, palm, length, _tip) in fingers.items():
            start, end = base + (length - 0.006) * axis, base + 0.006 * axis
            for kind, side in (("flexor", palm), ("extensor", -palm)):
                routing.add_straight_tendon(f"{n}_{kind}", start, end, side, max_contraction=max_contraction)
        return routing

    if max_volume is None:
        max_volume = float(mesh.volume) / 2000
    frames = {n: f[:4] for n, f in fingers.items()}
    return assemble(name, mesh, frames, route, max_volume=max_volume, tip_radius=tip_radius,
                    tip_points={n: f[4] for n, f in fingers.items()},
                    built_by="foamlab.hands.scans.from_surface", description="a hand from a user's surface",
                    repairs=done, scale=scale)
