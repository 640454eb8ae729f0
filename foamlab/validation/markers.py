"""Markers on the hand: the paper's fingertip estimate and the marker model (paper Sec. V-B).

The paper puts four markers around each fingertip, more on the platform and along each
finger. Each fingertip is the mean of its four markers plus 5 mm along the normal of their
plane, toward the tip (``p_j = 1/4 sum_k p_jk + 0.005 n_j``).

- :func:`fingertip` is the paper's estimate; with one marker of four hidden it restores
  it from the cluster's shape, and it says when fewer than three are visible.
- :class:`MarkerModel` says where each marker sits on the hand: on the foam (a point of
  the surface, carried along as the foam deforms, its centre ``height`` off the surface)
  or on the platform (fixed in the hand's frame). :meth:`MarkerModel.for_hand` lays out
  the paper's marker set on any hand; models save to and load from JSON.
- :func:`attach_points` and :func:`place_points` bind points to the surface and carry them
  along a deformed mesh (what the marker model, the identification and the virtual lab share);
  :func:`plane_normals` fits the planes of point clusters.

Example
-------
>>> import numpy as np
>>> ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]) * 0.006
>>> fingertip(ring, distal=(0, 0, 1)).round(4).tolist()
[0.0, 0.0, 0.005]
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh

from foamlab._util import read_json, write_json
from foamlab.hands.catalogue import get
from foamlab.model.hand import Hand
from foamlab.validation.mocap import MocapWarning

__all__ = ["MarkerModel", "fingertip", "attach_points", "place_points", "plane_normals", "MARKER_KINDS",
           "DEFAULT_MARKER_HEIGHT", "DEFAULT_TIP_OFFSET"]

#: the paper's distal offset of the fingertip from its markers' mean (m)
DEFAULT_TIP_OFFSET = 0.005
#: centre of a 6.4 mm marker on a 0.8 mm base, off the surface it is stuck to (m)
DEFAULT_MARKER_HEIGHT = 0.004
MARKERS_FORMAT = "foamlab-markers"


# ------------------------------------------------------------------- fingertips
def plane_normals(points):
    """Unit normals (..., 3) of the best-fit planes of (..., k, 3) points, and the ratio of
    the two largest spreads (small: the points are nearly on a line)."""
    centred = points - points.mean(axis=-2, keepdims=True)
    _, s, vt = np.linalg.svd(centred)
    return vt[..., 2, :], s[..., 1] / np.maximum(s[..., 0], 1e-300)


def fingertip(points, offset: float = DEFAULT_TIP_OFFSET, *, distal, reference=None,
              min_visible: int = 3):
    """The paper's fingertip estimate: the mean of a fingertip's markers plus ``offset``
    (m, 5 mm by default) along the normal of their best-fit plane, the normal's sign
    taken so that it points along ``distal`` (the finger's proximal-to-distal direction).

    Parameters
    ----------
    points : (k, 3) marker positions of one fingertip, or (n_frames, k, 3); NaN rows are
        occluded markers.
    offset : distal offset in m.
    distal : (3,) or (n_frames, 3) direction the fingertip points (only its sign against
        the normal is used; e.g. from a marker further down the finger to these ones).
    reference : (k, 3) the cluster's shape (e.g. a frame with every marker seen). A frame
        that misses some markers but sees at least ``min_visible`` (3) gets the missing ones
        back by fitting this shape rigidly to the visible ones, so its mean is still the
        mean of all k. Default: the mean shape of the frames that see every marker.
    min_visible : fewer visible markers than this give NaN, and a :class:`MocapWarning`
        says how many frames that was.

    Returns (3,) or (n_frames, 3) in the points' frame.

    Example
    -------
    >>> ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]) * 0.006 + [0, 0, 0.09]
    >>> fingertip(ring, distal=(0, 0, 1)).round(4).tolist()      # 5 mm beyond the ring
    [0.0, 0.0, 0.095]
    >>> frames = np.stack([ring, ring])
    >>> frames[1, 2] = np.nan                                       # one of four hidden
    >>> fingertip(frames, distal=(0, 0, 1))[1].round(4).tolist()
    [0.0, 0.0, 0.095]
    """
    P = np.asarray(points, dtype=float)
    single = P.ndim == 2
    if single:
        P = P[None]
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[1] < 3:
        raise ValueError(f"points must be (k >= 3, 3) or (n_frames, k, 3) marker positions, got "
                         f"{np.shape(points)}")
    n, k = P.shape[:2]
    min_visible = int(min_visible)
    if not 3 <= min_visible <= k:
        raise ValueError(f"min_visible must lie in 3..{k} (a plane needs three markers)")
    d = np.broadcast_to(np.asarray(distal, dtype=float), (n, 3))
    if not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=1) == 0):
        raise ValueError("distal must be a finite, non-zero direction (3,) or (n_frames, 3)")
    seen = np.isfinite(P).all(axis=2)
    count = seen.sum(axis=1)
    full = count == k
    P = P.copy()
    partial = np.nonzero((count >= min_visible) & ~full)[0]
    if partial.size:
        ref = _cluster_reference(P[full]) if reference is None else np.asarray(reference, float)
        if ref is None:
            warnings.warn(f"fingertip: {partial.size} frames miss a marker and no frame sees all {k} "
                          f"to learn the cluster's shape from; pass reference= (their NaN is kept)",
                          MocapWarning, stacklevel=2)
        else:
            if ref.shape != (k, 3):
                raise ValueError(f"reference must be ({k}, 3), got {ref.shape}")
            # the reference's rigid fit onto each frame's visible markers puts the hidden back
            R, t, _ = _rigid_batch(ref, P[partial], min_visible)
            restored = np.einsum("nij,kj->nki", R, ref) + t[:, None]
            P[partial] = np.where(seen[partial][..., None], P[partial], restored)
    ok = np.isfinite(P).all(axis=(1, 2))
    out = np.full((n, 3), np.nan)
    if ok.any():
        normals, spread = plane_normals(P[ok])
        sign = np.where(np.einsum("ij,ij->i", normals, d[ok]) < 0, -1.0, 1.0)
        tips = P[ok].mean(axis=1) + offset * sign[:, None] * normals
        tips[spread < 1e-3] = np.nan                      # markers on a line: no plane
        out[ok] = tips
    few = int((count < min_visible).sum())
    if few:
        warnings.warn(f"fingertip: {few} of {n} frames see fewer than {min_visible} of the {k} markers "
                      f"(first at frame {int(np.nonzero(count < min_visible)[0][0])}); their fingertip is "
                      f"NaN", MocapWarning, stacklevel=2)
    return out[0] if single else out


def _cluster_reference(frames):
    """Mean shape of fully seen frames (each aligned rigidly to the first), or None."""
    if len(frames) == 0:
        return None
    base = frames[0]
    step = max(1, len(frames) // 200)                 # a couple of hundred frames is plenty
    sel = frames[::step]
    R, t, _ = _rigid_batch(base, sel)                 # R base + t ~ each frame ...
    aligned = np.einsum("nkj,nji->nki", sel - t[:, None], R)   # ... so R^T (f - t) ~ base
    return aligned.mean(axis=0)


# -------------------------------------------------------------------- marker model
MARKER_KINDS = ("tip", "foam", "platform")


class MarkerModel:
    """Where each marker sits on a hand.

    A marker is one of three kinds:

    - ``"tip"``: one of a fingertip's cluster (``finger`` names the fingertip), on the foam;
    - ``"foam"``: elsewhere on the foam (along a finger: ``finger`` may name it);
    - ``"platform"``: on the rigid mount, fixed in the hand's frame.

    ``positions`` are marker centres at rest, in the hand's frame (m). A marker on the foam
    is attached to the point of the surface under its centre (the closest point) and sits
    ``height`` off it along the surface normal; as the foam deforms it goes with that point
    of the surface (:meth:`positions_at`).

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> model = MarkerModel.for_hand(hand)
    >>> len(model.names), model.tip_groups()["finger1"]
    (28, [0, 1, 2, 3])
    >>> bool(np.abs(model.positions_at(hand.nodes) - model.positions).max() < 1e-9)
    True
    """

    def __init__(self, hand: Hand, names, kinds, fingers, positions, *, height=DEFAULT_MARKER_HEIGHT,
                 metadata=None):
        if not isinstance(hand, Hand):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        self.hand = hand
        self.names = [str(n) for n in names]
        self.kinds = [str(k) for k in kinds]
        self.fingers = [None if f in (None, "") else str(f) for f in fingers]
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        k = len(self.names)
        if not (len(self.kinds) == len(self.fingers) == self.positions.shape[0] == k) or k == 0:
            raise ValueError("a marker model needs one name, kind, finger (or None) and position per marker")
        if len(set(self.names)) != k:
            raise ValueError("marker names must be unique")
        bad = [kd for kd in self.kinds if kd not in MARKER_KINDS]
        if bad:
            raise ValueError(f"marker kinds must be {MARKER_KINDS}, got {sorted(set(bad))}")
        if not np.all(np.isfinite(self.positions)):
            raise ValueError("marker positions must be finite (m, in the hand's frame)")
        for name, kd, f in zip(self.names, self.kinds, self.fingers):
            if kd == "tip" and f not in hand.fingertips:
                raise ValueError(f"tip marker {name!r} must name one of the hand's fingertips "
                                 f"({', '.join(hand.fingertip_names)}), got {f!r}")
        self.height = float(height)
        self.metadata = dict(metadata or {})
        self.on_surface = np.array([kd != "platform" for kd in self.kinds])
        self._attach(hand.nodes)

    # ------------------------------------------------------------- geometry
    def _attach(self, nodes):
        """Face and barycentric coordinates under each foam marker on the rest surface."""
        self._faces = np.full(len(self.names), -1)
        self._bary = np.zeros((len(self.names), 3))
        self._heights = np.zeros(len(self.names))
        idx = np.nonzero(self.on_surface)[0]
        if idx.size:
            face, bary, height = attach_points(nodes, self.hand.faces, self.positions[idx])
            self._faces[idx], self._bary[idx], self._heights[idx] = face, bary, height

    def positions_at(self, x) -> np.ndarray:
        """Marker centres (k, 3) for node positions x (n_nodes, 3), or (..., k, 3) for a
        stack (..., n_nodes, 3): foam markers follow their surface point and its normal,
        platform markers stay put."""
        x = np.asarray(x, dtype=float)
        out = np.broadcast_to(self.positions, x.shape[:-2] + self.positions.shape).copy()
        idx = np.nonzero(self.on_surface)[0]
        if idx.size:
            out[..., idx, :] = place_points(x, self.hand.faces[self._faces[idx]], self._bary[idx],
                                      self._heights[idx])
        return out

    def tip_groups(self) -> dict:
        """{fingertip name: [marker indices]} of the fingertip clusters, in the hand's order."""
        groups = {f: [i for i, (kd, g) in enumerate(zip(self.kinds, self.fingers)) if kd == "tip" and g == f]
                  for f in self.hand.fingertip_names}
        return {f: g for f, g in groups.items() if g}

    def fingertips(self, points, offset: float = DEFAULT_TIP_OFFSET, rest_points=None,
                   min_visible: int = 3) -> np.ndarray:
        """Fingertip estimates (..., n_fingers, 3) from marker points (..., k, 3) in the
        model's order: :func:`fingertip` per cluster.

        Each cluster is followed as a rigid body from its shape at rest, ``rest_points``
        (k, 3) in the same frame (default: the model's positions): the rotation of its
        visible markers (at least ``min_visible``) from rest turns the finger's rest axis
        into the frame's distal direction (so the normal's sign holds however far the
        finger curls) and puts back a hidden marker where the rest shape has it."""
        P = np.asarray(points, dtype=float)
        flat = P.reshape(-1, P.shape[-2], 3)
        ref_all = self.positions if rest_points is None else np.asarray(rest_points, float)
        axes = self.rest_axes()
        groups = self.tip_groups()
        out = np.full((flat.shape[0], len(groups), 3), np.nan)
        for j, (f, idx) in enumerate(groups.items()):
            cluster = flat[:, idx]
            ref = ref_all[idx]
            R, t, ok = _rigid_batch(ref, cluster, min_visible)
            distal = np.where(ok[:, None], np.einsum("nij,j->ni", R, axes[f]), axes[f])
            seen = np.isfinite(cluster).all(axis=2)
            fill = ok[:, None] & ~seen
            if fill.any():
                restored = np.einsum("nij,kj->nki", R, ref) + t[:, None]
                cluster = np.where(fill[..., None], restored, cluster)
            out[:, j] = fingertip(cluster, offset, distal=distal, min_visible=min_visible)
        return out.reshape(P.shape[:-2] + (len(groups), 3))

    def n_variants(self) -> int:
        """1 + the largest fingertip cluster: the variants of :meth:`fingertip_variants`."""
        return 1 + max((len(g) for g in self.tip_groups().values()), default=0)

    def fingertip_variants(self, points, offset: float = DEFAULT_TIP_OFFSET, rest_points=None) -> np.ndarray:
        """(..., n_fingers, V, 3): :meth:`fingertips` with every marker seen (variant 0) and
        with the j-th marker of each cluster hidden and put back from the rest shape
        (variant j + 1). A measured fingertip that had one marker hidden is compared with the
        simulated one built from the same three markers, so that the cluster's deformation
        (which the rigid put-back misses) is on both sides alike."""
        P = np.asarray(points, dtype=float)
        groups = list(self.tip_groups().values())
        out = [self.fingertips(P, offset, rest_points)]
        for j in range(self.n_variants() - 1):
            Q = P.copy()
            for g in groups:
                if j < len(g):
                    Q[..., g[j], :] = np.nan
            out.append(self.fingertips(Q, offset, rest_points))
        return np.stack(out, axis=-2)

    def patterns(self, points) -> np.ndarray:
        """(..., n_fingers) which variant of :meth:`fingertip_variants` each frame's seen
        markers make: 0 all seen, j + 1 the j-th hidden, -1 more than one hidden."""
        seen = np.isfinite(np.asarray(points, float)).all(axis=-1)
        out = []
        for g in self.tip_groups().values():
            s = seen[..., g]
            hidden = (~s).sum(axis=-1)
            pat = np.where(hidden == 0, 0, np.where(hidden == 1, np.argmin(s, axis=-1) + 1, -1))
            out.append(pat)
        return np.stack(out, axis=-1)

    def rest_axes(self) -> dict:
        """{fingertip: the unit direction it points at rest} (the normal of its node set's
        plane, signed away from the pins): the fallback distal direction."""
        return {f: _tip_axis(self.hand, f) for f in self.tip_groups()}

    def calibrated(self, rest_points, rest=None) -> "MarkerModel":
        """A model whose foam markers sit where ``rest_points`` (k, 3), measured at rest and
        registered into the hand's frame, show them: each moves to the surface point under
        its measurement, ``height`` off it (NaN rows and platform markers keep the model's
        place). ``rest`` is the pose the hand had then (node positions; default the
        undeformed mesh). This takes out the error of markers stuck on a few mm off their
        intended spot, which no simulator parameter could explain.

        Example
        -------
        >>> import foamlab
        >>> model = MarkerModel.for_hand(foamlab.hands.four_finger())
        >>> moved = model.positions + [0, 0.001, 0]              # all stuck on 1 mm along y
        >>> cal = model.calibrated(moved)
        >>> i = model.names.index("finger1_mid1")                # on the flat outer face (normal +x)
        >>> bool(np.abs(cal.positions[i] - moved[i]).max() < 1e-9)
        True
        """
        P = np.asarray(rest_points, dtype=float)
        if P.shape != self.positions.shape:
            raise ValueError(f"rest_points must be {self.positions.shape}, got {P.shape}")
        nodes = self.hand.nodes if rest is None else np.asarray(rest, float)
        new = self.positions.copy()
        use = self.on_surface & np.isfinite(P).all(axis=1)
        if use.any():
            face, bary, _ = attach_points(nodes, self.hand.faces, P[use])
            heights = np.full(int(use.sum()), self.height)
            # the same surface points on the undeformed hand, where attachments live
            new[use] = place_points(self.hand.nodes, self.hand.faces[face], bary, heights)
        return MarkerModel(self.hand, self.names, self.kinds, self.fingers, new, height=self.height,
                           metadata={**self.metadata, "calibrated": True})

    # ----------------------------------------------------------- layouts & files
    @classmethod
    def for_hand(cls, hand, *, height: float = DEFAULT_MARKER_HEIGHT, offset: float = DEFAULT_TIP_OFFSET,
                 along=(0.030, 0.055), platform_margin: float = 0.015) -> "MarkerModel":
        """The paper's marker set on a hand (Sec. V-B, Fig. 5).

        - four markers around each fingertip, one on each side of the finger (outer, left,
          inner, right of the direction away from the hand's centre), placed so that their
          mean plus ``offset`` along their plane's normal comes as close to the hand's
          fingertip at rest as the surface allows (on the four-finger hand 1.2 mm: the marker
          normals tilt where the tip is chamfered, so the estimate jumps across it);
        - one marker per entry of ``along`` on each finger's outer side, that far (m) from the
          tip down the finger, 30 degrees off the middle (clear of an extensor tendon);
        - four markers on the platform, ``height`` above the plane of the pins, at the corners
          of the pins' footprint widened by ``platform_margin`` (one corner moved in, so that
          the set has no symmetry).

        Example
        -------
        >>> import foamlab
        >>> model = MarkerModel.for_hand(foamlab.hands.four_finger())
        >>> tips = model.fingertips(model.positions)          # the construction at rest
        >>> bool(np.abs(tips - foamlab.hands.four_finger().rest_fingertips()).max() < 0.0015)
        True
        """
        hand = _hand(hand)
        mesh = trimesh.Trimesh(hand.nodes, hand.faces, process=False)
        centre = hand.nodes.mean(axis=0)
        names, kinds, fingers, pos = [], [], [], []

        def hit(origin, direction):
            loc, ray, tri = mesh.ray.intersects_location(origin[None], direction[None], multiple_hits=False)
            if not len(loc):
                raise ValueError(f"could not place a marker: no surface from {origin.round(4)} along "
                                 f"{direction.round(3)}")
            return loc[0] + height * mesh.face_normals[tri[0]]

        for f in hand.fingertip_names:
            tip = hand.nodes[hand.fingertips[f]].mean(axis=0)
            axis = _tip_axis(hand, f)
            u = tip - centre - (tip - centre) @ axis * axis
            if np.linalg.norm(u) < 1e-6:
                u = np.eye(3)[np.argmin(np.abs(axis))]
                u = u - u @ axis * axis
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            dirs = [u, v, -u, -v]
            c = tip - offset * axis
            best = None
            for _ in range(12):                   # bring the ring's estimate onto the tip
                ring = np.array([hit(c, d) for d in dirs])
                est = fingertip(ring, offset, distal=axis)
                if best is None or np.linalg.norm(est - tip) < best[0]:
                    best = (np.linalg.norm(est - tip), ring)
                if best[0] < 1e-9:
                    break
                c = c + (tip - est)
            ring = best[1]
            for k, p in enumerate(ring):
                names.append(f"{f}_tip{k + 1}")
                kinds.append("tip")
                fingers.append(f)
                pos.append(p)
            side = np.cos(np.pi / 6) * u + np.sin(np.pi / 6) * v
            for k, s in enumerate(along):
                names.append(f"{f}_mid{k + 1}")
                kinds.append("foam")
                fingers.append(f)
                pos.append(hit(tip - s * axis, side))
        pins = hand.nodes[hand.pins]
        normal, _ = plane_normals(pins)
        normal = normal * np.sign(normal @ (centre - pins.mean(axis=0)) or 1.0)
        e1 = np.eye(3)[np.argmin(np.abs(normal))]
        e1 = e1 - e1 @ normal * normal
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        rel = pins - pins.mean(axis=0)
        lo = np.array([(rel @ e1).min(), (rel @ e2).min()]) - platform_margin
        hi = np.array([(rel @ e1).max(), (rel @ e2).max()]) + platform_margin
        corners = [(hi[0], hi[1]), (lo[0], hi[1]), (lo[0], lo[1]), (hi[0], 0.5 * (lo[1] + hi[1]) + 0.25 * (hi[1] - lo[1]))]
        base = pins.mean(axis=0) + height * normal
        for k, (a, b) in enumerate(corners):
            names.append(f"platform{k + 1}")
            kinds.append("platform")
            fingers.append(None)
            pos.append(base + a * e1 + b * e2)
        return cls(hand, names, kinds, fingers, np.array(pos), height=height,
                   metadata={"layout": "foamlab.validation.markers.MarkerModel.for_hand", "offset": offset,
                             "along": list(along), "hand": hand.metadata.get("name", "hand")})

    def table(self) -> list:
        """One dict per marker (name, kind, finger, x/y/z in mm at rest, height in mm): the
        marker model's description, e.g. for ``pandas.DataFrame(model.table())``."""
        return [{"name": n, "kind": k, "finger": f or "", "x_mm": round(1e3 * p[0], 2),
                 "y_mm": round(1e3 * p[1], 2), "z_mm": round(1e3 * p[2], 2),
                 "height_mm": round(1e3 * h, 2) if s else None}
                for n, k, f, p, h, s in zip(self.names, self.kinds, self.fingers, self.positions,
                                            self._heights, self.on_surface)]

    def save(self, path) -> Path:
        """Write the model as JSON (``foamlab-markers``; atomic)."""
        body = {"hand": self.hand.metadata.get("name", "hand"), "hand_digest": self.hand.digest(),
                "units": "m", "height": self.height, "metadata": self.metadata,
                "markers": [{"name": n, "kind": k, "finger": f, "position": p.tolist()}
                            for n, k, f, p in zip(self.names, self.kinds, self.fingers, self.positions)]}
        return write_json(path, MARKERS_FORMAT, body)

    @classmethod
    def load(cls, path, hand) -> "MarkerModel":
        """Read a model written by :meth:`save` (or by hand: ``{"format": "foamlab-markers",
        "markers": [{"name", "kind", "finger", "position": [x, y, z]} or ..., "node": i}]}``;
        a marker given by ``node`` sits ``height`` off the surface at that node)."""
        hand = _hand(hand)

        def build(doc):
            names, kinds, fingers, pos = [], [], [], []
            height = float(doc.get("height", DEFAULT_MARKER_HEIGHT))
            normals = None
            for m in doc["markers"]:
                names.append(m["name"])
                kinds.append(m.get("kind", "foam"))
                fingers.append(m.get("finger"))
                if "position" in m:
                    pos.append(np.asarray(m["position"], float))
                else:
                    if normals is None:
                        normals = trimesh.Trimesh(hand.nodes, hand.faces, process=False).vertex_normals
                    node = int(m["node"])
                    if not 0 <= node < hand.n_nodes:
                        raise ValueError(f"marker {m['name']!r} names node {node}; the hand has 0..{hand.n_nodes - 1}")
                    pos.append(hand.nodes[node] + height * normals[node])
            return cls(hand, names, kinds, fingers, np.array(pos), height=height,
                       metadata=doc.get("metadata", {}))
        return read_json(path, MARKERS_FORMAT, "marker model", build,
                         remedy="write it again with MarkerModel.save")

    def __repr__(self):
        counts = {k: self.kinds.count(k) for k in MARKER_KINDS}
        return (f"<MarkerModel of {self.hand.metadata.get('name', 'hand')!r}: {len(self.names)} markers "
                f"({counts['tip']} fingertip, {counts['foam']} on the foam, {counts['platform']} platform)>")


