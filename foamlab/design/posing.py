"""Drag to pose: pull a node with a soft spring, or find the tendon activations that
bring chosen nodes to chosen places (paper Sec. V-A: "users can pick nodes and drag the
mesh into poses to explore the workspace").

Two ways to pose a hand by its nodes:

- :func:`poke` is direct manipulation. A spring of stiffness k (N/m) between a node (or
  a fingertip, the mean of its nodes) and a 3D target pulls the foam, the tendons held
  at their activations; the foam follows as far as its compliance lets it, and the
  spring's force says how hard the user pulls. The equilibrium is that of the energy
  E(x) + k/2 |p(x) - target|^2 (p: the point pulled), found exactly: the spring's force
  f is an unknown load, solved for by Newton's method on the three equations
  f = k (target - p(x(f))), whose Jacobian I + k C uses the point's compliance
  C = dp/df = P H^-1 P^T at the current equilibrium (H the energy's Hessian, P the map
  from node positions to the point). Each Newton step is one warm-started
  :meth:`foamlab.Simulator.solve` with that load. A plain fixed point
  (f <- k (target - p)) would diverge wherever k C > 1: a fingertip of the four-finger
  hand gives way 10 mm per newton sideways, so any spring stiffer than 100 N/m.
- :func:`reach` is "pose by tendons": bounded Gauss-Newton (Levenberg-Marquardt with
  the bounds of each step enforced by :func:`scipy.optimize.lsq_linear`) over the
  activations, with the implicit-function Jacobian of
  :meth:`foamlab.Simulator.node_jacobian`. It reports how close the routing gets and
  says whether it can reach the pose. It works for any set of nodes and fingertips
  with weights; :class:`foamlab.ik.learners.SimulationRefined` (every fingertip at once,
  refining a learner's guess) keeps its own loop, with every tendon free.

Example
-------
>>> import foamlab, numpy as np
>>> sim = foamlab.Simulator(foamlab.hands.four_finger())
>>> goal = sim.solve(np.r_[0.3, 0, 0, 0, 0, 0, 0, 0, 0.2, 0]).fingertip("finger1")
>>> pose = reach(sim, {"finger1": goal})
>>> pose.reachable, bool(pose.max_distance < 1e-4)
(True, True)
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from foamlab._util import positive
from foamlab.sim.simulator import Simulator, SolveResult, SolverError

__all__ = ["poke", "reach", "compliance", "gauss_newton", "PokeResult", "ReachResult", "DEFAULT_POKE_STIFFNESS"]

#: The poke spring in N/m: a drag 10 mm past where the foam is pulls 3 N, about the
#: force of a fingertip pressing a light object. A fingertip of the four-finger hand at
#: rest gives way 8-10 mm/N sideways (100-120 N/m), so it follows a drag about two
#: thirds of the way (measured: a 10 mm sideways drag of finger 1 stops 3.5 mm short,
#: pulling 1.05 N); a stiffer spring drags it closer and pulls harder.
DEFAULT_POKE_STIFFNESS = 300.0


# ---------------------------------------------------------------- node selection
def _where(hand, where):
    """(node indices, label) of a node index or a fingertip name: the point is the
    mean of these nodes (one node: the node itself)."""
    if isinstance(where, str):
        if where not in hand.fingertips:
            raise ValueError(f"no fingertip {where!r}; this hand's fingertips are "
                             f"{', '.join(hand.fingertip_names) or '(none)'}, or give a node index")
        return np.asarray(hand.fingertips[where], np.int64), where
    if isinstance(where, (bool, np.bool_)) or not isinstance(where, (int, np.integer)):
        raise ValueError(f"a point to pose is a node index (0..{hand.n_nodes - 1}) or a fingertip name "
                         f"({', '.join(hand.fingertip_names)}), got {where!r}")
    if not 0 <= int(where) < hand.n_nodes:
        raise ValueError(f"node {int(where)} is not in this hand (0..{hand.n_nodes - 1})")
    return np.array([int(where)], np.int64), int(where)


def selector(n_nodes, node_lists, scales=None) -> sp.csr_matrix:
    """Sparse (3 k, 3 n_nodes) operator: rows 3i..3i+2 give the mean of node_lists[i]
    (times scales[i]) from the flattened node positions."""
    rows, cols, vals = [], [], []
    for i, nodes in enumerate(node_lists):
        s = 1.0 if scales is None else float(scales[i])
        for d in range(3):
            rows.append(np.full(nodes.size, 3 * i + d))
            cols.append(3 * nodes + d)
            vals.append(np.full(nodes.size, s / nodes.size))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(3 * len(node_lists), 3 * n_nodes))


def _point3(value, what) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        p = np.full(1, np.nan)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be three finite numbers (x, y, z) in metres, got {value!r}")
    return p


def _check_sim(sim):
    if not isinstance(sim, Simulator):
        raise TypeError(f"the first argument must be a foamlab.Simulator, got {type(sim).__name__}")


# ------------------------------------------------------------------------ poke
@dataclass
class PokeResult:
    """The equilibrium of a poke: ``result`` (the :class:`~foamlab.SolveResult`, its
    ``forces`` the spring's pull spread over the point's nodes), the point pulled
    (``where``: node index or fingertip name), its ``position`` and the ``target`` (m),
    the spring's ``force`` on the point (N, = stiffness (target - position)),
    ``stiffness`` (N/m), whether Newton's method on the force ``converged``,
    ``iterations`` (Newton steps), ``solves`` (simulator solves), ``seconds``, and the
    point's ``compliance`` (3, 3) in m/N at the last Newton step (a warm start reuses
    it for its first step)."""

    result: SolveResult
    where: object
    target: np.ndarray
    position: np.ndarray
    force: np.ndarray
    stiffness: float
    converged: bool
    iterations: int
    solves: int
    seconds: float
    compliance: np.ndarray = field(repr=False, default=None)

    @property
    def distance(self) -> float:
        """How far the point stays from the target (m)."""
        return float(np.linalg.norm(self.target - self.position))

    @property
    def force_norm(self) -> float:
        """The spring's pull (N)."""
        return float(np.linalg.norm(self.force))

    @property
    def message(self) -> str:
        state = "" if self.converged else " (NOT converged: the pose shown is the last good one)"
        return (f"{self.where}: {1e3 * self.distance:.2f} mm from the target, pulled with "
                f"{self.force_norm:.3g} N{state}")

    def __repr__(self) -> str:
        return f"<PokeResult {self.message}>"


