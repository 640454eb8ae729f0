"""The :class:`Hand`: a tet mesh of the foam with pins, tendon routings and fingertips.

A hand is stored as two files side by side (see ``data/README.md``):

- ``NAME.json``: human-readable header: format version, units, metadata, pinned
  nodes, tendon routings (ordered node paths), each tendon's maximum contraction and
  fingertips (node sets);
- ``NAME.npz``: the arrays ``nodes`` (n, 3) float64 in metres, ``tets`` (m, 4) int
  and ``faces`` (k, 3) int (outward-oriented surface triangles).
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from foamlab._util import check_extent
from foamlab.model.embedding import Embedding
from foamlab.model.routing import Routing

__all__ = ["Hand", "boundary_faces", "DEFAULT_MAX_CONTRACTION"]

FORMAT = "foamlab-hand"
#: 2 added ``max_contraction``; a version-1 file has none and reads as 1.0 (there an
#: activation was the contraction level itself, so its recorded activations keep their meaning)
#: 3 added an optional ``routing`` (via points on the surface, foamlab.model.routing); a file
#: without one means node-bound tendons, as before
FORMAT_VERSION = 3

#: The contraction level alpha (l_c = l_0 (1 - alpha)) that activation 1 asks of a tendon.
#: The paper validated its model from 0 % to 50 % contraction and gave each physical
#: tendon a "maximum actuation" (normalised actuation 1); beyond about 0.6 a tendon of
#: this stiffness pulls kilonewtons and crushes the foam, which no servo can do.
DEFAULT_MAX_CONTRACTION = 0.5

def boundary_faces(tets: np.ndarray, nodes: np.ndarray | None = None) -> np.ndarray:
    """Surface triangles of a tet mesh: faces used by exactly one tet, wound so that
    their normals point out of the solid (for positively oriented tets).

    Example
    -------
    >>> boundary_faces(np.array([[0, 1, 2, 3]])).shape
    (4, 3)
    """
    tets = np.asarray(tets)
    # faces opposite vertex 0..3, wound outward for a tet with positive volume
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return np.ascontiguousarray(faces[counts[inverse.ravel()] == 1])


def _index_array(value, name: str, n_nodes: int, *, min_size: int = 1) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of node indices, got shape {arr.shape}")
    if arr.size < min_size:
        raise ValueError(f"{name} must name at least {min_size} node(s), got {arr.size}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise ValueError(f"{name} must hold integer node indices, got {arr[:5]}...")
        arr = arr.astype(np.int64)
    arr = arr.astype(np.int64)
    bad = arr[(arr < 0) | (arr >= n_nodes)]
    if bad.size:
        raise ValueError(f"{name} names node(s) {bad[:8].tolist()} that do not exist "
                         f"(the mesh has nodes 0..{n_nodes - 1})")
    return arr


class Hand:
    """A foam hand: nodes (m), tets, surface faces, pins, tendons, fingertips.

    Build one with :meth:`from_arrays`, :meth:`load`, or :mod:`foamlab.hands`.

    Attributes
    ----------
    nodes : (n_nodes, 3) float array, rest positions in metres
    tets : (n_tets, 4) int array, positively oriented linear tetrahedra
    faces : (n_faces, 3) int array, outward surface triangles
    pins : (n_pins,) int array, nodes held to their rest position by stiff springs
    tendons : dict name -> (m_i,) int array, the ordered node path of each tendon
    max_contraction : (n_tendons,) float array in (0, 1], tendon order: the contraction
        level that activation 1 means for each tendon (activation a contracts tendon t
        to l_c = l_0 (1 - a max_contraction[t]))
    max_tension : None (no limit) or (n_tendons,) float array in N: the most each
        tendon pulls (its servo's stall torque over the pulley radius)
    fingertips : dict name -> int array, the node set whose mean is the fingertip
    metadata : dict, free-form (units, provenance, ...)

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> hand.n_tendons, len(hand.fingertips)
    (10, 4)
    """

    def __init__(self, nodes, tets, faces, pins, tendons, fingertips, metadata, max_contraction,
                 max_tension=None, routing=None):
        self.nodes = nodes
        self.routing = routing
        self._embedding = None
        self.tets = tets
        self.faces = faces
        self.pins = pins
        self.tendons = tendons
        self.max_contraction = max_contraction
        self.max_tension = max_tension
        self.fingertips = fingertips
        self.metadata = metadata

    # ------------------------------------------------------------------ building
    @classmethod
    def from_arrays(cls, nodes, tets, pins, tendons=None, fingertips=None, *, faces=None,
                    metadata=None, fix_orientation: bool = False,
                    max_contraction=DEFAULT_MAX_CONTRACTION, max_tension=None,
                    scale: float = 1.0) -> "Hand":
        """Build and validate a hand from plain arrays.

        Parameters
        ----------
        nodes : (n, 3) rest positions in metres.
        tets : (m, 4) node indices of linear tetrahedra (positive volume).
        pins : node indices held in place (at least three, not collinear).
        tendons : {name: node path}, each path at least two nodes long.
        fingertips : {name: node indices}; a fingertip is the mean of its nodes.
        faces : optional surface triangles; computed from the tets when omitted.
        max_contraction : the contraction level of activation 1, in (0, 1]: one number
            for every tendon, one per tendon in order, or {name: value}.
        max_tension : the most each tendon can pull, in N (its servo's stall torque over
            the pulley radius): None for no limit, one number, one per tendon or {name:
            value}; see :meth:`with_max_tension`.
        fix_orientation : reorder the nodes of negatively oriented tets instead of
            rejecting them.
        scale : factor applied to ``nodes`` (e.g. 1e-3 for coordinates in millimetres).
            The scaled hand must measure 1 mm to 1 m across.

        Raises
        ------
        ValueError
            naming the problem: NaNs, wrong shapes, indices out of range,
            inverted or degenerate tets, unused nodes, too few pins, bad tendons,
            a size that suggests other units than metres.

        Example
        -------
        >>> X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.]]) * 0.01
        >>> h = Hand.from_arrays(X, [[0, 1, 2, 3]], pins=[0, 1, 2],
        ...                      tendons={"t": [0, 3]}, fingertips={"tip": [3]})
        >>> h.n_nodes, h.n_tets, h.n_tendons
        (4, 1, 1)
        """
        nodes = np.asarray(nodes, dtype=float)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] < 4:
            raise ValueError(f"nodes must be an (n >= 4, 3) array of positions in metres, "
                             f"got shape {nodes.shape}")
        if not np.all(np.isfinite(nodes)):
            bad = np.unique(np.nonzero(~np.isfinite(nodes))[0])
            raise ValueError(f"nodes contain NaN or infinite coordinates at node(s) {bad[:8].tolist()}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive factor, got {scale!r}")
        nodes = nodes * float(scale) if scale != 1.0 else nodes
        check_extent(float(np.ptp(nodes, axis=0).max()), scale, what="the hand")
        n = nodes.shape[0]
        tets = np.asarray(tets)
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] < 1:
            raise ValueError(f"tets must be an (m >= 1, 4) array of node indices, got shape {tets.shape}")
        tets = _index_array(tets.ravel(), "tets", n).reshape(-1, 4)
        repeated = np.nonzero((np.sort(tets, axis=1)[:, 1:] == np.sort(tets, axis=1)[:, :-1]).any(axis=1))[0]
        if repeated.size:
            raise ValueError(f"degenerate tets {repeated[:8].tolist()}: a tet uses the same node twice")
        vol = _signed_volumes(nodes, tets)
        scale = np.ptp(nodes, axis=0).max()
        tiny = np.abs(vol) <= 1e-12 * scale ** 3
        if tiny.any():
            raise ValueError(f"degenerate tets {np.nonzero(tiny)[0][:8].tolist()}: zero volume "
                             f"(flat or collapsed elements)")
        if (vol < 0).any():
            if not fix_orientation:
                raise ValueError(f"inverted tets {np.nonzero(vol < 0)[0][:8].tolist()} "
                                 f"({int((vol < 0).sum())} in all) have negative volume; "
                                 f"pass fix_orientation=True to reorder their nodes")
            tets = tets.copy()
            tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
        used = np.zeros(n, bool)
        used[tets.ravel()] = True
        if not used.all():
            raise ValueError(f"node(s) {np.nonzero(~used)[0][:8].tolist()} belong to no tet; "
                             f"remove unused nodes")
        pins = np.unique(_index_array(pins, "pins", n, min_size=3))
        centred = nodes[pins] - nodes[pins].mean(axis=0)
        if pins.size < 3 or np.linalg.matrix_rank(centred, tol=1e-9 * scale) < 2:
            raise ValueError("pins must hold at least three nodes that are not on one line; "
                             "otherwise the hand can rotate freely")
        tendons = dict(tendons or {})
        clean_tendons = {}
        for name, path in tendons.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"tendon names must be non-empty strings, got {name!r}")
            path = _index_array(path, f"tendon {name!r}", n, min_size=2)
            if np.any(path[1:] == path[:-1]):
                raise ValueError(f"tendon {name!r} repeats a node twice in a row "
                                 f"(zero-length segment)")
            seg = np.linalg.norm(np.diff(nodes[path], axis=0), axis=1)
            if np.any(seg <= 1e-9 * scale):
                raise ValueError(f"tendon {name!r} has a zero-length segment "
                                 f"(two path nodes at the same position)")
            clean_tendons[name] = path
        fingertips = dict(fingertips or {})
        clean_tips = {}
        for name, idx in fingertips.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"fingertip names must be non-empty strings, got {name!r}")
            clean_tips[name] = np.unique(_index_array(idx, f"fingertip {name!r}", n))
        if faces is None:
            faces = boundary_faces(tets)
        else:
            faces = _index_array(np.asarray(faces).ravel(), "faces", n).reshape(-1, 3)
        return cls(nodes, np.ascontiguousarray(tets), faces, pins, clean_tendons, clean_tips,
                   dict(metadata or {}), _max_contraction(max_contraction, list(clean_tendons)),
                   tension_limits(max_tension, list(clean_tendons)))

    def with_max_contraction(self, max_contraction) -> "Hand":
        """A copy of this hand whose activation 1 means another contraction level.

        Example
        -------
        >>> import foamlab
        >>> foamlab.hands.four_finger().with_max_contraction(0.3).max_contraction[:2]
        array([0.3, 0.3])
        """
        if self.routing is not None:
            routing = self.routing.copy()
            for name, mc in zip(self.tendon_names, _max_contraction(max_contraction, self.tendon_names)):
                routing.route(name).max_contraction = float(mc)
            return self.with_routing(routing)
        return Hand(self.nodes, self.tets, self.faces, self.pins, self.tendons, self.fingertips,
                    dict(self.metadata), _max_contraction(max_contraction, self.tendon_names),
                    self.max_tension)

    def with_routing(self, routing) -> "Hand":
        """A copy of this hand with another tendon routing (a :class:`foamlab.model.routing.Routing`
        of this mesh): its tendons, their maximum contractions and the way they attach.
        ``hand.tendons`` then holds each tendon's nearest surface nodes (for views and
        tools that need nodes); the simulator uses the routing's exact embedding. A force
        limit is kept for tendons that keep their names.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> r = foamlab.model.routing.Routing.from_hand(hand)
        >>> r.remove_tendon("finger1_left")
        >>> hand.with_routing(r).n_tendons
        9
        """
        if not isinstance(routing, Routing):
            raise TypeError(f"with_routing takes a foamlab.model.routing.Routing, got {type(routing).__name__}")
        if routing.nodes.shape != self.nodes.shape or not np.array_equal(routing.faces, self.faces):
            raise ValueError("this routing belongs to another mesh (its nodes or surface differ); "
                             "build it with Routing.from_hand(hand) on this hand")
        routing.validate(self.pins)
        names = routing.names
        if not names:
            raise ValueError("the routing has no tendons")
        limit = None
        if self.max_tension is not None:
            old = dict(zip(self.tendon_names, self.max_tension))
            limit = [old.get(n, np.inf) for n in names]
        return Hand(self.nodes, self.tets, self.faces, self.pins, routing.node_paths(), self.fingertips,
                    dict(self.metadata), _max_contraction(routing.max_contraction(), names),
                    tension_limits(limit, names), routing.copy())

    def embedding(self):
        """Where each tendon's points sit in the mesh (a :class:`foamlab.model.embedding.Embedding`):
        the routing's if the hand has one, else one node per point."""
        if self._embedding is None:
            self._embedding = (self.routing.embedding() if self.routing is not None
                               else Embedding.from_node_paths(self.tendons))
        return self._embedding

    def with_max_tension(self, max_tension) -> "Hand":
        """A copy of this hand whose tendons pull at most ``max_tension`` newtons (one
        number, one per tendon, {name: value}, or None for no limit): a servo stalls at
        its torque, so a tendon cannot pull more than stall torque / pulley radius
        (``foamlab.fabrication`` sizes them). The simulator then holds a tendon at its
        limit instead of contracting it further.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger().with_max_tension(20.0)
        >>> hand.max_tension[:2], hand.with_max_tension(None).max_tension
        (array([20., 20.]), None)
        """
        return Hand(self.nodes, self.tets, self.faces, self.pins, self.tendons, self.fingertips,
                    dict(self.metadata), self.max_contraction,
                    tension_limits(max_tension, self.tendon_names), self.routing)

    # ---------------------------------------------------------------- properties
    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def n_tendons(self) -> int:
        return len(self.tendons)

    @property
    def n_fingers(self) -> int:
        return len(self.fingertips)

    @property
    def tendon_names(self) -> list[str]:
        return list(self.tendons)

    @property
    def fingertip_names(self) -> list[str]:
        return list(self.fingertips)

    @property
    def tendon_rest_lengths(self) -> np.ndarray:
        """l_0 of each tendon: the length of its polyline in the rest mesh (m)."""
        return self.embedding().lengths(self.nodes)

    @property
    def volume(self) -> float:
        """Rest volume of the foam in m^3."""
        return float(_signed_volumes(self.nodes, self.tets).sum())

    def rest_fingertips(self) -> np.ndarray:
        """Fingertip positions (n_fingers, 3) of the undeformed hand."""
        return np.array([self.nodes[i].mean(axis=0) for i in self.fingertips.values()])

    def digest(self) -> str:
        """Content digest (SHA-1 hex) of everything that determines what the hand
        simulates: rest nodes, tets, pins, tendon routes, maximum contractions and
        fingertip node sets (not its name or other metadata). Caches and resumable
        outputs are keyed by it, so a re-routed tendon is never mistaken for the old one.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> hand.digest() == hand.with_max_contraction(0.5).digest() != hand.with_max_contraction(0.4).digest()
        True
        """
        h = hashlib.sha1()
        for arr in (self.nodes.astype(np.float64), self.tets.astype(np.int64), self.pins.astype(np.int64),
                    self.max_contraction.astype(np.float64)):
            h.update(np.ascontiguousarray(arr).tobytes())
        h.update(json.dumps({"tendons": {k: np.asarray(v).tolist() for k, v in self.tendons.items()},
                             "fingertips": {k: np.asarray(v).tolist() for k, v in self.fingertips.items()}},
                            sort_keys=False).encode())
        if self.max_tension is not None:        # hands without a limit keep their old digests
            h.update(b"max_tension" + self.max_tension.astype(np.float64).tobytes())
        if self.routing is not None:            # ... and so do hands without a routing
            h.update(b"routing" + self.routing.digest_text().encode())
        return h.hexdigest()

    def differences(self, other: "Hand", atol: float = 0.0) -> list[str]:
        """Which parts of the simulated content differ from another hand's.

        ``atol`` lets the rest nodes (m) and the routing's numbers (via points' barycentric
        coordinates, depths) differ by that much: float rounding differs between CPUs,
        so a hand rebuilt on another machine matches to about 1e-15, not bit for bit.
        Everything discrete (tets, pins, tendon node lists, fingertips, faces) must agree.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> hand.differences(hand.with_max_contraction(0.4))
        ['max_contraction']
        >>> nudged = Hand.from_arrays(hand.nodes + 1e-15, hand.tets, pins=hand.pins,
        ...                           tendons=hand.tendons, fingertips=hand.fingertips)
        >>> hand.differences(nudged), hand.differences(nudged, atol=1e-12)
        (['mesh'], [])
        """
        if not atol >= 0.0:
            raise ValueError(f"atol must be a tolerance >= 0, got {atol!r}")
        same = lambda a, b: np.array_equal(np.asarray(a), np.asarray(b))     # False for other shapes too
        same_sets = lambda x, y: list(x) == list(y) and all(same(v, y[k]) for k, v in x.items())
        parts = []
        close = lambda a, b: a.shape == b.shape and np.allclose(a, b, rtol=0.0, atol=atol)
        if not (close(self.nodes, other.nodes) and same(self.tets, other.tets)):
            parts.append("mesh")
        if not same(self.pins, other.pins):
            parts.append("pins")
        if not same_sets(self.tendons, other.tendons):
            parts.append("tendon routes")
        if not same(self.max_contraction, other.max_contraction):
            parts.append("max_contraction")
        if (self.max_tension is None) != (other.max_tension is None) or (
                self.max_tension is not None and not same(self.max_tension, other.max_tension)):
            parts.append("max_tension")
        mine = None if self.routing is None else self.routing.to_dict()
        theirs = None if getattr(other, "routing", None) is None else other.routing.to_dict()
        if not _same_numbers(mine, theirs, atol):
            parts.append("routing")
        if not same_sets(self.fingertips, other.fingertips):
            parts.append("fingertips")
        return parts

    def nodal_forces(self, loads) -> np.ndarray:
        """External forces as the simulator takes them, (n_nodes, 3) in N, from
        ``{where: (fx, fy, fz)}``: ``where`` is a fingertip name (the force is shared
        equally by its nodes, so the total is the force given) or a node index.

        Example
        -------
        >>> import foamlab
        >>> hand = foamlab.hands.four_finger()
        >>> f = hand.nodal_forces({"finger1": (0, 0, -0.5)})       # 0.5 N down on finger 1
        >>> f.shape, round(float(f[:, 2].sum()), 6)
        ((1001, 3), -0.5)
        """
        if not isinstance(loads, dict):
            raise TypeError(f"loads must be a dict {{fingertip name or node index: (fx, fy, fz) in N}}, "
                             f"got {type(loads).__name__}")
        forces = np.zeros((self.n_nodes, 3))
        for where, force in loads.items():
            try:
                force = np.asarray(force, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"the force on {where!r} must be three numbers (fx, fy, fz) in N, "
                                 f"got {force!r}") from None
            if force.shape != (3,) or not np.all(np.isfinite(force)):
                raise ValueError(f"the force on {where!r} must be three finite numbers (fx, fy, fz) in N, "
                                 f"got {force.tolist()}")
            if isinstance(where, str):
                if where not in self.fingertips:
                    raise ValueError(f"no fingertip {where!r}; this hand's fingertips are "
                                     f"{', '.join(self.fingertip_names) or '(none)'}, or give a node index")
                idx = self.fingertips[where]
                forces[idx] += force / len(idx)
            elif isinstance(where, (int, np.integer)) and 0 <= int(where) < self.n_nodes:
                forces[int(where)] += force
            else:
                raise ValueError(f"a load is placed by fingertip name or node index 0..{self.n_nodes - 1}, "
                                 f"got {where!r}")
        return forces

    def __repr__(self) -> str:
        name = self.metadata.get("name", "hand")
        return (f"<Hand {name!r}: {self.n_nodes} nodes, {self.n_tets} tets, "
                f"{self.n_tendons} tendons, {self.n_fingers} fingertips, {self.pins.size} pins>")

    # ------------------------------------------------------------------- storage
    def header(self) -> dict:
        """The JSON header of the hand file (everything but the arrays)."""
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "units": "SI (metres)",
            "n_nodes": self.n_nodes,
            "n_tets": self.n_tets,
            "metadata": self.metadata,
            "pins": self.pins.tolist(),
            "tendons": {k: v.tolist() for k, v in self.tendons.items()},
            "max_contraction": dict(zip(self.tendon_names, self.max_contraction.tolist())),
            "max_tension": (None if self.max_tension is None
                            else dict(zip(self.tendon_names, self.max_tension.tolist()))),
            "fingertips": {k: v.tolist() for k, v in self.fingertips.items()},
            **({} if self.routing is None else {"routing": self.routing.to_dict()}),
        }

    @classmethod
    def from_header(cls, header: dict, nodes, tets, faces, source: str = "the hand header") -> "Hand":
        """Rebuild a hand from :meth:`header` and its arrays (``source`` names where
        they came from in error messages)."""
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            got = header.get("format") if isinstance(header, dict) else type(header).__name__
            raise ValueError(f"{source} is not a foamlab hand (format {got!r})")
        if header.get("version", 0) > FORMAT_VERSION:
            raise ValueError(f"{source} has format version {header['version']}, newer than "
                             f"this foamlab reads ({FORMAT_VERSION}); upgrade foamlab")
        missing = [k for k in ("pins", "tendons", "fingertips") if k not in header]
        if missing:
            raise ValueError(f"{source} lacks {missing}; it is damaged: rebuild or re-save the hand")
        hand = cls.from_arrays(nodes, tets, pins=header["pins"], tendons=header["tendons"],
                               fingertips=header["fingertips"], faces=faces,
                               metadata=header.get("metadata", {}),
                               max_contraction=header.get("max_contraction", 1.0),
                               max_tension=header.get("max_tension"))
        if header.get("routing") is not None:
            routing = Routing.from_dict(header["routing"], hand.nodes, hand.faces, hand.tets)
            hand = hand.with_routing(routing).with_max_tension(hand.max_tension)
        return hand

    @staticmethod
    def _paths(path):
        """(json, npz) paths of a hand file; only a .json or .npz suffix is replaced,
        so "hand_v1.5" is hand_v1.5.json, not hand_v1.json."""
        path = Path(path)
        stem = path.with_suffix("") if path.suffix in (".json", ".npz") else path
        return stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".npz")

    def save(self, path) -> Path:
        """Write ``NAME.json`` and ``NAME.npz`` (see module docstring); returns the JSON path.

        Example
        -------
        >>> import foamlab, tempfile, pathlib
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> foamlab.hands.four_finger().save(folder / "hand_v1.5").name
        'hand_v1.5.json'
        """
        json_path, npz_path = self._paths(path)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        header = {**self.header(), "arrays": npz_path.name}
        np.savez_compressed(npz_path, nodes=self.nodes, tets=self.tets.astype(np.int32),
                            faces=self.faces.astype(np.int32))
        json_path.write_text(json.dumps(header, indent=1))
        return json_path

    @classmethod
    def load(cls, path) -> "Hand":
        """Read a hand written by :meth:`save` (give the .json or the .npz path).

        A missing, truncated or damaged file raises an error that names the file and
        says what to do (FileNotFoundError for a missing one, ValueError otherwise).

        Example
        -------
        >>> import foamlab
        >>> Hand.load(foamlab.hands.DATA_DIR / "four_finger.json").n_tendons
        10
        """
        json_path, _ = cls._paths(path)
        if not json_path.exists():
            raise FileNotFoundError(f"no hand file {json_path}: check the path (a hand is a .json "
                                    f"header with its .npz arrays beside it, as Hand.save writes them)")
        try:
            header = json.loads(json_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{json_path} is truncated or not valid JSON ({err}); it is not a readable "
                             f"hand file: restore it or save the hand again") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            got = header.get("format") if isinstance(header, dict) else type(header).__name__
            raise ValueError(f"{json_path} is not a foamlab hand file (format={got!r})")
        npz_path = json_path.parent / str(header.get("arrays", json_path.with_suffix(".npz").name))
        if not npz_path.exists():
            raise FileNotFoundError(f"{json_path} names its arrays {npz_path.name}, which is missing; "
                                    f"copy it next to the .json file (Hand.save writes both)")
        try:
            with np.load(npz_path) as arrays:
                nodes, tets, faces = arrays["nodes"], arrays["tets"], arrays["faces"]
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as err:
            raise ValueError(f"{npz_path} (the arrays of hand file {json_path.name}) is truncated or "
                             f"damaged ({type(err).__name__}: {err}); restore it or save the hand "
                             f"again") from None
        return cls.from_header(header, nodes, tets, faces, source=str(json_path))


