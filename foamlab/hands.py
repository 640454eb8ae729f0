"""Hand models, built procedurally: the paper's four-finger validation hand, an
anthropomorphic hand with an opposable thumb, a gripper and a three-finger hand; and
your own hand from a scanned surface (:func:`from_surface`).

:func:`four_finger` loads the shipped mesh from ``data/four_finger.json``;
:func:`build_four_finger` rebuilds it from scratch (surface with manifold3d,
tets with TetGen, tendons snapped to surface nodes), which is how that file was made.
:func:`anthropomorphic` loads ``data/anthropomorphic.json``, built by
:func:`foamlab.anthropomorphic.build` (smooth SDF surface, TetGen, a skin routing):

    python -m foamlab.build_hands --hand four_finger
    python -m foamlab.build_hands --hand anthropomorphic     # also gripper, three_finger, all
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from .hand import Hand, boundary_faces
from .meshing import tetrahedralize

__all__ = ["four_finger", "anthropomorphic", "gripper", "three_finger", "from_surface", "assemble", "build_four_finger", "four_finger_surface", "route_tendon", "available", "get",
           "shipped_surface", "reproducible_surface", "DATA_DIR"]

DATA_DIR = Path(__file__).resolve().parent.parent / "data"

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


def four_finger_surface(edge_length: float = 0.006) -> trimesh.Trimesh:
    """Watertight surface of the four-finger hand (palm + four tapered fingers).

    Example
    -------
    >>> four_finger_surface().is_watertight
    True
    """
    import manifold3d as mf

    palm = mf.Manifold.cube((2 * PALM_HALF, 2 * PALM_HALF, PALM_HEIGHT), center=False) \
        .translate((-PALM_HALF, -PALM_HALF, 0.0))
    solid = palm
    for direction in FINGER_DIRECTIONS.values():
        solid = solid + mf.Manifold.hull_points(_finger_hull_points(direction))
    solid = solid.refine_to_length(edge_length)
    mesh = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                           process=True)


def _surface_nodes(nodes, tets):
    return np.unique(boundary_faces(tets))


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


def build_four_finger(max_volume: float = 2e-7, edge_length: float = 0.03, open_slivers: bool = False) -> Hand:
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
    of surface nodes within 4 mm of its finger's top.
    """
    nodes, tets, quality = tetrahedralize(four_finger_surface(edge_length), max_volume=max_volume,
                                          min_ratio=1.5, min_dihedral=15.0, open_slivers=open_slivers)
    surface = _surface_nodes(nodes, tets)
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
        tendons[f"{name}_flexor"] = route_tendon(nodes, surface, [
            inner_tip + [0, 0, tip_z], inner_base + [0, 0, PALM_HEIGHT + 0.002],
            inner_base - 0.010 * d + [0, 0, PALM_HEIGHT]])
        tendons[f"{name}_extensor"] = route_tendon(nodes, surface, [
            outer + [0, 0, tip_z], outer + [0, 0, 0.006]])
        if name == "finger1":
            for side, sign in (("left", 1), ("right", -1)):
                half_tip = FINGER_TIP[1] / 2
                half_base = FINGER_BASE[1] / 2
                tendons[f"{name}_{side}"] = route_tendon(nodes, surface, [
                    c * d + sign * half_tip * t + [0, 0, tip_z],
                    c * d + sign * half_base * t + [0, 0, PALM_HEIGHT + 0.002],
                    c * d + sign * (half_base + 0.008) * t + [0, 0, PALM_HEIGHT]])
        in_finger = (nodes[surface] @ d > c - FINGER_BASE[0]) & (nodes[surface, 2] > z_top - 0.004)
        fingertips[name] = surface[in_finger]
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


def assemble(name, surface, fingers, route, *, max_volume, min_ratio=1.5, min_dihedral=12.0,
             tip_radius=None, tip_points=None, description="", built_by="", patch_model="affine",
             **metadata) -> Hand:
    """A procedural hand from its surface: TetGen mesh, the wrist or base face (z = 0)
    pinned, fingertips, and a routing designed on the skin.

    ``fingers`` is {name: (base, axis, palm side, length)} (m, unit vectors): each
    fingertip is the set of surface nodes within 4 mm of base + length * axis along the
    axis and within 15 mm of it (or, with ``tip_radius``, within that distance of that
    point, or of ``tip_points[name]``); the axes and palm sides go into the hand file as its
    finger frames (:mod:`foamlab.anatomy`). ``route(routing)`` adds the tendons to an
    empty :class:`foamlab.routing.Routing` of the mesh (with ``patch_model``, see
    :mod:`foamlab.routing`). How the anthropomorphic hand, the gripper and the three-finger
    hand are built."""
    from .routing import Routing

    import warnings

    with warnings.catch_warnings(record=True) as caught:
        # slivers on the curved skin that cannot be opened: recorded in the hand file instead
        warnings.simplefilter("always", UserWarning)
        nodes, tets, quality = tetrahedralize(surface, max_volume=max_volume, min_ratio=min_ratio,
                                              min_dihedral=min_dihedral)
    on_skin = _surface_nodes(nodes, tets)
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


def four_finger() -> Hand:
    """The shipped four-finger validation hand (``data/four_finger.json``).

    Example
    -------
    >>> hand = four_finger()
    >>> hand.n_tendons, hand.fingertip_names
    (10, ['finger1', 'finger2', 'finger3', 'finger4'])
    """
    return _shipped("four_finger")


