"""Inverse kinematics learners: fingertip positions -> tendon activations (paper Sec. V-C).

All follow scikit-learn's estimator API: parameters in the constructor,
``fit(fingertips, activations)`` and ``predict(target_fingertips) -> activations``
(clipped to the allowed range), and ``predict`` before ``fit`` raises scikit-learn's
:class:`~sklearn.exceptions.NotFittedError`. Fingertips are flattened, (n_samples, 3 n_fingers),
in metres.

- :class:`NearestNeighbor`, :class:`Ridge`, :class:`MLP`: the paper's learned methods;
- :class:`LocalLinear`: an affine fit on the k nearest training poses (beyond the paper);
- :class:`SimulationRefined`: any learner's guess refined by bounded Levenberg-Marquardt
  on the simulator itself, using :meth:`foamlab.Simulator.fingertip_jacobian`, each
  query warm-started from the poses solved for the earlier ones.

- :class:`DDPGHER`: the paper's reinforcement learner, stable-baselines3's DDPG with a
  hindsight experience replay buffer on :class:`foamlab.ik.rl.FoamHandGoalEnv`.
"""
from __future__ import annotations

import hashlib

import numpy as np
from scipy.spatial import cKDTree
from scipy.optimize import lsq_linear
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import NotFittedError

from foamlab._util import whole
from foamlab.ik.rl import (FoamHandGoalEnv, layer_sizes, load_training, policy_on, read_policy, save_policy,
                           save_training)
from foamlab.sim.processes import spawned_map, worker_count
from foamlab.sim.simulator import Simulator
from foamlab.sim.warmstart import Reservoir, solve_chain, solve_warm, tendon_groups

__all__ = ["fit_mlps", "NearestNeighbor", "Ridge", "MLP", "LocalLinear", "SimulationRefined", "DDPGHER"]


def _check_xy(X, Y=None):
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] % 3:
        raise ValueError(f"fingertips must be (n_samples, 3 n_fingers) in metres, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("fingertips contain NaN or infinity")
    if Y is None:
        return X
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
        raise ValueError(f"activations must be (n_samples, n_tendons) with {X.shape[0]} rows, "
                         f"got shape {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise ValueError("activations contain NaN or infinity")
    return X, Y


class _Learner(RegressorMixin, BaseEstimator):
    low: float
    high: float

    def _clip(self, Y):
        return np.clip(Y, self.low, self.high)

    def _check_fitted(self, X):
        if not hasattr(self, "n_features_in_"):   # scikit-learn's error (a ValueError and an AttributeError)
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit(fingertips, activations)")
        X = _check_xy(X)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"expected {self.n_features_in_} fingertip coordinates per row, got {X.shape[1]}")
        return X


class NearestNeighbor(_Learner):
    """The activations of the training pose whose fingertips are nearest (Euclidean).

    Example
    -------
    >>> nn = NearestNeighbor().fit([[0, 0, 0.], [1, 0, 0]], [[0.1], [0.9]])
    >>> nn.predict([[0.8, 0, 0]]).tolist()
    [[0.9]]
    """

    def __init__(self, low=0.0, high=1.0):
        self.low, self.high = low, high

    def fit(self, fingertips, activations):
        X, Y = _check_xy(fingertips, activations)
        self.tree_, self.Y_ = cKDTree(X), Y.copy()
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, target_fingertips):
        X = self._check_fitted(target_fingertips)
        _, idx = self.tree_.query(X)
        return self._clip(self.Y_[idx])


class Ridge(_Learner):
    """Linear ridge regression (L2), alpha chosen by cross-validation (RidgeCV).

    Example
    -------
    >>> X = np.random.default_rng(0).normal(size=(50, 3)); Y = X @ [[0.05], [0.1], [0.0]] + 0.5
    >>> bool(np.allclose(Ridge().fit(X, Y).predict(X), Y, atol=1e-3))
    True
    """

    def __init__(self, alphas=tuple(np.logspace(-8, 3, 23)), low=0.0, high=1.0):
        self.alphas, self.low, self.high = alphas, low, high

    def fit(self, fingertips, activations):
        from sklearn.linear_model import RidgeCV
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        alphas = np.atleast_1d(np.asarray(self.alphas, dtype=float))
        if not (alphas.size and np.all(np.isfinite(alphas)) and np.all(alphas > 0)):
            raise ValueError(f"alphas must be regularisation strengths > 0 (one or several to choose from "
                             f"by cross-validation), got {self.alphas!r}")
        X, Y = _check_xy(fingertips, activations)
        self.model_ = make_pipeline(StandardScaler(), RidgeCV(alphas=self.alphas)).fit(X, Y)
        self.alpha_ = float(self.model_[-1].alpha_)
        self.n_features_in_, self.n_outputs_ = X.shape[1], Y.shape[1]
        return self

    def predict(self, target_fingertips):
        # scikit-learn drops the axis of a single output (a one-tendon hand keeps it);
        # models stored before n_outputs_ existed read it from their coefficients
        X = self._check_fitted(target_fingertips)
        pred = self.model_.predict(X)
        n_out = getattr(self, "n_outputs_", None) or np.atleast_2d(self.model_[-1].coef_).shape[0]
        return self._clip(np.asarray(pred).reshape(-1, n_out))