def _hand(spec) -> Hand:
    return get(spec)


def attach_points(nodes, faces, points):
    """(face, barycentric, height) of the surface point closest to each point: the
    point is ``height`` off the surface along that face's outward normal."""
    mesh = trimesh.Trimesh(nodes, faces, process=False)
    q, _, face = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(nodes[faces[face]], q)
    height = np.einsum("ij,ij->i", points - q, mesh.face_normals[face])
    return face, bary, height


def place_points(x, tri_nodes, bary, heights):
    """Points at barycentric ``bary`` of triangles ``tri_nodes`` (m, 3) of node positions x
    (..., n, 3), ``heights`` off them along their unit normals: (..., m, 3)."""
    tri = x[..., tri_nodes, :]                                   # (..., m, 3, 3)
    p = np.einsum("mj,...mjd->...md", bary, tri)
    n = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return p + heights[:, None] * n


def _rigid_batch(ref, points, min_visible=3):
    """Rigid fits of one shape ``ref`` (k, 3) onto many frames ``points`` (n, k, 3) with
    hidden (NaN) markers left out: (R (n, 3, 3), t (n, 3), ok (n,)) with ``R ref + t`` ~
    points; ok where at least ``min_visible`` markers are seen. The Kabsch solution, in a
    batch (weights 0 for hidden markers) because it runs for every frame and every
    derivative of the identification."""
    seen = np.isfinite(points).all(axis=2)
    w = seen.astype(float)
    cnt = w.sum(axis=1)
    ok = cnt >= min_visible
    Q = np.where(seen[..., None], points, 0.0)
    safe = np.maximum(cnt, 1.0)[:, None]
    cq = (w[..., None] * Q).sum(axis=1) / safe
    cp = (w[..., None] * ref[None]).sum(axis=1) / safe
    H = np.einsum("nk,nki,nkj->nij", w, ref[None] - cp[:, None], Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("nji,nkj->nik", Vt, U)))
    d[d == 0] = 1.0
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.einsum("nji,njk,nlk->nil", Vt, D, U)
    t = cq - np.einsum("nij,nj->ni", R, cp)
    return R, t, ok


def _tip_axis(hand: Hand, finger: str) -> np.ndarray:
    """Unit direction a fingertip points at rest: the normal of its node set's plane,
    signed away from the pins (or, for fewer than three nodes, pins -> tip)."""
    nodes = hand.nodes[hand.fingertips[finger]]
    tip = nodes.mean(axis=0)
    away = tip - hand.nodes[hand.pins].mean(axis=0)
    if len(nodes) >= 3:
        n, spread = plane_normals(nodes)
        if spread > 1e-3 and np.linalg.matrix_rank(nodes - tip, tol=1e-9) >= 2:
            return n * (1.0 if n @ away >= 0 else -1.0)
    return away / np.linalg.norm(away)
