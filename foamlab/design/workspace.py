"""Workspaces: where a routing can take each fingertip (paper Sec. V-A: "drag the mesh
into poses to explore the workspace").

:func:`sample` solves random activations and keeps every fingertip's position: one
point cloud per finger. A :class:`Workspace` answers the designer's questions about it:

- how big is each finger's workspace (:meth:`Workspace.volumes`: the convex hull's
  volume, or an alpha shape's, in m^3);
- how close can two fingertips come, and with which activations
  (:meth:`Workspace.closest_approach`: "can the tips of finger 1 and 4 touch?");
- how do two routings compare (:func:`compare`, a table), and where are the clouds
  (:meth:`Workspace.show` in a :class:`foamlab.view.scene.HandScene`).

Random activations are drawn per tendon *name* (common random numbers): two routings
that share a tendon give it the same activations in the same samples, so a comparison
shows the tendons that differ, not the luck of the draw. A hull of n random samples is
smaller than the true workspace (its corners, all tendons of a finger at their limits
together, are rarely drawn): compare workspaces sampled with the same n, or take n
large enough that the volume has settled (see the README's figures).

Example
-------
>>> import foamlab
>>> ws = sample(foamlab.Simulator(foamlab.hands.four_finger()), n=6, seed=0)
>>> sorted(ws.volumes()), bool(ws.volumes()["finger1"] > 0)
(['finger1', 'finger2', 'finger3', 'finger4'], True)
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
import html

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from foamlab._util import replacing, require_file
from foamlab.design.posing import gauss_newton, selector
from foamlab.sim.simulator import Simulator
from foamlab.sim.warmstart import chain_order as _chain_order
from foamlab.view.scene import HandScene

__all__ = ["Workspace", "Approach", "sample", "compare", "draw_activations", "opposition"]

#: colours of the clouds drawn by :meth:`Workspace.show`, one per finger (cycled)
CLOUD_COLORS = (0x1F77B4, 0x2CA02C, 0x9467BD, 0x17BECF, 0x8C564B, 0xE377C2)


def draw_activations(tendon_names, n: int, seed=0, low=0.0, high=1.0) -> np.ndarray:
    """(n, n_tendons) activations uniform in [low, high], each tendon's column drawn
    from its own stream, seeded by ``seed`` and the tendon's name: the same name gets
    the same column in any routing.

    Example
    -------
    >>> a = draw_activations(["flexor", "extensor"], 3, seed=0)
    >>> b = draw_activations(["extensor"], 3, seed=0)
    >>> bool(np.array_equal(a[:, 1], b[:, 0]))
    True
    """
    names = list(tendon_names)
    if isinstance(n, (bool, np.bool_)) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer (the number of samples), got {n!r}")
    lo = np.broadcast_to(np.asarray(low, float), (len(names),))
    hi = np.broadcast_to(np.asarray(high, float), (len(names),))
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo < 0) or np.any(hi > 1) \
            or np.any(lo > hi):
        raise ValueError(f"the activation range must satisfy 0 <= low <= high <= 1 (one number, or one per "
                         f"tendon), got low={np.asarray(low).tolist()}, high={np.asarray(high).tolist()}")
    cols = [np.random.default_rng([int(seed), zlib.crc32(name.encode())]).random(int(n)) for name in names]
    return lo + (hi - lo) * np.column_stack(cols) if cols else np.zeros((int(n), 0))


@dataclass
class Approach:
    """The closest two fingertips came: ``distance`` (m) between the fingertip points
    (each the mean of its nodes), the ``activations`` that gave it, the two fingertip
    ``positions`` (2, 3), the sample ``index`` (None when refined), whether it was
    ``refined`` by optimisation, and ``contact``: the distance (m) below which the two
    tips' foam overlaps, the sum of their radii (the largest distance from a fingertip
    point to its nodes, at rest). The simulator has no contact: a distance below
    ``contact`` means the tips meet (and would press on each other)."""

    pair: tuple
    distance: float
    activations: np.ndarray
    positions: np.ndarray
    index: int | None
    refined: bool
    contact: float

    @property
    def touch(self) -> bool:
        return self.distance <= self.contact

    @property
    def message(self) -> str:
        a, b = self.pair
        how = "optimised" if self.refined else "over the samples"
        verdict = "can touch" if self.touch else "cannot touch"
        return (f"{a} and {b} {verdict}: their tips come within {1e3 * self.distance:.1f} mm ({how}; "
                f"the tips meet below {1e3 * self.contact:.1f} mm)")

    def __repr__(self) -> str:
        return f"<Approach {self.message}>"


@dataclass(eq=False)
class Workspace:
    """Fingertip point clouds of one routing: ``activations`` (n, n_tendons), the
    ``fingertips`` they gave (n, n_fingers, 3) m, ``converged`` (n,) (unconverged
    samples are left out of every answer), the names of tendons and fingertips, the
    hand's name and the sampling settings; ``simulator`` (not saved) lets
    :meth:`closest_approach` refine."""

    activations: np.ndarray
    fingertips: np.ndarray
    converged: np.ndarray
    tendon_names: list
    fingertip_names: list
    hand_name: str = "hand"
    seed: int = 0
    seconds: float = 0.0
    contact_radii: np.ndarray = None
    simulator: object = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.activations = np.asarray(self.activations, float)
        self.fingertips = np.asarray(self.fingertips, float)
        self.converged = np.asarray(self.converged, bool)
        n = len(self.activations)
        if self.fingertips.shape != (n, len(self.fingertip_names), 3) or self.converged.shape != (n,):
            raise ValueError(f"a workspace needs fingertips (n, {len(self.fingertip_names)}, 3) and converged "
                             f"(n,) for its {n} samples, got {self.fingertips.shape} and {self.converged.shape}")
        if self.contact_radii is None:
            self.contact_radii = np.zeros(len(self.fingertip_names))
        self.contact_radii = np.asarray(self.contact_radii, float)

    @property
    def n(self) -> int:
        """Samples that converged (the ones every answer uses)."""
        return int(self.converged.sum())

    def points(self, finger: str) -> np.ndarray:
        """(n, 3) positions of one fingertip over the converged samples (m)."""
        return self.fingertips[self.converged, self._finger(finger)]

    def volumes(self, alpha: float | None = None) -> dict:
        """{finger: workspace volume in m^3}: the convex hull of its point cloud
        (scipy.spatial.ConvexHull), or with ``alpha`` (m) an alpha shape's: the
        Delaunay tetrahedra of the cloud whose circumsphere radius is below ``alpha``
        (smaller, where the cloud is not convex; alpha -> infinity gives the hull).
        A cloud that is flat or has fewer than four points has volume 0.

        Example
        -------
        >>> ws = Workspace(np.zeros((5, 1)), [[[0, 0, 0]], [[1, 0, 0]], [[0, 1, 0]], [[0, 0, 1]],
        ...                [[1, 1, 1]]], np.ones(5, bool), ["t"], ["tip"])
        >>> round(ws.volumes()["tip"], 4), round(ws.volumes(alpha=10.0)["tip"], 4)
        (0.5, 0.5)
        """
        if alpha is not None and not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be a positive length in metres (e.g. 0.005), got {alpha!r}")
        return {name: _volume(self.points(name), alpha) for name in self.fingertip_names}

    def closest_approach(self, pairs=None, refine: bool = False, max_iter: int = 20) -> dict:
        """{(finger a, finger b): :class:`Approach`}: the smallest distance between the
        two fingertip points over the samples, and the activations giving it. With
        ``refine`` (needs the workspace's simulator), bounded Gauss-Newton then
        minimises that distance from the best sample (:func:`foamlab.design.posing.gauss_newton`).
        ``pairs``: a list of (a, b) names; default every pair.

        Example
        -------
        >>> ws = Workspace(np.array([[0.0], [1.0]]), [[[0, 0, 0], [0, 3, 0]], [[0, 1, 0], [0, 2, 0]]],
        ...                np.ones(2, bool), ["t"], ["a", "b"])
        >>> ws.closest_approach()[("a", "b")].distance, ws.closest_approach()[("a", "b")].activations
        (1.0, array([1.]))
        """
        names = self.fingertip_names
        if pairs is None:
            pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        if self.n == 0:
            raise ValueError("no sample of this workspace converged; sample it again")
        if refine and self.simulator is None:
            raise ValueError("refining needs the simulator the workspace was sampled with "
                             "(workspace.simulator = foamlab.Simulator(hand))")
        out = {}
        A, X = self.activations[self.converged], self.fingertips[self.converged]
        index = np.nonzero(self.converged)[0]
        for pair in pairs:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and pair[0] != pair[1]):
                raise ValueError(f"a pair is two different fingertip names, got {pair!r}")
            i, j = self._finger(pair[0]), self._finger(pair[1])
            d = np.linalg.norm(X[:, i] - X[:, j], axis=1)
            k = int(np.argmin(d))
            best = Approach(tuple(pair), float(d[k]), A[k].copy(), X[k, [i, j]].copy(), int(index[k]), False,
                            float(self.contact_radii[i] + self.contact_radii[j]))
            if refine:
                best = self._refine(best, i, j, max_iter)
            out[tuple(pair)] = best
        return out

    def _refine(self, best, i, j, max_iter):
        sim = self.simulator
        hand = sim.hand
        if list(hand.tendon_names) != list(self.tendon_names):
            raise ValueError("the workspace's simulator is of another routing than its samples")
        nodes = [np.asarray(hand.fingertips[n], np.int64) for n in (self.fingertip_names[i], self.fingertip_names[j])]
        P = selector(sim.n_nodes, nodes)
        S = P[:3] - P[3:]                       # p_i - p_j
        start = sim.solve(best.activations)
        a, res, r, *_ = gauss_newton(sim, S, np.zeros(3), start.activations, start, max_iter=max_iter)
        distance = float(np.linalg.norm(r))
        if not res.converged or distance >= best.distance:
            return best
        pos = (P @ res.x.ravel()).reshape(2, 3)
        return Approach(best.pair, distance, a.copy(), pos, None, True, best.contact)

    def show(self, scene, colors=CLOUD_COLORS, radius: float = 0.0012, label: str = "workspace"):
        """Draw each finger's cloud in a :class:`foamlab.view.scene.HandScene` (marker sets
        named ``{label}_{finger}``; a second workspace with another label sits beside)."""
        for k, name in enumerate(self.fingertip_names):
            scene.show_points(f"{label}_{name}", self.points(name), color=colors[k % len(colors)], radius=radius)

    def table(self):
        """Volumes (mm^3) and closest approaches (mm) as a pandas Series."""
        import pandas as pd

        rows = {f"{name} volume (mm^3)": 1e9 * v for name, v in self.volumes().items()}
        rows.update({f"{a}-{b} closest (mm)": 1e3 * ap.distance for (a, b), ap in self.closest_approach().items()})
        return pd.Series(rows, name=self.hand_name)

    # ------------------------------------------------------------------ files
    def save(self, path) -> Path:
        """Write the samples to an ``.npz`` file (atomically: a failed save leaves the
        file there before unchanged)."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"a workspace is saved as .npz, got {path.name!r}")
        with replacing(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, format=np.array("foamlab-workspace"), activations=self.activations,
                         fingertips=self.fingertips, converged=self.converged,
                         tendon_names=np.array(self.tendon_names), fingertip_names=np.array(self.fingertip_names),
                         hand_name=np.array(self.hand_name), seed=np.array(self.seed),
                         seconds=np.array(self.seconds), contact_radii=self.contact_radii)
        return path

    @classmethod
    def load(cls, path, simulator=None) -> "Workspace":
        """Read a workspace written by :meth:`save` (the file is only read)."""
        path = require_file(path, "workspace file", "sample it again and save it with Workspace.save")
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["format"]) != "foamlab-workspace":
                    raise KeyError("format")
                return cls(z["activations"], z["fingertips"], z["converged"], z["tendon_names"].tolist(),
                           z["fingertip_names"].tolist(), str(z["hand_name"]), int(z["seed"]),
                           float(z["seconds"]), z["contact_radii"], simulator)
        except (KeyError, ValueError, OSError, EOFError) as err:
            raise ValueError(f"{path} is not a foamlab workspace file or is damaged ({type(err).__name__}: "
                             f"{err}); sample it again; the file was left as it is") from None

    def _finger(self, name) -> int:
        if name not in self.fingertip_names:
            raise ValueError(f"no fingertip {name!r}; this workspace has {', '.join(self.fingertip_names)}")
        return self.fingertip_names.index(name)