class _HessianFactor:
    """The energy's Hessian factorised by CHOLMOD (cvxopt), the symbolic analysis kept
    per simulator while the sparsity pattern stays the same."""

    _cache = weakref.WeakKeyDictionary()

    @classmethod
    def solve(cls, sim, res, rhs) -> np.ndarray:
        from cvxopt import cholmod, matrix, spmatrix

        # the spring's load is linear in x: it adds nothing to the Hessian
        L = sp.tril(sim.hessian(res.x, res.activations)).tocsc()
        L.sort_indices()
        cols = np.repeat(np.arange(L.shape[0]), np.diff(L.indptr)).astype("i")
        A = spmatrix(matrix(L.data), matrix(L.indices.astype("i")), matrix(cols), L.shape)
        held = cls._cache.get(sim)
        if held is None or not (np.array_equal(held[0], L.indptr) and np.array_equal(held[1], L.indices)):
            held = (L.indptr.copy(), L.indices.copy(), cholmod.symbolic(A, uplo="L"))
            cls._cache[sim] = held
        try:
            cholmod.numeric(A, held[2])
        except ArithmeticError:
            raise SolverError("the Hessian at this pose is not positive definite (an unstable "
                              "equilibrium): the spring's pull cannot be solved for here") from None
        B = matrix(np.asfortranarray(rhs, dtype=float))
        cholmod.solve(held[2], B)
        return np.array(B).reshape(rhs.shape)


