"""The factorised Hessians a :class:`foamlab.sim.simulator.Simulator` keeps between steps and solves.

Newton's method factors the Hessian at most steps; the simulator reuses a factor for
quasi-Newton steps while they converge fast, warm-starts the next solve with it, and keeps
the exact factor at an equilibrium aside so that a second warm start from there needs no
refactorisation. :class:`FactorCache` holds that rotation of factors (all sharing one
symbolic analysis): the current factor, a spare that a refactorisation goes into (so a failed
one, an indefinite Hessian, leaves the current factor usable), the kept one, and what they
were made of. :class:`EquilibriumFactor` is the public handle on the exact factor at one
equilibrium (:meth:`foamlab.sim.simulator.Simulator.factor_at`) for sensitivity solves.

Example
-------
>>> import foamlab, numpy as np
>>> sim = foamlab.Simulator(foamlab.hands.four_finger())
>>> res = sim.solve(np.full(10, 0.2))
>>> H = sim.factor_at(res)
>>> y = H.solve(np.ones(3 * sim.n_nodes))
>>> bool(np.allclose(sim.hessian(res.x, res.activations) @ y, 1.0))
True
"""
from __future__ import annotations

import numpy as np
import qdldl

__all__ = ["FactorCache", "EquilibriumFactor", "CholmodFactor", "QdldlFactor", "LINEAR_SOLVERS"]


class CholmodFactor:
    """Supernodal Cholesky (CHOLMOD via cvxopt): symbolic analysis once per pattern,
    numeric refactorisation per Newton step. Fails (returns False) if not PD."""

    name = "cholmod"

    def __init__(self, pattern):
        from cvxopt import cholmod, matrix, spmatrix
        self._cholmod, self._matrix = cholmod, matrix
        cols = np.repeat(np.arange(pattern.n_dof), np.diff(pattern.indptr))
        # the indices as cvxopt integer matrices straight from numpy (lists cost 10 ms)
        self._A = spmatrix(np.ones(pattern.nnz), matrix(pattern.indices.astype(int)),
                           matrix(cols.astype(int)), (pattern.n_dof, pattern.n_dof))
        # CHOLMOD's supernodal factor with its default ordering (AMD or METIS)
        cholmod.options["supernodal"] = 2
        self._A.V = matrix(np.where(pattern.indices == cols, 1.0, 0.0))
        self._F = cholmod.symbolic(self._A, uplo="U")
        self._rhs = self._rhs_view = None

    def factorize(self, data) -> bool:
        self._A.V = self._matrix(data)
        try:
            self._cholmod.numeric(self._A, self._F)
        except ArithmeticError:
            return False
        return True

    def solve(self, b):
        b = np.asarray(b, dtype=float)
        if b.ndim == 1:
            # reuse one cvxopt matrix and a numpy view of it: no conversions per solve
            if self._rhs is None:
                self._rhs = self._matrix(0.0, (b.size, 1))
                self._rhs_view = np.asarray(memoryview(self._rhs)).reshape(-1)
            self._rhs_view[:] = b
            self._cholmod.solve(self._F, self._rhs)
            return self._rhs_view.copy()
        B = self._matrix(b)
        self._cholmod.solve(self._F, B)
        return np.array(B).reshape(b.shape)


class QdldlFactor:
    """LDL^T (QDLDL) with the AMD ordering and elimination tree reused; PD is checked
    on the pivots."""

    name = "qdldl"

    def __init__(self, pattern):
        self._pattern = pattern
        self._solver = None

    def factorize(self, data) -> bool:
        U = self._pattern.matrix(data)
        try:
            if self._solver is None:
                self._solver = qdldl.Solver(U, upper=True)
            else:
                self._solver.update(U, upper=True)
        except Exception:  # zero pivot: singular
            return False
        return bool(self._solver.factors()[1].min() > 0)

    def solve(self, b):
        b = np.asarray(b, dtype=float)
        if b.ndim == 1:
            return self._solver.solve(b)
        return np.column_stack([self._solver.solve(b[:, i]) for i in range(b.shape[1])])


#: the linear solvers a Simulator can factor with, by name
LINEAR_SOLVERS = {"cholmod": CholmodFactor, "qdldl": QdldlFactor}