def _volume(points, alpha=None) -> float:
    if len(points) < 4:
        return 0.0
    try:
        if alpha is None:
            return float(ConvexHull(points).volume)
        tri = Delaunay(points)
    except QhullError:              # flat or degenerate: no volume
        return 0.0
    X = points[tri.simplices]                           # (k, 4, 3)
    E = X[:, 1:] - X[:, :1]
    vol = np.abs(np.linalg.det(E)) / 6
    # circumcentre c - x0 solves 2 E (c - x0) = |E|^2 row-wise
    ok = vol > 1e-30
    rhs = (E[ok] ** 2).sum(axis=2)
    centre = np.linalg.solve(2 * E[ok], rhs[:, :, None])[:, :, 0]
    radius = np.linalg.norm(centre, axis=1)
    return float(vol[ok][radius < alpha].sum())


def _contact_radii(hand):
    """Each fingertip's reach from its point to its nodes at rest (m)."""
    out = []
    for name in hand.fingertip_names:
        pts = hand.nodes[hand.fingertips[name]]
        out.append(float(np.linalg.norm(pts - pts.mean(axis=0), axis=1).max()))
    return np.array(out)


def sample(sim, n: int = 200, seed=0, low=0.0, high=1.0, *, progress: bool = False) -> Workspace:
    """Sample a routing's workspace: solve ``n`` random activations (uniform in
    [low, high] per tendon, drawn per tendon name: :func:`draw_activations`) and keep
    the fingertips.

    The samples are solved along a nearest-neighbour chain through activation space,
    each warm-started from the one before (a cold solve where that fails). Measured
    on the 2-core machine under load, four-finger hand: about 0.1 s per sample
    (200 samples in 20-30 s).

    Parameters
    ----------
    sim : foamlab.Simulator of the hand (and routing) to explore.
    n : samples; seed : their seed; low, high : the activation range (one number or
        one per tendon).
    progress : show a tqdm progress bar.

    Example
    -------
    >>> import foamlab
    >>> ws = sample(foamlab.Simulator(foamlab.hands.four_finger()), n=8, seed=1, high=0.5)
    >>> ws.n, ws.fingertips.shape
    (8, (8, 4, 3))
    """
    if not isinstance(sim, Simulator):
        raise TypeError(f"sample needs a foamlab.Simulator, got {type(sim).__name__}")
    hand = sim.hand
    t0 = time.perf_counter()
    A = draw_activations(hand.tendon_names, n, seed, low, high)
    tips = np.full((len(A), hand.n_fingers, 3), np.nan)
    ok = np.zeros(len(A), bool)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(A), unit="pose", desc="sampling the workspace")
    prev = None
    try:
        for i in _chain_order(A):
            res = sim.solve(A[i], x0=prev)
            if not res.converged and prev is not None:
                res = sim.solve(A[i])
            ok[i] = res.converged
            if res.converged:
                tips[i] = res.fingertips
            prev = res if res.converged else None
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return Workspace(A, tips, ok, list(hand.tendon_names), list(hand.fingertip_names),
                     str(hand.metadata.get("name", "hand")), int(seed), time.perf_counter() - t0,
                     _contact_radii(hand), sim)