class MLP(_Learner):
    """The paper's supervised network: four hidden layers of 30 ReLU units, a tanh
    output scaled to [low, high], Adam (lr 1e-3, betas 0.9/0.999, eps 1e-8), mean
    squared error on activations, ``epochs`` passes in mini-batches of ``batch_size``.
    Inputs are standardised with the training set's mean and spread (torch, CPU).
    """

    def __init__(self, hidden=(30, 30, 30, 30), epochs=300, batch_size=20, lr=1e-3,
                 seed=0, low=0.0, high=1.0):
        self.hidden, self.epochs, self.batch_size, self.lr = hidden, epochs, batch_size, lr
        self.seed, self.low, self.high = seed, low, high

    def _check_params(self):
        if int(self.epochs) != self.epochs or self.epochs < 1:
            raise ValueError(f"epochs must be a positive integer, got {self.epochs!r}")
        if int(self.batch_size) != self.batch_size or self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {self.batch_size!r}")
        if not 0 <= self.low < self.high <= 1:
            raise ValueError(f"the activation range must satisfy 0 <= low < high <= 1, "
                             f"got low={self.low}, high={self.high}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr!r}")

    def _net(self, n_in, n_out):
        import torch

        layers, width = [], n_in
        for h in self.hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        layers += [torch.nn.Linear(width, n_out), torch.nn.Tanh()]
        return torch.nn.Sequential(*layers)

    def fit(self, fingertips, activations):
        X, Y = _check_xy(fingertips, activations)
        _train_jointly([self], X, Y)
        return self

    def predict(self, target_fingertips):
        import torch

        X = self._check_fitted(target_fingertips)
        with torch.no_grad():
            t = self.net_(torch.tensor((X - self.mean_) / self.scale_, dtype=torch.float32)).numpy()
        return self._clip(self.low + (self.high - self.low) * (t.astype(float) + 1) / 2)


def fit_mlps(fingertips, activations, seeds, **params):
    """Several :class:`MLP` that differ only in ``seed``, trained at once; each ends
    as it would trained alone (up to float rounding), in about the time of one.

    Example
    -------
    >>> import numpy as np
    >>> X, Y = np.random.default_rng(0).random((50, 6)), np.random.default_rng(1).random((50, 2))
    >>> [m.seed for m in fit_mlps(X, Y, seeds=[0, 1], epochs=2)]
    [0, 1]
    """
    X, Y = _check_xy(fingertips, activations)
    models = [MLP(seed=int(s), **params) for s in seeds]
    if not models:
        raise ValueError("seeds must name at least one seed")
    _train_jointly(models, X, Y)
    return models


def _train_jointly(models, X, Y):
    """Adam on the stacked weights of networks that share everything but the seed.

    Each layer is one batched matrix product over the networks, so the Python and
    dispatch overhead of a batch of 20 (the bulk of the cost for nets this small)
    is paid once for all seeds. Adam is elementwise and the loss is the sum of the
    networks' own losses, so every network gets exactly its own updates: its own
    initialisation (torch seed) and its own shuffling (numpy seed).
    """
    import torch

    m0 = models[0]
    for m in models:
        m._check_params()
    mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-12
    Xt = torch.tensor((X - mean) / scale, dtype=torch.float32)
    # the tanh output t in [-1, 1] maps to low + (high - low) (t + 1) / 2
    Tt = torch.tensor(2 * (Y - m0.low) / (m0.high - m0.low) - 1, dtype=torch.float32)
    nets = []
    for m in models:
        torch.manual_seed(m.seed)
        nets.append(m._net(X.shape[1], Y.shape[1]))
    layers = [[layer for layer in net if isinstance(layer, torch.nn.Linear)] for net in nets]
    W = [torch.stack([ls[k].weight.detach().T for ls in layers]).contiguous().requires_grad_()
         for k in range(len(layers[0]))]                       # (n_nets, in, out)
    B = [torch.stack([ls[k].bias.detach() for ls in layers])[:, None, :].contiguous().requires_grad_()
         for k in range(len(layers[0]))]                       # (n_nets, 1, out)
    # foreach: the same arithmetic as the per-tensor loop (bit for bit), in fewer
    # dispatches; a tenth off each step of nets this small on a CPU
    opt = torch.optim.Adam(W + B, lr=m0.lr, betas=(0.9, 0.999), eps=1e-8, foreach=True)
    rngs = [np.random.default_rng(m.seed) for m in models]
    n, last = len(X), len(W) - 1
    curves = []
    for _ in range(m0.epochs):
        perms = torch.as_tensor(np.stack([rng.permutation(n) for rng in rngs]))
        total = torch.zeros(len(models))
        for s in range(0, n, m0.batch_size):
            idx = perms[:, s:s + m0.batch_size]
            h = Xt[idx]
            for k in range(len(W)):
                h = torch.baddbmm(B[k], h, W[k])
                h = torch.tanh(h) if k == last else torch.relu(h)
            losses = ((h - Tt[idx]) ** 2).mean(dim=(1, 2))     # each net's own MSE
            opt.zero_grad()
            losses.sum().backward()
            opt.step()
            total += losses.detach() * idx.shape[1]
        curves.append((total / n).tolist())
    with torch.no_grad():
        for j, (m, net, ls) in enumerate(zip(models, nets, layers)):
            for k, layer in enumerate(ls):
                layer.weight.copy_(W[k][j].T)
                layer.bias.copy_(B[k][j, 0])
            m.net_, m.mean_, m.scale_ = net, mean, scale
            m.loss_curve_ = [c[j] for c in curves]
            m.n_features_in_ = X.shape[1]