class FactorCache:
    """The rotation of Hessian factors one simulator keeps, over one sparsity ``pattern``
    (an object with ``n_dof``, ``nnz``, ``indices``, ``indptr`` and ``matrix(data)``).

    ``current`` is the factor steps solve with (None before the first); ``valid`` says whether it holds a recent
    positive definite Hessian (a warm start may begin with it); ``axial`` is the taut-tendon
    mask its Hessian was assembled with; ``owner`` the SolveResult whose solve left it, and
    ``memory`` the quasi-Newton curvature pairs gathered on top of it. :meth:`factorize`
    refactors into a spare, so a failure leaves ``current`` as it was. After
    :meth:`mark_exact` (the current factor is the exact one at an equilibrium), the next
    factorisation keeps that factor aside; :meth:`restore` brings it back for a warm
    start from that equilibrium without a refactorisation. ``factorizations`` counts the
    successful ones and ``generation`` every change of ``current``.

    Example
    -------
    >>> import numpy as np, scipy.sparse as sp
    >>> class Diagonal:                   # a 2 x 2 diagonal pattern
    ...     n_dof, nnz = 2, 2
    ...     indices, indptr = np.array([0, 1], np.int32), np.array([0, 1, 2], np.int32)
    ...     def matrix(self, data):
    ...         return sp.csc_matrix((data, self.indices, self.indptr), shape=(2, 2))
    >>> cache = FactorCache("qdldl", Diagonal())
    >>> cache.factorize(np.array([2.0, 4.0]), np.zeros(0, bool)), cache.valid
    (True, True)
    >>> cache.current.solve(np.array([2.0, 2.0])).tolist()
    [1.0, 0.5]
    >>> cache.factorize(np.array([-1.0, 4.0]), np.zeros(0, bool))   # indefinite: refused
    False
    >>> cache.current.solve(np.array([2.0, 2.0])).tolist(), cache.factorizations
    ([1.0, 0.5], 1)
    """

    def __init__(self, linear_solver: str, pattern, n_tendons: int = 0):
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {sorted(LINEAR_SOLVERS)}, got {linear_solver!r}")
        self.linear_solver = linear_solver
        self.pattern = pattern
        # Two factors with the same symbolic analysis: a refactorisation goes into the
        # spare, so a failed one (indefinite Hessian) leaves the last good factor usable.
        # Each is made (its symbolic analysis run) when first factored into: a simulator
        # that never solves, or solves once, costs no more.
        self.current = None
        self._spare = None
        self._storage = None         # a third factor, made when first needed (factorize)
        self.axial = np.zeros(n_tendons, dtype=bool)
        self.factorizations = 0
        self.generation = 0
        self.reset()

    def _new(self):
        return LINEAR_SOLVERS[self.linear_solver](self.pattern)

    def reset(self) -> None:
        """Forget what the factors were for (they stay allocated): no valid factor, no
        owner, no curvature pairs, nothing kept."""
        self.valid = False
        self.owner = None
        self.memory = None
        # the exact factor at one equilibrium, kept out of the rotation: (result, factor,
        # axial springs), and the result whose factor is to be kept next
        self._kept = None
        self._protect = None

    def invalidate(self) -> None:
        """The current factor is no longer one to warm-start with (it stays what it is)."""
        self.valid = False

    def factorize(self, data, axial) -> bool:
        """Factor the Hessian values ``data`` (assembled with taut-tendon mask ``axial``)
        into the spare; on success it becomes the current factor. On failure (not positive
        definite) the current factor is untouched and False is returned."""
        if self._spare is None:
            self._spare = self._new()
        if not self._spare.factorize(data):
            return False
        if self._protect is not None and self.valid:
            # the current factor is the exact one at an equilibrium: keep it aside
            if self._storage is None:       # the factor kept before is overwritten
                self._storage = self._kept[1] if self._kept is not None else self._new()
            self._kept = (self._protect, self.current, self.axial)
            self.current, self._spare, self._storage = self._spare, self._storage, None
        else:
            self.current, self._spare = self._spare, self.current
        self._protect = None
        self.axial = axial
        self.valid = True
        self.factorizations += 1
        self.generation += 1
        return True

    def mark_exact(self, result) -> None:
        """The current factor is the exact Hessian at equilibrium ``result`` (just
        factored there): it owns it, and the next factorisation keeps it aside."""
        self.owner = self._protect = result

    def restore(self, result) -> bool:
        """Make the exact factor at ``result`` the current one, if one is held (current,
        or kept aside): what refactoring there would give, without the work. False if
        there is none."""
        if self._protect is result and self.valid:
            # no factorisation since the one at result: it is still the current factor
            self.owner, self.memory = result, None
            return True
        if self._kept is None or self._kept[0] is not result:
            return False
        _owner, factor, axial = self._kept
        self._kept, self._storage = None, self.current
        self.current, self.axial = factor, axial
        self.valid, self.memory = True, None
        self.owner = self._protect = result
        self.generation += 1
        return True


class EquilibriumFactor:
    """The factorised Hessian H of a simulator at one equilibrium ``result``, for
    sensitivity solves H y = rhs (implicit-function derivatives: H dx/dtheta = -dg/dtheta).
    Made by :meth:`foamlab.sim.simulator.Simulator.factor_at`; it stays usable until the
    simulator refactors (its next solve, or another ``factor_at``), after which
    :meth:`solve` refuses rather than answer with another matrix.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> res = sim.solve(np.full(10, 0.2))
    >>> H = sim.factor_at(res)
    >>> H.solve(np.zeros((3 * sim.n_nodes, 2))).shape
    (3003, 2)
    >>> _ = sim.solve(np.full(10, 0.3)); H.current
    False
    """

    def __init__(self, cache: FactorCache, result):
        self._cache = cache
        self.result = result
        self._generation = cache.generation

    @property
    def current(self) -> bool:
        """Whether the simulator still holds this factor (solve works)."""
        return self._cache.generation == self._generation

    def solve(self, rhs) -> np.ndarray:
        """y with H y = rhs, for one right-hand side (3 n_nodes,) or several as columns
        (3 n_nodes, k)."""
        if not self.current:
            raise ValueError("this factor is gone: the simulator has refactored since factor_at(res) "
                             "(a solve, or another factor_at); call factor_at(res) again")
        try:
            b = np.asarray(rhs, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"rhs must be an array of numbers, got {type(rhs).__name__}") from None
        n = self._cache.pattern.n_dof
        if b.ndim not in (1, 2) or b.shape[0] != n:
            raise ValueError(f"rhs must have shape ({n},) or ({n}, k) (3 n_nodes rows), got {b.shape}")
        return self._cache.current.solve(b)
