"""Two-part moulds to 3D print, for casting a foam hand (paper Sec. III: foam cores are
cast in moulds "3D printed as negatives of a digital hand model").

:func:`mould` takes a :class:`~foamlab.Hand` (or any closed surface) and returns a
:class:`Mould`: a block around the hand minus the hand (manifold3d booleans), split along
a parting plane into a lower and an upper part, with

- the **parting plane** chosen to minimise undercuts (or given): each part is pulled off
  along the plane's normal, so a hand face in the upper half that faces down (or one in
  the lower half that faces up) would lock the part; the plane goes where the hand is
  widest among the directions and levels with the least such area;
- **registration keys**: hemispheres on the lower part's parting face, matching hollows
  (radius + a print clearance) in the upper part;
- a **pour hole** into the thickest region of the hand (the centre of its largest
  inscribed ball), and **vents** at the local high points of the cavity for the pouring
  orientation (where air would be trapped), each a channel straight up out of the block;
- a **wrist channel** through the wall at the pinned face (the hand's mount: it holds the
  base insert while the foam cures and lets the tendons' tubes out).

Every part is checked to be watertight and a 2-manifold; the cavity the assembled parts
enclose (channels excluded) is checked against the hand's volume; parts are laid out in
their print orientation (parting face up, so the cavity needs no support) and checked
against a printer bed. STL files are written in millimetres, as slicers expect.

Example
-------
>>> import foamlab
>>> m = mould(foamlab.hands.four_finger())
>>> [p.name for p in m.parts], abs(m.cavity_error) < 0.01
(['lower', 'upper'], True)
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
import manifold3d as mf
from scipy.spatial import cKDTree
from scipy.sparse.csgraph import connected_components
from scipy.sparse import coo_matrix

from foamlab._util import positive, replacing, write_json
from foamlab.hands.catalogue import get
from foamlab.hands.meshing import check_surface
from foamlab.model.hand import Hand
from foamlab.view.scene import HandScene, HandView

__all__ = ["mould", "Mould", "MouldPart", "MouldError", "undercut_area", "DEFAULT_BED"]

#: a common desktop printer's build volume (m), e.g. 220 x 220 x 250 mm
DEFAULT_BED = (0.22, 0.22, 0.25)
#: faces within this angle of the pull direction's normal plane are walls without draft
_DRAFT_TOL = math.radians(0.5)
#: material kept between a key (or channel) and the cavity or the block's outside (m)
_MIN_WALL = 0.0015


class MouldError(ValueError):
    """A mould that cannot be made as asked (the message says what to change), or a
    part that failed its checks."""


@dataclass
class MouldPart:
    """One printable part. ``mesh`` is where it sits on the assembled mould (the hand's
    frame, metres); ``print_mesh`` is the same part in its print orientation, on the bed
    (z >= 0, parting face up), metres."""

    name: str
    mesh: trimesh.Trimesh
    print_mesh: trimesh.Trimesh
    volume: float                  # m^3 of material
    watertight: bool
    manifold: bool
    fits_bed: bool | None = None
    bed_message: str = ""

    @property
    def print_extents(self) -> np.ndarray:
        """(3,) size of the part in its print orientation (m)."""
        return np.asarray(self.print_mesh.extents)


@dataclass
class Mould:
    """A two-part mould of a hand (see :func:`mould`). Lengths in metres, volumes m^3."""

    parts: list
    hand_volume: float
    cavity_volume: float           # enclosed by the assembled parts, channels excluded
    shape_mismatch: float          # volume of (cavity - hand) + (hand - cavity)
    channel_volume: float          # pour hole + vents + wrist channel, inside the block
    pull_direction: np.ndarray     # the upper part comes off along +pull_direction
    parting_point: np.ndarray      # a point of the parting plane
    undercut_area: float           # m^2 of hand surface facing against its part's pull
    surface_area: float            # m^2 of hand surface
    parting_line_length: float     # perimeter of the hand's section at the parting plane (m)
    wall: float
    keys: np.ndarray               # (k, 3) key centres on the parting plane
    key_radius: float
    clearance: float
    up: np.ndarray                 # the pouring orientation (up while the foam cures)
    pour: dict | None              # {"point", "thickest", "diameter"}: the hole meets the hand at
    #                                "point" (above the "thickest" interior point) and runs up
    vents: list = field(default_factory=list)       # [{"point", "diameter"}]
    wrist: dict | None = None      # {"point", "direction", "diameter"}
    bed: tuple | None = None
    notes: list = field(default_factory=list)

    @property
    def cavity_error(self) -> float:
        """(cavity volume - hand volume) / hand volume."""
        return (self.cavity_volume - self.hand_volume) / self.hand_volume

    @property
    def print_volume(self) -> float:
        """Material of all parts, m^3 (solid; a slicer's infill uses less)."""
        return float(sum(p.volume for p in self.parts))

    @property
    def fits_bed(self) -> bool | None:
        """Whether every part fits the printer bed (None: no bed given)."""
        if self.bed is None:
            return None
        return all(p.fits_bed for p in self.parts)

    def report(self) -> dict:
        """Everything about the mould as plain numbers (SI, plus mm and cm^3 for reading)."""
        mm = lambda v: [round(float(x) * 1e3, 3) for x in np.atleast_1d(v)]
        return {
            "units": "SI (m, m^3); *_mm and *_cm3 fields repeat them for reading; STL files are in mm",
            "hand_volume": self.hand_volume, "hand_volume_cm3": round(self.hand_volume * 1e6, 3),
            "cavity_volume": self.cavity_volume, "cavity_volume_cm3": round(self.cavity_volume * 1e6, 3),
            "cavity_error": self.cavity_error, "shape_mismatch_cm3": round(self.shape_mismatch * 1e6, 4),
            "channel_volume_cm3": round(self.channel_volume * 1e6, 3),
            "print_volume": self.print_volume, "print_volume_cm3": round(self.print_volume * 1e6, 2),
            "pull_direction": self.pull_direction.round(6).tolist(),
            "parting_point_mm": mm(self.parting_point),
            "undercut_area_mm2": round(self.undercut_area * 1e6, 2),
            "undercut_share": self.undercut_area / self.surface_area,
            "parting_line_length_mm": round(self.parting_line_length * 1e3, 2),
            "wall_mm": self.wall * 1e3, "key_radius_mm": self.key_radius * 1e3,
            "clearance_mm": self.clearance * 1e3, "keys_mm": [mm(k) for k in self.keys],
            "up": self.up.round(6).tolist(),
            "pour": None if self.pour is None else {"point_mm": mm(self.pour["point"]),
                                                   "thickest_mm": mm(self.pour["thickest"]),
                                                   "diameter_mm": self.pour["diameter"] * 1e3},
            "vents": [{"point_mm": mm(v["point"]), "diameter_mm": v["diameter"] * 1e3} for v in self.vents],
            "wrist": None if self.wrist is None else {
                "point_mm": mm(self.wrist["point"]), "direction": np.round(self.wrist["direction"], 6).tolist(),
                "diameter_mm": self.wrist["diameter"] * 1e3},
            "bed_mm": None if self.bed is None else mm(self.bed),
            "parts": [{"name": p.name, "volume_cm3": round(p.volume * 1e6, 3), "watertight": p.watertight,
                       "manifold": p.manifold, "print_extents_mm": mm(p.print_extents),
                       "fits_bed": p.fits_bed, "bed_message": p.bed_message} for p in self.parts],
            "notes": list(self.notes),
        }

    def export(self, folder, prefix: str = "mould") -> list:
        """Write each part as ``PREFIX_NAME.stl`` (print orientation, millimetres) and
        the report as ``PREFIX.json`` into ``folder`` (created if missing); each file is
        written to a temporary name first and then moved into place. Returns the paths.

        Example
        -------
        >>> import foamlab, tempfile
        >>> m = mould(foamlab.hands.four_finger())
        >>> [p.name for p in m.export(tempfile.mkdtemp())]
        ['mould_lower.stl', 'mould_upper.stl', 'mould.json']
        """
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = []
        for part in self.parts:
            path = folder / f"{prefix}_{part.name}.stl"
            mesh_mm = part.print_mesh.copy()
            mesh_mm.apply_scale(1e3)
            _atomic_bytes(path, mesh_mm.export(file_type="stl"))
            paths.append(path)
        paths.append(write_json(folder / f"{prefix}.json", "foamlab-mould-report", self.report()))
        return paths

    def preview(self, hand: Hand | None = None, explode: float = 0.02):
        """A :class:`foamlab.view.scene.HandScene` with the hand and the parts pulled apart by
        ``explode`` m along the pull direction (display it, or its ``.view``)."""
        d = self.pull_direction
        scene = None if hand is None else HandScene(hand)
        view = HandView() if scene is None else scene.view
        colours = {"lower": 0x6C8EBF, "upper": 0x9DBF6C}
        for part in self.parts:
            shift = (1 if part.name == "upper" else -1) * explode * d
            layer = _LayerMesh(np.asarray(part.mesh.vertices), np.asarray(part.mesh.faces))
            view.add_layer(f"mould_{part.name}", layer, color=colours.get(part.name, 0x999999),
                           tip_radius=0.0, positions=layer.nodes + shift)
        if self.pour is not None:
            view.set_markers("pour", np.asarray(self.pour["point"])[None], color=0x1F77B4, radius=0.003)
        if self.vents:
            view.set_markers("vents", np.array([v["point"] for v in self.vents]), color=0xD62728, radius=0.002)
        return scene if scene is not None else view


class _LayerMesh:
    """A plain triangle mesh drawn as a layer of a HandView (no tendons or fingertips)."""

    def __init__(self, nodes, faces):
        self.nodes = np.asarray(nodes, float)
        self.faces = np.asarray(faces, np.int64)
        self.tendons, self.fingertips = {}, {}
        self.n_nodes = len(self.nodes)


# ----------------------------------------------------------------------------- helpers
def _atomic_bytes(path: Path, data: bytes) -> None:
    with replacing(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _to_manifold(mesh: trimesh.Trimesh):
    m = mf.Manifold(mf.Mesh64(vert_properties=np.ascontiguousarray(mesh.vertices, np.float64),
                              tri_verts=np.ascontiguousarray(mesh.faces, np.uint32)))
    if m.status() != mf.Error.NoError or m.is_empty():
        raise MouldError(f"the hand's surface is not a closed 2-manifold for manifold3d ({m.status()}); "
                         f"repair it (foamlab.hands.meshing.check_surface says what is wrong)")
    return m


def _to_trimesh(m) -> trimesh.Trimesh:
    mesh = m.to_mesh64()
    # process=False: manifold3d's vertices are already shared; trimesh's merging (within
    # 1e-8) could join two distinct vertices of a fine feature and break the 2-manifold
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)


def _rotation_to_z(d: np.ndarray) -> np.ndarray:
    """A rotation matrix R with R @ d = (0, 0, 1)."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(d, z), float(d @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def _affine(R, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.hstack([np.asarray(R, float), np.asarray(t, float).reshape(3, 1)])


def _cylinder(p, q, radius, segments):
    """A manifold3d cylinder from point p to point q."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    length = float(np.linalg.norm(q - p))
    c = mf.Manifold.cylinder(length, radius, radius, segments)
    R = _rotation_to_z(q - p).T                      # z -> direction
    return c.transform(_affine(R, p))


def undercut_area(mesh: trimesh.Trimesh, direction, offset: float) -> float:
    """Hand surface (m^2) that locks a two-part mould split by the plane
    ``x . direction = offset``: faces above the plane (whose part is pulled off along
    +direction) that face against it, and faces below that face along it. Walls within
    0.5 degrees of the pull direction count as draft-free, not as undercuts. (A face
    hidden behind another part of the hand along the pull is not detected.)

    Example
    -------
    >>> box = trimesh.creation.box((0.02, 0.02, 0.02))
    >>> undercut_area(box, (0, 0, 1), 0.0), round(undercut_area(box, (0, 0, 1), 0.011) * 1e6)
    (0.0, 400)
    """
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    nd = mesh.face_normals @ d
    above = mesh.triangles_center @ d > offset
    tol = math.sin(_DRAFT_TOL)
    bad = (above & (nd < -tol)) | (~above & (nd > tol))
    return float(mesh.area_faces[bad].sum())


def _candidate_directions(mesh) -> np.ndarray:
    """World axes, the surface's principal axes and the 13 directions of a cube lattice."""
    lattice = [np.array(v, float) for v in np.ndindex(3, 3, 3)]
    lattice = [v - 1 for v in lattice]
    dirs = [np.eye(3)[i] for i in (2, 0, 1)]
    pts = mesh.vertices - mesh.vertices.mean(axis=0)
    dirs += list(np.linalg.svd(pts, full_matrices=False)[2])
    dirs += [v for v in lattice if np.any(v)]
    unique = []
    for v in dirs:
        v = v / np.linalg.norm(v)
        if v[np.argmax(np.abs(v))] < 0:
            v = -v                                     # a plane's two pull directions are the same choice
        if not any(abs(v @ u) > 1 - 1e-9 for u in unique):
            unique.append(v)
    return np.array(unique)


def _best_parting(mesh, man, pinned_normal=None, levels: int = 61):
    """(direction, offset, undercut area) of the plane with the least undercut area;
    ties go to the widest section of the hand, then to a pull along the wrist's normal."""
    area = mesh.area_faces
    total = float(area.sum())
    rows = []
    for d in _candidate_directions(mesh):
        h = mesh.triangles_center @ d
        lo, hi = float(h.min()), float(h.max())
        span = hi - lo
        for off in np.linspace(lo + 0.02 * span, hi - 0.02 * span, levels):
            rows.append((undercut_area(mesh, d, off), d, off))
    best = min(r[0] for r in rows)
    tied = [r for r in rows if r[0] <= best + 1e-4 * total]
    scored = []
    for u, d, off in tied:
        section = man.transform(_affine(_rotation_to_z(d))).slice(off).area()
        align = 0.0 if pinned_normal is None else abs(float(d @ pinned_normal))
        scored.append((section, align, d, off))
    widest = max(s[0] for s in scored)
    wide = [s for s in scored if s[0] >= widest * (1 - 1e-3)]
    best_align = max(s[1] for s in wide)
    d = next(s[2] for s in wide if s[1] >= best_align - 1e-9)
    offs = np.array(sorted(s[3] for s in wide if np.allclose(s[2], d)))
    off = float(offs[np.argmin(np.abs(offs - np.median(offs)))])   # the middle of the widest levels
    return d, off, undercut_area(mesh, d, off)


def _inside(points, mesh, chunk=256):
    """Generalised winding number > 1/2: which points lie inside a closed surface."""
    T = mesh.triangles
    inside = np.zeros(len(points), bool)
    for s in range(0, len(points), chunk):
        P = points[s:s + chunk]
        a, b, c = (T[None, :, k] - P[:, None] for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("pij,pij->pi", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pij,pij->pi", a, b) * lc + np.einsum("pij,pij->pi", b, c) * la
               + np.einsum("pij,pij->pi", c, a) * lb)
        w = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
        inside[s:s + chunk] = w > 0.5
    return inside


def _surface_samples(mesh, n=20000, seed=0):
    """The surface's vertices and ``n`` points spread over its faces (seeded)."""
    samples, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.vstack([samples, mesh.vertices])


def _pour_point(mesh, man, up, interior=None, reach=1.0):
    """Where the pour hole meets the hand: above its thickest region. Among interior
    points within 10 % of the largest distance to the surface (the centres of the largest
    inscribed balls, approximately: distances to 20,000 surface samples), the one with
    the shortest way straight up out of the hand and nothing of the hand above that.
    Returns (entry point on the surface, thickest point, its distance to the surface)."""
    tree = cKDTree(_surface_samples(mesh))
    if interior is None:
        lo, hi = mesh.bounds
        n = 24
        grid = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], n + 2)[1:-1] for i in range(3)],
                                    indexing="ij"), axis=-1).reshape(-1, 3)
        interior = grid[_inside(grid, mesh)]
        if not len(interior):
            interior = mesh.vertices.mean(axis=0)[None]
    dist, _ = tree.query(interior)
    order = np.argsort(-dist)
    thick = order[dist[order] >= 0.9 * dist[order[0]]][:400]
    found = []
    for k in thick:
        p = interior[k]
        hits = man.ray_cast(tuple(p), tuple(p + reach * up))
        if len(hits) == 1:                     # one exit, and no more of the hand above it
            found.append((hits[0].distance * reach, k, np.asarray(hits[0].position, float)))
    best = None
    if found:
        shortest = min(f[0] for f in found)
        group = [f for f in found if f[0] <= shortest + 0.001]      # within 1 mm of the shortest way
        middle = np.mean([interior[f[1]] for f in group], axis=0)
        way, k, entry = min(group, key=lambda f: np.linalg.norm(interior[f[1]] - middle))
        best = (way, -dist[k], entry, interior[k])
    if best is None:                           # every way up crosses the hand again: take the thickest
        p = interior[order[0]]
        hits = man.ray_cast(tuple(p), tuple(p + reach * up))
        entry = np.asarray(hits[-1].position, float) if hits else p
        return entry, p, float(dist[order[0]])
    return best[2], best[3], float(-best[1])