class LocalLinear(_Learner):
    """Beyond the paper: an affine map fitted (ridge-regularised least squares) to the
    ``k`` training poses nearest to each target. Where the forward map is smooth this
    is first-order accurate in the neighbourhood size, while nearest neighbour is
    zeroth-order: it interpolates between samples instead of snapping to one.
    """

    def __init__(self, k=30, ridge=1e-8, low=0.0, high=1.0):
        self.k, self.ridge, self.low, self.high = k, ridge, low, high

    def fit(self, fingertips, activations):
        whole(self.k, "k", what=" (training poses per local fit)")
        if not (np.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be a number >= 0, got {self.ridge!r}")
        X, Y = _check_xy(fingertips, activations)
        if len(X) < 2:
            raise ValueError("LocalLinear needs at least two training poses")
        self.tree_, self.X_, self.Y_ = cKDTree(X), X.copy(), Y.copy()
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, target_fingertips):
        X = self._check_fitted(target_fingertips)
        k = min(self.k, len(self.X_))
        _, idx = self.tree_.query(X, k=k)
        idx = idx.reshape(len(X), k)
        out = np.empty((len(X), self.Y_.shape[1]))
        for i, (x, nb) in enumerate(zip(X, idx)):
            D = self.X_[nb] - x                      # centred at the target
            scale = np.abs(D).max() + 1e-12
            A = np.hstack([np.ones((k, 1)), D / scale])
            reg = self.ridge * np.eye(A.shape[1])
            reg[0, 0] = 0.0
            coef = np.linalg.solve(A.T @ A + reg * k, A.T @ self.Y_[nb])
            out[i] = coef[0]                         # the affine fit evaluated at the target
        return self._clip(out)


