"""Tendon routings as designs: via points on the hand's surface (paper Sec. V-A).

The paper's tool lets a user "pick sets of nodes to create tendon routings" and "add, alter
and remove tendons". Here a tendon route is an ordered list of **via points**, each a point
on the hand's surface (a triangle of ``hand.faces`` and barycentric coordinates, plus an
optional depth under the skin), from its **anchor** (the distal end, where it is tied) to its
**exit** (where it leaves toward its servo). Between consecutive via points a segment is
``"straight"`` (a stitch through the foam) or ``"geodesic"`` (it follows the surface's
shortest path, potpourri3d's edge-flip geodesics).

The simulator binds each point into the mesh by an **embedding**: its position is an affine
combination y = sum_j w_j x_j + c of node positions, and the tendon's tension reaches the
nodes through the same weights (energy-consistent; :mod:`foamlab.sim.fem`). A via point on the
surface uses its triangle's barycentric weights (c = 0), one under the skin the weights of the
tetrahedron that holds it. With a ``patch_radius`` a via point spreads its load over the
surface nodes within that radius: smooth weights w_j ~ (1 - (d_j / r)^2)^2, corrected by
the least change that keeps them non-negative and makes them reproduce the via point's rest
position (the *affine* patch model: weights summing to one, c below 0.1 um, so the point moves
with the skin under any rigid motion). A tendon that pulls on single nodes is a point load on
a continuum and its effect does not converge as the mesh is refined; a patch of a fixed
physical size does. The paper's node-bound tendon is the special case of a via point on a
node (:meth:`Routing.from_hand`).

Routings saved before 2026-12-22 use the *offset* patch model: the normalised smooth weights
and a constant c that puts the point back on the skin at rest. That c is fixed in space, so it
does not turn with the finger: a 1-3 mm offset on a finger curled by 90 degrees moves its via
point by about as much against the skin, as much as a 5 % contraction shortens a tendon (the
shipped hands' figures: foamlab/model/README.md, Measurements). Such files load with
the model they were made with (their recorded results stay reproducible);
:meth:`Routing.with_patch_model` converts.
"""
from __future__ import annotations

import copy
import json
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import nnls

from foamlab.model.embedding import Embedding

__all__ = ["ViaPoint", "TendonRoute", "Routing", "SEGMENT_KINDS", "DEFAULT_SPACING", "MAX_PATCH_RADIUS",
           "DEFAULT_PATCH_RADIUS", "PATCH_MODELS"]

SEGMENT_KINDS = ("straight", "geodesic")
#: two consecutive via points must be at least this far apart (m)
DEFAULT_SPACING = 1.0e-3
#: new tendons spread each via point's pull over the skin within this radius (m); 0 binds
#: a via point to its triangle only (Routing.from_hand keeps node-bound tendons as they were)
DEFAULT_PATCH_RADIUS = 3.0e-3
#: the largest patch radius a via point may pull on (m): larger is a unit mistake (3 mm is 0.003)
MAX_PATCH_RADIUS = 0.05
#: how a patch binds its via point (module docstring): "affine" (weights that reproduce the
#: point; objective) or "offset" (routings saved before 2026-12-22: a rest offset fixed in space)
PATCH_MODELS = ("affine", "offset")