def _high_points(mesh, up, radius, tol=1e-6):
    """Clusters of surface vertices that no point of the surface within ``radius`` rises
    above (where air collects under a ceiling when the mould stands with ``up`` up); one
    point per cluster: its highest vertex nearest the cluster's middle."""

    V = np.asarray(mesh.vertices)
    z = V @ up
    S = _surface_samples(mesh, seed=2)
    zs = S @ up
    near = cKDTree(S).query_ball_point(V, radius)
    high = np.array([z[i] >= zs[nb].max() - tol for i, nb in enumerate(near)])
    # a ceiling: the vertex has a face whose outward normal points up
    up_face = mesh.face_normals @ up > 0.2
    ceiling = np.zeros(len(V), bool)
    ceiling[np.unique(mesh.faces[up_face])] = True
    idx = np.nonzero(high & ceiling)[0]
    if not len(idx):
        return []
    pairs = cKDTree(V[idx]).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
    n, label = connected_components(graph, directed=False)
    stree = cKDTree(S)
    points = []
    for c in range(n):
        members = idx[label == c]
        top = members[z[members] >= z[members].max() - tol]
        centre = V[top].mean(axis=0)
        # the highest surface point nearest the middle of the cluster's top (on a flat
        # plateau, its middle rather than a corner)
        near = np.array(sorted({j for nb in stree.query_ball_point(V[top], radius) for j in nb}))
        level = near[zs[near] >= z[top].max() - tol]
        candidates = np.vstack([V[top], S[level]]) if len(level) else V[top]
        points.append(candidates[np.argmin(np.linalg.norm(candidates - centre, axis=1))])
    return points


