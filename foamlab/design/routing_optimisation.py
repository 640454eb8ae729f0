"""Routing optimisation: move a tendon's via points so that the hand can reach chosen poses
(beyond the paper; in the spirit of Megaro et al., "Designing cable-driven actuation
networks", who refine routing points by optimisation).

A designer gives fingertip target poses (say a pinch and a lateral wiggle) and one tendon.
:func:`optimise_tendon` moves that tendon's via points over the hand's surface so that, for
every pose, some activations bring the fingertips as close as possible to the targets:

    minimise  C(q) = sum_poses sum_targets |p_i(a*_pose(q)) - t_i|^2
    with      a*_pose(q) = argmin_a (the same sum for one pose)      (foamlab.design.posing.reach)

q holds, for each free via point, a move (u, v) in its tangent plane (the plane of its
triangle at the start), in millimetres; the moved point is projected back onto the surface
(:meth:`foamlab.model.routing.Routing.via_point`). The inner problem is the bounded Gauss-Newton
of :func:`foamlab.design.posing.reach`, warm-started from the best pose found so far and capped at
a few iterations so that one evaluation stays cheap (about a second on the four-finger
hand). The outer problem is derivative-free (scipy's Powell or Nelder-Mead with bounds):
C(q) is piecewise smooth at best (a via point that crosses a triangle edge changes the
embedding's weights, tendons go slack), and a derivative-free search only needs C.

A routing that breaks a rule (via points closer than ``spacing``, a straight segment that
leaves the body, a via point on the pinned base: whatever :meth:`foamlab.Hand.with_routing`
refuses) or whose equilibrium the simulator cannot find is not a crash: it costs a penalty
larger than any reachable cost, so the search turns away from it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from foamlab._util import positive
from foamlab.design.posing import reach, target_points
from foamlab.model.hand import Hand
from foamlab.model.routing import Routing
from foamlab.sim.simulator import Simulator, SolverError

__all__ = ["optimise_tendon", "OptimisationResult", "DEFAULT_BOUND", "DEFAULT_OPT_SPACING"]

#: how far (m) each via point may move in each tangent direction from where it starts
DEFAULT_BOUND = 8e-3
#: any two via points of the optimised tendon stay at least this far apart (m)
DEFAULT_OPT_SPACING = 2e-3
#: the cost (mm^2) of a routing that breaks a rule; reachable costs are far below it
_PENALTY_MM2 = 1e4


class _Budget(Exception):
    """Raised inside the objective when ``max_evals`` is spent (scipy's maxfev is a hint)."""


@dataclass
class OptimisationResult:
    """What :func:`optimise_tendon` found.

    ``hand`` (the optimised :class:`foamlab.Hand`) and its ``routing``; ``tendon`` and the
    ``via`` indices that moved; ``start_positions`` and ``positions`` of those via points
    (m, rest frame); per target pose the reach error (the residual distance
    sqrt(sum_i |p_i - t_i|^2) after :func:`foamlab.design.posing.reach`) ``before_mm`` (the start
    routing) and ``after_mm``; ``activations`` (per pose, the optimised routing's);
    ``evaluations`` (routings tried, the start included), ``rejected`` (of those, how many
    broke a rule or failed to solve), ``seconds``, ``method`` and ``stop`` (why it ended).
    """

    hand: object
    routing: object
    tendon: str
    via: list
    start_positions: np.ndarray
    positions: np.ndarray
    before_mm: list
    after_mm: list
    activations: list
    evaluations: int
    rejected: int
    seconds: float
    method: str
    stop: str
    history_mm2: list = field(default_factory=list, repr=False)

    @property
    def moved_mm(self) -> dict:
        """{via index: how far it moved (mm)}."""
        d = np.linalg.norm(self.positions - self.start_positions, axis=1) * 1e3
        return dict(zip(self.via, d.round(3).tolist()))

    @property
    def message(self) -> str:
        poses = ", ".join(f"{b:.2f} -> {a:.2f}" for b, a in zip(self.before_mm, self.after_mm))
        moved = ", ".join(f"{i}: {d:.1f}" for i, d in self.moved_mm.items())
        return (f"{self.tendon}: reach error per pose (mm) {poses}; via points moved (mm) {moved}; "
                f"{self.evaluations} evaluations ({self.rejected} rejected) in {self.seconds:.1f} s")

    def __repr__(self) -> str:
        return f"<OptimisationResult {self.message}>"


# --------------------------------------------------------------------- checks
def _check_targets(hand, targets) -> list:
    if isinstance(targets, dict):
        targets = [targets]
    if not isinstance(targets, (list, tuple)) or not targets:
        raise ValueError("targets must be a non-empty list of poses, each {fingertip name or node index: "
                         f"(x, y, z) in m}}, got {targets!r:.80}")
    for k, pose in enumerate(targets):
        if not isinstance(pose, dict) or not pose:
            raise ValueError(f"target pose {k} must be a non-empty dict {{fingertip name or node index: "
                             f"(x, y, z) in m}}, got {pose!r:.80}")
        target_points(hand, pose)                   # names and points checked here, not penalised later
    return list(targets)


def _check_via(route, tendon, via) -> list:
    n = len(route.via)
    if via is None:
        return list(range(n - 1))              # all but the exit: it sits where the servo pulls
    try:
        idx = [int(i) for i in via]
    except (TypeError, ValueError):
        raise ValueError(f"via must be a list of via point indices of {tendon!r} (0..{n - 1}), got {via!r}") from None
    if not idx or any(i != j for i, j in zip(idx, via)):
        raise ValueError(f"via must be a non-empty list of integer indices (0..{n - 1}), got {via!r}")
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise ValueError(f"tendon {tendon!r} has via points 0..{n - 1}; {bad} are out of range")
    if len(set(idx)) != len(idx):
        raise ValueError(f"via names an index twice: {idx}")
    return idx


def _tangent_frames(routing, route, via) -> np.ndarray:
    """(k, 2, 3) two unit vectors spanning each via point's triangle plane."""
    frames = []
    for i in via:
        tri = routing.nodes[routing.faces[route.via[i].face]]
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        n /= np.linalg.norm(n)
        t1 = tri[1] - tri[0]
        t1 = t1 - (t1 @ n) * n
        t1 /= np.linalg.norm(t1)
        frames.append([t1, np.cross(n, t1)])
    return np.asarray(frames)


def _min_gap(points) -> float:
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    return float(d[np.triu_indices(len(points), 1)].min()) if len(points) > 1 else np.inf


# ------------------------------------------------------------------- the search
def optimise_tendon(hand, tendon: str, targets, *, via=None, max_evals: int = 60,
                    spacing: float = DEFAULT_OPT_SPACING, bound: float = DEFAULT_BOUND,
                    method: str = "Powell", reach_iter: int = 8, reach_tol: float = 1e-5,
                    material=None, seed: int = 0, progress: bool = False) -> OptimisationResult:
    """Move one tendon's via points over the surface so that activations exist that reach
    the target poses.

    Parameters
    ----------
    hand : foamlab.Hand, the designer's hand (its routing, or its node paths as via points).
    tendon : the name of the tendon whose via points move.
    targets : a list of poses, each {fingertip name or node index: (x, y, z) in m} (one
        dict is one pose); each pose gets its own activations.
    via : the indices of the via points that move (default: all but the exit).
    max_evals : the most routings tried (the start included); each costs one
        :meth:`foamlab.Hand.with_routing`, one :class:`foamlab.Simulator` and one capped
        :func:`foamlab.design.posing.reach` per pose (about 1 s on the four-finger hand).
    spacing : any two via points of the tendon stay at least this far apart (m).
    bound : each via point moves at most this far (m) along each of its two tangent
        directions (default 8 mm).
    method : "Powell" or "Nelder-Mead" (scipy.optimize.minimize, with bounds).
    reach_iter, reach_tol : the inner :func:`foamlab.design.posing.reach` 's Gauss-Newton steps
        per evaluation and its tolerance (m).
    material : the simulator's material (default Table I).
    seed : draws the signs of Nelder-Mead's first simplex steps (Powell is
        deterministic); the same seed gives the same search.
    progress : show a tqdm bar over the evaluations.

    Returns
    -------
    OptimisationResult : the optimised hand and routing, reach errors before/after per pose
    (mm), the moves, evaluations and seconds. The best routing tried is returned, so the
    error after is never above the error before.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> hand = foamlab.hands.four_finger()
    >>> sim = foamlab.Simulator(hand)
    >>> goal = sim.solve({"finger2_flexor": 0.4}).fingertip("finger2")
    >>> r = foamlab.model.routing.Routing.from_hand(hand)
    >>> r.move_via("finger2_flexor", 0, r.positions("finger2_flexor")[0] + [0, 0.004, 0])
    >>> out = optimise_tendon(hand.with_routing(r), "finger2_flexor", [{"finger2": goal}],
    ...                       via=[0], max_evals=3)
    >>> out.evaluations <= 3, out.after_mm[0] <= out.before_mm[0]
    (True, True)
    """
    t0 = time.perf_counter()


    if not isinstance(hand, Hand):
        raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
    base = Routing.from_hand(hand)
    if tendon not in base.names:
        raise ValueError(f"no tendon {tendon!r}; this hand's tendons are {', '.join(base.names)}")
    poses = _check_targets(hand, targets)
    route = base.route(tendon)
    via = _check_via(route, tendon, via)
    if isinstance(max_evals, (bool, np.bool_)) or int(max_evals) != max_evals or max_evals < 1:
        raise ValueError(f"max_evals must be a positive integer, got {max_evals!r}")
    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing >= 0):
        raise ValueError(f"spacing must be a distance >= 0 in metres (2 mm is 0.002), got {spacing!r}")
    bound_mm = positive(bound, "bound", "m") * 1e3
    if bound_mm > 50:
        raise ValueError(f"bound is in metres: {bound!r} m lets a via point wander off the hand (8 mm is 0.008)")
    if method not in ("Powell", "Nelder-Mead"):
        raise ValueError(f"method must be 'Powell' or 'Nelder-Mead', got {method!r}")
    if int(reach_iter) != reach_iter or reach_iter < 1:
        raise ValueError(f"reach_iter must be a positive integer, got {reach_iter!r}")
    start_points = base.positions(tendon)
    if _min_gap(start_points) < spacing:
        raise ValueError(f"the start routing of {tendon!r} already has via points {_min_gap(start_points) * 1e3:.2f} "
                         f"mm apart, closer than spacing={spacing * 1e3:g} mm: give a smaller spacing or "
                         f"spread its via points")
    frames = _tangent_frames(base, route, via)
    depths = [route.via[i].depth for i in via]

    warm = [None] * len(poses)                 # the best pose found so far, per target pose
    state = {"evals": 0, "rejected": 0, "best": None, "history": []}
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=int(max_evals), desc=f"optimising {tendon}")

    def routing_at(q):
        """The routing with the free via points moved by q (mm), or a reason it is refused."""
        moved = start_points[via] + np.einsum("kd,kdx->kx", q.reshape(-1, 2) * 1e-3, frames)
        r = base.copy()
        points = start_points.copy()
        try:
            for i, p, depth in zip(via, moved, depths):
                r.move_via(tendon, i, r.via_point(p, depth))
        except ValueError as err:
            return None, str(err), 0.0
        points[via] = r.positions(tendon)[via]
        gap = _min_gap(points)
        if gap < spacing:
            return None, f"via points {gap * 1e3:.2f} mm apart", spacing - gap
        return r, "", 0.0

    def evaluate(q):
        """Reach error (mm^2 summed over poses), the hand, the reach results."""
        r, why, short = routing_at(q)
        if r is None:
            return _PENALTY_MM2 * (1 + 1e3 * short), None, None, why
        try:
            candidate = hand.with_routing(r)
            sim = Simulator(candidate, material)
            results = []
            for k, pose in enumerate(poses):
                start = None
                if warm[k] is not None:
                    start = sim.solve(warm[k].activations, x0=warm[k].result)
                    if not start.converged:
                        start = None
                x0 = start if start is not None else warm[k].activations if warm[k] is not None else None
                results.append(reach(sim, pose, x0=x0, tol=reach_tol, max_iter=int(reach_iter)))
        except (ValueError, SolverError) as err:
            return _PENALTY_MM2, None, None, str(err)
        if not all(res.result.converged for res in results):
            return _PENALTY_MM2, None, None, "the equilibrium was not found"
        cost = sum(sum(d ** 2 for d in res.distances.values()) for res in results) * 1e6
        return cost, candidate, results, ""

    seen = {}                                  # scipy asks again for points it has (the start)

    def objective(q):
        q = np.asarray(q, float)
        key = q.round(6).tobytes()
        if key in seen:
            return seen[key]
        if state["evals"] >= max_evals:
            raise _Budget
        cost, candidate, results, why = evaluate(q)
        state["evals"] += 1
        state["rejected"] += candidate is None
        state["history"].append(cost)
        state["why"] = why
        best = state["best"]
        if candidate is not None and (best is None or cost < best[0]):
            state["best"] = (cost, q.copy(), candidate, results)
            warm[:] = results
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"best {np.sqrt(state['best'][0]) if state['best'] else np.nan:.3f} mm")
        seen[key] = cost
        return cost

    q0 = np.zeros(2 * len(via))
    try:
        objective(q0)
        if state["best"] is None:
            raise ValueError(f"the start routing cannot be optimised: {state['why']}; fix it first")
        before = state["best"][3]
        bounds = [(-bound_mm, bound_mm)] * q0.size
        options = {"maxfev": int(max_evals), "xtol": 0.05, "ftol": 1e-4}
        if method == "Nelder-Mead":
            # a first simplex of 2 mm steps, their signs drawn from the seed
            signs = np.random.default_rng(seed).choice([-1.0, 1.0], q0.size)
            options = {"maxfev": int(max_evals), "xatol": 0.05, "fatol": 1e-6,
                       "initial_simplex": np.vstack([q0, q0 + 2.0 * np.diag(signs)])}
        else:
            options["direc"] = 2.0 * np.eye(q0.size)          # first line searches take mm steps
        try:
            out = minimize(objective, q0, method=method, bounds=bounds, options=options)
            stop = str(out.message)
        except _Budget:
            stop = f"max_evals ({max_evals}) reached"
    except _Budget:
        before, stop = state["best"][3], f"max_evals ({max_evals}) reached"
    finally:
        if bar is not None:
            bar.close()
    cost, q, best_hand, after = state["best"]
    error = lambda results: [float(np.sqrt(sum(d ** 2 for d in res.distances.values()))) * 1e3 for res in results]
    return OptimisationResult(best_hand, best_hand.routing, tendon, via, start_points[via],
                              best_hand.routing.positions(tendon)[via], error(before), error(after),
                              [res.activations for res in after], state["evals"], state["rejected"],
                              time.perf_counter() - t0, method, stop, state["history"])