def _per_tendon(value, names: list, what: str, unit: str = "") -> np.ndarray:
    """One float per tendon from one number, one per tendon in order, or {name: value}."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(names))
        missing = [n for n in names if n not in value]
        if unknown or missing:
            raise ValueError(f"{what} must give every tendon a value: unknown {unknown}, "
                             f"missing {missing}")
        value = [value[n] for n in names]
    try:
        return np.broadcast_to(np.asarray(value, dtype=float), (len(names),)).copy()
    except (ValueError, TypeError):
        raise ValueError(f"{what} must be one number or one per tendon ({len(names)}){unit}, "
                         f"got {value!r}") from None


def _max_contraction(value, names: list) -> np.ndarray:
    arr = _per_tendon(value, names, "max_contraction")
    bad = ~np.isfinite(arr) | (arr <= 0) | (arr > 1)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise ValueError(f"max_contraction must lie in (0, 1] (a fraction of the rest length): "
                         f"tendon {names[i]!r} has {arr[i]}")
    return arr


def tension_limits(value, names: list):
    """None (no limit) or a positive force in N per tendon."""
    if value is None:
        return None
    arr = _per_tendon(value, names, "max_tension (or None for no limit)", " in N")
    bad = np.isnan(arr) | (arr <= 0)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise ValueError(f"max_tension must be a positive force in N (inf for no limit on a "
                         f"tendon): tendon {names[i]!r} has {arr[i]}")
    return arr


def _signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    X = nodes[tets]
    e = X[:, 1:] - X[:, :1]
    return np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0


def _same_numbers(a, b, atol) -> bool:
    """Equal nested data (dicts, lists, strings, ints), floats within ``atol``."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_numbers(a[k], b[k], atol) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_numbers(x, y, atol) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return (isinstance(a, (int, float)) and isinstance(b, (int, float))
                and not isinstance(a, bool) and not isinstance(b, bool) and abs(a - b) <= atol)
    return type(a) is type(b) and a == b