def _point(value, what) -> np.ndarray:
    p = np.asarray(value, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be a point: three finite numbers (m), got {value!r}")
    return p


def _direction(value, what) -> np.ndarray:
    d = np.asarray(value, float)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
        raise ValueError(f"{what} must be a non-zero direction (three numbers), got {value!r}")
    return d / np.linalg.norm(d)


@dataclass(frozen=True)
class ViaPoint:
    """A point on the hand's surface: triangle ``face`` (a row of ``hand.faces``),
    barycentric coordinates ``bary`` (three numbers >= 0 summing to 1) and ``depth``
    under the skin in metres (0: on the surface)."""

    face: int
    bary: tuple
    depth: float = 0.0

    def to_dict(self) -> dict:
        return {"face": int(self.face), "bary": [float(b) for b in self.bary], "depth": float(self.depth)}

    def __deepcopy__(self, memo) -> "ViaPoint":
        # immutable: a copy of a routing (undo history, Routing.copy) shares its via points
        return self


@dataclass
class TendonRoute:
    """One tendon: via points from anchor (first) to exit (last), the kind of each
    segment between them, its maximum contraction (activation 1) and the patch radius
    (m) over which each via point spreads its load (0: on its triangle only)."""

    via: list
    segments: list
    max_contraction: float = 0.5
    patch_radius: float = 0.0

    def to_dict(self) -> dict:
        return {"via": [v.to_dict() for v in self.via], "segments": list(self.segments),
                "max_contraction": float(self.max_contraction), "patch_radius": float(self.patch_radius)}


class Routing:
    """The tendon routing of a hand: named :class:`TendonRoute` s over its surface, with
    undo/redo. Bound to one mesh (its rest nodes, surface faces and tets); a routing
    moves to another mesh of the same surface with :meth:`transfer`.

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> r = foamlab.model.routing.Routing.from_hand(hand)
    >>> bool(abs(r.rest_lengths()["finger1_flexor"] - hand.tendon_rest_lengths[0]) < 1e-12)
    True
    >>> r.add_tendon("palm_pull", [hand.tendons["finger2_flexor"][0], (0.0, -0.009, 0.02)])
    >>> r.names[-1], len(r.route("palm_pull").via)
    ('palm_pull', 2)
    >>> r.undo(); "palm_pull" in r.names
    False
    """

    def __init__(self, nodes, faces, tets, tendons=None, *, spacing: float = DEFAULT_SPACING,
                 patch_model: str = "affine"):
        if patch_model not in PATCH_MODELS:
            raise ValueError(f"patch_model must be one of {PATCH_MODELS}, got {patch_model!r}")
        self.nodes = np.asarray(nodes, float)
        self.faces = np.asarray(faces, np.int64)
        self.tets = np.asarray(tets, np.int64)
        self.spacing = float(spacing)
        self.patch_model = patch_model
        self._tendons: dict = {}
        self._undo, self._redo = [], []
        # what this mesh alone determines, shared with every copy (copy, with_patch_model)
        self._mesh_caches = _MeshCaches()
        self._embedded = (None, None)       # (the tendons' embedding key, their Embedding)
        for name, route in (tendons or {}).items():
            self._check_route(name, route)
            self._tendons[name] = route

    def __getstate__(self):
        # the geodesic solver (potpourri3d) cannot be pickled: a dataset's Dask workers
        # receive the hand, and with it its routing; they rebuild the solver if they need it
        state = dict(self.__dict__)
        state["_mesh_caches"] = self._mesh_caches.picklable()
        return state

    # ------------------------------------------------------------ building
    @classmethod
    def from_hand(cls, hand) -> "Routing":
        """The hand's routing: its own if it has one, else its node paths as via points
        on those nodes (straight segments, no patch): the same tendons exactly."""
        # a Hand by what it has (the hand module builds routings, so it cannot be imported here)
        if not all(hasattr(hand, a) for a in ("nodes", "faces", "tets", "tendons", "max_contraction")):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        if getattr(hand, "routing", None) is not None:
            return hand.routing.copy()
        r = cls(hand.nodes, hand.faces, hand.tets)
        for (name, path), mc in zip(hand.tendons.items(), hand.max_contraction):
            r._tendons[name] = TendonRoute([r.via_point(int(n)) for n in path],
                                           ["straight"] * (len(path) - 1), float(mc), 0.0)
        return r

    def transfer(self, target) -> "Routing":
        """This routing on another mesh of the same surface (``target``: a Hand, or
        (nodes, faces, tets)): each via point's rest position lands on the other mesh's
        surface (projected; its depth kept), segments, contractions and patches as they
        are. How a design survives remeshing, e.g. for a refinement study.

        Example
        -------
        >>> import foamlab
        >>> from foamlab.hands.meshing import box_mesh
        >>> def finger(divisions):
        ...     nodes, tets = box_mesh((0.016, 0.016, 0.08), divisions)
        ...     base = np.nonzero(nodes[:, 2] == 0)[0]
        ...     return foamlab.Hand.from_arrays(nodes, tets, pins=base, tendons={"t": base[:2]},
        ...                                     fingertips={"tip": base[:1]})
        >>> hands = [finger((2, 2, 8)), finger((4, 4, 16))]
        >>> r = Routing(hands[0].nodes, hands[0].faces, hands[0].tets)
        >>> r.add_tendon("flexor", [(0.0, 0.008, 0.075), (0.0, 0.0065, 0.04), (0.0, 0.008, 0.004)])
        >>> moved = r.transfer(hands[1])
        >>> bool(abs(moved.rest_lengths()["flexor"] - r.rest_lengths()["flexor"]) < 1e-9)
        True
        """
        if hasattr(target, "nodes") and hasattr(target, "faces") and hasattr(target, "tets"):
            nodes, faces, tets = target.nodes, target.faces, target.tets
        else:
            try:
                nodes, faces, tets = target
            except (TypeError, ValueError):
                raise ValueError("transfer to a Hand or to (nodes, faces, tets) of another mesh") from None
        moved = Routing(nodes, faces, tets, spacing=self.spacing, patch_model=self.patch_model)
        for name, route in self._tendons.items():
            on_skin = [np.asarray(v.bary) @ self.nodes[self.faces[v.face]] for v in route.via]
            via = [moved.via_point(p, v.depth) for p, v in zip(on_skin, route.via)]
            there = TendonRoute(via, list(route.segments), route.max_contraction, route.patch_radius)
            moved._check_route(name, there)
            moved._tendons[name] = there
        return moved

    def copy(self) -> "Routing":
        twin = Routing(self.nodes, self.faces, self.tets, spacing=self.spacing, patch_model=self.patch_model)
        twin._tendons = copy.deepcopy(self._tendons)
        # the same mesh: the same surface, geodesic solver, patches and segment gaps; the
        # same tendons: the same embedding (checked against them on use)
        twin._mesh_caches = self._mesh_caches
        twin._embedded = self._embedded
        return twin

    def with_patch_model(self, patch_model: str) -> "Routing":
        """A copy whose patches bind their via points by ``patch_model`` (:data:`PATCH_MODELS`;
        the module docstring says why "affine" is right and "offset" is kept).

        Example
        -------
        >>> import foamlab
        >>> legacy = foamlab.hands.anthropomorphic().routing
        >>> legacy.patch_model, legacy.with_patch_model("affine").patch_model
        ('offset', 'affine')
        """
        if patch_model not in PATCH_MODELS:
            raise ValueError(f"patch_model must be one of {PATCH_MODELS}, got {patch_model!r}")
        twin = self.copy()
        twin.patch_model = patch_model
        return twin

    @property
    def names(self) -> list:
        return list(self._tendons)

    def route(self, name: str) -> TendonRoute:
        self._require(name)
        return self._tendons[name]

    def via_point(self, where, depth: float = 0.0) -> ViaPoint:
        """A ViaPoint from a node index (on one of its triangles), a 3D point in metres
        (projected onto the surface) or a ViaPoint (checked)."""
        if isinstance(where, ViaPoint):
            return where
        if np.ndim(where) == 0:
            node = int(where)
            if not 0 <= node < len(self.nodes):
                raise ValueError(f"node {node} is not in this mesh (0..{len(self.nodes) - 1})")
            rows, cols = np.nonzero(self.faces == node)
            if rows.size == 0:
                raise ValueError(f"node {node} is inside the foam, not on its surface: a via point must "
                                 f"be on the surface (give a surface node, a 3D point, or a depth)")
            bary = np.zeros(3)
            bary[cols[0]] = 1.0
            return ViaPoint(int(rows[0]), tuple(bary), float(depth))
        p = np.asarray(where, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"a via point is a node index, a 3D point (3 numbers, m) or a ViaPoint, got {where!r}")
        surface = self._trimesh()
        closest, distance, face = surface.nearest.on_surface(p[None])
        bary = trimesh.triangles.points_to_barycentric(surface.triangles[face], closest)[0]
        bary = np.clip(bary, 0.0, None)
        return ViaPoint(int(face[0]), tuple(bary / bary.sum()), float(depth))

    # ----------------------------------------------------------- editing
    def add_tendon(self, name: str, via_points, segments="straight", *, max_contraction: float = 0.5,
                   patch_radius: float = DEFAULT_PATCH_RADIUS) -> None:
        """Add a tendon through ``via_points`` (node indices, 3D points or ViaPoints),
        anchor first; ``segments`` one kind for all or one per segment."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a tendon name must be a non-empty string, got {name!r}")
        if name in self._tendons:
            raise ValueError(f"there is already a tendon {name!r}; remove or rename it first")
        via = [self.via_point(v) for v in via_points]
        kinds = [segments] * max(len(via) - 1, 0) if isinstance(segments, str) else list(segments)
        route = TendonRoute(via, kinds, float(max_contraction), float(patch_radius))
        self._check_route(name, route)
        self._edit(lambda t: t.__setitem__(name, route))

    def remove_tendon(self, name: str) -> None:
        self._require(name)
        self._edit(lambda t: t.pop(name))

    def rename_tendon(self, old: str, new: str) -> None:
        self._require(old)
        if not isinstance(new, str) or not new or new in self._tendons:
            raise ValueError(f"cannot rename {old!r} to {new!r}: give a new, unused, non-empty name")
        def rename(tendons):
            items = list(tendons.items())
            tendons.clear()
            tendons.update({(new if k == old else k): v for k, v in items})
        self._edit(rename)

    def move_via(self, name: str, index: int, where) -> None:
        """Move via point ``index`` of a tendon to ``where``."""
        route = self._changed(name)
        route.via[self._index(route, index)] = self.via_point(where, route.via[index].depth)
        self._replace(name, route)

    def insert_via(self, name: str, index: int, where, kind: str = "straight") -> None:
        """Insert a via point before position ``index`` (len(via) appends at the exit)."""
        route = self._changed(name)
        if not 0 <= index <= len(route.via):
            raise ValueError(f"tendon {name!r} has {len(route.via)} via points; insert at 0..{len(route.via)}")
        route.via.insert(index, self.via_point(where))
        route.segments.insert(min(index, len(route.segments)), kind)
        self._replace(name, route)

    def delete_via(self, name: str, index: int) -> None:
        route = self._changed(name)
        if len(route.via) <= 2:
            raise ValueError(f"tendon {name!r} has two via points; a tendon needs at least two "
                             f"(remove the tendon instead)")
        del route.via[self._index(route, index)]
        del route.segments[min(index, len(route.segments) - 1)]
        self._replace(name, route)

    def set_segment(self, name: str, index: int, kind: str) -> None:
        route = self._changed(name)
        if not 0 <= index < len(route.segments):
            raise ValueError(f"tendon {name!r} has segments 0..{len(route.segments) - 1}, got {index}")
        route.segments[index] = kind
        self._replace(name, route)

    def set_tendon(self, name: str, *, max_contraction=None, patch_radius=None) -> None:
        route = self._changed(name)
        if max_contraction is not None:
            route.max_contraction = float(max_contraction)
        if patch_radius is not None:
            route.patch_radius = float(patch_radius)
        self._replace(name, route)

    @contextmanager
    def grouped(self):
        """Edits inside this block undo as one step (a drag that moves a via point
        through many positions)."""
        before, depth = copy.deepcopy(self._tendons), len(self._undo)
        try:
            yield self
        finally:
            if len(self._undo) > depth:
                del self._undo[depth:]
                self._undo.append(before)

    def mirror_tendon(self, name: str, new_name: str, point, normal) -> None:
        """Add ``new_name``: tendon ``name`` reflected across the plane through
        ``point`` with ``normal`` (e.g. a finger's mid-plane: a flexor's twin on the
        other side), each via point projected back onto the surface."""
        point, normal = np.asarray(point, float), np.asarray(normal, float)
        if point.shape != (3,) or normal.shape != (3,) or not np.linalg.norm(normal) > 0:
            raise ValueError("a mirror plane needs a point (3,) and a non-zero normal (3,), in metres")
        n = normal / np.linalg.norm(normal)
        rest = self.positions(name)
        mirrored = rest - 2.0 * ((rest - point) @ n)[:, None] * n
        self._copy(name, new_name, mirrored)

    def copy_tendon(self, name: str, new_name: str, translation, rotation=None) -> None:
        """Add ``new_name``: tendon ``name`` moved by p -> rotation @ p + translation
        (``rotation`` a 3 x 3 rotation matrix, default none; ``translation`` (3,) m), each
        via point projected back onto the surface. From one finger to another:
        ``foamlab.model.anatomy.frame_map`` gives the rotation and translation between their
        frames (a plain shift suits fingers that face the same way)."""
        shift = np.asarray(translation, float)
        if shift.shape != (3,) or not np.all(np.isfinite(shift)):
            raise ValueError(f"translation must be three numbers in metres, got {translation!r}")
        R = np.eye(3) if rotation is None else np.asarray(rotation, float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation must be a 3 x 3 rotation matrix (orthonormal, determinant +1); "
                             "use mirror_tendon for a reflection")
        self._copy(name, new_name, self.positions(name) @ R.T + shift)

    def add_straight_tendon(self, name: str, start, end, side, *, n_via: int = 6,
                            segments: str = "geodesic", **options) -> None:
        """A preset: a tendon "straight up" one side of a finger, from ``start`` (near the
        fingertip: the anchor) to ``end`` (near its base: the exit), on the side of the
        surface that ``side`` points to (a direction, e.g. the palm's normal for a flexor,
        minus it for an extensor). ``n_via`` points on the line are pushed out along
        ``side`` and projected onto the surface; ``options`` go to :meth:`add_tendon`.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> r = Routing.from_hand(hand)
        >>> tip = hand.rest_fingertips()[1]
        >>> r.add_straight_tendon("finger2_palm_side", tip - [0, 0, 0.004], tip - [0, 0, 0.06], side=(0, 1, 0))
        >>> len(r.route("finger2_palm_side").via), r.route("finger2_palm_side").segments[0]
        (6, 'geodesic')
        """
        start, end = _point(start, "start"), _point(end, "end")
        if int(n_via) < 2:
            raise ValueError(f"n_via must be at least 2, got {n_via}")
        line = start + np.linspace(0.0, 1.0, int(n_via))[:, None] * (end - start)
        self.add_tendon(name, self._skin_hits(line, [_direction(side, "side")] * len(line)), segments,
                        **options)

    def add_skin_tendon(self, name: str, waypoints, side, *, spacing: float = 0.008,
                        segments: str = "geodesic", **options) -> None:
        """A preset: a tendon along the polyline ``waypoints`` (anchor first, m), laid on
        the skin on the side that ``side`` points to (one direction for all, or one per
        waypoint, blended between them), a via point about every ``spacing`` m and at
        each waypoint. Each point is pushed out along its side and projected onto the
        nearest skin there (this finger's, not a neighbour's). ``options`` go to
        :meth:`add_tendon`. How the shipped hands route tendons that bend round a palm.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> r = Routing.from_hand(hand)
        >>> tip = hand.rest_fingertips()[1]
        >>> down_and_in = [tip - [0, 0, 0.004], tip - [0, 0, 0.075], (0.0, 0.005, 0.02)]
        >>> r.add_skin_tendon("finger2_long_flexor", down_and_in, side=[(0, -1, 0), (0, -1, 0), (0, 0, 1)])
        >>> len(r.route("finger2_long_flexor").via)
        13
        """
        points = np.array([_point(p, "a waypoint") for p in waypoints])
        if len(points) < 2:
            raise ValueError(f"a tendon needs at least two waypoints, got {len(points)}")
        sides = [side] * len(points) if np.ndim(side) == 1 else list(side)
        if len(sides) != len(points):
            raise ValueError(f"give one side for all waypoints or one per waypoint ({len(points)}), "
                             f"got {len(sides)}")
        sides = np.array([_direction(d, "side") for d in sides])
        if not spacing > 0:
            raise ValueError(f"spacing must be a positive length in m, got {spacing!r}")
        line, dirs = [points[0]], [sides[0]]
        for k in range(len(points) - 1):
            n = max(1, int(np.ceil(np.linalg.norm(points[k + 1] - points[k]) / spacing)))
            for t in np.linspace(0.0, 1.0, n + 1)[1:]:
                line.append(points[k] + t * (points[k + 1] - points[k]))
                dirs.append(_direction((1 - t) * sides[k] + t * sides[k + 1], "a blended side"))
        self.add_tendon(name, self._skin_hits(np.array(line), dirs), segments, **options)

    def _skin_hits(self, line, sides):
        """Each point of ``line`` pushed out along its side and projected onto the
        surface crossing nearest to it on that side."""
        surface = self._trimesh()
        hits = []
        for p, unit in zip(line, sides):
            reach = 0.05 * unit                             # from far outside toward the line
            locations, _, _ = surface.ray.intersects_location([p + reach], [-reach])
            ahead = (locations - p) @ unit if len(locations) else np.zeros(0)
            if np.any(ahead >= -1e-9):
                # the crossing nearest the line on that side: this finger's skin, not a neighbour's
                hit = locations[np.argmin(np.where(ahead >= -1e-9, ahead, np.inf))]
            elif len(ahead) and np.abs(ahead).min() <= 0.005:
                hit = locations[np.argmin(np.abs(ahead))]    # the point is just outside the skin
            else:
                raise ValueError(f"no surface on the {tuple(np.round(unit, 2).tolist())} side of "
                                 f"{tuple(np.round(p * 1e3, 1).tolist())} mm; check the points and sides")
            if not hits or np.linalg.norm(hit - hits[-1]) >= 2 * self.spacing:
                hits.append(hit)      # (where the line turns a corner two can land together)
        return hits

    def _copy(self, name, new_name, points):
        route = self.route(name)
        self.add_tendon(new_name, [self.via_point(p, v.depth) for p, v in zip(points, route.via)],
                        list(route.segments), max_contraction=route.max_contraction,
                        patch_radius=route.patch_radius)

    def undo(self) -> None:
        if not self._undo:
            raise ValueError("nothing to undo")
        self._redo.append(copy.deepcopy(self._tendons))
        self._tendons = self._undo.pop()

    def redo(self) -> None:
        if not self._redo:
            raise ValueError("nothing to redo")
        self._undo.append(copy.deepcopy(self._tendons))
        self._tendons = self._redo.pop()

    # --------------------------------------------------------- questions
    def rest_lengths(self) -> dict:
        """{name: rest length (m)} of every tendon, as the simulator measures it."""
        emb = self.embedding()
        return dict(zip(emb.names, emb.lengths(self.nodes)))

    def positions(self, name: str) -> np.ndarray:
        """Rest positions (k, 3) of a tendon's via points (m)."""
        return np.array([self._rest_point(v) for v in self.route(name).via])

    def embedding(self) -> Embedding:
        """Every tendon's points (via points and the points of geodesic segments) bound
        into the mesh (see the module docstring). Computed once for the tendons as they
        are (an edit, an undo or a change of patch model or spacing computes it afresh;
        copies of this routing share it): do not write into its arrays.

        Example
        -------
        >>> import foamlab
        >>> r = Routing.from_hand(foamlab.hands.four_finger())
        >>> r.embedding() is r.embedding() is r.copy().embedding()
        True
        >>> r.remove_tendon("finger1_left"); r.embedding().n_tendons
        9
        """
        key = self._embedding_key()
        if self._embedded[0] != key:
            self._embedded = (key, self._embed_all())
        return self._embedded[1]

    def _embedding_key(self):
        """Everything the embedding depends on besides the mesh (cheap to build and compare)."""
        return (self.patch_model, self.spacing,
                tuple((name, tuple(r.via), tuple(r.segments), r.patch_radius) for name, r in self._tendons.items()))

    def _embed_all(self) -> Embedding:
        per_tendon = []
        for name, route in self._tendons.items():
            points = []
            for i, v in enumerate(route.via):
                if i > 0 and route.segments[i - 1] == "geodesic":
                    points += [self._embed(self.via_point(p), route.patch_radius)
                               for p in self._geodesic_points(route.via[i - 1], v)]
                points.append(self._embed(v, route.patch_radius))
            per_tendon.append(points)
        return Embedding.from_points(self.names, per_tendon)

    def node_paths(self) -> dict:
        """Each tendon as the nearest surface nodes of its points (consecutive repeats
        dropped): the paper's node-bound form, for views and tools that need nodes."""
        emb = self.embedding()
        paths = {}
        for t, name in enumerate(emb.names):
            nearest = []
            for p in range(emb.point_ptr[t], emb.point_ptr[t + 1]):
                lo, hi = emb.w_ptr[p], emb.w_ptr[p + 1]
                n = int(emb.nodes[lo + np.argmax(emb.weights[lo:hi])])
                if not nearest or nearest[-1] != n:
                    nearest.append(n)
            if len(nearest) < 2:
                raise ValueError(f"tendon {name!r} has all its points nearest one node; spread its via points")
            paths[name] = np.array(nearest)
        return paths

    def max_contraction(self) -> dict:
        return {name: r.max_contraction for name, r in self._tendons.items()}

    # ------------------------------------------------------------- storage
    def to_dict(self) -> dict:
        doc = {"spacing": self.spacing, "tendons": {n: r.to_dict() for n, r in self._tendons.items()}}
        if self.patch_model != "offset":
            # no key means "offset" (files before the key): their contents, digests and
            # recorded results stay as they were
            doc["patch_model"] = self.patch_model
        return doc

    @classmethod
    def from_dict(cls, doc: dict, nodes, faces, tets) -> "Routing":
        try:
            tendons = {name: TendonRoute([ViaPoint(int(v["face"]), tuple(float(b) for b in v["bary"]),
                                                   float(v.get("depth", 0.0))) for v in r["via"]],
                                         list(r["segments"]), float(r.get("max_contraction", 0.5)),
                                         float(r.get("patch_radius", 0.0)))
                       for name, r in doc["tendons"].items()}
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"the routing is damaged ({type(err).__name__}: {err}); save the hand again") from None
        model = doc.get("patch_model", "offset")
        if model not in PATCH_MODELS:
            raise ValueError(f"the routing's patch_model {model!r} is not one of {PATCH_MODELS}; "
                             f"save the hand again with this foamlab")
        return cls(nodes, faces, tets, tendons, spacing=float(doc.get("spacing", DEFAULT_SPACING)),
                   patch_model=model)

    def digest_text(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    # --------------------------------------------------------------- checks
    def validate(self, pins=()) -> None:
        """Check every tendon (raises ValueError naming the problem): via points on the
        surface, segments of known kinds, consecutive points at least ``spacing`` apart,
        straight segments inside the body, no via point but the exit on pinned nodes."""
        pinned = set(int(p) for p in np.atleast_1d(pins))
        for name, route in self._tendons.items():
            self._check_route(name, route)
            for i, v in enumerate(route.via[:-1]):
                held = self.faces[v.face][np.asarray(v.bary) > 0]
                if pinned and all(int(n) in pinned for n in held):
                    raise ValueError(f"via point {i} of tendon {name!r} is on the pinned base: a tendon "
                                     f"pulling there moves nothing; only its exit may be there")
        straight = [(name, i, route.via[i], route.via[i + 1]) for name, route in self._tendons.items()
                    for i, kind in enumerate(route.segments) if kind == "straight"]
        gaps = self._segment_gaps([(a, b) for _, _, a, b in straight])
        for (name, i, _, _), gap in zip(straight, gaps):
            if gap > 0.5e-3:
                raise ValueError(f"segment {i} of tendon {name!r} (via point {i} to {i + 1}) leaves the "
                                 f"body by up to {gap * 1e3:.1f} mm: add a via point between, or "
                                 f"make it a geodesic segment (it then follows the surface)")

    def _segment_gaps(self, segments) -> list:
        """How far (m) each straight segment (a pair of ViaPoints) leaves the body, sampled
        at 4 inner points; one batched query for the segments not seen before (the studio
        validates on every edit, and most segments are unchanged)."""
        cache = self._mesh_caches.gaps
        new = [seg for seg in dict.fromkeys(segments) if seg not in cache]
        if new:
            surface = self._trimesh()
            inner = np.concatenate([self._rest_point(a) + np.linspace(0.2, 0.8, 4)[:, None] *
                                    (self._rest_point(b) - self._rest_point(a)) for a, b in new])
            outside = ~surface.contains(inner)
            gap = np.zeros(len(inner))
            if outside.any():
                gap[outside] = np.abs(surface.nearest.signed_distance(inner[outside]))
            for seg, g in zip(new, gap.reshape(-1, 4).max(axis=1)):
                cache[seg] = float(g)
        return [cache[seg] for seg in segments]

    def _check_route(self, name, route: TendonRoute):
        if len(route.via) < 2:
            raise ValueError(f"tendon {name!r} needs at least two via points (anchor and exit), got {len(route.via)}")
        if len(route.segments) != len(route.via) - 1:
            raise ValueError(f"tendon {name!r} has {len(route.via)} via points and {len(route.segments)} "
                             f"segment kinds; give one kind per segment ({len(route.via) - 1})")
        bad = [k for k in route.segments if k not in SEGMENT_KINDS]
        if bad:
            raise ValueError(f"tendon {name!r}: unknown segment kind {bad[0]!r}; use one of {SEGMENT_KINDS}")
        if not 0 < route.max_contraction <= 1:
            raise ValueError(f"tendon {name!r}: max_contraction must lie in (0, 1], got {route.max_contraction}")
        if not (np.isfinite(route.patch_radius) and 0 <= route.patch_radius <= MAX_PATCH_RADIUS):
            raise ValueError(f"tendon {name!r}: patch_radius must be 0..{MAX_PATCH_RADIUS} m, got {route.patch_radius} "
                             f"(it is in metres: 3 mm is 0.003)")
        for i, v in enumerate(route.via):
            if not 0 <= v.face < len(self.faces):
                raise ValueError(f"via point {i} of tendon {name!r} names face {v.face}, not on this "
                                 f"surface (0..{len(self.faces) - 1})")
            b = np.asarray(v.bary, float)
            if b.shape != (3,) or b.min() < -1e-9 or abs(b.sum() - 1) > 1e-6:
                raise ValueError(f"via point {i} of tendon {name!r} is off its triangle (barycentric "
                                 f"{tuple(np.round(b, 4).tolist())}: three numbers >= 0 summing to 1)")
            if not (np.isfinite(v.depth) and v.depth >= 0):
                raise ValueError(f"via point {i} of tendon {name!r}: depth must be >= 0 m, got {v.depth}")
        rest = np.array([self._rest_point(v) for v in route.via])
        gaps = np.linalg.norm(np.diff(rest, axis=0), axis=1)
        if gaps.min() < self.spacing:
            i = int(np.argmin(gaps))
            raise ValueError(f"via points {i} and {i + 1} of tendon {name!r} are {gaps[i] * 1e3:.2f} mm "
                             f"apart, closer than the spacing {self.spacing * 1e3:g} mm: move or delete one")

    # ------------------------------------------------------------ internals
    def _require(self, name):
        if name not in self._tendons:
            raise ValueError(f"no tendon {name!r}; this routing has {', '.join(map(repr, self._tendons)) or '(none)'}")

    def _index(self, route, index):
        if not -len(route.via) <= index < len(route.via):
            raise ValueError(f"via point index {index} out of range (0..{len(route.via) - 1})")
        return index % len(route.via)

    def _edit(self, change):
        before = copy.deepcopy(self._tendons)
        change(self._tendons)
        self._undo.append(before)
        self._redo.clear()

    def _changed(self, name) -> TendonRoute:
        self._require(name)
        return copy.deepcopy(self._tendons[name])

    def _replace(self, name, route):
        self._check_route(name, route)
        self._edit(lambda t: t.__setitem__(name, route))

    def _rest_point(self, v: ViaPoint) -> np.ndarray:
        tri = self.nodes[self.faces[v.face]]
        p = np.asarray(v.bary) @ tri
        if v.depth:
            n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
            p = p - v.depth * n / np.linalg.norm(n)
        return p

    def _embed(self, v: ViaPoint, patch_radius: float):
        if v.depth > 0:
            return self._embed_in_tet(v)
        if patch_radius > 0 and self.patch_model == "affine":
            key = (v, patch_radius)
            patches = self._mesh_caches.patches
            if key not in patches:
                patches[key] = self._affine_patch(v, patch_radius)
            return patches[key]
        p = self._rest_point(v)
        if patch_radius > 0:
            surface_nodes = self._surface_nodes()
            d = np.linalg.norm(self.nodes[surface_nodes] - p, axis=1)
            inside = d < patch_radius
            if inside.any():
                w = (1.0 - (d[inside] / patch_radius) ** 2) ** 2
                nodes = surface_nodes[inside]
                w = w / w.sum()
                return nodes, w, p - w @ self.nodes[nodes]
        keep = np.asarray(v.bary) > 0
        return self.faces[v.face][keep], np.asarray(v.bary)[keep], np.zeros(3)

    def _affine_patch(self, v: ViaPoint, patch_radius):
        """Weights over the patch's nodes and the via point's triangle: the smooth bump,
        changed as little as possible (non-negative least squares) so that they sum to one
        and reproduce the rest point p (to 0.1 um or better; the last trace goes into c). The
        triangle's barycentric weights are one such set, so there always is one, and the
        change is never larger than going over to them. Non-negative: every node of a patch
        is pulled the way the tendon pulls, as the skin around a stitch is."""
        p = self._rest_point(v)
        skin = self._surface_nodes()
        near = skin[np.linalg.norm(self.nodes[skin] - p, axis=1) < patch_radius]
        nodes = np.union1d(near, self.faces[v.face])
        X = self.nodes[nodes]
        d = np.linalg.norm(X - p, axis=1)
        bump = (1.0 - np.minimum(d / patch_radius, 1.0) ** 2) ** 2
        bump = bump / bump.sum() if bump.sum() > 0 else np.full(len(nodes), 1.0 / len(nodes))
        # rows: closeness to the bump, then (heavily weighted) sum one and reproduction of p
        reproduce = 1e5 * np.vstack([(X - p).T / patch_radius, np.ones(len(nodes))])
        A = np.vstack([np.eye(len(nodes)), reproduce])
        b = np.concatenate([bump, [0.0, 0.0, 0.0, 1e5]])
        w = nnls(A, b, maxiter=50 * len(nodes))[0]
        keep = w > 1e-12
        nodes, w = nodes[keep], w[keep] / w[keep].sum()
        return nodes, w, p - w @ self.nodes[nodes]

    def _embed_in_tet(self, v: ViaPoint):
        p = self._rest_point(v)
        X = self.nodes[self.tets]
        T = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))
        lam = np.linalg.solve(T, (p - X[:, 0])[:, :, None])[:, :, 0]
        bary = np.column_stack([1 - lam.sum(axis=1), lam])
        inside = np.nonzero(bary.min(axis=1) >= -1e-9)[0]
        if inside.size == 0:
            raise ValueError(f"a via point {v.depth * 1e3:.1f} mm under the skin lies outside the foam; "
                             f"use a smaller depth")
        k = inside[0]
        return self.tets[k], np.clip(bary[k], 0, None) / np.clip(bary[k], 0, None).sum(), np.zeros(3)

    def _surface_nodes(self):
        caches = self._mesh_caches
        if caches.skin_nodes is None:                       # once per mesh: every patch asks
            caches.skin_nodes = np.unique(self.faces)
        return caches.skin_nodes

    def _trimesh(self):
        caches = self._mesh_caches
        if caches.surface is None:
            caches.surface = trimesh.Trimesh(self.nodes, self.faces, process=False)
        return caches.surface

    def _geodesic_points(self, a: ViaPoint, b: ViaPoint) -> np.ndarray:
        """Interior points of the surface's shortest path from a to b (edge-flip
        geodesic between the nearest surface vertices)."""
        import potpourri3d as pp3d
        caches = self._mesh_caches
        if caches.geodesic is None:
            used = self._surface_nodes()
            local = np.full(len(self.nodes), -1)
            local[used] = np.arange(used.size)
            caches.geodesic = (pp3d.EdgeFlipGeodesicSolver(self.nodes[used], local[self.faces]), used, local)
        solver, used, local = caches.geodesic
        ends = []
        for v in (a, b):
            ends.append(int(local[self.faces[v.face][int(np.argmax(v.bary))]]))
        if ends[0] == ends[1]:
            return np.zeros((0, 3))
        path = solver.find_geodesic_path(ends[0], ends[1])
        pa, pb = self._rest_point(a), self._rest_point(b)
        inner = path[1:-1]
        far = (np.linalg.norm(inner - pa, axis=1) >= self.spacing) & (np.linalg.norm(inner - pb, axis=1) >= self.spacing)
        return inner[far]


class _MeshCaches:
    """What a routing derives from its mesh alone, made when first asked for and never
    changed after: the surface (trimesh, for projections and inside tests), the geodesic
    solver, the affine patches ((ViaPoint, radius) -> weights) and the straight segments'
    gaps ((ViaPoint, ViaPoint) -> m). Copies of a routing share one, so an edit in the
    design studio (a routing copied into a new hand) rebuilds none of it."""

    def __init__(self):
        self.surface = None
        self.geodesic = None
        self.patches: dict = {}
        self.gaps: dict = {}
        self.skin_nodes = None

    def picklable(self) -> "_MeshCaches":
        # the geodesic solver (potpourri3d) cannot be pickled: a dataset's Dask workers
        # receive the hand, and with it its routing; they rebuild the solver if they need it
        twin = _MeshCaches()
        twin.__dict__.update(self.__dict__)
        twin.geodesic = None
        return twin
