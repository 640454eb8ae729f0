"""Warm starts: guesses for a new equilibrium from the equilibria already solved.

A solve from rest to a large activation needs load continuation and tens of Newton
steps (about 60 on the anthropomorphic hand); one started near the answer needs a few.
Everything that solves many poses keeps the equilibria it has solved and starts the
next one from a guess built from them:

- :func:`tendon_groups` finds which tendons move the same part of the hand (a finger),
  and how much each node belongs to each part;
- :class:`Reservoir` keeps the latest equilibria and builds a *patchwork* guess: each
  part from a local linear fit (:func:`local_linear_weights`) through the equilibria
  nearest in that part's own activations;
- :func:`solve_warm` tries the guesses, then the previous equilibrium, then rest;
- :func:`solve_chain` solves many poses in a nearest-neighbour order (:func:`chain_order`),
  each warm-started from the reservoir and the pose before it.

Newton then solves to the full tolerance, so a guess changes the time, not the answer.
Used by :mod:`foamlab.ik.datasets` (each worker), :class:`foamlab.ik.rl.FoamHandGoalEnv` (each
step) and :class:`foamlab.ik.learners.SimulationRefined` (each query).
"""
from __future__ import annotations

import numpy as np

__all__ = ["tendon_groups", "Reservoir", "local_linear_weights", "solve_warm", "chain_order",
           "solve_chain"]