def compliance(sim, res, where) -> np.ndarray:
    """The point's compliance dp/df (3, 3) in m/N at an equilibrium: how far a node (or
    a fingertip, the mean of its nodes) moves per newton of force on it, the tendons
    held. P H^-1 P^T with H the energy's Hessian (one sparse Cholesky factorisation).

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> C = compliance(sim, sim.solve(np.zeros(10)), "finger1")
    >>> bool(np.allclose(C, C.T)), bool(np.all(np.linalg.eigvalsh(C) > 0))
    (True, True)
    """
    _check_sim(sim)
    nodes, _ = _where(sim.hand, where)
    P = selector(sim.n_nodes, [nodes])
    Z = _HessianFactor.solve(sim, res, P.T.toarray())
    C = np.asarray(P @ Z)
    return (C + C.T) / 2


def poke(sim, node, target, stiffness: float = DEFAULT_POKE_STIFFNESS, x0=None, *,
         activations=None, tol: float = 1e-6, max_iter: int = 20) -> PokeResult:
    """Pull ``node`` (a node index or a fingertip name) toward ``target`` with a spring.

    Parameters
    ----------
    sim : foamlab.Simulator
    node : node index, or fingertip name (then the mean of its nodes is pulled and the
        force is shared by them equally).
    target : (3,) the cursor's 3D point in metres.
    stiffness : the spring in N/m (default :data:`DEFAULT_POKE_STIFFNESS`, 300 N/m).
    x0 : warm start: the previous :class:`PokeResult` of a drag (its pose, and, for the
        same point, its force and compliance: a drag step then costs two or three
        solves), a SolveResult, or None (from the hand at rest).
    activations : the tendons, held during the poke (default: those of ``x0``, else 0).
    tol : converged when the spring's force and its stretch agree to ``tol`` metres,
        |f / k - (target - p)| <= tol.
    max_iter : the most Newton steps.

    Returns
    -------
    PokeResult : the pose, the spring's force (N), how far the point stays from the target.

    Newton's method on the spring's force f: r(f) = f - k (target - p(f)), dr/df = I + k C
    with C the point's compliance (:func:`compliance`) at the current pose, recomputed
    every step (exact Newton; one sparse factorisation, about as costly as a warm solve).
    A step whose solve fails is halved (up to five times).

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> rest = sim.solve(np.zeros(10))
    >>> target = rest.fingertip("finger1") + [0.0, 0.010, 0.0]        # 10 mm sideways
    >>> p = poke(sim, "finger1", target, x0=rest)
    >>> p.converged, bool(0 < p.distance < 0.010), bool(abs(p.force_norm - 300 * p.distance) < 1e-3)
    (True, True, True)
    >>> q = poke(sim, "finger1", target + [0, 0.001, 0], x0=p)         # the drag goes on
    >>> q.converged, q.solves <= 4
    (True, True)
    """
    t0 = time.perf_counter()
    _check_sim(sim)
    nodes, label = _where(sim.hand, node)
    target = _point3(target, "the target")
    k = positive(stiffness, "stiffness", "N/m")
    tol = positive(tol, "tol", "m")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    f, C, start = np.zeros(3), None, None
    if isinstance(x0, PokeResult):
        start = x0.result
        if x0.where == label and x0.result.converged:
            f, C = x0.force.copy(), x0.compliance
    elif isinstance(x0, SolveResult):
        start = x0
    elif x0 is not None:
        raise TypeError(f"x0 must be a PokeResult, a SolveResult or None, got {type(x0).__name__}")
    if start is not None and not start.converged:
        start = None
    if activations is None:
        activations = start.activations if start is not None else np.zeros(sim.hand.n_tendons)
    a = activations                   # the first solve checks them (array or {tendon: value})

    def load(force):
        out = np.zeros((sim.n_nodes, 3))
        out[nodes] = force / nodes.size
        return out

    res = sim.solve(a, x0=start, forces=load(f))
    a = res.activations
    solves, steps = 1, 0
    if not res.converged:       # the warm start's force does not hold here: start unloaded
        f, C = np.zeros(3), None
        res = sim.solve(a, forces=load(f))
        solves += 1
    converged = False
    for _ in range(int(max_iter) + 1):
        p = res.x[nodes].mean(axis=0)
        r = f - k * (target - p)
        if res.converged and np.linalg.norm(r) <= k * tol:
            converged = True
            break
        if steps == max_iter or not res.converged:
            break
        if C is None or steps > 0:
            C = compliance(sim, res, label)
        df = -np.linalg.solve(np.eye(3) + k * C, r)
        steps += 1
        for _half in range(6):
            trial = sim.solve(a, x0=res, forces=load(f + df))
            solves += 1
            if trial.converged:
                break
            df = df / 2
        if not trial.converged:
            break
        f, res = f + df, trial
    position = res.x[nodes].mean(axis=0)
    return PokeResult(res, label, target, position, k * (target - position), k, converged, steps,
                      solves, time.perf_counter() - t0, C)