class SimulationRefined(_Learner):
    """Beyond the paper: start from ``base``'s guess, then bounded Levenberg-Marquardt
    on the simulator: minimise |fingertips(a) - target|^2 over a in [low, high] with
    the implicit-function Jacobian of :meth:`foamlab.Simulator.fingertip_jacobian`.

    ``fit`` fits the base learner (:class:`LocalLinear` unless ``base`` is given);
    ``predict`` refines each target until every fingertip coordinate is within
    ``tol`` (m; 50 um by default, far below what motion capture resolves), for
    ``max_iter`` steps at most, or until it stalls (two steps in a row that shorten
    the error by less than ``FLAT_GAIN`` of it, 0.1 %). ``last_errors_`` holds the final mean fingertip
    distance per target (m).

    Each step solves the bound-constrained linearised problem (scipy's
    ``lsq_linear``), so a step that reaches a bound still moves the other
    activations as far as they should go (clipping an unconstrained step does not).
    A tendon that is slack at the current pose has a zero Jacobian column, so every
    trial lifts such tendons to where they just start to pull: the pose barely
    changes, and the next Jacobian says what pulling them would do. The other side
    of that kink: a step that would slacken a taut tendon is held where its predicted
    tension (:meth:`foamlab.Simulator.tension_jacobian`) reaches zero, since past it
    the tendon no longer pulls and the Jacobian, which assumes it does, mispredicts.
    Without the hold, such tendons go slack and taut on alternate steps, and queries
    creep to the tolerance in many steps whose predicted gains never come (timings:
    foamlab/ik/README.md, Measurements).

    Each query's first solve starts from rest, softened where its tendons would pull
    with more than ``soft_start_force`` (N; :attr:`foamlab.Simulator.soft_start_force`,
    for that solve only; None keeps the simulator's own). Each step's damping is
    Marquardt's plus ``damping_floor`` times the largest column's for every tendon, so
    that a tendon that barely moves the fingertips is not sent across its range by one
    step. Together these are faster than a warm start with plain Marquardt damping on
    the anthropomorphic hand and about as fast on the four-finger hand
    (foamlab/ik/README.md, Measurements).

    With ``warm_start`` (on by default only where ``seed_poses`` is given) every pose
    solved is kept (:class:`foamlab.sim.warmstart.Reservoir`, the latest
    ``reservoir_size``) and each query's first solve starts from the patchwork guess
    built from them instead. ``seed_poses`` training poses (a random subset, drawn
    with ``seed``) are solved into the reservoir at ``fit``, so that the first
    queries start from good guesses too. Before the soft start this was the faster
    way (seeding took a quarter off against the unseeded warm start); now the cold,
    softened first solve is faster (a guess leaves some elements crushed, and
    Newton's first steps from it are cut to 0.1-1 % by the line search).

    ``n_jobs`` processes refine the targets of one ``predict`` at once (None or 1:
    this process; -1: one per CPU), each with its own copy of the simulator and of
    the reservoir. Each query is refined on its own, so without a warm start the
    answers are the same bits in any number of processes; with one, each process's
    reservoir grows with its own queries only (answers within the tolerance of each
    other), and this object's reservoir keeps only the poses solved in this process.
    The processes start afresh for each ``predict`` (about 3 s on the anthropomorphic
    hand: imports, the hand's set-up, the pickled learner): worth it for batches of
    targets, not for one.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> from foamlab.ik.datasets import generate
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> train = generate(sim.hand, 60, seed=0, progress=False)
    >>> target = sim.solve(np.full(10, 0.4)).fingertips.ravel()
    >>> ik = SimulationRefined(sim).fit(train.fingertips, train.activations)
    >>> a = ik.predict(target[None])
    >>> bool(ik.last_errors_[0] < 5e-5)          # within 50 um of the target
    True
    """

    #: an accepted step that shortens the fingertip error by less than this fraction
    #: of it is flat; two flat steps in a row end the refinement
    FLAT_GAIN = 1e-3
    #: metres of fingertip error that a newton of predicted negative tension weighs as
    #: in a step's least squares: a tendon the step would make slack is held at zero
    #: tension all but exactly (1e-3 gave the same times and errors, 30 targets)
    SLACK_WEIGHT = 1.0

    def __init__(self, simulator, base=None, max_iter=20, tol=5e-5, low=0.0, high=1.0,
                 warm_start=None, reservoir_size=5000, seed_poses=0, seed=0,
                 soft_start_force=100.0, damping_floor=1e-2, n_jobs=None):
        self.simulator, self.base, self.max_iter, self.tol = simulator, base, max_iter, tol
        self.low, self.high = low, high
        self.warm_start, self.reservoir_size = warm_start, reservoir_size
        self.seed_poses, self.seed = seed_poses, seed
        self.soft_start_force, self.damping_floor = soft_start_force, damping_floor
        self.n_jobs = n_jobs

    def fit(self, fingertips, activations):

        if not isinstance(self.simulator, Simulator):
            raise TypeError(f"SimulationRefined refines by simulation: its simulator must be a "
                             f"foamlab.Simulator, got {type(self.simulator).__name__}")
        X, Y = _check_xy(fingertips, activations)
        if not isinstance(self.seed_poses, (int, np.integer)) or self.seed_poses < 0:
            raise ValueError(f"seed_poses must be a whole number >= 0, got {self.seed_poses!r}")
        if self.seed_poses and self.warm_start is False:
            raise ValueError("seed_poses fills the warm-start reservoir: it needs warm_start=True")
        if self.soft_start_force is not None and not self.soft_start_force > 0:
            raise ValueError(f"soft_start_force must be a force > 0 (N) or None, got {self.soft_start_force!r}")
        if not (np.isfinite(self.damping_floor) and self.damping_floor >= 0):
            raise ValueError(f"damping_floor must be a number >= 0, got {self.damping_floor!r}")
        worker_count(self.n_jobs, 1)   # checked here too: a wrong n_jobs costs no fitting
        warm = bool(self.seed_poses) if self.warm_start is None else bool(self.warm_start)
        reservoir = Reservoir(self.reservoir_size, *tendon_groups(self.simulator)) if warm else None
        if self.seed_poses and self.seed_poses > reservoir.size:
            raise ValueError(f"seed_poses ({self.seed_poses}) exceeds the {reservoir.size} poses the "
                             f"reservoir keeps (reservoir_size, capped at {Reservoir.MAX_BYTES // 2**20} MiB): "
                             f"it would drop the first seeds")
        self.base_ = (self.base if self.base is not None else LocalLinear(low=self.low, high=self.high))
        self.base_.fit(X, Y)             # checked first: a wrong seed_poses costs no fitting
        self.reservoir_ = reservoir
        self.n_seeded_ = self._seed_reservoir(Y) if self.seed_poses else 0
        self.n_features_in_ = X.shape[1]
        return self

    def _seed_reservoir(self, activations):
        rng = np.random.default_rng(self.seed)
        picked = activations[rng.choice(len(activations), min(int(self.seed_poses), len(activations)),
                                        replace=False)]
        solved = solve_chain(self.simulator, self._clip(picked), self.reservoir_)
        return sum(bool(res.converged) for _i, res, _spent in solved)

    def predict(self, target_fingertips):
        X = self._check_fitted(target_fingertips)
        A = self._clip(self.base_.predict(X))
        jobs = worker_count(self.n_jobs, len(X))
        if jobs > 1:
            refined = _refine_in_processes(self, A, X, jobs)
        else:
            refined = (self._refine(a, target) for a, target in zip(A, X))
        errors = np.zeros(len(X))
        for i, (a, error) in enumerate(refined):
            A[i], errors[i] = a, error
        self.last_errors_ = errors
        return A

    def _first_solve(self, a):
        if self.reservoir_ is not None:
            return solve_warm(self.simulator, a, self.reservoir_)[0]
        return self.simulator.solve(a, soft_start_force=self.soft_start_force)

    def _keep(self, res):
        if self.reservoir_ is not None:
            self.reservoir_.add(res)

    def _taut(self, a, res):
        """``a`` with every tendon slack at ``res`` lifted to where it starts to pull,
        where that is within the range: to a tenth of the simulator's force tolerance,
        so that at ``res`` itself the lifted pose needs no Newton step (a margin of 1e-6
        in activation pulled with about 6 mN on the anthropomorphic hand, and the solve
        that lifts took 7 Newton steps)."""
        sim = self.simulator
        per_activation = sim.tendon_stiffness * sim.rest_lengths * sim.max_contraction    # N
        threshold = ((1.0 - res.tendon_lengths / sim.rest_lengths) / sim.max_contraction
                     + 0.1 * sim.force_tol / per_activation)
        lift = (res.tendon_tensions <= 0) & (threshold <= self.high) & (threshold > a)
        return np.where(lift, threshold, a)

    def _step(self, J, r, a, lam, tensions=None, G=None):
        """The damped step that minimises |J s + r|^2 + lam |D s|^2 within the bounds,
        D^2 = diag(J^T J) + damping_floor max(diag(J^T J)) (Marquardt's scaling, plus a
        Levenberg part that is the same for every tendon).

        With the tendons' ``tensions`` (N) and their Jacobian ``G``
        (:meth:`foamlab.Simulator.tension_jacobian`), a taut tendon that the step would
        make slack (predicted tension T + G s < 0) is held at zero predicted tension
        instead (a row SLACK_WEIGHT (G s + T) added, then the step solved again): past
        that point it no longer pulls, so J, which assumes it does, mispredicts there."""
        scale = np.einsum("ij,ij->j", J, J)
        damping = np.sqrt(lam * (scale + self.damping_floor * scale.max()) + 1e-12)
        lo, hi = self.low - a, self.high - a
        bounds = (np.minimum(lo, 0.0) - 1e-15, np.maximum(hi, 0.0) + 1e-15)
        held = np.zeros(a.size, dtype=bool)
        while True:
            rows, rhs = [J, np.diag(damping)], [-r, np.zeros(a.size)]
            if held.any():
                rows.append(self.SLACK_WEIGHT * G[held])
                rhs.append(-self.SLACK_WEIGHT * tensions[held])
            step = lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=bounds).x
            if G is None:
                return step
            slackened = (tensions > 0) & ~held & (tensions + G @ step < 0)
            if not slackened.any():
                return step
            held |= slackened

    def _refine(self, a, target):
        # not foamlab.design.posing.gauss_newton: that one keeps tendons that barely move the
        # targets still (uniform damping with a floor, right for posing one fingertip);
        # fitting every fingertip at once needs each tendon to move as far as the linear
        # model asks; with gauss_newton's damping the fit needed more solves and ended
        # farther from the targets (foamlab/design/README.md, Measurements)
        sim = self.simulator
        res = self._first_solve(a)
        lifted = self._taut(a, res)
        if np.any(lifted != a):
            trial = sim.solve(lifted, x0=res)
            if trial.converged:
                a, res = lifted, trial
        self._keep(res)
        r = res.fingertips.ravel() - target
        cost, lam, flat = float(r @ r), 1e-3, 0
        for _ in range(self.max_iter):
            if np.abs(r).max() < self.tol or flat >= 2:
                break
            # a fresh Jacobian each step, not Broyden's update of the last one: that saves
            # its factorisation but takes more steps (30 anthropomorphic targets, loaded
            # machine: 1.87 s a query against 1.49 s; errors 0.0048 against 0.0045 mm mean)
            N = sim.node_jacobian(res)
            J, G = sim.fingertip_jacobian(res, N), sim.tension_jacobian(res, N)
            for _ in range(8):
                step = self._step(J, r, a, lam, res.tendon_tensions, G)
                a_new = self._taut(np.clip(a + step, self.low, self.high), res)
                trial = sim.solve(a_new, x0=res)
                r_new = trial.fingertips.ravel() - target
                if trial.converged and float(r_new @ r_new) < cost:
                    # stalled: two steps in a row that shorten |r| by under FLAT_GAIN of
                    # it (one target crept from 44.45 to 44.41 um in 16 steps, 3 s)
                    gain = 1.0 - np.sqrt(float(r_new @ r_new) / cost)
                    flat = flat + 1 if gain < self.FLAT_GAIN else 0
                    a, res, r = a_new, trial, r_new
                    cost, lam = float(r @ r), max(lam / 3, 1e-9)
                    self._keep(res)
                    break
                lam *= 10
            else:
                break
        return a, float(np.linalg.norm(r.reshape(-1, 3), axis=1).mean())