def _finger_tendons(hand, finger) -> np.ndarray:
    """Mask of the tendons named for a finger (name starts with it: "index_flexor")."""
    return np.array([n == finger or n.startswith(f"{finger}_") for n in hand.tendon_names])


def opposition(sim, fingers=None, thumb: str = "thumb", tol: float = 5e-3, starts: int = 6, seed=0,
               max_iter: int = 30) -> dict:
    """The Kapandji-style opposition test: for each finger, activations that bring the
    thumb's tip within ``tol`` m of that fingertip, found by bounded Gauss-Newton on the
    distance between the two fingertip points over the thumb's and that finger's tendons
    (those whose names start with the two names; the rest stay slack), from ``starts``
    seeded random starts (the first: every one of those tendons at 0.5), stopping at the
    first start that gets within 0.8 ``tol``. The best activations are then re-simulated from
    rest, and that distance is the one reported.

    Returns {finger: :class:`Approach`} (``refined`` True; ``touch`` says whether the
    foam of the two tips overlaps, the simulator having no contact).

    Example
    -------
    >>> import foamlab
    >>> sim = foamlab.Simulator(foamlab.hands.anthropomorphic())
    >>> index = opposition(sim, ["index"])["index"]
    >>> bool(index.distance <= 5e-3)
    True
    """
    if not isinstance(sim, Simulator):
        raise TypeError(f"opposition needs a foamlab.Simulator, got {type(sim).__name__}")
    hand = sim.hand
    names = hand.fingertip_names
    if thumb not in names:
        raise ValueError(f"no fingertip {thumb!r} on this hand (it has {', '.join(names)}); name the thumb")
    fingers = [n for n in names if n != thumb] if fingers is None else list(fingers)
    unknown = [f for f in fingers if f not in names or f == thumb]
    if unknown:
        raise ValueError(f"{unknown} are not fingertips other than the thumb ({', '.join(names)})")
    tol = float(tol)
    if not tol > 0:
        raise ValueError(f"tol must be a positive distance in m, got {tol!r}")
    radii = _contact_radii(hand)
    rng = np.random.default_rng(seed)
    out = {}
    for finger in fingers:
        free = _finger_tendons(hand, thumb) | _finger_tendons(hand, finger)
        if not free.any():
            raise ValueError(f"no tendon is named for {thumb!r} or {finger!r} (names like "
                             f"'{finger}_flexor'), so opposition cannot tell which tendons to use")
        P = selector(sim.n_nodes, [np.asarray(hand.fingertips[n], np.int64) for n in (thumb, finger)])
        S = P[:3] - P[3:]
        best = None
        for k in range(int(starts)):
            a0 = np.zeros(hand.n_tendons)
            a0[free] = 0.5 if k == 0 else rng.uniform(0.0, 1.0, int(free.sum()))
            start = sim.solve(a0)
            if not start.converged:
                continue
            a, res, r, *_ = gauss_newton(sim, S, np.zeros(3), a0, start, free=free, max_iter=max_iter,
                                         done=lambda r: float(np.linalg.norm(r)) <= 0.8 * tol)
            d = float(np.linalg.norm(r))
            if best is None or d < best[0]:
                best = (d, a.copy())
            if d <= 0.8 * tol:          # a margin for the re-simulation from rest
                break
        if best is None:
            raise ValueError(f"no start of the {thumb}-{finger} search converged")
        check = sim.solve(best[1])                         # re-simulated from rest
        tips = (P @ check.x.ravel()).reshape(2, 3)
        i, j = names.index(thumb), names.index(finger)
        out[finger] = Approach((thumb, finger), float(np.linalg.norm(tips[0] - tips[1])), best[1], tips,
                               None, True, float(radii[i] + radii[j]))
    return out