# ------------------------------------------------------------------------ reach
@dataclass
class ReachResult:
    """What :func:`reach` found: ``activations`` and their equilibrium ``result``;
    per target (keyed as given) the ``targets``, the ``positions`` reached and their
    ``distances`` (m); ``max_distance`` (m); ``reachable`` (every target within
    ``tol``); ``iterations`` (Gauss-Newton steps), ``solves``, ``seconds``; ``stop``
    (why it stopped) and ``message``, e.g. "this routing can reach that pose: closest
    is 0.001 mm"."""

    activations: np.ndarray
    result: SolveResult
    targets: dict
    positions: dict
    distances: dict
    max_distance: float
    reachable: bool
    tol: float
    iterations: int
    solves: int
    seconds: float
    stop: str

    @property
    def message(self) -> str:
        can = "can" if self.reachable else "cannot"
        worst = max(self.distances, key=self.distances.get)
        each = ", ".join(f"{k}: {1e3 * d:.3f} mm" for k, d in self.distances.items())
        tail = "" if self.reachable or len(self.distances) == 1 else f"; farthest {worst}"
        return (f"this routing {can} reach that pose (within {1e3 * self.tol:g} mm): closest is "
                f"{1e3 * self.max_distance:.3f} mm ({each}{tail})")

    def __str__(self) -> str:
        return self.message

    def __repr__(self) -> str:
        return f"<ReachResult {self.message}; {self.iterations} steps, {self.seconds * 1e3:.0f} ms>"


def _tighten(sim, a, res, high, free=None):
    """Make slack tendons just taut: raise each to the activation at which its
    contracted length is 1 nm short of its length in this pose. Its pull there is
    k_t 1 nm = 0.1 mN, so the pose stays the equilibrium (to 1e-4 N, about a micrometre
    at the fingertips) and is not solved again, but the tendon's Jacobian column,
    zero while slack, now says what pulling it would do."""
    threshold = (1.0 - (res.tendon_lengths - 1e-9) / sim.rest_lengths) / sim.max_contraction
    slack = (res.tendon_tensions <= 0) & (threshold <= high) & (threshold > a)
    if free is not None:
        slack &= free
    if not slack.any():
        return a, res
    a = a.copy()
    a[slack] = threshold[slack]
    return a, replace(res, activations=a.copy(), tendon_tensions=sim.tendon_tensions(res.x, a))


#: the least damping of a Gauss-Newton step (relative to the strongest tendon's column):
#: enough that tendons which barely move the targets (another finger's) stay where they
#: are instead of co-contracting to make up the last micrometres (measured on 12 single
#: fingertip targets: peak tension 135 N at 1e-9, 49 N at 1e-4; reach times alike)
LAMBDA_FLOOR = 1e-4
#: a tendon whose Jacobian column is below this fraction of the strongest one hardly moves
#: the targets (another finger's tendon for a fingertip target: under 1 % on the
#: four-finger hand)
IDLE_COLUMN = 0.05


def _moving_tendons(sim, S, start, high):
    """The tendons that move the targets: Jacobian column (taut) at least IDLE_COLUMN of
    the strongest. The others stay where they are: for a fingertip target, another
    finger's flexor and extensor would otherwise co-contract (40-50 N against each
    other) to shift it by micrometres through the palm."""
    _, taut = _tighten(sim, start.activations, start, high)
    J = np.asarray(S @ sim.node_jacobian(taut))
    norms = np.sqrt((J * J).sum(axis=0))
    return norms >= IDLE_COLUMN * max(norms.max(), 1e-15)