def _refine_in_worker(model, task):
    a, target = task
    return model._refine(a, target)


def _refine_in_processes(model, A, X, jobs):
    """Refine each (guess, target) pair in ``jobs`` spawned processes, one query per
    task (queries differ up to fivefold in time); results in the targets' order."""
    return spawned_map(_refine_in_worker, zip(A, X), jobs, shared=model)


class DDPGHER(_Learner):
    """DDPG with hindsight experience replay (stable-baselines3) on the simulator.

    ``fit(fingertips, activations)`` interacts with the simulator for
    ``total_timesteps`` environment steps, toward goals drawn from the training
    fingertips. Samples (``n_simulations_``) put the method on the same axis as the
    supervised learners: every simulator solve and every goal drawn (a solved pose of
    the training set) counts as one. With ``training_goals=False`` each goal is the
    solve of random activations instead (the same count, more compute). ``predict``
    rolls the policy out from rest toward each target and returns the final
    activations; its rollouts run on a copy of the simulator, so predicting never
    disturbs training.

    ``checkpoints``: step counts at which ``fit`` pauses and calls
    ``on_checkpoint(steps, self)`` (``predict`` then uses the policy as trained so
    far). Training is split into ``learn`` calls that continue one another, so the
    policy at a checkpoint is the one a run of that many steps ends with: one run
    gives the whole learning curve. The simulator forgets its solver state after each
    checkpoint (:meth:`foamlab.Simulator.forget`), so neither scoring nor saving leaves
    a trace in training.

    ``save_dir``: a folder where ``fit`` saves the whole training state at each
    checkpoint (:func:`foamlab.ik.rl.save_training`, the latest kept). A fit that finds
    there a state of the same parameters, hand and goals continues from it instead of
    from step 0 (``resumed_from_`` says from which step; checkpoints before it are
    not called back) and ends with the policy that an uninterrupted fit with the same
    checkpoints ends with, weight for weight.

    Parameters follow the paper's setting where it gives one; the rest are
    stable-baselines3 defaults: ``max_steps`` actions per episode, each changing the
    activations by up to ``step_size``; ``n_sampled_goal`` relabelled goals per
    transition with the "future" strategy. What the paper leaves open, for the
    ordering experiment (:mod:`foamlab.ik.ordering`): ``goal_units`` ("m": goals as
    absolute fingertip positions in metres; "cm_from_rest": in centimetres from the
    rest pose, scaled like the observation), ``action`` ("delta" or "absolute", see
    :class:`foamlab.ik.rl.FoamHandGoalEnv`) and ``net_arch`` (hidden layers of actor and
    critic; None: stable-baselines3's [400, 300]).

    Example
    -------
    >>> import foamlab, numpy as np
    >>> from foamlab.ik.datasets import generate
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> train = generate(sim.hand, 10, seed=0, progress=False)
    >>> seen = []
    >>> model = DDPGHER(sim, total_timesteps=40, learning_starts=10, batch_size=8,
    ...                 checkpoints=(20,)).fit(train.fingertips, train.activations,
    ...                 on_checkpoint=lambda steps, m: seen.append(steps))
    >>> seen, model.predict(train.fingertips[:2]).shape
    ([20, 40], (2, 10))
    >>> activations, fingertips = model.rollout(train.fingertips[0])   # rest, then 5 actions
    >>> activations.shape, fingertips.shape
    ((6, 10), (6, 12))
    """

    def __init__(self, simulator=None, total_timesteps=20000, max_steps=5, step_size=0.25,
                 n_sampled_goal=4, learning_starts=200, batch_size=256, seed=0, low=0.0, high=1.0,
                 checkpoints=(), training_goals=True, save_dir=None, goal_units="m", action="delta",
                 net_arch=None):
        self.simulator, self.total_timesteps, self.max_steps = simulator, total_timesteps, max_steps
        self.step_size, self.n_sampled_goal, self.learning_starts = step_size, n_sampled_goal, learning_starts
        self.batch_size, self.seed, self.low, self.high = batch_size, seed, low, high
        self.checkpoints, self.training_goals, self.save_dir = checkpoints, training_goals, save_dir
        self.goal_units, self.action, self.net_arch = goal_units, action, net_arch

    def _env(self, simulator, goal_pool=None, reservoir_size=20000):
        if self.simulator is None:
            raise ValueError("DDPGHER learns by acting on a simulator: DDPGHER(simulator=foamlab.Simulator(hand))")
        return FoamHandGoalEnv(simulator, self.max_steps, self.step_size, self.low, self.high,
                               goal_pool=goal_pool, seed=self.seed, reservoir_size=reservoir_size,
                               goal_units=self.goal_units, action=self.action)

    def _stops(self):
        total = int(self.total_timesteps)
        stops = sorted({int(c) for c in self.checkpoints} | {total})
        if stops[0] < 1 or stops[-1] > total:
            raise ValueError(f"checkpoints must lie in [1, total_timesteps={total}], "
                             f"got {sorted(self.checkpoints)}")
        return stops

    def fit(self, fingertips, activations, on_checkpoint=None):
        from stable_baselines3 import DDPG, HerReplayBuffer
        from stable_baselines3.common.noise import NormalActionNoise

        X, Y = _check_xy(fingertips, activations)
        stops = self._stops()
        self.env_ = self._env(self.simulator, goal_pool=X if self.training_goals else None)
        self.simulator.forget()
        self.n_features_in_ = X.shape[1]
        self.run_key_ = self._run_key(X)
        key = self.run_key_ if self.save_dir is not None else None
        resumed = None if key is None else load_training(self.save_dir, self.env_, key, stops[-1])
        if resumed is None:
            n_t = self.env_.action_space.shape[0]
            policy_kwargs = None if self.net_arch is None else {"net_arch": layer_sizes(self.net_arch)}
            self.model_ = DDPG(
                "MultiInputPolicy", self.env_, seed=self.seed, verbose=0, batch_size=self.batch_size,
                policy_kwargs=policy_kwargs,
                learning_starts=self.learning_starts,
                action_noise=NormalActionNoise(np.zeros(n_t), 0.2 * np.ones(n_t)),
                replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs=dict(n_sampled_goal=self.n_sampled_goal, goal_selection_strategy="future"))
            done = 0
        else:
            self.model_, done = resumed
        self.resumed_from_ = done
        for stop in (s for s in stops if s >= done):
            trained = stop > done
            if trained:
                # continuing learn() calls (no reset of counters, env or noise) add up to one run
                self.model_.learn(total_timesteps=stop - done, reset_num_timesteps=done == 0)
                done = stop
            self.n_simulations_, self.steps_ = self.env_.n_simulations, stop
            self._rollout_env = None        # predictions at a checkpoint owe nothing to earlier ones
            if on_checkpoint is not None:
                on_checkpoint(stop, self)
            self.simulator.forget()
            if trained and key is not None:
                save_training(self.model_, self.env_, self.save_dir, stop, key)
        return self

    def _run_key(self, goals):
        """What a saved run must share with this fit to be continued by it."""
        # the setup options added later count only where they differ from their defaults,
        # so that runs saved before them still resume
        later = {"goal_units": "m", "action": "delta", "net_arch": None}
        given = dict(self.get_params(), net_arch=layer_sizes(self.net_arch))
        params = {k: v for k, v in given.items()
                  if k not in ("simulator", "total_timesteps", "checkpoints", "save_dir")
                  and not (k in later and v == later[k])}
        goal_digest = hashlib.sha1(np.ascontiguousarray(goals).tobytes()).hexdigest() \
            if self.training_goals else None
        return {"params": params, "hand": self.simulator.hand.digest(), "simulator": self._physics(),
                "goals": goal_digest}

    def _physics(self):
        sim = self.simulator
        return {"material": repr(sim.material), "force_tol": sim.force_tol,
                "tendon_stiffness": np.asarray(sim.tendon_stiffness, float).tolist(),
                "pin_stiffness": float(sim.pin_stiffness), "gravity": np.asarray(sim.gravity).tolist()}

    def save_policy(self, path, **notes):
        """Save the policy as trained so far (its actor network, a few hundred kB) with
        what it was trained with, so that :meth:`load_policy` can predict with it again
        without training; ``notes`` (JSON-able) are kept beside, e.g. the training time.

        Example
        -------
        >>> import foamlab, tempfile, pathlib
        >>> from foamlab.ik.datasets import generate
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> train = generate(sim.hand, 10, seed=0, progress=False)
        >>> model = DDPGHER(sim, total_timesteps=20, learning_starts=10, batch_size=8)
        >>> model = model.fit(train.fingertips, train.activations)
        >>> path = model.save_policy(pathlib.Path(tempfile.mkdtemp()) / "policy.npz", fit_s=1.0)
        >>> again = DDPGHER.load_policy(path, foamlab.Simulator(foamlab.hands.four_finger()))
        >>> bool(np.allclose(again.predict(train.fingertips[:2]), model.predict(train.fingertips[:2])))
        True
        """
        if not hasattr(self, "model_"):
            raise NotFittedError("DDPGHER is not fitted yet: call fit(fingertips, activations)")
        params = {k: v for k, v in self.get_params().items() if k not in ("simulator", "save_dir")}
        params["checkpoints"] = [int(c) for c in params["checkpoints"]]
        params["net_arch"] = layer_sizes(params["net_arch"])
        header = {"params": params, "steps": int(self.steps_), "n_simulations": int(self.n_simulations_),
                  "n_features_in": int(self.n_features_in_), "run": self.run_key_, "notes": notes}
        return save_policy(self.model_.actor, path, header)

    @classmethod
    def load_policy(cls, path, simulator):
        """A DDPGHER that predicts with the policy saved by :meth:`save_policy`, on
        ``simulator`` (of the hand and physics it was trained on, else refused).
        ``steps_`` says how many environment steps it was trained for, ``notes_``
        what was noted beside it. See :meth:`save_policy` for an example."""
        header, weights = read_policy(path)
        params = dict(header["params"])
        params["checkpoints"] = tuple(params["checkpoints"])
        learner = cls(simulator, **params)
        run = header["run"]
        if run["hand"] != simulator.hand.digest():
            name = simulator.hand.metadata.get("name", "unnamed")
            raise ValueError(f"{path} is a policy for another hand (digest {run['hand']}), "
                             f"not for this one ({name}, digest {simulator.hand.digest()})")
        if run["simulator"] != learner._physics():
            raise ValueError(f"{path} was trained on a simulator with other physics {run['simulator']}, "
                             f"not this one's {learner._physics()}")
        learner.env_ = learner._env(simulator)
        learner.model_ = policy_on(learner.env_, weights, params["net_arch"])
        learner.n_features_in_, learner.n_simulations_ = header["n_features_in"], header["n_simulations"]
        learner.steps_, learner.run_key_, learner.notes_ = header["steps"], run, header["notes"]
        learner.resumed_from_, learner._rollout_env = header["steps"], None
        return learner

    def predict(self, target_fingertips):
        X = self._check_fitted(target_fingertips)
        out = np.empty((len(X), self.env_.action_space.shape[0]))
        for i, goal in enumerate(X):
            out[i] = self._rollout(goal)[0][-1]
        return self._clip(out)

    def rollout(self, target_fingertips):
        """The policy's episode toward one target, as ``predict`` plays it: the
        activations and fingertips (m, flattened) at rest and after each of its
        ``max_steps`` actions, arrays of ``max_steps + 1`` rows (where a step's solve
        failed, the fingertips stay those of the last pose that converged). See the
        class example."""
        X = self._check_fitted(np.atleast_2d(np.asarray(target_fingertips, dtype=float)))
        if len(X) != 1:
            raise ValueError(f"rollout takes one target (one row of fingertips), got {len(X)}; "
                             f"predict takes many")
        return self._rollout(X[0])

    def _rollout(self, goal):
        if self._rollout_env is None:
            self._rollout_env = self._env(self.simulator.copy(), reservoir_size=5000)
        env = self._rollout_env
        obs = env.set_goal(goal)
        steps = [(env._a.copy(), env._res.fingertips.ravel().copy())]
        for _ in range(self.max_steps):
            action, _ = self.model_.predict(obs, deterministic=True)
            obs, _, _, _, _ = env.step(action)
            steps.append((env._a.copy(), env._res.fingertips.ravel().copy()))
        activations, fingertips = map(np.array, zip(*steps))
        return activations, fingertips