def _pinned_face(hand: Hand, mesh_faces=None):
    """Area-weighted centroid, outward unit normal and area of the pinned surface faces."""
    pinned = np.zeros(hand.n_nodes, bool)
    pinned[hand.pins] = True
    faces = hand.faces[pinned[hand.faces].all(axis=1)]
    if not len(faces):
        return None
    X = hand.nodes[faces]
    n = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]) / 2
    area = np.linalg.norm(n, axis=1)
    normal = n.sum(axis=0)
    if np.linalg.norm(normal) < 1e-12:
        return None
    return (X.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum(), normal / np.linalg.norm(normal), \
        float(area.sum())


def _positive(value, name, unit):
    return positive(value, name, unit)


def _diameter_or_none(value, name):
    if value is None or value is False:
        return None
    return _positive(value, name, "m (a diameter), or None for none")


def _bed_fit(extents, bed):
    e, b = np.asarray(extents), np.asarray(bed)
    fits = e[2] <= b[2] and ((e[0] <= b[0] and e[1] <= b[1]) or (e[1] <= b[0] and e[0] <= b[1]))
    size = " x ".join(f"{x * 1e3:.0f}" for x in e)
    bsize = " x ".join(f"{x * 1e3:.0f}" for x in b)
    if fits:
        return True, f"{size} mm in print orientation: fits the {bsize} mm bed"
    return False, (f"{size} mm in print orientation: does NOT fit the {bsize} mm bed; use a larger "
                   f"printer, a thinner wall, or cut the part in two (e.g. with "
                   f"manifold3d's split_by_plane) and glue it after printing")


# ------------------------------------------------------------------------------- mould
def mould(hand_or_surface, *, wall: float = 0.010, parting=None, keys: int = 4,
          key_radius: float = 0.0025, clearance: float = 0.0002, pour: float | None = 0.008,
          vents: float | None = 0.002, vent_spacing: float = 0.01, wrist: float | None = 0.008,
          up=None, bed=DEFAULT_BED, scale: float = 1.0, segments: int = 32) -> Mould:
    """A two-part mould of a hand (or of any closed surface) to 3D print.

    Parameters
    ----------
    hand_or_surface : a :class:`~foamlab.Hand`, a hand name or file (see
        :func:`foamlab.hands.get`), or a closed surface (trimesh.Trimesh, (vertices,
        faces) or an STL/OBJ path; checked by :func:`foamlab.hands.meshing.check_surface`).
    wall : thickness of the block around the hand's bounding box, m.
    parting : None to choose the plane with the least undercut area; a normal (3,) to
        choose only its level; or (normal, point) for a given plane. The upper part is
        pulled off along +normal, the lower along -normal.
    keys, key_radius, clearance : number of registration keys (0: none), their radius
        and the print clearance between a male key and its hollow, m (0.2 mm suits FDM).
    pour : pour hole diameter, m (None: no pour hole); it starts at the thickest point of
        the hand and runs straight up (``up``) out of the block.
    vents, vent_spacing : vent diameter (None: no vents); a vent rises from every local
        high point of the cavity (no vertex within ``vent_spacing`` higher) not already
        served by the pour hole.
    wrist : diameter of the channel through the wall at the pinned face (a Hand's pins;
        None: no channel, also for plain surfaces).
    up : the pouring orientation (up while the foam cures); default: the upper part's
        pull direction, so pour hole and vents go through the upper part.
    bed : printer build volume (x, y, z) in m, or None not to check.
    scale : factor for a surface's coordinates (1e-3 for a file in mm).
    segments : facets of each key and channel circle.

    Returns
    -------
    Mould
        ``parts`` (lower, upper), volumes, the parting plane and undercut area, keys,
        pour hole, vents, wrist channel, bed fit; :meth:`Mould.export` writes STL files
        and a JSON report, :meth:`Mould.preview` shows it in the 3D view.

    Raises
    ------
    ValueError (MouldError)
        bad parameters, a wall too thin for the keys, or a part that fails its checks
        (not watertight, not a 2-manifold, cavity volume off the hand's by 1 % or more).

    A UserWarning says when a part does not fit the bed.

    Example
    -------
    >>> import trimesh
    >>> cube = trimesh.creation.box((0.03, 0.03, 0.03))
    >>> m = mould(cube, wall=0.008, parting=(0, 0, 1))       # split across z, at the widest level
    >>> round(m.hand_volume * 1e6, 3), round(m.cavity_volume * 1e6, 3), m.undercut_area
    (27.0, 27.0, 0.0)
    >>> [p.watertight and p.manifold for p in m.parts]
    [True, True]
    """
    wall = _positive(wall, "wall", "m")
    key_radius = _positive(key_radius, "key_radius", "m")
    if not (isinstance(clearance, (int, float)) and math.isfinite(clearance) and 0 <= clearance < key_radius):
        raise ValueError(f"clearance must be a length in m, >= 0 and below key_radius, got {clearance!r}")
    if isinstance(keys, bool) or not isinstance(keys, (int, np.integer)) or keys < 0:
        raise ValueError(f"keys must be a whole number of registration keys (0 for none), got {keys!r}")
    pour, vents, wrist = (_diameter_or_none(pour, "pour"), _diameter_or_none(vents, "vents"),
                          _diameter_or_none(wrist, "wrist"))
    vent_spacing = _positive(vent_spacing, "vent_spacing", "m")
    if int(segments) < 8:
        raise ValueError(f"segments must be at least 8, got {segments!r}")
    segments = int(segments)

    hand = None
    if isinstance(hand_or_surface, Hand) or (isinstance(hand_or_surface, (str, Path))
                                             and not Path(str(hand_or_surface)).suffix.lower()
                                             in (".stl", ".obj", ".ply", ".off")):
        hand = get(hand_or_surface)
        surface = trimesh.Trimesh(hand.nodes, hand.faces, process=True)
        surface = check_surface(surface, _check_crossings=False)
        hand_volume = hand.volume
    else:
        surface = check_surface(hand_or_surface, scale=scale)
        hand_volume = float(surface.volume)
    man = _to_manifold(surface)
    if abs(man.volume() - hand_volume) > 1e-6 * hand_volume:
        raise MouldError(f"the hand's surface encloses {man.volume() * 1e6:.3f} cm^3 but its tets "
                         f"{hand_volume * 1e6:.3f} cm^3: its faces do not bound its tets")
    pinned = _pinned_face(hand) if hand is not None else None

    # --- the parting plane ---------------------------------------------------------
    if parting is None:
        d, offset, undercut = _best_parting(surface, man, None if pinned is None else pinned[1])
    else:
        try:
            shape = np.asarray(parting, dtype=object).shape
            normal, point = (parting, None) if shape == (3,) else parting
            d = np.asarray(normal, float)
            point = None if point is None else np.asarray(point, float)
        except (TypeError, ValueError):
            d = point = None
        if (d is None or d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0
                or (point is not None and (point.shape != (3,) or not np.all(np.isfinite(point))))):
            raise ValueError(f"parting must be a plane normal (3,), or (normal, point) with a point (3,) "
                             f"of the plane in m, got {parting!r}")
        d = d / np.linalg.norm(d)
        if point is None:                # the level: least undercut, then widest, then the middle
            h = surface.triangles_center @ d
            rows = []
            for off in np.linspace(h.min(), h.max(), 63)[1:-1]:
                section = man.transform(_affine(_rotation_to_z(d))).slice(off).area()
                rows.append((undercut_area(surface, d, off), section, off))
            least = min(r[0] for r in rows)
            rows = [r for r in rows if r[0] <= least + 1e-4 * surface.area]
            widest = max(r[1] for r in rows)
            offs = np.array([r[2] for r in rows if r[1] >= widest * (1 - 1e-3)])
            offset = float(offs[np.argmin(np.abs(offs - np.median(offs)))])
        else:
            offset = float(point @ d)
        h = surface.vertices @ d
        if not h.min() < offset < h.max():
            raise MouldError(f"the parting plane must cut the hand (its level along the normal must lie "
                             f"between {h.min() * 1e3:.1f} and {h.max() * 1e3:.1f} mm), got {offset * 1e3:.1f} mm")
        undercut = undercut_area(surface, d, offset)
    # keep the plane off vertex levels, so no face lies in it
    h = surface.vertices @ d
    while np.min(np.abs(h - offset)) < 1e-7:
        offset += 2e-7

    up = d.copy() if up is None else np.asarray(up, float)
    if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) == 0:
        raise ValueError(f"up must be a direction (3,), got {up!r}")
    up = up / np.linalg.norm(up)

    # --- the block, in a frame whose z is the pull direction ------------------------
    R = _rotation_to_z(d)
    to_local, to_world = _affine(R), _affine(R.T)
    hand_l = man.transform(to_local)
    bb = np.asarray(hand_l.bounding_box()).reshape(2, 3)
    lo, hi = bb[0] - wall, bb[1] + wall
    block = mf.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))
    level = offset                                  # the plane is z = level in the local frame
    reach = float(np.linalg.norm(hi - lo)) * 2      # longer than any path through the block

    # --- channels: pour hole, vents, wrist ------------------------------------------
    up_l = R @ up
    openings = []
    pour_info = wrist_info = None
    notes = []
    if pour is not None:
        interior = None if hand is None else hand.nodes[hand.tets].mean(axis=1)
        entry, p, depth = _pour_point(surface, man, up, interior, reach)
        if depth < pour / 2:
            notes.append(f"the thickest region is {2 * depth * 1e3:.1f} mm across, less than the pour hole "
                         f"({pour * 1e3:.1f} mm): pour slowly or choose a smaller pour=")
        start = entry - 0.0005 * up
        openings.append(_cylinder(R @ start, R @ start + reach * up_l, pour / 2, segments))
        pour_info = {"point": entry, "thickest": p, "diameter": pour}
    vent_list = []
    if vents is not None:
        for q in _high_points(surface, up, vent_spacing):
            if pour_info is not None:
                rel = q - pour_info["point"]
                if np.linalg.norm(rel - (rel @ up) * up) < vent_spacing and rel @ up <= vent_spacing:
                    continue                           # the pour hole lets this air out
            start = q - 0.0005 * up
            openings.append(_cylinder(R @ start, R @ start + reach * up_l, vents / 2, segments))
            vent_list.append({"point": q, "diameter": vents})
    if wrist is not None and pinned is not None:
        c, n, pin_area = pinned
        if math.pi * (wrist / 2) ** 2 > pin_area:
            notes.append(f"the wrist channel ({wrist * 1e3:.1f} mm) is wider than the pinned face "
                         f"({pin_area * 1e6:.0f} mm^2): choose a smaller wrist=")
        start = c - 0.0005 * n
        openings.append(_cylinder(R @ start, R @ (start + reach * n), wrist / 2, segments))
        wrist_info = {"point": c, "direction": n, "diameter": wrist}
    channels = mf.Manifold.batch_boolean(openings, mf.OpType.Add) if openings else mf.Manifold()

    shell = block - hand_l - channels
    upper, lower = shell.split_by_plane((0.0, 0.0, 1.0), level)

    # --- registration keys ----------------------------------------------------------
    centres = _key_centres(keys, hand_l, channels, lo, hi, level, key_radius + clearance, surface, R)
    if keys and len(centres) < keys:
        need = 2 * (key_radius + clearance + _MIN_WALL) * 1e3
        raise MouldError(f"no room for {keys} registration keys of radius {key_radius * 1e3:.1f} mm between the "
                         f"hand and the block's edge at the parting plane (found {len(centres)}): give a "
                         f"thicker wall (about {wall * 1e3 + need:.0f} mm), a smaller key_radius, or fewer keys")
    for cxy in centres:
        centre = (float(cxy[0]), float(cxy[1]), level)
        male = mf.Manifold.sphere(key_radius, segments).translate(centre).trim_by_plane((0, 0, 1), level)
        female = mf.Manifold.sphere(key_radius + clearance, segments).translate(centre).trim_by_plane(
            (0, 0, 1), level)
        lower = lower + male
        upper = upper - female

    # --- checks ------------------------------------------------------------------------
    cavity_all = block - (lower + upper)
    pieces = cavity_all.decompose()
    if not pieces:
        raise MouldError("the assembled parts leave no cavity: the booleans failed; report this surface")
    main = max(pieces, key=lambda p: (p ^ hand_l).volume())
    channels_out = channels - hand_l if openings else mf.Manifold()
    cavity = main - channels_out
    cavity_volume = cavity.volume()
    mismatch = (cavity - hand_l).volume() + (hand_l - cavity).volume()
    channel_volume = (channels_out ^ block).volume() if openings else 0.0
    error = (cavity_volume - hand_volume) / hand_volume
    if not abs(error) < 0.01:
        raise MouldError(f"the mould's cavity holds {cavity_volume * 1e6:.3f} cm^3, {100 * error:+.2f} % off the "
                         f"hand's {hand_volume * 1e6:.3f} cm^3 (a key or channel cuts into it, or a boolean "
                         f"failed): change wall, key_radius or the channels")

    parts = []
    flip = _affine(np.diag([1.0, -1.0, -1.0]))      # upper part: parting face up on the bed
    for name, local, to_print in (("lower", lower, _affine(np.eye(3))), ("upper", upper, flip)):
        if local.status() != mf.Error.NoError or local.is_empty():
            raise MouldError(f"the {name} part is not a valid solid ({local.status()}); report this surface")
        if len(local.decompose()) != 1:
            notes.append(f"the {name} part falls apart into {len(local.decompose())} pieces: choose another "
                         f"parting plane (parting=...)")
        world = _to_trimesh(local.transform(to_world))
        printed = _to_trimesh(local.transform(to_print))
        printed.apply_translation(-printed.bounds[0])
        part = MouldPart(name, world, printed, float(local.volume()), bool(printed.is_watertight),
                         bool(printed.is_winding_consistent and printed.is_volume))
        if not (part.watertight and part.manifold):
            raise MouldError(f"the {name} part is not watertight and a 2-manifold (watertight={part.watertight}, "
                             f"volume={part.manifold}); report this surface")
        if bed is not None:
            part.fits_bed, part.bed_message = _bed_fit(part.print_extents, bed)
        parts.append(part)
    if bed is not None:
        bed = tuple(float(_positive(b, "bed", "m")) for b in bed)
        for part in parts:
            if not part.fits_bed:
                warnings.warn(f"mould part {part.name!r}: {part.bed_message}", UserWarning, stacklevel=2)

    section = hand_l.slice(level)
    perimeter = sum(float(np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1).sum())
                    for poly in section.to_polygons())
    draft_free = surface.area_faces[np.abs(surface.face_normals @ d) < math.sin(_DRAFT_TOL)].sum()
    notes += [
        f"print each part parting face up (as exported): the cavity opens upward and needs no support; "
        f"keys are hemispheres with {clearance * 1e3:.1f} mm clearance",
        f"{100 * draft_free / surface.area:.0f} % of the hand's surface is parallel to the pull (no draft): "
        f"the flexible foam demoulds anyway; use a release agent",
        "clamp the halves, stand the mould with the pour hole up and pour; vents let the air out as the "
        "foam rises; trim the sprue and vent stubs after curing",
    ]
    if wrist_info is not None:
        notes.append("plug the wrist channel with the hand's mounting insert (or tape) before pouring")
    if undercut > 1e-4 * surface.area:
        notes.append(f"{undercut * 1e6:.0f} mm^2 of surface faces against its part's pull (undercut): the "
                     f"flexible foam may tear there; consider another parting plane")
    return Mould(parts=parts, hand_volume=float(hand_volume), cavity_volume=float(cavity_volume),
                 shape_mismatch=float(mismatch), channel_volume=float(channel_volume), pull_direction=d,
                 parting_point=R.T @ np.array([0.0, 0.0, level]) + 0.0, undercut_area=float(undercut),
                 surface_area=float(surface.area), parting_line_length=perimeter, wall=wall,
                 keys=np.array([R.T @ np.array([x, y, level]) for x, y in centres]).reshape(-1, 3),
                 key_radius=key_radius, clearance=float(clearance), up=up, pour=pour_info, vents=vent_list,
                 wrist=wrist_info, bed=None if bed is None else tuple(bed), notes=notes)