def gauss_newton(sim, S, goal, a, res, *, low=0.0, high=1.0, done=None, max_iter=30, min_gain=1e-7,
                 free=None):
    """Bounded Gauss-Newton on the activations: minimise |S x(a) - goal|^2 for
    low <= a <= high, S a (k, 3 n_nodes) matrix on the flattened node positions, from
    activations ``a`` and their equilibrium ``res``. Each step solves the
    Levenberg-Marquardt problem min |J d + r|^2 + lam |D d|^2 with the bounds on d
    (scipy.optimize.lsq_linear), J = S dx/da (:meth:`Simulator.node_jacobian`), D the
    largest column norm of J (the activations share one unit); a step is kept if it
    lowers the cost (up to eight tries, lam x 10 each). ``done(r)`` ends it early; so
    do two steps in a row that shorten |r| by less than ``min_gain`` (m), and a step
    that not even the linear model can improve on. ``free`` (a mask over the tendons,
    default all) says which activations may change. Returns (a, res, r, steps, solves,
    stop reason). :func:`reach` and :meth:`foamlab.design.workspace.Workspace.closest_approach`
    are built on it."""
    solves = 0
    free = np.ones(len(a), bool) if free is None else np.asarray(free, bool)
    a, res = _tighten(sim, np.clip(a, low, high), res, high, free)
    r = S @ res.x.ravel() - goal
    cost, lam, steps, stop, flat = float(r @ r), 1e-4, 0, "max_iter", 0
    while steps < max_iter:
        if done is not None and done(r):
            stop = "reached"
            break
        J = np.asarray(S @ sim.node_jacobian(res))[:, free]
        # damping on every activation alike (they share one unit), scaled to J: a tendon
        # that barely moves the targets (another finger's) then stays where it is
        D = np.full(J.shape[1], max(float(np.sqrt((J * J).sum(axis=0)).max()), 1e-12))
        lb, ub = low - a[free], high - a[free]
        steps += 1
        improved = False
        for _try in range(8):
            # the bounds on each step, not a clip after it: a tendon at 0 or 1 stays there
            A = np.vstack([J, np.sqrt(lam) * np.diag(D)])
            d = np.zeros(a.size)
            d[free] = lsq_linear(A, np.concatenate([-r, np.zeros(J.shape[1])]), bounds=(lb, ub),
                                 method="bvls").x
            a_new = np.clip(a + d, low, high)
            predicted = r + J @ (a_new - a)[free]
            if np.abs(a_new - a).max() < 1e-12 or cost - float(predicted @ predicted) <= 1e-9 * cost:
                break           # not even the linear model improves: a minimum (or the bounds)
            trial = sim.solve(a_new, x0=res)
            solves += 1
            r_new = S @ trial.x.ravel() - goal
            if trial.converged and float(r_new @ r_new) < cost:
                gain = np.sqrt(cost) - np.sqrt(float(r_new @ r_new))
                a, res = _tighten(sim, a_new, trial, high, free)
                r = S @ res.x.ravel() - goal
                cost = float(r @ r)
                lam = max(lam / 5, LAMBDA_FLOOR)
                improved = True
                flat = flat + 1 if gain < min_gain else 0
                break
            lam *= 10
        if not improved:
            stop = "stalled: no step lowers the distance (a local minimum, or tendons at their limits)"
            break
        if flat >= 2:
            stop = "stalled: the distance no longer falls"
            break
    else:
        if done is not None and done(r):
            stop = "reached"
    return a, res, r, steps, solves, stop


def target_points(hand, targets):
    if not isinstance(targets, dict) or not targets:
        raise ValueError("targets must be a non-empty dict {node index or fingertip name: (x, y, z) in m}, "
                         f"got {targets!r:.80}")
    keys, node_lists, goals = [], [], []
    for key, value in targets.items():
        nodes, label = _where(hand, key)
        keys.append(label)
        node_lists.append(nodes)
        goals.append(_point3(value, f"the target of {key!r}"))
    if len(set(keys)) != len(keys):
        raise ValueError(f"a point is named twice in targets: {keys}")
    return keys, node_lists, np.array(goals)