def _shipped(name):
    path = DATA_DIR / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; rebuild it with "
                                f"`python -m foamlab.build_hands --hand {name}`")
    return Hand.load(path)


#: How far (m) a rebuilt surface's vertices may lie from a shipped surface's and still be the
#: same surface: float rounding (up to 1.2e-16 m measured between two CPUs), not geometry.
SURFACE_ROUNDING = 1e-12


def shipped_surface(name: str) -> trimesh.Trimesh | None:
    """The exact (float64) surface the shipped procedural hand ``name`` was meshed from
    (``data/NAME_surface.npz``), or None where there is none (the four-finger hand, your
    own hands). The ``.stl`` next to it is the same surface in float32, for viewers.

    Example
    -------
    >>> shipped_surface("gripper").is_watertight, shipped_surface("four_finger")
    (True, None)
    """
    path = DATA_DIR / f"{name}_surface.npz"
    if not path.exists():
        return None
    with np.load(path) as arrays:
        return trimesh.Trimesh(arrays["vertices"], arrays["faces"], process=False)


def reproducible_surface(name: str, surface: trimesh.Trimesh,
                         atol: float = SURFACE_ROUNDING) -> trimesh.Trimesh:
    """``surface``, or the shipped hand ``name``'s own surface where the two are the same
    surface to float rounding (the same triangles, every vertex within ``atol`` m).

    Why: numpy's transcendental functions and OpenBLAS's kernels round differently on
    different CPUs (with AVX-512 or without), so the last bits of a relaxed SDF surface
    depend on the machine, and TetGen turns such last-bit differences into another mesh
    (measured: the gripper's surface, within 1.6e-17 m of the shipped one, meshed into
    1,629 nodes instead of 1,620). Meshing the shipped coordinates keeps a rebuild the
    shipped mesh on any machine; a surface that really changed (another SDF or edge
    length) is returned as it is.

    Example
    -------
    >>> from foamlab import gripper
    >>> s = gripper.surface()
    >>> float(np.abs(reproducible_surface("gripper", s).vertices - s.vertices).max()) < 1e-12
    True
    >>> coarse = gripper.surface(0.006)
    >>> reproducible_surface("gripper", coarse) is coarse      # another surface: meshed as it is
    True
    """
    shipped = shipped_surface(name)
    if (shipped is None or shipped.vertices.shape != surface.vertices.shape
            or not np.array_equal(shipped.faces, surface.faces)
            or not np.allclose(shipped.vertices, surface.vertices, rtol=0.0, atol=atol)):
        return surface
    return shipped


def from_surface(surface, **options) -> Hand:
    """Your own hand from a scanned or CAD surface: see :func:`foamlab.scans.from_surface`
    (repair, scale and orient, mesh, pin, a starting routing)."""
    from .scans import from_surface as build

    return build(surface, **options)


def anthropomorphic() -> Hand:
    """The shipped anthropomorphic hand (``data/anthropomorphic.json``): five fingers
    with an opposable thumb, 17 tendons (:mod:`foamlab.anthropomorphic`).

    Example
    -------
    >>> hand = anthropomorphic()
    >>> hand.n_tendons, hand.fingertip_names
    (17, ['thumb', 'index', 'middle', 'ring', 'little'])
    """
    return _shipped("anthropomorphic")


def gripper() -> Hand:
    """The shipped two-finger gripper (``data/gripper.json``, :mod:`foamlab.gripper`).

    Example
    -------
    >>> gripper().tendon_names
    ['left_flexor', 'left_extensor', 'right_flexor', 'right_extensor']
    """
    return _shipped("gripper")


def three_finger() -> Hand:
    """The shipped three-finger hand (``data/three_finger.json``, :mod:`foamlab.three_finger`).

    Example
    -------
    >>> three_finger().n_tendons, three_finger().fingertip_names
    (7, ['finger1', 'finger2', 'finger3'])
    """
    return _shipped("three_finger")


#: the hands shipped with foamlab, by name (see :func:`available`)
BUILT_IN = {"four_finger": four_finger, "anthropomorphic": anthropomorphic, "gripper": gripper,
            "three_finger": three_finger}


def available() -> list[str]:
    """Names of the hands shipped with foamlab (each loads with :func:`get`).

    Example
    -------
    >>> available()
    ['four_finger', 'anthropomorphic', 'gripper', 'three_finger']
    """
    return list(BUILT_IN)


def get(spec) -> Hand:
    """A hand from a built-in name (:func:`available`), a hand file path (the ``.json``
    or ``.npz`` written by :meth:`Hand.save`) or a :class:`Hand` (returned as is).

    Every command and function of foamlab that takes a hand takes any of these.

    Example
    -------
    >>> get("four_finger").n_tendons
    10
    >>> get(DATA_DIR / "four_finger.json").n_tendons
    10
    """
    if isinstance(spec, Hand):
        return spec
    if isinstance(spec, (str, Path)):
        text = str(spec)
        if text in BUILT_IN:
            return BUILT_IN[text]()
        path = Path(text)
        if path.suffix in (".json", ".npz") or path.exists() or path.with_name(path.name + ".json").exists():
            return Hand.load(path)
        raise ValueError(f"unknown hand {text!r}: give a built-in hand ({', '.join(available())}) "
                         f"or the path of a hand file (.json, written by Hand.save)")
    raise ValueError(f"a hand is a built-in name ({', '.join(available())}), a hand file path or a "
                     f"foamlab.Hand, got {type(spec).__name__}")