def compare(ws_a: Workspace, ws_b: Workspace, labels=("A", "B"), alpha: float | None = None):
    """A table (pandas DataFrame) of two workspaces side by side: each finger's
    volume (mm^3) and each pair's closest approach (mm), with the ratio B / A.

    With and without finger 1's lateral tendons (sample both with the same n and
    seed)::

        r = foamlab.model.routing.Routing.from_hand(hand)
        r.remove_tendon("finger1_left"); r.remove_tendon("finger1_right")
        compare(sample(Simulator(hand)), sample(Simulator(hand.with_routing(r))),
                labels=("all tendons", "no laterals"))

    Example
    -------
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]) * 0.01   # m
    >>> tips = np.stack([pts, pts + [0.05, 0, 0]], axis=1)                  # two fingers
    >>> a = Workspace(np.zeros((5, 1)), tips, np.ones(5, bool), ["t"], ["f1", "f2"])
    >>> b = Workspace(np.zeros((5, 1)), tips * [2, 1, 1], np.ones(5, bool), ["t"], ["f1", "f2"])
    >>> compare(a, b, labels=("narrow", "wide")).round(1)
                        narrow    wide  ratio
    f1 volume (mm^3)     500.0  1000.0    2.0
    f2 volume (mm^3)     500.0  1000.0    2.0
    f1-f2 closest (mm)    50.0   100.0    2.0
    """
    import pandas as pd

    if not (isinstance(ws_a, Workspace) and isinstance(ws_b, Workspace)):
        raise ValueError("compare takes two Workspaces (from foamlab.design.workspace.sample)")
    if list(ws_a.fingertip_names) != list(ws_b.fingertip_names):
        raise ValueError(f"the workspaces have different fingertips ({ws_a.fingertip_names} vs "
                         f"{ws_b.fingertip_names}): compare routings of the same hand")
    if len(labels) != 2 or labels[0] == labels[1]:
        raise ValueError(f"labels must be two different names, got {labels!r}")
    rows = {}
    va, vb = ws_a.volumes(alpha), ws_b.volumes(alpha)
    for name in ws_a.fingertip_names:
        rows[f"{name} volume (mm^3)"] = (1e9 * va[name], 1e9 * vb[name])
    ca, cb = ws_a.closest_approach(), ws_b.closest_approach()
    for pair in ca:
        rows[f"{pair[0]}-{pair[1]} closest (mm)"] = (1e3 * ca[pair].distance, 1e3 * cb[pair].distance)
    table = pd.DataFrame.from_dict(rows, orient="index", columns=list(labels))
    with np.errstate(divide="ignore", invalid="ignore"):
        table["ratio"] = table[labels[1]] / table[labels[0]]
    return table