def tendon_groups(sim, level=0.5, coupled=0.6):
    """Which tendons move the same part of the hand, and how much each node belongs
    to each group.

    From the Jacobians at the pose with every activation at ``level``: each tendon
    belongs to the fingertip it moves most (|d tip / d a_t|); a tendon that moves a
    second fingertip by more than ``coupled`` times as much joins the two fingertips'
    groups into one. A tendon slack at that pose (its Jacobian is zero) goes to the
    fingertip its name starts with, else into a group of its own. (Before, tendons were
    grouped by the overlap of their whole motion fields; on the anthropomorphic hand
    the palm's shared motion, and one slack tendon, put all 17 into one group, so that
    no warm start was near enough and 66 of 80 poses were solved from rest.)
    weights[node, G] = |dx_node / da_G|^2 over the sum for all groups (rows sum to 1).
    If the solve fails, or every tendon is slack there, all tendons form one group.

    Returns (groups, weights): a list of tendon index arrays and (n_nodes, n_groups).

    Example
    -------
    >>> import foamlab
    >>> groups, weights = tendon_groups(foamlab.Simulator(foamlab.hands.four_finger()))
    >>> [g.tolist() for g in groups]
    [[0, 1, 8, 9], [2, 3], [4, 5], [6, 7]]
    """
    hand = sim.hand
    n_t, n_f = hand.n_tendons, hand.n_fingers
    one = [np.arange(n_t)], np.ones((sim.n_nodes, 1))
    if n_t == 0 or n_f == 0:
        return one
    res = sim.solve(np.full(n_t, float(level)))
    if not res.converged:
        return one
    r = np.linalg.norm(sim.node_jacobian(res).reshape(sim.n_nodes, 3, n_t), axis=1)
    tip = np.linalg.norm(sim.fingertip_jacobian(res).reshape(n_f, 3, n_t), axis=1)     # (fingers, tendons)
    if not tip.any():
        return one                             # every tendon slack: nothing to tell them apart
    parent = list(range(n_f + n_t))            # union-find over fingertips, then lone tendons

    def find(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    owner = np.empty(n_t, int)
    for t in range(n_t):
        if tip[:, t].max() <= 0:
            named = [f for f, name in enumerate(hand.fingertip_names) if hand.tendon_names[t].startswith(name)]
            owner[t] = named[0] if named else n_f + t
            continue
        order = np.argsort(-tip[:, t])
        owner[t] = order[0]
        for f in order[1:]:
            if tip[f, t] > coupled * tip[order[0], t]:
                parent[find(f)] = find(order[0])
    label = np.array([find(o) for o in owner])
    groups = [np.nonzero(label == g)[0] for g in dict.fromkeys(label)]
    weights = np.stack([(r[:, g] ** 2).sum(axis=1) for g in groups], axis=1)
    weights[:, [k for k, g in enumerate(groups) if not r[:, g].any()]] = 1e-30
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
    return groups, weights


class Reservoir:
    """The latest equilibria this worker has solved (node positions in float32, at
    most ``size``, the oldest dropped first), and the warm-start guess built from
    them.

    The guess is a patchwork: each group of tendons that moves one part of the hand
    (:func:`tendon_groups`: a finger, on the four-finger hand) takes that part's
    shape from the equilibria whose activations *of that group* are nearest (a
    local linear fit through them), blended by the nodes' weights. The fingers
    interact only weakly through the palm, and neighbours in a group's 2 to 4
    dimensions are far closer than in all 10: on 3,000 poses, 0.001-0.03 away
    instead of 0.14. On the four-finger hand a warm-started solve took 31 ms from
    the nearest equilibrium (4.6 factorisations), 23 ms from the patchwork of
    nearest ones and 15 ms from the patchwork of local fits (1.6). Chunks are k-d
    cells handed out depth first, so the recent equilibria are also the nearby
    ones.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> kept = Reservoir(100, *tendon_groups(sim))
    >>> kept.guess(np.full(10, 0.3)) is None          # nothing solved yet
    True
    >>> kept.add(sim.solve(np.full(10, 0.3)))
    >>> kept.guess(np.full(10, 0.31)).shape
    (1001, 3)
    """

    #: node positions kept are capped at this many bytes per worker
    MAX_BYTES = 256 * 2 ** 20

    def __init__(self, size, groups, weights):
        self.groups, self.weights = groups, weights
        n_nodes = weights.shape[0]
        self.size = int(max(0, min(size, self.MAX_BYTES // (12 * n_nodes))))
        self.count, self._next = 0, 0
        self.keys = np.zeros((self.size, sum(len(g) for g in groups)))
        self.X = np.zeros((self.size, n_nodes, 3), np.float32)
        self._indicator = np.zeros((self.keys.shape[1], len(groups)))
        for j, g in enumerate(groups):
            self._indicator[g, j] = 1.0

    def add(self, res):
        if not res.converged or not self.size:
            return
        slot = self._next
        self.keys[slot], self.X[slot] = res.activations, res.x
        self._next = (slot + 1) % self.size
        self.count = min(self.count + 1, self.size)

    def guesses(self, a, radius=np.inf):
        """Candidate start positions for activations ``a``, best first: the patchwork
        of local linear fits, the patchwork of nearest poses (a linear fit can
        extrapolate into an inverted element where the foam is crushed, at large
        contractions), and the nearest pose in all activations (a real equilibrium,
        so never inverted). Yields nothing when nothing is kept yet, or when some
        group's nearest pose is farther than ``radius`` in its activations."""
        if not self.count:
            return
        keys, X = self.keys[:self.count], self.X[:self.count]
        d2 = ((keys - a) ** 2) @ self._indicator                   # (count, n_groups)
        if np.sqrt(d2.min(axis=0).max()) > radius:
            return
        fitted = np.zeros(X.shape[1:])
        for j, g in enumerate(self.groups):
            idx, hat = local_linear_weights(keys[:, g] - a[g], d2[:, j])
            part = np.tensordot(hat, X[idx], axes=1) if idx.size > 1 else X[idx[0]]
            fitted += self.weights[:, j:j + 1] * part
        yield fitted
        nearest = np.zeros(X.shape[1:])
        for j in range(len(self.groups)):
            nearest += self.weights[:, j:j + 1] * X[int(np.argmin(d2[:, j]))]
        yield nearest
        yield X[int(np.argmin(d2.sum(axis=1)))].astype(float)

    def guess(self, a, radius=np.inf):
        """The first of :meth:`guesses`, or None."""
        return next(self.guesses(a, radius), None)


def local_linear_weights(offsets, d2, ridge=1e-6):
    """Indices of the nearest kept poses and the weights that give a local linear
    fit's value at offset 0: x(a) ~ c + B (a_k - a) fitted to them by Gaussian-
    weighted least squares, c = sum_k hat_k x_k. Linear rather than nearest: on the
    four-finger hand it cut a warm-started solve from 23 ms to 15 ms (3,000 poses
    kept). Too few poses, or an exact match, give the nearest alone."""
    dim = offsets.shape[1]
    k = max(6, 2 * dim + 2)
    if len(d2) <= k:
        return np.array([int(np.argmin(d2))]), np.ones(1)
    idx = np.argpartition(d2, k)[:k]
    dist = np.sqrt(d2[idx])
    if dist.max() <= 0.0 or dist.min() <= 1e-12:
        return idx[[int(np.argmin(dist))]], np.ones(1)
    w = np.exp(-2.0 * (dist / dist.max()) ** 2)
    D = np.hstack([np.ones((k, 1)), offsets[idx]])
    G = D.T @ (D * w[:, None]) + ridge * np.eye(dim + 1)
    hat = np.linalg.solve(G, D.T * w)[0]          # first row of G^-1 D^T W
    return idx, hat


def solve_warm(sim, a, reservoir, prev=None, warm_radius=np.inf):
    """The first valid guess (no inverted element), then the previous equilibrium,
    then rest; returns (result, iterations spent on failed tries). At large
    contractions the fitted patchwork often inverts an element and the nearest
    patchwork then usually works, which is why they come in this order
    (foamlab/sim/README.md, Measurements).

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> kept = Reservoir(100, *tendon_groups(sim))
    >>> kept.add(sim.solve(np.full(10, 0.3)))
    >>> res, spent = solve_warm(sim, np.full(10, 0.32), kept)
    >>> bool(res.converged), spent          # the first guess converged
    (True, 0)
    """
    spent = 0
    for guess in reservoir.guesses(a, warm_radius):
        try:
            res = sim.solve(a, x0=guess, continuation=False)
        except ValueError:          # the guess inverts an element (solve checks x0)
            continue
        if res.converged:
            return res, spent
        spent += res.iterations
        break
    if prev is not None and prev.converged and np.linalg.norm(a - prev.activations) <= warm_radius:
        res = sim.solve(a, x0=prev)
        if res.converged:
            return res, spent
        spent += res.iterations
    res = sim.solve(a)
    return res, spent


def chain_order(activations) -> np.ndarray:
    """Greedy nearest-neighbour order through the samples (rows), from the first, so
    that each solve can warm-start from a nearby equilibrium.

    Example
    -------
    >>> chain_order(np.array([[0.0], [0.9], [0.1], [0.5]])).tolist()
    [0, 2, 3, 1]
    """
    activations = np.asarray(activations, float)
    n = len(activations)
    order, left = [0], np.ones(n, bool)
    left[0] = False
    for _ in range(n - 1):
        d = np.linalg.norm(activations - activations[order[-1]], axis=1)
        d[~left] = np.inf
        nxt = int(np.argmin(d))
        order.append(nxt)
        left[nxt] = False
    return np.array(order)


def solve_chain(sim, activations, reservoir, warm_radius=np.inf):
    """Solve every row of ``activations`` in :func:`chain_order`, each by
    :func:`solve_warm` from ``reservoir`` and the pose solved just before it; each
    converged equilibrium goes into the reservoir. Yields (row index, result,
    iterations spent on failed tries) in solving order.

    Example
    -------
    >>> import foamlab
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> kept = Reservoir(100, *tendon_groups(sim))
    >>> [(i, bool(res.converged)) for i, res, _ in solve_chain(sim, np.array([[0.3] * 10, [0.1] * 10]), kept)]
    [(0, True), (1, True)]
    >>> kept.count
    2
    """
    prev = None
    for i in chain_order(activations):
        res, spent = solve_warm(sim, activations[i], reservoir, prev, warm_radius)
        reservoir.add(res)
        prev = res
        yield int(i), res, spent