def _weights(weights, keys):
    if weights is None:
        return np.ones(len(keys))
    if isinstance(weights, dict):
        unknown = [k for k in weights if k not in keys]
        if unknown:
            raise ValueError(f"weights name {unknown}, which are not targets ({keys})")
        w = np.array([weights.get(k, 1.0) for k in keys], dtype=float)
    else:
        w = np.asarray(weights, dtype=float).ravel()
        if w.size != len(keys):
            raise ValueError(f"give one weight per target ({len(keys)}: {keys}) or a dict, got {w.size}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"weights must be positive finite numbers, got {w.tolist()}")
    return w


def reach(sim, targets, weights=None, x0=None, tol: float = 1e-4, max_iter: int = 30, *,
          low: float = 0.0, high: float = 1.0) -> ReachResult:
    """Activations in [low, high] that bring nodes or fingertips as close as they can
    get to 3D targets.

    Parameters
    ----------
    sim : foamlab.Simulator
    targets : {node index or fingertip name: (x, y, z) in m}; a fingertip is the mean of
        its nodes.
    weights : optional, one positive weight per target (a sequence in the order of
        ``targets``, or {key: weight}, the rest 1): the cost is sum_i w_i |p_i - t_i|^2.
    x0 : where to start: None (all activations 0), a SolveResult (e.g. the pose shown:
        its activations and equilibrium), or activations (array or {tendon: value}).
    tol : the pose counts as reached when every target is within ``tol`` m (0.1 mm);
        the search stops there.
    max_iter : the most Gauss-Newton steps.
    low, high : the activation range.

    Bounded Gauss-Newton (:func:`gauss_newton`) with the implicit-function Jacobian;
    slack tendons are first made just taut so that their columns are not zero.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> rest = sim.solve(np.zeros(10)).fingertip("finger2")
    >>> far = reach(sim, {"finger2": rest + [0.0, 0.0, 0.05]}, max_iter=2)   # 5 cm up: too far
    >>> far.reachable, far.message.startswith("this routing cannot reach that pose")
    (False, True)
    """
    t0 = time.perf_counter()
    _check_sim(sim)
    keys, node_lists, goals = target_points(sim.hand, targets)
    w = _weights(weights, keys)
    tol = positive(tol, "tol", "m")
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"the activation range must satisfy 0 <= low < high <= 1, got low={low}, high={high}")
    start_solves = 1
    if isinstance(x0, SolveResult):
        inside = np.all((x0.activations >= low) & (x0.activations <= high))
        start, start_solves = (x0, 0) if x0.converged and inside else \
            (sim.solve(np.clip(x0.activations, low, high)), 1)
    elif x0 is None:
        start = sim.solve(np.full(sim.hand.n_tendons, float(low)))
    else:
        start = sim.solve(x0)
        if np.any((start.activations < low) | (start.activations > high)):
            start = sim.solve(np.clip(start.activations, low, high), x0=start)
            start_solves = 2
    scale = np.sqrt(w)
    S = selector(sim.n_nodes, node_lists, scale)
    goal = (goals * scale[:, None]).ravel()

    def distances(r):
        return np.linalg.norm(r.reshape(-1, 3), axis=1) / scale

    reached = lambda r: distances(r).max() <= tol
    free = _moving_tendons(sim, S, start, high)
    a, res, r, steps, solves, stop = gauss_newton(
        sim, S, goal, start.activations, start, low=low, high=high, free=free,
        done=reached, max_iter=int(max_iter), min_gain=0.01 * tol)
    if not reached(r) and not free.all() and steps < max_iter:
        # the tendons that move the targets cannot: let every tendon help (through the palm)
        a, res, r, more, more_solves, stop = gauss_newton(
            sim, S, goal, a, res, low=low, high=high, done=reached, max_iter=int(max_iter) - steps,
            min_gain=0.01 * tol)
        steps, solves = steps + more, solves + more_solves
    d = distances(r)
    positions = (S @ res.x.ravel()).reshape(-1, 3) / scale[:, None]
    return ReachResult(a, res, dict(zip(keys, goals)), dict(zip(keys, positions)),
                       dict(zip(keys, d.tolist())), float(d.max()), bool(d.max() <= tol), tol,
                       steps, solves + start_solves, time.perf_counter() - t0, stop)