def compare_view(ws_a: Workspace, ws_b: Workspace, labels=("A", "B"), *, height: int = 420,
                 gap: float | None = None):
    """Two routings side by side in one 3D view: each workspace's hand (its tendons
    drawn) at rest with its fingertip clouds, ``ws_a`` on the left, and a caption with
    each finger's volume. Both workspaces need their simulator (as :func:`sample`
    gives them). ``gap`` between the two hands (m; default one hand's width, so that they
    stay apart from the view's oblique camera). Returns an ipywidgets VBox (``.scenes``
    holds the two HandScenes).

    Example
    -------
    >>> import foamlab
    >>> from foamlab.model.routing import Routing
    >>> hand = foamlab.hands.four_finger()
    >>> r = Routing.from_hand(hand); r.remove_tendon("finger1_left"); r.remove_tendon("finger1_right")
    >>> a = sample(foamlab.Simulator(hand), n=6, seed=1)
    >>> b = sample(foamlab.Simulator(hand.with_routing(r)), n=6, seed=1)
    >>> box = compare_view(a, b, labels=("all tendons", "no laterals"))
    >>> [s.prefix for s in box.scenes], len(box.scenes[0].view.layers)
    (['all tendons', 'no laterals'], 2)
    """
    import ipywidgets as w

    for ws, label in zip((ws_a, ws_b), ("first", "second")):
        if not isinstance(ws, Workspace):
            raise ValueError(f"the {label} argument is not a Workspace (from foamlab.design.workspace.sample)")
        if ws.simulator is None:
            raise ValueError(f"the {label} workspace has no simulator (a loaded one): "
                             f"Workspace.load(path, simulator=foamlab.Simulator(hand)) gives it one")
    if len(labels) != 2 or labels[0] == labels[1]:
        raise ValueError(f"labels must be two different names, got {labels!r}")
    hands = [ws.simulator.hand for ws in (ws_a, ws_b)]
    width = max(np.ptp(h.nodes[:, 0]) for h in hands)
    half = 0.5 * (width + (width if gap is None else float(gap)))
    first = HandScene(hands[0], prefix=str(labels[0]), offset=(-half, 0.0, 0.0), height=height)
    second = HandScene(hands[1], view=first.view, prefix=str(labels[1]), offset=(half, 0.0, 0.0))
    captions = []
    for ws, scene, label in zip((ws_a, ws_b), (first, second), labels):
        scene.update(ws.simulator.solve(np.zeros(ws.simulator.hand.n_tendons)))
        ws.show(scene, label="workspace")
        volumes = ", ".join(f"{name} {1e9 * v:,.0f}" for name, v in ws.volumes().items())
        captions.append(f"<b>{html.escape(str(label))}</b> ({ws.simulator.hand.n_tendons} tendons, "
                        f"{ws.n} samples): {volumes} mm&sup3;")
    first.reset_camera()
    box = w.VBox([w.HTML("left: " + captions[0] + "<br>right: " + captions[1]), first.view])
    box.scenes = (first, second)
    return box
