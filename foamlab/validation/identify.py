"""Parameter identification: fit the simulator to measured fingertips (beyond the paper).

The paper tuned its material by eye (Sec. V-A, Table I). Here the parameters are fitted
by least squares to the fingertips measured in the validation protocol
(:mod:`foamlab.validation`), with ``scipy.optimize.least_squares``:

- the foam's Young's modulus E (and, if asked, Poisson's ratio nu and density rho);
- each tendon's **slack** s_t, its effective contraction offset (a fraction of its rest
  length): the physical tendon is ``s_t l_0`` longer than the model's, so it takes up
  that much before it pulls;
- a **hysteresis** half-width h shared by the tendons: friction in the tendon's path
  makes the effective contraction lag the command by h while it is pulled and lead it by
  h while it is released (a backlash, or "play", operator, :func:`play`);
- optionally each tendon's **via-point offset** v_t (m): its route shifted sideways across
  the surface (the mesh around it carried along smoothly, :func:`via_fields`).

So a tendon commanded to contraction c contracts effectively to e = c - s_t -+ h, its
length limit l_c = l_0 (1 - e) (negative e: slack). The simulator is solved at every
station of the protocol; the Jacobian of the equilibrium with respect to the parameters
comes from the implicit function theorem: at equilibrium g(x, theta) = dE/dx = 0, so

    dx*/dtheta = -H^-1 dg/dtheta,

with H the Hessian, factored once per station (the simulator's own factor), and
dg/dtheta from the simulator's gradient at fixed x (exactly for E and rho, on which g
depends linearly; by central differences for nu and the via offsets; in closed form for
slack and hysteresis, through the tendon's length limit). The fingertips are the marker
construction (:meth:`foamlab.validation.markers.MarkerModel.fingertips`) on the simulated mesh, the
same as on the measured markers.

:func:`fit` reports the error before and after, the parameters' standard errors from
the Jacobian, and the singular values of the (scaled) Jacobian: directions in parameter
space that move the fingertips by almost nothing are what the data cannot tell apart.

Example
-------
>>> import numpy as np
>>> e, de_dh = play(np.array([[0.0], [0.2], [0.1], [0.0]]), slack=[0.02], hysteresis=0.005)
>>> e.ravel().round(3).tolist(), de_dh.ravel().tolist()
([-0.025, 0.175, 0.085, -0.015], [-1.0, -1.0, 1.0, 1.0])
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from scipy.optimize import least_squares

from foamlab.hands.catalogue import get
from foamlab.model.hand import Hand
from foamlab.model.material import Material
from foamlab.sim.simulator import Simulator, SolverError
from foamlab.validation.markers import MarkerModel, attach_points, place_points, plane_normals
from foamlab.validation.protocol import Protocol, aligned

__all__ = ["Parameters", "HandModel", "FitResult", "fit", "play", "via_fields", "GROUPS", "SCALES",
           "VIA_RADIUS", "VIA_LIMIT"]

#: the parameter groups :func:`fit` knows, in vector order
GROUPS = ("youngs_modulus", "poisson_ratio", "density", "slack", "hysteresis", "via")
#: the size of a change worth seeing in each group, in the fitted coordinates (log E, nu,
#: log rho, slack as a fraction of rest length, h likewise, via offset in m): the scale of
#: the optimisation and of the singular values
SCALES = {"youngs_modulus": 0.05, "poisson_ratio": 0.02, "density": 0.1, "slack": 0.002,
          "hysteresis": 0.001, "via": 0.0005}
#: radius (m) around a tendon's route within which :func:`via_fields` carries the mesh along
VIA_RADIUS = 0.008
#: via-point offsets are kept within +-this (m): beyond ~3 mm the carried-along mesh of the
#: shipped hand inverts elements (its slivers)
VIA_LIMIT = 0.0022
_BOUNDS = {"youngs_modulus": (math.log(3e5), math.log(3e7)), "poisson_ratio": (0.0, 0.45),
           "density": (math.log(10.0), math.log(2000.0)), "slack": (-0.05, 0.1),
           "hysteresis": (0.0, 0.02), "via": (-VIA_LIMIT, VIA_LIMIT)}


# ------------------------------------------------------------------ parameters
@dataclass
class Parameters:
    """A point of the model family: material, per-tendon slack and via offsets, hysteresis.

    Attributes
    ----------
    youngs_modulus : E in Pa
    poisson_ratio : nu
    density : rho in kg/m^3
    slack : (n_tendons,) effective contraction offset of each tendon (fraction of its rest
        length; positive: the tendon is longer than modelled, slack)
    hysteresis : half-width h of the tendons' play (fraction of rest length)
    via : (n_tendons,) sideways offset of each tendon's route (m), see :func:`via_fields`

    Example
    -------
    >>> import foamlab
    >>> p = Parameters.nominal(foamlab.hands.four_finger())
    >>> p.youngs_modulus, p.slack.shape, p.material().poisson_ratio
    (3000000.0, (10,), 0.25)
    """

    youngs_modulus: float
    poisson_ratio: float
    density: float
    slack: np.ndarray
    hysteresis: float = 0.0
    via: np.ndarray = None

    def __post_init__(self):
        self.slack = np.asarray(self.slack, dtype=float).copy()
        self.via = np.zeros_like(self.slack) if self.via is None else np.asarray(self.via, float).copy()
        if self.via.shape != self.slack.shape:
            raise ValueError(f"via and slack need one value per tendon, got {self.via.shape} and "
                             f"{self.slack.shape}")
        self.youngs_modulus, self.poisson_ratio = float(self.youngs_modulus), float(self.poisson_ratio)
        self.density, self.hysteresis = float(self.density), float(self.hysteresis)
        if self.hysteresis < 0:
            raise ValueError(f"hysteresis is a half-width >= 0, got {self.hysteresis}")
        if np.any(np.abs(self.via) > VIA_LIMIT + 1e-12):
            raise ValueError(f"via offsets must lie within +-{VIA_LIMIT * 1e3:g} mm (the carried-along "
                             f"mesh would invert beyond), got {np.abs(self.via).max() * 1e3:.2f} mm")
        self.material()                                   # checks E, nu, rho

    @classmethod
    def nominal(cls, hand: Hand, material: Material | None = None) -> "Parameters":
        """The model as built: the material (Table I by default), no slack, no play, routes
        as meshed."""
        m = Material.table_i() if material is None else material
        return cls(m.youngs_modulus, m.poisson_ratio, m.density, np.zeros(hand.n_tendons), 0.0,
                   np.zeros(hand.n_tendons))

    def material(self) -> Material:
        return Material(self.density, self.youngs_modulus, self.poisson_ratio)

    def copy(self) -> "Parameters":
        return replace(self)

    def vector(self, groups) -> np.ndarray:
        """The fitted coordinates of ``groups`` (log E, nu, log rho, slack..., h, via...)."""
        parts = {"youngs_modulus": [math.log(self.youngs_modulus)], "poisson_ratio": [self.poisson_ratio],
                 "density": [math.log(self.density)], "slack": self.slack, "hysteresis": [self.hysteresis],
                 "via": self.via}
        return np.concatenate([np.asarray(parts[g], float) for g in groups]) if groups else np.zeros(0)

    def with_vector(self, groups, x) -> "Parameters":
        """A copy with ``groups`` set from the fitted coordinates ``x``."""
        p, x, n = self.copy(), np.asarray(x, float), len(self.slack)
        i = 0
        for g in groups:
            size = n if g in ("slack", "via") else 1
            v = x[i:i + size]
            i += size
            if g == "youngs_modulus":
                p.youngs_modulus = math.exp(v[0])
            elif g == "poisson_ratio":
                p.poisson_ratio = float(v[0])
            elif g == "density":
                p.density = math.exp(v[0])
            elif g == "slack":
                p.slack = v.copy()
            elif g == "hysteresis":
                p.hysteresis = float(v[0])
            elif g == "via":
                p.via = v.copy()
        p.__post_init__()
        return p

    def to_dict(self, tendon_names=None) -> dict:
        names = tendon_names or [f"tendon{i}" for i in range(len(self.slack))]
        return {"youngs_modulus": self.youngs_modulus, "poisson_ratio": self.poisson_ratio,
                "density": self.density, "hysteresis": self.hysteresis,
                "slack": dict(zip(names, self.slack.tolist())), "via": dict(zip(names, self.via.tolist()))}

    @classmethod
    def from_dict(cls, d: dict, tendon_names) -> "Parameters":
        return cls(d["youngs_modulus"], d["poisson_ratio"], d["density"],
                   [d["slack"][n] for n in tendon_names], d.get("hysteresis", 0.0),
                   [d.get("via", {}).get(n, 0.0) for n in tendon_names])


def names_of(groups, tendon_names) -> list:
    """Names of the fitted coordinates of ``groups``."""
    label = {"youngs_modulus": "log E", "poisson_ratio": "nu", "density": "log density",
             "hysteresis": "hysteresis"}
    out = []
    for g in groups:
        if g in ("slack", "via"):
            out += [f"{g} {t}" for t in tendon_names]
        else:
            out.append(label[g])
    return out


def _check_groups(groups) -> tuple:
    groups = tuple(groups)
    bad = [g for g in groups if g not in GROUPS]
    if bad:
        raise ValueError(f"unknown parameter group(s) {bad}; choose from {', '.join(GROUPS)}")
    return tuple(g for g in GROUPS if g in groups)       # canonical order


# ----------------------------------------------------------------- tendon model
def play(commanded, slack, hysteresis: float):
    """Effective contraction of each tendon through the protocol: a play (backlash)
    operator of half-width ``hysteresis`` on the commanded contraction less its slack.

    ``commanded`` is (n_stations, n_tendons), in protocol order; a tendon starts on its
    loading branch (e = c - s - h). While the command rises the tendon lags it by h, when
    it falls it leads by h, in between it holds. Returns (e, de/dh), both (n_stations,
    n_tendons); de/ds is -1 throughout.

    Example
    -------
    >>> e, _ = play([[0.0], [0.3], [0.29], [0.0]], slack=[0.0], hysteresis=0.01)
    >>> e.ravel().round(3).tolist()          # 0.29 lies within the play: the tendon holds
    [-0.01, 0.29, 0.29, 0.01]
    """
    c = np.asarray(commanded, dtype=float)
    s = np.asarray(slack, dtype=float)
    h = float(hysteresis)
    e = np.empty_like(c)
    d = np.empty_like(c)
    prev = c[0] - s - h
    dprev = -np.ones(c.shape[1])
    for k in range(c.shape[0]):
        lo, hi = c[k] - s - h, c[k] - s + h
        cur, dcur = prev.copy(), dprev.copy()
        up, down = prev < lo, prev > hi
        cur[up], dcur[up] = lo[up], -1.0
        cur[down], dcur[down] = hi[down], 1.0
        e[k], d[k] = cur, dcur
        prev, dprev = cur, dcur
    return e, d


# --------------------------------------------------------------- route offsets
def via_fields(hand: Hand, radius: float = VIA_RADIUS) -> np.ndarray:
    """(n_tendons, n_nodes, 3): the displacement of every node per metre of each tendon's
    via-point offset.

    A tendon's route moves sideways across the surface: along n x u at each of its nodes (n
    the surface normal, u the route's direction; the sign chosen so the route moves one way),
    so it stays on the surface. The mesh within ``radius`` of the route moves along with it,
    fading smoothly to nothing (1 - (d / radius)^2)^2, and not at all near the pins; surface
    nodes only slide within their faces (along an edge where faces meet, not at all at a
    corner), so the foam's shape stays and only the tendon sits elsewhere in it.

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> F = via_fields(hand)
    >>> path = hand.tendons["finger1_flexor"]
    >>> float(np.median(np.linalg.norm(F[0, path], axis=1)))      # the route itself moves 1 m per m
    1.0
    """
    X = hand.nodes
    normals = trimesh.Trimesh(X, hand.faces, process=False).vertex_normals
    z_pins = hand.nodes[hand.pins]
    out = np.zeros((hand.n_tendons, hand.n_nodes, 3))
    # distance from the pins' plane: the field fades out within 4 mm of it
    pn, _ = plane_normals(z_pins)
    height = np.abs((X - z_pins.mean(axis=0)) @ pn)
    fade_pins = np.clip(height / 0.004, 0.0, 1.0)
    for t, path in enumerate(hand.tendons.values()):
        P = X[path]
        u = np.gradient(P, axis=0)
        u /= np.linalg.norm(u, axis=1)[:, None]
        v = np.cross(normals[path], u)
        v /= np.linalg.norm(v, axis=1)[:, None]
        v *= np.where(v @ v.mean(axis=0) < 0, -1.0, 1.0)[:, None]
        A, B = P[:-1], P[1:]
        AB = B - A
        s = np.clip(np.einsum("nkd,kd->nk", X[:, None] - A[None], AB) / (AB * AB).sum(1), 0.0, 1.0)
        Q = A[None] + s[..., None] * AB[None]
        dist = np.linalg.norm(X[:, None] - Q, axis=2)
        k = dist.argmin(axis=1)
        sk = s[np.arange(len(X)), k][:, None]
        direction = (1 - sk) * v[k] + sk * v[k + 1]
        direction /= np.linalg.norm(direction, axis=1)[:, None]
        w = np.clip(1.0 - (dist[np.arange(len(X)), k] / radius) ** 2, 0.0, None) ** 2
        out[t] = _slide_on_surface(hand, (w * fade_pins)[:, None] * direction)
        out[t, hand.pins] = 0.0
    return out


def _slide_on_surface(hand: Hand, d: np.ndarray) -> np.ndarray:
    """Node displacements d (n, 3) with the surface nodes' components off the surface
    removed: out of the span of the (distinct, within 10 degrees) normals of the faces
    around each surface node."""
    mesh = trimesh.Trimesh(hand.nodes, hand.faces, process=False)
    fn = mesh.face_normals
    out = d.copy()
    moving = np.nonzero(np.linalg.norm(d, axis=1) > 0)[0]
    faces_of = {}
    for f, tri in enumerate(hand.faces):
        for v in tri:
            faces_of.setdefault(int(v), []).append(f)
    for v in moving:
        if v not in faces_of:
            continue                                   # an interior node moves freely
        planes = []
        for n in fn[faces_of[v]]:
            for i, m in enumerate(planes):
                if n @ (m / np.linalg.norm(m)) > np.cos(np.radians(10)):
                    planes[i] = m + n
                    break
            else:
                planes.append(n.copy())
        basis = np.linalg.svd(np.array(planes), full_matrices=False)[2][:min(len(planes), 3)]
        out[v] -= basis.T @ (basis @ d[v])
    return out


# -------------------------------------------------------------------- the model
def _set_effective(sim: Simulator, a, e):
    """Make ``sim`` contract tendon t to l_c = l_0 (1 - e_t) at activations ``a``.

    With tendon slack o the simulator contracts to l_0 (1 + o - a m)
    (:meth:`Simulator.set_tendon_slack`); o = a m - e gives l_c = l_0 (1 - e), and keeps
    d l_c / d a = -l_0 m, so ``sim.node_jacobian`` still differentiates by the commanded
    activation."""
    sim.set_tendon_slack(a * sim.hand.max_contraction - e)


class HandModel:
    """The simulator family :func:`fit` searches, on one protocol.

    Parameters
    ----------
    hand : Hand (or a name / file, see :func:`foamlab.hands.get`)
    protocol : a :class:`foamlab.validation.Protocol` (its stations and commands)
    markers : the :class:`foamlab.validation.markers.MarkerModel` whose construction gives the fingertips
        (default :meth:`MarkerModel.for_hand`); with ``tips="nodes"`` the hand's own
        fingertip node sets are used instead
    only : solve only the stations of these tendons (names): a smaller, faster model (the
        tendons' play still runs through the whole protocol); :func:`fit` then fits only
        these tendons' slack and via offsets
    simulator_options : keyword arguments for every :class:`Simulator` made
    via_radius : see :func:`via_fields`

    :meth:`fingertips` solves every station (warm-started from the last solution at that
    station, of whatever parameters) and :meth:`jacobian` differentiates them.

    Example
    -------
    >>> import foamlab
    >>> from foamlab.validation import Protocol
    >>> hand = foamlab.hands.four_finger()
    >>> model = HandModel(hand, Protocol(("finger1_flexor",), levels=(0.0, 0.25)))
    >>> model.fingertips(Parameters.nominal(hand)).shape          # stations x fingers x 3
    (3, 4, 3)
    """

    def __init__(self, hand, protocol, markers=None, *, tips: str = "markers", only=None,
                 simulator_options=None, via_radius: float = VIA_RADIUS):

        self.hand = get(hand)
        self.protocol = protocol
        every = list(protocol.stations())
        self._full_commanded = protocol.commanded(self.hand)
        if only is None:
            self.only = None
            self._sel = np.arange(len(every))
        else:
            unknown = [t for t in only if t not in protocol.tendons]
            if unknown:
                raise ValueError(f"only names tendon(s) {unknown} the protocol does not move "
                                 f"({', '.join(protocol.tendons)})")
            self.only = tuple(only)
            self._sel = np.array([i for i, st in enumerate(every) if st.tendon in self.only])
        #: the stations this model solves (all of the protocol's, or those of ``only``)
        self.stations = [every[i] for i in self._sel]
        self.commanded = self._full_commanded[self._sel]
        self.activations = self.commanded / self.hand.max_contraction
        if tips not in ("markers", "nodes"):
            raise ValueError(f"tips must be 'markers' (the marker construction) or 'nodes' (the hand's "
                             f"fingertip node sets), got {tips!r}")
        self.tips = tips
        self.markers = MarkerModel.for_hand(self.hand) if markers is None else markers
        if self.markers.hand is not self.hand and self.markers.hand.digest() != self.hand.digest():
            raise ValueError("the marker model was made for another hand; build it for this one")
        self.simulator_options = dict(simulator_options or {})
        self.fields = via_fields(self.hand, via_radius)
        self._hands, self._sims, self._attach = {}, {}, {}
        self._last = [None] * len(self.stations)        # last solution at each station
        self._cache_key, self._cache = None, None
        self._tips_key, self._tips = None, None
        self._jac_key, self._jac = None, {}
        self._predictor = None
        self.solves = 0
        self.solve_seconds = 0.0

    # ------------------------------------------------------------- building
    def hand_for(self, via) -> Hand:
        """The hand with its routes offset by ``via`` (m per tendon)."""
        key = tuple(np.round(np.asarray(via, float), 12))
        if key not in self._hands:
            if not any(key):
                self._hands[key] = self.hand
            else:
                nodes = self.hand.nodes + np.tensordot(np.asarray(via, float), self.fields, axes=1)
                try:
                    self._hands[key] = Hand.from_header(self.hand.header(), nodes, self.hand.tets,
                                                        self.hand.faces, source="the offset routes")
                except ValueError as err:
                    raise ValueError(f"via offsets {np.round(np.asarray(via) * 1e3, 2).tolist()} mm invert the "
                                     f"mesh ({err}); keep them smaller") from None
            if len(self._hands) > 64:
                self._hands.pop(next(iter(self._hands)))
        return self._hands[key]

    def simulator(self, params: Parameters) -> Simulator:
        """A simulator of these parameters' material and routes (cached)."""
        key = (params.youngs_modulus, params.poisson_ratio, params.density, tuple(np.round(params.via, 12)))
        if key not in self._sims:
            self._sims[key] = Simulator(self.hand_for(params.via), params.material(), **self.simulator_options)
            if len(self._sims) > 48:
                self._sims.pop(next(iter(self._sims)))
        return self._sims[key]

    def effective(self, params: Parameters, commanded=None):
        """(e, de/dh) of this model's stations: :func:`play` on the whole protocol's commands
        (``commanded``: (n_protocol_stations, n_tendons), default the protocol's)."""
        c = self._full_commanded if commanded is None else np.asarray(commanded, float)
        if c.shape != self._full_commanded.shape:
            raise ValueError(f"commanded must be {self._full_commanded.shape} (every station of the "
                             f"protocol), got {c.shape}")
        e, d = play(c, params.slack, params.hysteresis)
        return e[self._sel], d[self._sel]

    def _attachments(self, via):
        """The markers' surface points on this route offset's mesh: a marker is stuck on
        the foam where it is, so it is attached to whatever part of the re-meshed surface
        lies under it."""
        key = tuple(np.round(np.asarray(via, float), 12))
        if key not in self._attach:
            hand = self.hand_for(via)
            idx = np.nonzero(self.markers.on_surface)[0]
            face, bary, height = attach_points(hand.nodes, hand.faces, self.markers.positions[idx])
            self._attach[key] = (idx, hand.faces[face], bary, height)
            if len(self._attach) > 64:
                self._attach.pop(next(iter(self._attach)))
        return self._attach[key]

    def marker_positions(self, x, via) -> np.ndarray:
        """Marker centres for node positions x (..., n_nodes, 3) of the mesh with routes ``via``."""
        idx, tri, bary, height = self._attachments(via)
        x = np.asarray(x, float)
        out = np.broadcast_to(self.markers.positions, x.shape[:-2] + self.markers.positions.shape).copy()
        out[..., idx, :] = place_points(x, tri, bary, height)
        return out

    def tips_of(self, x, via, variants: bool = False) -> np.ndarray:
        """Fingertips (..., n_fingers, 3) of node positions x (..., n_nodes, 3); with
        ``variants`` (..., n_fingers, V, 3), see
        :meth:`foamlab.validation.markers.MarkerModel.fingertip_variants` (V = 1 for node fingertips)."""
        if self.tips == "nodes":
            hand = self.hand_for(via)
            tips = np.stack([np.asarray(x)[..., idx, :].mean(axis=-2) for idx in hand.fingertips.values()],
                            axis=-2)
            return tips[..., None, :] if variants else tips
        pos = self.marker_positions(x, via)
        if variants:
            return self.markers.fingertip_variants(pos)
        return self.markers.fingertips(pos)

    # -------------------------------------------------------------- solving
    def solve(self, params: Parameters, commanded=None, progress=None) -> list:
        """Equilibria (SolveResults) of the model's stations for ``params``, in protocol
        order. ``commanded`` (every station of the protocol x n_tendons) replaces the
        protocol's commands (e.g. with a servo's error added); activations stay the
        protocol's."""
        e, _ = self.effective(params, commanded)
        key = self._key(params) + e.tobytes()
        if self._cache_key == key:
            return self._cache
        sim = self.simulator(params)
        results, done, prev = [], {}, None
        t0 = time.perf_counter()
        for s in range(len(self.stations)):
            row = (tuple(np.round(self.activations[s], 12)), tuple(np.round(e[s], 12)))
            if row in done:
                results.append(results[done[row]])
                continue
            _set_effective(sim, self.activations[s], e[s])
            res = None
            # warm starts: the implicit-function prediction from the last Jacobian, the last
            # solution at this station (other parameters), the station before in the protocol,
            # and last a cold start with load continuation
            starts = [x for x in (self._predict(s, params), self._last[s], prev) if x is not None] + [None]
            for x0 in starts:
                try:
                    if isinstance(x0, np.ndarray):      # a guess, not an equilibrium: factor it afresh
                        res = sim.solve(self.activations[s], x0=x0, continuation=False, reuse_factor=False)
                    else:
                        res = sim.solve(self.activations[s], x0=x0)
                except ValueError:                     # x0 inverts an element here: try the next
                    continue
                self.solves += 1
                if res.converged:
                    break
            if res is None or not res.converged:
                raise SolverError(f"station {self.stations[s].label} did not converge with {self.describe(params)}"
                                  + (f": {res.message}" if res is not None else ""))
            self._last[s] = prev = res
            done[row] = len(results)
            results.append(res)
            if progress is not None:
                progress.update(1)
        self.solve_seconds += time.perf_counter() - t0
        self._cache_key, self._cache = key, results
        return results

    def _key(self, params):
        return params.vector(GROUPS).tobytes()

    def _predict(self, s, params):
        """x + dx/dtheta (theta - theta_J) at station s from the last Jacobian (None if there
        is none, or the step is zero)."""
        if self._predictor is None:
            return None
        groups, theta, per_station = self._predictor
        if s not in per_station:
            return None
        step = params.vector(groups) - theta
        if not np.any(step):
            return None
        x, dX = per_station[s]
        return x + (dX @ step.astype(np.float32)).reshape(-1, 3)

    def normals_of(self, x, via) -> np.ndarray:
        """Outward unit normals (..., n_markers, 3) of the surface under each marker for node
        positions x (platform markers: +z of the hand's frame)."""
        idx, tri, bary, height = self._attachments(via)
        x = np.asarray(x, float)
        out = np.zeros(x.shape[:-2] + self.markers.positions.shape)
        out[..., :, 2] = 1.0
        t = x[..., tri, :]
        n = np.cross(t[..., 1, :] - t[..., 0, :], t[..., 2, :] - t[..., 0, :])
        out[..., idx, :] = n / np.linalg.norm(n, axis=-1, keepdims=True)
        return out

    def fingertips(self, params: Parameters) -> np.ndarray:
        """Simulated fingertips (n_stations, n_fingers, 3) in the hand's frame (m)."""
        return self.fingertip_variants(params)[:, :, 0]

    def fingertip_variants(self, params: Parameters) -> np.ndarray:
        """(n_stations, n_fingers, V, 3): the fingertips from all markers and with each
        cluster marker left out in turn (to match what the cameras saw)."""
        key = self._key(params)
        if self._tips_key != key:
            X = np.stack([r.x for r in self.solve(params)])
            self._tips_key, self._tips = key, self.tips_of(X, params.via, variants=True)
        return self._tips

    def jacobian(self, params: Parameters, groups) -> np.ndarray:
        """d fingertips / d (fitted coordinates of ``groups``): (n_stations, n_fingers, V, 3,
        n_params) for the fingertip variants of :meth:`fingertip_variants` (the variants with
        a marker put back share the full construction's derivative), by the implicit function
        theorem (see the module docstring). Columns already computed at these parameters are
        reused."""
        groups = _check_groups(groups)
        key = self._key(params)
        if self._jac_key != key:
            self._jac_key, self._jac = key, {}
        todo = tuple(g for g in groups if g not in self._jac)
        if todo:
            self._jac.update(self._jacobian(params, todo))
        return np.concatenate([self._jac[g] for g in groups], axis=-1)

    def _jacobian(self, params: Parameters, groups) -> dict:
        results = self.solve(params)
        sim = self.simulator(params)
        e, de_dh = self.effective(params)
        m = self.hand.max_contraction
        n_t = self.hand.n_tendons
        # simulators a little off these parameters: their gradient at a fixed x, less this
        # one's, is dg/dtheta times the step (exactly, for E and rho: g is linear in them)
        mat = params.material()
        eps, dnu, dvia = 1e-3, 1e-4, 5e-6
        twins = {}
        if "youngs_modulus" in groups:
            twins["youngs_modulus"] = [(self._twin(params, youngs_modulus=mat.youngs_modulus * (1 + eps)), 1 / eps)]
        if "poisson_ratio" in groups:
            twins["poisson_ratio"] = [(self._twin(params, poisson_ratio=mat.poisson_ratio + dnu), 1 / dnu)]
        if "density" in groups:
            twins["density"] = [(self._twin(params, density=mat.density * (1 + eps)), 1 / eps)]
        if "via" in groups:
            for t in range(n_t):
                up = params.via.copy()
                up[t] += dvia
                twins[("via", t)] = [(self._twin(params, via=up), 1 / dvia)]
        V = 1 if self.tips == "nodes" else self.markers.n_variants()
        sizes = {g: (n_t if g in ("slack", "via") else 1) for g in groups}
        out = {g: np.zeros((len(self.stations), self.hand.n_fingers, V, 3, sizes[g])) for g in groups}
        unique, first = [], {}
        for s, res in enumerate(results):
            if id(res) in first:
                continue
            first[id(res)] = s
            a = self.activations[s]
            _set_effective(sim, a, e[s])
            H = sim.factor_at(res)                           # the Hessian at res, factorised
            dx_de = sim.node_jacobian(res, factor=H) / m     # (3n, n_t)
            g0 = sim.gradient(res.x, a).ravel()              # ~0: the equilibrium's residual
            cols = []
            for g in groups:
                if g == "slack":
                    cols += [("x", -dx_de[:, t]) for t in range(n_t)]
                elif g == "hysteresis":
                    cols.append(("x", dx_de @ de_dh[s]))
                elif g == "via":
                    cols += [("g", self._dg(twins[("via", t)], res.x, a, e[s], g0)) for t in range(n_t)]
                else:
                    cols.append(("g", self._dg(twins[g], res.x, a, e[s], g0)))
            G = [c for kind, c in cols if kind == "g"]
            solved = iter(-H.solve(np.column_stack(G)).T) if G else iter(())
            unique.append((s, res.x, np.column_stack([c if kind == "x" else next(solved) for kind, c in cols])))
        full = np.zeros((len(self.stations), self.hand.n_fingers, V, 3, sum(sizes.values())))
        for k in range(0, len(unique), 16):                  # the fingertips' derivatives, in batches
            chunk = unique[k:k + 16]
            d = self._tip_derivative(np.stack([x for _, x, _ in chunk]), np.stack([dX for _, _, dX in chunk]),
                                     params.via)
            for (s, _, _), ds in zip(chunk, d):
                full[s] = ds
        offsets = np.cumsum([0] + [sizes[g] for g in groups])
        for g, lo, hi in zip(groups, offsets[:-1], offsets[1:]):
            out[g] = full[..., lo:hi]
        if "via" in groups and self.tips == "markers":
            # a marker stays where it was stuck on the foam, so moving the mesh under it moves
            # its attachment: d tips / d via at fixed x, by central differences
            X = np.stack([x for _, x, _ in unique])
            rows = [s for s, _, _ in unique]
            d = 2e-5
            for t in range(n_t):
                up, dn = params.via.copy(), params.via.copy()
                up[t] += d
                dn[t] -= d
                out["via"][rows, ..., t] += ((self.tips_of(X, up) - self.tips_of(X, dn)) / (2 * d))[:, :, None]
        for g in groups:
            for s, res in enumerate(results):
                out[g][s] = out[g][first[id(res)]]
        # the next solves start from the linear prediction x + dx/dtheta dtheta
        self._predictor = (groups, params.vector(groups),
                           {s: (x, dX.astype(np.float32)) for s, x, dX in unique})
        return out

    def _twin(self, params, **change):
        """A simulator of ``params`` changed a little, only ever asked for its gradient
        (so it uses the linear solver that is cheapest to set up: qdldl factors lazily)."""
        p = params.copy()
        for k, v in change.items():
            setattr(p, k, v)
        return Simulator(self.hand_for(p.via), p.material(),
                         **{**self.simulator_options, "linear_solver": "qdldl"})

    def _dg(self, terms, x, a, e, g0):
        """Sum of weight * (gradient of each (simulator, weight) at x - g0): a difference
        quotient of dE/dx along one parameter, with x held fixed."""
        total = 0.0
        for twin, weight in terms:
            _set_effective(twin, a, e)
            total = total + weight * (twin.gradient(x, a).ravel() - g0)
        return total

    def _tip_derivative(self, x, dX, via):
        """Directional derivatives of the fingertips at node positions x (b, n, 3) along the
        columns of dX (b, 3n, p): (b, n_fingers, V, 3, p). Node fingertips are linear in x;
        the marker construction is differentiated by central differences (a 1 um step along
        each column); the variants with a marker put back take the full construction's."""
        b, _, p = dX.shape
        D = np.swapaxes(dX, 1, 2).reshape(b, p, -1, 3)
        if self.tips == "nodes":
            hand = self.hand_for(via)
            d = np.stack([D[:, :, idx].mean(axis=2) for idx in hand.fingertips.values()], axis=2)  # (b, p, f, 3)
            return np.moveaxis(d[:, :, :, None, :], 1, -1)
        scale = np.abs(dX).max(axis=1)                                      # (b, p)
        eps = np.where(scale > 0, 1e-6 / np.maximum(scale, 1e-300), 0.0)
        step = D * eps[:, :, None, None]
        plus = self.tips_of(x[:, None] + step, via)                         # (b, p, f, 3)
        minus = self.tips_of(x[:, None] - step, via)
        safe = np.where(eps > 0, eps, 1.0)[:, :, None, None]
        d = (plus - minus) / (2 * safe) * (eps > 0)[:, :, None, None]
        return self._all_variants(np.moveaxis(d, 1, -1))

    def _all_variants(self, d):
        """(..., f, 3, p) -> (..., f, V, 3, p): a fingertip with a marker put back moves as the
        full construction does (to first order; only the optimiser's steps, not its answer,
        depend on this)."""
        V = self.markers.n_variants()
        return np.repeat(d[..., :, None, :, :], V, axis=-3)

    def describe(self, params: Parameters) -> str:
        return (f"E = {params.youngs_modulus:.4g} Pa, nu = {params.poisson_ratio:.3g}, "
                f"rho = {params.density:.4g} kg/m^3, h = {params.hysteresis:.4g}")


# ----------------------------------------------------------------------- fitting
@dataclass
class FitResult:
    """What :func:`fit` found.

    Attributes
    ----------
    parameters, initial : the fitted and the starting :class:`Parameters`
    groups, names : the fitted parameter groups and the names of their coordinates
    x, x0 : fitted and starting coordinates (log E, nu, log rho, slack, h, via in m)
    std : standard error of each coordinate, sigma^2 (J^T J)^-1 with sigma^2 the residual
        variance (nan where the data do not determine it)
    rms_before, rms_after : RMS fingertip error on the fitting trials (m, per coordinate:
        the residuals' RMS)
    mean_error_before, mean_error_after : mean Euclidean fingertip error (m) on them
    singular_values : of the Jacobian with each coordinate scaled by :data:`SCALES` (and the
        ``analyse`` groups added), divided by sqrt(n_residuals): the RMS fingertip change
        (m) of a typical change of the parameters along each singular direction
    singular_vectors : (k, p) rows: those directions, over ``analysis_names``
    nfev, njev, seconds, message : the optimiser's bookkeeping
    model : the :class:`HandModel` (to simulate held-out trials: :meth:`errors`)
    """

    parameters: Parameters
    initial: Parameters
    groups: tuple
    names: list
    x: np.ndarray
    x0: np.ndarray
    std: np.ndarray
    rms_before: float
    rms_after: float
    mean_error_before: float
    mean_error_after: float
    singular_values: np.ndarray
    singular_vectors: np.ndarray
    analysis_names: list
    nfev: int
    njev: int
    seconds: float
    message: str
    model: HandModel = field(repr=False)
    stations: list = field(repr=False, default_factory=list)

    def errors(self, measurements, params: Parameters | None = None) -> np.ndarray:
        """Euclidean fingertip errors (m) of ``params`` (default: the fitted ones) on
        measurements (n_trials, n_stations, n_fingers), NaN where not measured, over the
        stations the fit used."""
        params = self.parameters if params is None else params
        meas, pattern = _measured(measurements, self.model, self.stations)
        sim = _select(self.model.fingertip_variants(params)[self.stations], pattern)
        return np.linalg.norm(meas - sim, axis=-1)

    def held_out(self, measurements) -> dict:
        """Mean fingertip error (m) on other trials before (initial parameters) and after."""
        before = self.errors(measurements, self.initial)
        after = self.errors(measurements)
        return {"before": float(np.nanmean(before)), "after": float(np.nanmean(after)),
                "ratio": float(np.nanmean(after) / np.nanmean(before))}

    def confidence(self) -> list:
        """One dict per fitted coordinate: name, value, standard error, in readable units
        (E in Pa with a relative error, slack and hysteresis in % of rest length, via in mm)."""
        rows = []
        for name, v, s in zip(self.names, self.x, self.std):
            if name == "log E":
                rows.append({"name": "E (Pa)", "value": math.exp(v), "std": math.exp(v) * s, "relative": s})
            elif name == "log density":
                rows.append({"name": "density (kg/m^3)", "value": math.exp(v), "std": math.exp(v) * s, "relative": s})
            elif name.startswith("via"):
                rows.append({"name": name + " (mm)", "value": 1e3 * v, "std": 1e3 * s})
            elif name.startswith("slack") or name == "hysteresis":
                rows.append({"name": name + " (%)", "value": 100 * v, "std": 100 * s})
            else:
                rows.append({"name": name, "value": v, "std": s})
        return rows

    def weakest(self, k: int = 3, top: int = 3) -> list:
        """The ``k`` parameter directions the data say least about: (RMS fingertip change in m
        per typical change, [(coefficient, name), ...] of its ``top`` largest components)."""
        out = []
        order = np.argsort(self.singular_values)
        for i in order[:k]:
            v = self.singular_vectors[i]
            big = np.argsort(-np.abs(v))[:top]
            out.append((float(self.singular_values[i]), [(round(float(v[j]), 3), self.analysis_names[j]) for j in big]))
        return out

    def summary(self) -> str:
        lines = [f"fit of {', '.join(self.groups)}: {self.message} ({self.nfev} evaluations, "
                 f"{self.seconds:.0f} s)",
                 f"mean fingertip error on the fitting trials: {1e3 * self.mean_error_before:.2f} mm -> "
                 f"{1e3 * self.mean_error_after:.2f} mm"]
        for row in self.confidence():
            lines.append(f"  {row['name']:28s} {row['value']:12.5g} +- {row['std']:.3g}")
        return "\n".join(lines)


def _measured(measurements, model: HandModel, stations) -> tuple:
    """Measured station fingertips (k, s, f, 3) and their marker patterns (k, s, f) at the
    model's ``stations`` (indices)."""
    tips, pats = zip(*[aligned(m, [model.stations[i] for i in stations]) for m in measurements])
    return np.stack(tips), np.stack(pats)


def _select(variants, pattern):
    """variants (s, f, V, 3[, p]) picked per trial by pattern (k, s, f): (k, s, f, 3[, p])."""
    idx = np.clip(pattern, 0, variants.shape[2] - 1)
    s_idx = np.arange(variants.shape[0])[None, :, None]
    f_idx = np.arange(variants.shape[1])[None, None, :]
    return variants[s_idx, f_idx, idx]


def fit(measurements, model: HandModel | None = None, *, hand="four_finger", markers=None, protocol=None,
        groups=("youngs_modulus", "slack", "hysteresis", "via"), initial: Parameters | None = None,
        prior=None, analyse=("poisson_ratio", "density"), max_nfev: int = 30,
        tol: float = 1e-6, progress: bool = False) -> FitResult:
    """Fit simulator parameters to measured fingertips by least squares.

    Parameters
    ----------
    measurements : measured trials: :class:`foamlab.validation.Measurement` objects (from
        :func:`foamlab.validation.measure`), each with fingertips per protocol station in the
        hand's frame. Fit on some trials and keep others to test on
        (:meth:`FitResult.held_out`).
    model : the :class:`HandModel` to fit (default: one made from ``hand``, ``markers`` and
        ``protocol``; pass the same model again to reuse its warm starts). A model made with
        ``only=`` some tendons fits their stations and their per-tendon parameters only
    hand, markers, protocol : used when no model is given (protocol default: the paper's,
        :meth:`foamlab.validation.Protocol.paper`; markers default: the paper's set on the hand)
    groups : which parameters to fit, of :data:`GROUPS`: ``"youngs_modulus"``,
        ``"poisson_ratio"``, ``"density"``, ``"slack"`` (one per tendon), ``"hysteresis"``
        (one, shared), ``"via"`` (one route offset per tendon)
    initial : where to start (default: the nominal parameters of the model's hand, Table I)
    prior : optional {group: sigma}: a Gaussian prior around ``initial`` of that width (in the
        fitted coordinates) for groups the data say little about
    analyse : groups not fitted whose Jacobian columns are added to the singular-value
        analysis (what the data could not tell apart if they were fitted too)
    max_nfev, tol : the optimiser's budget and tolerance (``least_squares``, "trf", bounded)
    progress : show a progress bar of the simulator solves

    The residuals are the simulated minus the measured fingertip coordinates (in mm), over
    every trial, station and fingertip measured.

    Example
    -------
    >>> fit([], groups=("stiffness",))
    Traceback (most recent call last):
    ...
    ValueError: unknown parameter group(s) ['stiffness']; choose from youngs_modulus, poisson_ratio, density, slack, hysteresis, via
    """
    groups = _check_groups(groups)
    analyse = tuple(g for g in _check_groups(analyse) if g not in groups)
    if not groups:
        raise ValueError("choose at least one parameter group to fit")
    if not measurements:
        raise ValueError("fit needs at least one measured trial (validation.measure)")
    if model is None:
        h = get(hand)
        model = HandModel(h, Protocol.paper(h) if protocol is None else protocol, markers)
    p0 = Parameters.nominal(model.hand) if initial is None else initial.copy()
    names_t = model.hand.tendon_names
    use_t = list(range(model.hand.n_tendons)) if model.only is None else [names_t.index(t) for t in model.only]
    stations = list(range(len(model.stations)))
    meas, pattern = _measured(measurements, model, stations)                # (k, s, f, 3), (k, s, f)
    mask = np.isfinite(meas).all(axis=-1)
    if mask.sum() < 3:
        raise ValueError("the measurements have (almost) no fingertips at this protocol's stations; "
                         "check that they were measured with the same protocol")
    all_names = names_of(groups, names_t)
    # coordinates of tendons outside the fit stay fixed
    free = np.array([not (n.startswith(("slack ", "via ")) and names_t.index(n.split(" ", 1)[1]) not in use_t)
                     for n in all_names])
    full0 = p0.vector(groups)
    scales = np.concatenate([[SCALES[g]] * (len(names_t) if g in ("slack", "via") else 1) for g in groups])
    lo = np.concatenate([[_BOUNDS[g][0]] * (len(names_t) if g in ("slack", "via") else 1) for g in groups])
    hi = np.concatenate([[_BOUNDS[g][1]] * (len(names_t) if g in ("slack", "via") else 1) for g in groups])
    x0 = np.clip(full0[free], lo[free] + 1e-12, hi[free] - 1e-12)
    free_names = list(np.array(all_names)[free])
    prior = dict(prior or {})
    unknown = [g for g in prior if g not in groups]
    if unknown:
        raise ValueError(f"prior on {unknown}, which are not fitted (groups: {', '.join(groups)})")
    prior_rows = [j for j, n in enumerate(free_names) if _group_of(n) in prior]
    prior_sigma = np.array([float(prior[_group_of(free_names[j])]) for j in prior_rows])

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(desc="identification solves", unit="solve")

    def params_of(x):
        full = full0.copy()
        full[free] = x
        return p0.with_vector(groups, full)

    def residuals(x):
        p = params_of(x)
        before = model.solves
        tips = _select(model.fingertip_variants(p)[stations], pattern)
        if bar is not None:
            bar.update(model.solves - before)
        r = (tips - meas)[mask].ravel() / 1e-3
        if prior_rows:
            r = np.concatenate([r, (x[prior_rows] - x0[prior_rows]) / prior_sigma])
        return r

    def jacobian(x):
        p = params_of(x)
        J = _select(model.jacobian(p, groups)[stations][..., free], pattern)   # (k, s, f, 3, p)
        rows = J[mask].reshape(-1, J.shape[-1]) / 1e-3
        if prior_rows:
            P = np.zeros((len(prior_rows), len(x)))
            P[np.arange(len(prior_rows)), prior_rows] = 1.0 / prior_sigma
            rows = np.vstack([rows, P])
        return rows

    t0 = time.perf_counter()
    r0 = residuals(x0)
    n_data = int(mask.sum() * 3)
    sol = least_squares(residuals, x0, jac=jacobian, bounds=(lo[free], hi[free]), x_scale=scales[free],
                        method="trf", max_nfev=max_nfev, ftol=tol, xtol=tol, gtol=tol)
    seconds = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    p_fit = params_of(sol.x)
    J = sol.jac[:n_data]
    dof = max(n_data - len(sol.x), 1)
    sigma2 = float((sol.fun[:n_data] ** 2).sum() / dof)
    std = _standard_errors(J, sigma2)       # residuals in mm, J in mm per coordinate: std in coordinates
    # identifiability: fitted and analysed groups, scaled, at the solution
    a_groups = _check_groups(groups + analyse)
    a_names = [n for n, f in zip(names_of(a_groups, names_t), _free_mask(a_groups, names_t, use_t)) if f]
    JA = _select(model.jacobian(p_fit, a_groups)[stations][..., _free_mask(a_groups, names_t, use_t)], pattern)
    JA = JA[mask].reshape(-1, JA.shape[-1])
    a_scales = np.array([SCALES[_group_of(n)] for n in a_names])
    U, S, Vt = np.linalg.svd(JA * a_scales, full_matrices=False)
    err0 = np.linalg.norm(_select(model.fingertip_variants(p0)[stations], pattern) - meas, axis=-1)
    err1 = np.linalg.norm(_select(model.fingertip_variants(p_fit)[stations], pattern) - meas, axis=-1)
    return FitResult(parameters=p_fit, initial=p0, groups=groups, names=free_names,
                     x=sol.x, x0=x0, std=std, rms_before=float(np.sqrt(np.mean(r0[:n_data] ** 2)) * 1e-3),
                     rms_after=float(np.sqrt(np.mean(sol.fun[:n_data] ** 2)) * 1e-3),
                     mean_error_before=float(np.nanmean(err0)), mean_error_after=float(np.nanmean(err1)),
                     singular_values=S / math.sqrt(JA.shape[0]), singular_vectors=Vt, analysis_names=a_names,
                     nfev=int(sol.nfev), njev=int(sol.njev or 0), seconds=seconds, message=sol.message,
                     model=model, stations=stations)


def _group_of(name: str) -> str:
    for g, label in (("youngs_modulus", "log E"), ("poisson_ratio", "nu"), ("density", "log density"),
                     ("hysteresis", "hysteresis")):
        if name == label:
            return g
    return name.split(" ", 1)[0]


def _free_mask(groups, tendon_names, use_t) -> np.ndarray:
    return np.array([not (n.startswith(("slack ", "via ")) and tendon_names.index(n.split(" ", 1)[1]) not in use_t)
                     for n in names_of(groups, tendon_names)])


def _standard_errors(J, sigma2) -> np.ndarray:
    """sqrt(diag(sigma^2 (J^T J)^-1)), nan for directions J does not see."""
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    keep = S > S.max() * 1e-8 if S.size else S > 0
    inv = np.where(keep, 1.0 / np.where(keep, S, 1.0) ** 2, 0.0)
    var = sigma2 * (Vt.T ** 2 * inv).sum(axis=1)
    unseen = (np.abs(Vt[~keep]) > 1e-3).any(axis=0) if (~keep).any() else np.zeros(J.shape[1], bool)
    std = np.sqrt(var)
    std[unseen] = np.nan
    return std