def _key_centres(n, hand_l, channels, lo, hi, level, radius, surface, R):
    """Up to n key centres (x, y) on the parting plane z = level of the local frame:
    at least radius + a minimum wall from the hand (in 3-D), the channels and the
    block's sides, spread out (farthest-point order, starting farthest from the hand)."""
    if n == 0:
        return []
    margin = radius + _MIN_WALL
    xs = np.linspace(lo[0] + margin, hi[0] - margin, 41)
    ys = np.linspace(lo[1] + margin, hi[1] - margin, 41)
    if xs[0] >= xs[-1] or ys[0] >= ys[-1]:
        return []
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    pts3 = np.column_stack([grid, np.full(len(grid), level)])
    samples, _ = trimesh.sample.sample_surface(surface, 20000, seed=1)
    local_surface = np.vstack([samples, surface.vertices]) @ R.T
    dist, _ = cKDTree(local_surface).query(pts3)
    section = hand_l.slice(level)
    from matplotlib.path import Path as MplPath
    outside = np.ones(len(grid), bool)
    for poly in section.to_polygons():
        outside &= ~MplPath(poly).contains_points(grid)
    ok = outside & (dist >= margin)
    if not channels.is_empty():
        # a key must not touch a channel: test a small sphere around it
        for k in np.nonzero(ok)[0]:
            ball = mf.Manifold.sphere(margin, 12).translate(tuple(pts3[k]))
            if not (ball ^ channels).is_empty():
                ok[k] = False
    cand = grid[ok]
    if not len(cand):
        return []
    chosen = [int(np.argmax(dist[ok]))]
    gap = np.linalg.norm(cand - cand[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(gap))
        if gap[k] < 2 * radius + _MIN_WALL:
            break
        chosen.append(k)
        gap = np.minimum(gap, np.linalg.norm(cand - cand[k], axis=1))
    return [cand[k] for k in chosen]
