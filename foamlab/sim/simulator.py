"""Static equilibrium of a tendon-driven foam hand (paper Section V-A).

:class:`Simulator` minimises the total energy

    E(x) = E_foam + E_contractile + E_pins - sum_i (m_i g + f_i) . x_i

over the node positions x with Newton's method, as the paper does. The tendons' points
are embedded in the mesh (:mod:`foamlab.model.embedding`: barycentric, tetrahedron or
skin-patch weights on nodes; a tendon through nodes is the special case of weight one).
The Hessian's sparsity pattern and its fill-reducing symbolic analysis are computed once
per hand; every Newton step only refills numbers and refactors, by default with CHOLMOD's
supernodal Cholesky (through cvxopt, ``linear_solver="cholmod"``) or with QDLDL's LDL^T
(``linear_solver="qdldl"``), and reuses a factorisation for quasi-Newton steps while they
converge fast.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from foamlab._util import whole
from foamlab.model.activations import check_activations
from foamlab.model.hand import Hand, tension_limits
from foamlab.model.material import Material
from foamlab.sim import fem
from foamlab.sim.factors import LINEAR_SOLVERS, EquilibriumFactor, FactorCache

__all__ = ["Simulator", "SolveResult", "SolverError",
           "DEFAULT_TENDON_STIFFNESS", "DEFAULT_PIN_STIFFNESS", "DEFAULT_FORCE_TOL"]

#: Tendon spring constant k_t in N/m. About ten times the axial stiffness of a
#: 16 mm foam finger (E A / L ~ 1e4 N/m at Table I's E), so a taut tendon stays
#: within a few per cent of its contracted length while Newton still converges fast.
DEFAULT_TENDON_STIFFNESS = 1.0e5
#: Pin spring constant k_p in N/m: ~50x the local stiffness E h of a 5 mm element.
DEFAULT_PIN_STIFFNESS = 1.0e6
#: Convergence: the largest net force on any node, |dE/dx_i|, below this (N).
DEFAULT_FORCE_TOL = 1.0e-5


class SolverError(RuntimeError):
    """Raised in strict mode when the equilibrium solve does not converge."""


@dataclass
class SolveResult:
    """An equilibrium (or the best state reached) of :meth:`Simulator.solve`.

    ``fingertips`` is (n_fingers, 3) in metres, in ``hand.fingertips`` order;
    ``fingertips.ravel()`` matches the rows of :meth:`Simulator.fingertip_jacobian`.
    ``residual`` is the largest nodal force imbalance |dE/dx_i| in N; the solve
    converged when it is below the simulator's ``force_tol``. ``iterations`` counts
    every step (Newton steps and quasi-Newton steps on a reused factorisation);
    ``factorizations`` counts Hessian factorisations, the expensive part.
    """

    x: np.ndarray
    activations: np.ndarray
    forces: np.ndarray | None
    fingertips: np.ndarray
    converged: bool
    iterations: int
    energy: float
    residual: float
    tendon_lengths: np.ndarray
    tendon_tensions: np.ndarray
    message: str = ""
    factorizations: int = 0
    continuation_stages: int = 1
    seconds: float = 0.0
    fingertip_names: list = field(default_factory=list)

    def fingertip(self, name: str) -> np.ndarray:
        """Position (3,) of the named fingertip.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> sim.solve(np.zeros(10)).fingertip("finger1").shape
        (3,)
        """
        if name not in self.fingertip_names:
            raise ValueError(f"no fingertip {name!r}; this hand's fingertips are "
                             f"{', '.join(map(repr, self.fingertip_names)) or '(none)'}")
        return self.fingertips[self.fingertip_names.index(name)]

    def __repr__(self) -> str:
        state = "converged" if self.converged else "NOT converged"
        return (f"<SolveResult {state} in {self.iterations} iterations, residual "
                f"{self.residual:.2e} N, energy {self.energy:.6g} J>")


class _MeshData:
    """What a simulator precomputes of the mesh and material alone, shared by every
    simulator of that mesh (:meth:`Simulator.copy`, :meth:`Simulator.with_hand`): rest
    shape operators, lumped masses, and the element part of the Hessian's sparsity
    pattern (its sorted upper-triangle keys col * n_dof + row with the diagonal's, and
    where each element entry falls among them). Never written after construction."""

    def __init__(self, nodes, tets, material):
        self.nodes_source, self.tets_source, self.material = nodes, tets, material
        self.rest = np.ascontiguousarray(nodes, dtype=float)
        self.tets = np.ascontiguousarray(tets, dtype=np.int64)
        self.n_nodes = self.rest.shape[0]
        self.Dm_inv, self.vol = fem.rest_shape_operators(self.rest, self.tets)
        masses = np.zeros(self.n_nodes)
        np.add.at(masses, self.tets.ravel(), np.repeat(material.density * self.vol / 4.0, 4))
        self.masses = masses
        n_dof = self.n_dof = 3 * self.n_nodes
        rows, cols = _block_indices(self.tets)
        self.elem_entries = rows.size
        self.elem_upper = rows <= cols
        key = cols[self.elem_upper].astype(np.int64) * n_dof + rows[self.elem_upper]
        self.diag_key = np.arange(n_dof, dtype=np.int64) * n_dof + np.arange(n_dof)
        self.keys, inverse = np.unique(np.concatenate([key, self.diag_key]), return_inverse=True)
        self.elem_inverse = inverse.ravel()[:key.size]

    def serves(self, hand, material) -> bool:
        """Whether this is the precomputation for ``hand``'s mesh and ``material``."""
        if material != self.material:
            return False
        same = lambda a, b: a is b or (np.shape(a) == np.shape(b) and np.array_equal(a, b))
        return same(hand.nodes, self.nodes_source) and same(hand.tets, self.tets_source)


class _Pattern:
    """The fixed sparsity pattern of the Hessian and scatter maps into it: the mesh's
    element pattern (:class:`_MeshData`) with the tendons' dense blocks over their nodes
    (``unions``) merged in.

    The upper triangle is stored in CSC order for QDLDL; each element/tendon entry knows
    its slot (lower-triangle entries map to -1 and are skipped). The slots are those of
    np.unique over all the upper-triangle keys at once (the sorted distinct keys), found
    by inserting the tendons' new keys into the mesh's sorted ones: a routing edit costs
    a merge, not a sort of every element entry.
    """

    def __init__(self, mesh: _MeshData, unions):
        n_dof = self.n_dof = mesh.n_dof
        self._mesh, self._unions = mesh, [np.asarray(u) for u in unions]
        tendon = [_block_indices(u[None, :]) for u in self._unions]
        t_rows = np.concatenate([r for r, _ in tendon]) if tendon else np.zeros(0, np.int64)
        t_cols = np.concatenate([c for _, c in tendon]) if tendon else np.zeros(0, np.int64)
        t_upper = t_rows <= t_cols
        t_key = t_cols[t_upper].astype(np.int64) * n_dof + t_rows[t_upper]
        old = mesh.keys
        t_distinct = np.unique(t_key)
        pos = np.searchsorted(old, t_distinct)
        known = pos < old.size
        known[known] = old[pos[known]] == t_distinct[known]
        uniq = np.insert(old, pos[~known], t_distinct[~known])
        # where each of the mesh's keys went: shifted by the new keys inserted before it
        shift = np.cumsum(np.bincount(pos[~known], minlength=old.size + 1))[:old.size]
        moved = np.arange(old.size) + shift
        self.elem_slots = np.full(mesh.elem_entries, -1, dtype=np.int64)
        self.elem_slots[mesh.elem_upper] = moved[mesh.elem_inverse]
        self.tendon_slots = np.full(t_rows.size, -1, dtype=np.int64)
        self.tendon_slots[t_upper] = np.searchsorted(uniq, t_key)
        self.indices = (uniq % n_dof).astype(np.int32)
        col = uniq // n_dof
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(col, minlength=n_dof))]).astype(np.int32)
        self.nnz = uniq.size
        self.diag_slots = np.searchsorted(uniq, mesh.diag_key)

    def serves(self, mesh: _MeshData, unions) -> bool:
        """Whether this is the pattern of this mesh with tendon blocks over ``unions``."""
        return (mesh is self._mesh and len(unions) == len(self._unions)
                and all(np.array_equal(u, v) for u, v in zip(unions, self._unions)))

    @property
    def coo_rows(self) -> np.ndarray:
        """Row of every entry: element blocks, tendon blocks, then the diagonal."""
        return self._coo_pair[0]

    @property
    def coo_cols(self) -> np.ndarray:
        return self._coo_pair[1]

    @functools.cached_property
    def _coo_pair(self):
        blocks = [_block_indices(self._mesh.tets)] + [_block_indices(u[None, :]) for u in self._unions]
        diag = np.arange(self.n_dof)
        blocks.append((diag, diag))
        return np.concatenate([r for r, _ in blocks]), np.concatenate([c for _, c in blocks])

    def matrix(self, data) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n_dof, self.n_dof))


def _block_indices(node_lists: np.ndarray):
    """(rows, cols) of dense 3m x 3m blocks over the given node lists (k, m)."""
    dof = (3 * node_lists[:, :, None] + np.arange(3)).reshape(node_lists.shape[0], -1)
    rows = np.repeat(dof[:, :, None], dof.shape[1], axis=2)
    cols = np.repeat(dof[:, None, :], dof.shape[1], axis=1)
    return rows.ravel(), cols.ravel()


_CONSTRUCTOR_SETTINGS = ("tendon_stiffness", "pin_stiffness", "gravity", "force_tol", "max_iter",
                         "strict", "linear_solver", "max_tension", "tendon_slack")
#: the settings that are one per tendon: a simulator of another hand takes the hand's own
_PER_TENDON_SETTINGS = ("max_tension", "tendon_slack")


def _simulator_from_settings(hand, material, settings, shared=None):
    """A Simulator with these settings and fresh solver state (copy, pickling); ``shared``
    is a simulator whose mesh precomputation (and, for the same tendons, sparsity pattern)
    the new one takes instead of computing its own."""
    sim = Simulator.__new__(Simulator)
    sim._shared_setup = shared
    sim.__init__(hand, material, **{k: settings[k] for k in _CONSTRUCTOR_SETTINGS if k in settings})
    for name, value in settings.items():
        if name not in _CONSTRUCTOR_SETTINGS:
            setattr(sim, name, value)
    return sim


class Simulator:
    """Newton statics for a :class:`~foamlab.Hand`.

    Parameters
    ----------
    hand : Hand
    material : Material, default Table I (160 kg/m^3, 3e6 Pa, 0.25).
    tendon_stiffness : k_t in N/m (default :data:`DEFAULT_TENDON_STIFFNESS`).
    pin_stiffness : k_p in N/m (default :data:`DEFAULT_PIN_STIFFNESS`).
    gravity : (3,) m/s^2, applied to lumped nodal masses rho V / 4 per tet corner.
    force_tol : convergence threshold on the largest nodal residual force (N).
    max_iter : Newton iterations per continuation stage.
    strict : raise :class:`SolverError` instead of returning an unconverged result.
    linear_solver : "cholmod" (supernodal CHOLMOD via cvxopt, default) or "qdldl".
    max_tension : the most each tendon pulls, in N: one number, one per tendon or
        {name: value}; None (default) takes the hand's ``max_tension`` (no limit unless
        the hand sets one). A tendon at its limit pulls with that force and contracts no
        further (see fem.tendon_terms for the energy).
    tendon_slack : extra length of each tendon as a fraction of its rest length l_0
        (one number, one per tendon or {name: value}; None, the default, is none): see
        :meth:`set_tendon_slack`.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> hand = foamlab.hands.four_finger()
    >>> sim = foamlab.Simulator(hand)
    >>> res = sim.solve(np.full(hand.n_tendons, 0.1))
    >>> res.converged
    True
    """

    def __init__(self, hand: Hand, material: Material | None = None, *,
                 tendon_stiffness: float = DEFAULT_TENDON_STIFFNESS,
                 pin_stiffness: float = DEFAULT_PIN_STIFFNESS,
                 gravity=(0.0, 0.0, -9.81), force_tol: float = DEFAULT_FORCE_TOL,
                 max_iter: int = 50, strict: bool = False, linear_solver: str = "cholmod",
                 max_tension=None, tendon_slack=None):
        if not isinstance(hand, Hand):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        self.hand = hand
        self.material = Material.table_i() if material is None else material
        if not isinstance(self.material, Material):
            raise TypeError(f"material must be a foamlab.Material, got {type(material).__name__}")
        self.tendon_stiffness = _positive(tendon_stiffness, "tendon_stiffness", "N/m")
        self.pin_stiffness = _positive(pin_stiffness, "pin_stiffness", "N/m")
        self.force_tol = _positive(force_tol, "force_tol", "N")
        gravity = np.asarray(gravity, dtype=float)
        if gravity.shape != (3,) or not np.all(np.isfinite(gravity)):
            raise ValueError(f"gravity must be three finite numbers in m/s^2, got {gravity!r}")
        self.gravity = gravity
        if int(max_iter) < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        self.max_iter = int(max_iter)
        self.strict = bool(strict)
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {sorted(LINEAR_SOLVERS)}, got {linear_solver!r}")
        self.linear_solver = linear_solver
        limit = hand.max_tension if max_tension is None else tension_limits(max_tension, hand.tendon_names)
        #: (n_tendons,) N, inf where a tendon has no limit
        self.max_tension = (np.full(hand.n_tendons, np.inf) if limit is None
                            else np.asarray(limit, dtype=float).copy())
        # Factor reuse policy (tuned on the four-finger hand with foamlab.bench): a
        # Newton step that cuts the largest nodal force below ``newton_ratio`` times its
        # old value lets the next step reuse the factor; quasi-Newton steps on a
        # reused factor continue while each cuts it below ``chord_ratio`` times.
        # 0.8 rather than 0.5: fewer factorisations in anthropomorphic solves from rest,
        # four-finger ones no slower (figures: foamlab/sim/README.md, Measurements)
        self.newton_ratio = 0.8
        self.chord_ratio = 1.0
        #: ... and at most this many quasi-Newton steps in a row
        self.max_quasi_steps = 10
        #: curvature pairs kept for the quasi-Newton (L-BFGS) steps on a reused factor
        self.lbfgs_memory = 8
        #: try one cubic-interpolation step after an accepted line-search step
        self.line_refine = True
        #: where the exact Hessian is indefinite, first try the last good factor
        self.stale_fallback = True
        #: a start that is not an equilibrium of nearby activations (rest, a guess) whose
        #: tendons would pull harder than this (N) is first solved with softer tendons
        #: (:meth:`_soft_start`); None turns that off
        self.soft_start_force = SOFT_START_FORCE
        shared, self._shared_setup = getattr(self, "_shared_setup", None), None
        self._setup(shared)
        self.set_tendon_slack(tendon_slack)

    def copy(self) -> "Simulator":
        """A new Simulator with this one's hand and settings and none of its solver
        state (held factorisation, warm-start memory): for a second, independent user
        of the same model, e.g. a learner that evaluates while it trains. A pickled
        Simulator (sent to a worker process) unpickles as such a copy. The copy shares
        this one's precomputation of the mesh and sparsity pattern (never written
        after set-up), so making it costs little.

        Example
        -------
        >>> import foamlab
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger(), force_tol=1e-6)
        >>> sim.copy().force_tol
        1e-06
        """
        return _simulator_from_settings(self.hand, self.material, self._settings(), shared=self)

    def with_hand(self, hand: Hand, **options) -> "Simulator":
        """A new Simulator of ``hand`` with this one's material and settings (``options``,
        Simulator's keyword arguments, override them), as ``Simulator(hand, material,
        ...)`` would make it, and answering bit for bit as that one does. Where ``hand``
        has this one's mesh (nodes and tets), e.g. after a routing edit
        (:meth:`foamlab.Hand.with_routing`), it takes this simulator's mesh precomputation
        (rest shape operators, masses, the element sparsity pattern) and only adds the
        tendons: how the design studio re-makes its simulator on every edit. The settings
        that are one per tendon (max_tension, tendon_slack) come from ``hand`` (its own
        force limits, no slack) unless ``options`` give them.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> hand = foamlab.hands.four_finger()
        >>> sim = foamlab.Simulator(hand, force_tol=1e-6)
        >>> r = foamlab.model.routing.Routing.from_hand(hand)
        >>> r.remove_tendon("finger1_left")
        >>> edited = sim.with_hand(hand.with_routing(r))
        >>> edited.hand.n_tendons, edited.force_tol
        (9, 1e-06)
        >>> a = np.full(9, 0.3)
        >>> fresh = foamlab.Simulator(hand.with_routing(r), force_tol=1e-6)
        >>> bool(np.array_equal(edited.solve(a).x, fresh.solve(a).x))
        True
        """
        if not isinstance(hand, Hand):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        settings = {k: v for k, v in self._settings().items() if k not in _PER_TENDON_SETTINGS}
        unknown = sorted(set(options) - set(_CONSTRUCTOR_SETTINGS) - {"material"})
        if unknown:
            raise TypeError(f"with_hand got unknown option(s) {unknown}; Simulator takes "
                            f"material and {', '.join(_CONSTRUCTOR_SETTINGS)}")
        material = options.pop("material", None) or self.material
        settings.update(options)
        return _simulator_from_settings(hand, material, settings, shared=self)

    def __reduce__(self):
        # what copy() keeps (hand and settings), not the solver state: the factor is a
        # CHOLMOD object that does not pickle, and a worker process builds its own
        return _simulator_from_settings, (self.hand, self.material, self._settings())

    def _settings(self) -> dict:
        names = _CONSTRUCTOR_SETTINGS + ("newton_ratio", "chord_ratio", "max_quasi_steps", "lbfgs_memory",
                                         "line_refine", "stale_fallback", "soft_start_force")
        return {name: getattr(self, name) for name in names}

    # --------------------------------------------------------------- set-up
    def _setup(self, shared=None):
        hand = self.hand
        # the mesh's part: from the simulator this one is made from, if it has this mesh
        mesh = shared._mesh if shared is not None and shared._mesh.serves(hand, self.material) else None
        self._mesh = mesh = mesh if mesh is not None else _MeshData(hand.nodes, hand.tets, self.material)
        self.rest = mesh.rest
        self.n_nodes = hand.n_nodes
        self._tets = mesh.tets
        self._Dm_inv, self._vol = mesh.Dm_inv, mesh.vol
        self._mu, self._lam = self.material.mu, self.material.lam
        self.masses = mesh.masses
        self._gravity_force = self.masses[:, None] * self.gravity[None, :]
        # tendon points bound into the mesh (foamlab.model.routing: via points, patches; a
        # node-bound tendon has one node per point)
        emb = self._embedding = hand.embedding()
        self._union_ptr, self._union_nodes, self._w_local = emb.local_index()
        unions = [self._union_nodes[self._union_ptr[t]:self._union_ptr[t + 1]] for t in range(emb.n_tendons)]
        self._l0 = hand.tendon_rest_lengths if unions else np.zeros(0)
        self._m = np.asarray(hand.max_contraction, dtype=float).copy()
        self._pins = hand.pins.astype(np.int64)
        # fingertip averaging operator S: (3 F, 3 n)
        rows, cols, vals = [], [], []
        for f, idx in enumerate(hand.fingertips.values()):
            for i in range(3):
                rows += [3 * f + i] * len(idx)
                cols += list(3 * idx + i)
                vals += [1.0 / len(idx)] * len(idx)
        self._tip_op = sp.csr_matrix((vals, (rows, cols)), shape=(3 * hand.n_fingers, 3 * self.n_nodes))
        # Hessian pattern: element blocks, tendon blocks, pin diagonal (+ full diagonal)
        same = shared is not None and shared._pattern.serves(mesh, unions)
        self._pattern = shared._pattern if same else _Pattern(mesh, unions)
        self._elem_slots = self._pattern.elem_slots
        self._tendon_slots = self._pattern.tendon_slots
        self._base_data = np.zeros(self._pattern.nnz)
        pin_dof = (3 * self._pins[:, None] + np.arange(3)).ravel()
        self._base_data[self._pattern.diag_slots[pin_dof]] = self.pin_stiffness
        self._tendon_hess = np.zeros(sum((3 * len(u)) ** 2 for u in unions))
        self._data = np.zeros(self._pattern.nnz)
        # the rotation of factorisations (current, spare, kept at an equilibrium); the
        # factors themselves (and their symbolic analyses) are made when first needed
        self._factors = FactorCache(self.linear_solver, self._pattern, hand.n_tendons)
        self.forget()

    # ------------------------------------------------------------ tendon slack
    @property
    def rest_lengths(self) -> np.ndarray:
        """The length (m) each tendon contracts from: l_0 (1 + slack), l_0 its rest
        length in the mesh (``hand.tendon_rest_lengths``)."""
        return self._rest_lengths

    @property
    def max_contraction(self) -> np.ndarray:
        """The contraction level of activation 1 per tendon, as a fraction of
        :attr:`rest_lengths`: hand.max_contraction / (1 + slack), so that activation 1
        still shortens a tendon by l_0 hand.max_contraction."""
        return self._max_contraction

    @property
    def tendon_slack(self) -> np.ndarray:
        """(n_tendons,) the slack set by :meth:`set_tendon_slack` (0: none)."""
        return self._slack.copy()

    def set_tendon_slack(self, slack) -> None:
        """Give each tendon extra length ``slack`` (a fraction of its rest length l_0: one
        number, one per tendon or {tendon name: value}; None or 0: none): the tendon is
        then l_0 (1 + slack) long and contracts to l_c = l_0 (1 + slack - a m) at activation
        a (m = hand.max_contraction): slack takes up the first l_0 slack of contraction, a
        negative slack is a pre-tension. Activation 1 still shortens the tendon by l_0 m,
        so the sensitivities (:meth:`node_jacobian`) stay derivatives by the activation.
        How a fit (foamlab.validation.identify) gives each tendon the contraction it
        measured. The factorisation held for warm starts stays: it only preconditions the
        next solve's first steps (whose line search judges them on the new energy);
        sensitivities always factor afresh.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> l0 = sim.rest_lengths.copy()
        >>> sim.set_tendon_slack(0.1)
        >>> bool(np.allclose(sim.contracted_lengths(np.full(10, 1.0)), l0 * (1.1 - 0.5)))
        True
        >>> sim.set_tendon_slack(None); bool(np.array_equal(sim.rest_lengths, l0))
        True
        """
        names = self.hand.tendon_names
        if slack is None:
            o = np.zeros(len(names))
        elif isinstance(slack, dict):
            unknown = [k for k in slack if k not in names]
            if unknown:
                raise ValueError(f"tendon_slack names unknown tendon(s) {unknown}; this hand's tendons "
                                 f"are {', '.join(names)}")
            o = np.zeros(len(names))
            for k, v in slack.items():
                o[names.index(k)] = _number(v, f"the slack of tendon {k!r}")
        else:
            try:
                if isinstance(slack, (str, bytes)):
                    raise TypeError
                o = np.asarray(slack, dtype=float)
            except (TypeError, ValueError):
                raise TypeError(f"tendon_slack must be a number, {len(names)} numbers (one per tendon) or "
                                f"{{tendon name: slack}}, got {type(slack).__name__}") from None
            if o.ndim == 0:
                o = np.full(len(names), float(o))
            if o.shape != (len(names),):
                raise ValueError(f"tendon_slack must have one value per tendon ({len(names)}: "
                                 f"{', '.join(names)}), got shape {o.shape}")
        if not np.all(np.isfinite(o)) or np.any(o <= -1):
            raise ValueError(f"tendon_slack must be finite fractions of the rest length above -1 "
                             f"(a tendon cannot be shorter than nothing), got {np.round(o, 6).tolist()}")
        self._slack = o.copy()
        self._rest_lengths = self._l0 * (1.0 + o)
        self._max_contraction = self._m / (1.0 + o)

    def forget(self):
        """Drop what earlier solves left for later ones (the factorised Hessian and
        quasi-Newton memory a warm start reuses): the next solve runs as on a new
        Simulator. Answers agree to the tolerance either way; forgetting makes them
        agree bit for bit, e.g. for a training run continued from a saved state.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> first = sim.solve(np.full(10, 0.3))
        >>> guess = first.x + 1e-4
        >>> sim.forget()
        >>> a = sim.solve(np.full(10, 0.31), x0=guess).x
        >>> b = sim.copy().solve(np.full(10, 0.31), x0=guess).x
        >>> bool(np.array_equal(a, b))
        True
        """
        self._factors.reset()
        self._tau = 1e-4             # last diagonal shift that made the Hessian PD

    # ------------------------------------------------------- energy and derivatives
    # The solver's settings that a stage may change (the tendon stiffness k of a soft
    # start) are arguments here, not attributes rewritten around a call.
    def _evaluate(self, x, a, f_const, k):
        """Total energy and gradient (n, 3) with tendon stiffness k. Returns (inf, None)
        for an inverted state."""
        grad = np.zeros((self.n_nodes, 3))
        E = fem.element_forces(x, self._tets, self._Dm_inv, self._vol, self._mu, self._lam, grad)
        if not np.isfinite(E):
            return np.inf, None
        E += self._tendons_pins_loads(x, a, f_const, grad, False, k)[0]
        return E, grad

    def _evaluate_hessian(self, x, a, f_const, k, project=False):
        """As :meth:`_evaluate`, and the Hessian values into self._data (with ``project``,
        element stress derivatives projected to PSD). Returns (E, gradient, axial):
        ``axial`` the taut-tendon mask the tendon blocks were assembled with, which a
        factor of these values is made with (FactorCache.factorize); (inf, None, None)
        for an inverted state."""
        if project:
            return self._evaluate_projected(x, a, f_const, k)
        grad = np.zeros((self.n_nodes, 3))
        E = fem.element_forces(x, self._tets, self._Dm_inv, self._vol, self._mu, self._lam, grad)
        if not np.isfinite(E):
            return np.inf, None, None
        Et, axial = self._tendons_pins_loads(x, a, f_const, grad, True, k)
        self._assemble_hessian(x)
        return E + Et, grad, axial

    def _assemble_hessian(self, x):
        """Exact Hessian values into self._data (the tendon blocks must be current:
        tendon_terms with want_hess=True has just run at x)."""
        self._data[:] = self._base_data
        fem.element_hessians_upper(x, self._tets, self._Dm_inv, self._vol, self._mu,
                                   self._lam, self._elem_slots, self._data)
        fem.scatter_add(self._tendon_hess, self._tendon_slots, self._data)

    def _evaluate_projected(self, x, a, f_const, k):
        """As _evaluate_hessian, with element stress derivatives projected to
        positive semi-definite (the serial reference kernel)."""
        grad = np.zeros((self.n_nodes, 3))
        self._data[:] = self._base_data
        E = fem.elastic_gradient_hessian(x, self._tets, self._Dm_inv, self._vol, self._mu,
                                         self._lam, grad, self._data, self._elem_slots,
                                         True, True)
        if not np.isfinite(E):
            return np.inf, None, None
        Et, axial = self._tendons_pins_loads(x, a, f_const, grad, True, k)
        fem.scatter_add(self._tendon_hess, self._tendon_slots, self._data)
        return E + Et, grad, axial

    def _tendons_pins_loads(self, x, a, f_const, grad, want_hess, k):
        """Tendon, pin and load energies; their gradients are added into grad. Returns
        (energy, taut-tendon mask of the tendon blocks written, None without want_hess)."""
        Et, lengths = self._tendon_terms(x, self.contraction_levels(a), grad, want_hess, k)
        axial = self._axial_springs(lengths, a, k) if want_hess else None
        return Et + fem.pins_and_loads(x, self.rest, self._pins, self.pin_stiffness, f_const, grad), axial

    def _tendon_terms(self, x, contractions, grad, want_hess, k):
        """Tendon energy and lengths at x; adds the tendon forces into grad (and with
        want_hess writes the tendon blocks into self._tendon_hess)."""
        e = self._embedding
        return fem.embedded_tendon_terms(x, e.point_ptr, e.w_ptr, e.nodes, e.weights, self._w_local,
                                         e.offsets, self._union_ptr, self._union_nodes, self.rest_lengths,
                                         contractions, k, grad, self._tendon_hess,
                                         want_hess, self.max_tension)

    def _energy(self, x, a, f_const, k):
        E = fem.elastic_energy(x, self._tets, self._Dm_inv, self._vol, self._mu, self._lam)
        if not np.isfinite(E):
            return np.inf
        return E + self._tendons_pins_loads(x, a, f_const, np.zeros_like(x), False, k)[0]

    def _loads(self, forces):
        if forces is None:
            return self._gravity_force
        return self._gravity_force + forces

    def energy(self, x, activations, forces=None) -> float:
        """Total energy E(x) in J (inf if an element is inverted)."""
        a, f, x = self._check_activations(activations), self._check_forces(forces), self._check_x(x)
        return float(self._energy(x, a, self._loads(f), self.tendon_stiffness))

    def gradient(self, x, activations, forces=None) -> np.ndarray:
        """dE/dx (n_nodes, 3) in N: minus the net force on each node."""
        a, f, x = self._check_activations(activations), self._check_forces(forces), self._check_x(x)
        E, g = self._evaluate(x, a, self._loads(f), self.tendon_stiffness)
        if g is None:
            raise ValueError("x inverts at least one element (J <= 0); the energy is undefined there")
        return g

    def hessian(self, x, activations, project=False) -> sp.csc_matrix:
        """Full symmetric Hessian d2E/dx2 (3n, 3n) in N/m, dofs ordered x0, y0, z0, x1, ..."""
        a, x = self._check_activations(activations), self._check_x(x)
        E, g, _ = self._evaluate_hessian(x, a, self._gravity_force, self.tendon_stiffness, project=project)
        if g is None:
            raise ValueError("x inverts at least one element (J <= 0); the Hessian is undefined there")
        U = self._pattern.matrix(self._data.copy())
        return (U + sp.triu(U, 1).T).tocsc()

    def tendon_lengths(self, x) -> np.ndarray:
        """Current length l(x) of each tendon (m), as the energy sees it (segments
        shorter than fem.SEGMENT_SMOOTHING = 1 um are smoothed)."""
        x = self._check_x(x)
        _, lengths = self._tendon_terms(x, np.zeros(self.hand.n_tendons), np.zeros_like(x), False,
                                        self.tendon_stiffness)
        return lengths

    def tendon_tensions(self, x, activations) -> np.ndarray:
        """Tension min(k_t max(0, l - l_c), max_tension) of each tendon (N)."""
        a = self._check_activations(activations)
        stretch = self.tendon_lengths(x) - self.contracted_lengths(a)
        return np.minimum(self.tendon_stiffness * np.maximum(stretch, 0.0), self.max_tension)

    def contraction_levels(self, activations) -> np.ndarray:
        """The paper's contraction level alpha_c of each tendon for normalised activations:
        alpha_c = a * hand.max_contraction (activation 1 = the tendon's maximum actuation).

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> sim.contraction_levels(np.full(10, 0.6))[:2]          # max contraction 0.5
        array([0.3, 0.3])
        """
        return self.max_contraction * np.asarray(activations, dtype=float)

    def contracted_lengths(self, activations) -> np.ndarray:
        """l_c = l_0 (1 - alpha_c) of each tendon (m): taut beyond it, slack below."""
        return self.rest_lengths * (1.0 - self.contraction_levels(activations))

    def fingertips_of(self, x) -> np.ndarray:
        """Fingertip positions (n_fingers, 3): the mean of each fingertip's nodes."""
        x = self._check_x(x)
        return (self._tip_op @ x.ravel()).reshape(-1, 3)

    # ------------------------------------------------------------------ solving
    def solve(self, activations, x0=None, forces=None, *, strict: bool | None = None,
              max_iter: int | None = None, continuation: bool = True,
              soft_start_force: float | None = None, reuse_factor: bool | None = None) -> SolveResult:
        """Static equilibrium for normalised tendon activations in [0, 1].

        Parameters
        ----------
        activations : (n_tendons,) in [0, 1]: 0 leaves a tendon at its rest length, 1
            contracts it to ``hand.max_contraction`` (paper: "maximum actuation"); the
            contraction level is alpha_c = a max_contraction and l_c = l_0 (1 - alpha_c).
            Or a dict {tendon name: activation}; tendons it does not name stay at 0.
        x0 : warm start: node positions (n_nodes, 3), or a previous SolveResult (then
            its activations seed the load continuation, if one is needed).
        forces : optional external forces in N: an (n_nodes, 3) array, or a dict
            {fingertip name or node index: (fx, fy, fz)} (see :meth:`Hand.nodal_forces`;
            a fingertip's force is shared by its nodes).
        strict : raise SolverError if not converged (default: the simulator's setting).
        max_iter : iterations per continuation stage (default: the simulator's setting).
        continuation : fall back to load continuation if Newton alone fails (turn it
            off for a guessed ``x0`` that is not an equilibrium of any activations:
            the caller then retries from a real one).
        soft_start_force : this solve's threshold (N) for the soft start described
            below (default: the simulator's :attr:`soft_start_force`; ``math.inf``: never
            soften).
        reuse_factor : begin with the factorisation held from earlier solves (default:
            for a warm start ``x0``, as below); False factors afresh at the start, e.g. for
            node positions guessed far from the equilibrium the last solve left.

        Newton's method with the exact Hessian and a backtracking Armijo line search
        on the energy that also rejects element inversion (J <= 0). Where the exact
        Hessian is not positive definite (its Cholesky factorisation fails) the step
        comes from the last good factorisation, else from H + tau diag(H), and as a
        last resort from a per-element projection of dP/dF to PSD. While steps
        converge fast, the factorisation is reused for quasi-Newton (L-BFGS) steps;
        a warm start begins with the previous solve's factorisation (for a small
        change this first step is the implicit-function predictor). A start that is no
        converged result (rest, or node positions) whose tendons would pull harder than
        ``soft_start_force`` is first solved with softer tendons (:meth:`_soft_start`:
        penalty continuation, same answer). If this fails,
        load continuation steps the activations from the start state (adaptively: a
        stage that fails is retried at half the step from the last one reached).
        Converged means max_i |dE/dx_i| <= force_tol (default 1e-5 N).

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> a = np.zeros(sim.hand.n_tendons); a[0] = 0.3
        >>> res = sim.solve(a)
        >>> res2 = sim.solve(a + 0.05 * (np.arange(a.size) == 0), x0=res)
        >>> res.converged and res2.converged
        True
        """
        t0 = time.perf_counter()
        a = self._check_activations(activations)
        f = self._check_forces(forces)
        strict = self.strict if strict is None else bool(strict)
        if max_iter is None:
            max_iter = self.max_iter
        else:
            max_iter = whole(max_iter, "max_iter", what=" (Newton iterations per stage)")
        if soft_start_force is None:
            soft_start_force = self.soft_start_force
        elif isinstance(soft_start_force, bool) or not (isinstance(soft_start_force, (int, float))
                                                          and soft_start_force > 0):
            raise ValueError(f"soft_start_force must be a force > 0 (N), got {soft_start_force!r}")
        if reuse_factor is not None and not isinstance(reuse_factor, (bool, np.bool_)):
            raise TypeError(f"reuse_factor must be True, False or None, got {reuse_factor!r}")
        factors = self._factors
        if reuse_factor is False:
            factors.invalidate()
        start_a = np.zeros_like(a)
        start_f = None
        if isinstance(x0, SolveResult):
            start_a, start_f = x0.activations, x0.forces
            x_start = x0.x
            if (reuse_factor is not False and x0 is not factors.owner and x0.converged
                    and not factors.restore(x0)):
                self._factor_at(x0)
        elif x0 is None:
            x_start = self.rest
            # a cold start owes nothing to earlier solves (reproducible in any order)
            factors.valid, self._tau = False, 1e-4
        else:
            x_start = x0
        x_start = self._check_x(x_start, "x0")
        if not np.isfinite(self._energy(x_start, a, self._loads(f), self.tendon_stiffness)):
            raise ValueError("x0 inverts at least one element (J <= 0); start from a valid state")
        loads = self._loads(f)
        warm = isinstance(x0, SolveResult) and x0.converged
        x_soft, soft = (x_start, None) if warm else self._soft_start(x_start, a, loads, max_iter,
                                                                              soft_start_force)
        x, stats = self._newton(x_soft, a, loads, max_iter, allow_reuse=x0 is not None)
        if soft is not None:
            stats["iterations"] += soft["iterations"]
            stats["factorizations"] += soft["factorizations"]
            if stats["converged"] and soft["stages"]:
                stats["message"] = (f"converged after a soft start ({soft['stages']} stage"
                                    f"{'s' if soft['stages'] > 1 else ''} with softer tendons)")
            elif stats["converged"] and soft.get("stopped_short"):
                stats["message"] = "converged after a soft start (from where its stage with softer tendons stopped)"
        stages = 1
        if continuation and not stats["converged"]:
            x, stats, stages = self._continue(x_start, start_a, self._loads(start_f), a, loads, max_iter, stats)
        res = self._result(x, a, f, stats, stages, time.perf_counter() - t0)
        factors.owner = res if res.converged and factors.valid else None
        if strict and not res.converged:
            raise SolverError(f"equilibrium solve did not converge: {res.message} "
                              f"(residual {res.residual:.3e} N > force_tol {self.force_tol:.1e} N "
                              f"after {res.iterations} iterations)")
        return res

    def _soft_start(self, x, a, loads, max_iter, threshold):
        """Penalty continuation from a start that is no nearby equilibrium: where the
        tendons at ``x`` are stretched past their contracted lengths so far that they
        would pull with more than ``threshold`` N, solve first with the tendon
        stiffness cut tenfold (as often as needed, at most 4 times, each stage to a
        loose SOFT_STAGE_TOL) and raise it stage by stage back to k_t. The foam then
        bends to about its final shape in a well-conditioned problem, and the stiff
        tendons only correct it; the answer is the same equilibrium (the last solve
        is the full one, to force_tol). From rest, a cold anthropomorphic solve
        (contractions of up to 50 %) starts with tendons that would pull with
        kilonewtons, and Newton then takes many short steps; softened, it needs a
        fraction of the factorisations. A stage that fails ends the softening where it
        got to: its last iterate, where that has a lower energy than the stage's start
        (dropping it can make Newton start again from rest and fail, leaving load
        continuation to finish). Figures: foamlab/sim/README.md, Measurements.
        Returns (x, work done: iterations,
        factorizations, stages that converged), or (x, None) where no stage is needed."""
        if threshold is None or not self.hand.n_tendons:
            return x, None
        stretch = self.tendon_lengths(x) - self.contracted_lengths(a)
        k_full = self.tendon_stiffness
        tol = max(SOFT_STAGE_TOL, self.force_tol)
        pull = k_full * max(float(stretch.max()), 0.0)
        ks = [k_full]
        while pull * ks[0] / k_full > threshold and len(ks) <= 4:
            ks.insert(0, ks[0] / 10.0)
        if len(ks) == 1:
            return x, None
        work = {"iterations": 0, "factorizations": 0, "stages": 0}
        try:
            for k in ks[:-1]:
                self._factors.invalidate()
                x_stage, st = self._newton(x, a, loads, max_iter, allow_reuse=False, stiffness=k, tol=tol)
                work["iterations"] += st["iterations"]
                work["factorizations"] += st["factorizations"]
                if not st["converged"]:
                    # its last iterate, if better in the full problem, still saves work
                    if self._energy(x_stage, a, loads, k_full) < self._energy(x, a, loads, k_full):
                        x, work["stopped_short"] = x_stage, True
                    break
                x = x_stage
                work["stages"] += 1
        finally:
            self._factors.invalidate()     # the factor held is of the softer tendons
        return x, work

    def _continue(self, x_start, start_a, start_loads, a, loads, max_iter, stats):
        """Load continuation from the start state: walk t from 0 to 1 through the
        activations and loads start + t (target - start), each stage a warm-started
        Newton solve from the last equilibrium reached. A stage that fails is retried
        from there at half the step; one that converges doubles the next step. (Before,
        a failure restarted from the start state with four times as many stages: on the
        anthropomorphic hand one pose took 281 iterations that way.) Gives up below a
        step of 1/MAX_STAGES. Returns (x, stats, stages)."""
        total = dict(stats)
        xs, t, dt, stages, tries = x_start.copy(), 0.0, 0.5, 0, 1
        self._factors.invalidate()
        while t < 1.0 and dt >= 1.0 / MAX_STAGES:
            tries += 1
            t_next = min(1.0, t + dt)
            x_try, st = self._newton(xs, start_a + t_next * (a - start_a),
                                     start_loads + t_next * (loads - start_loads), max_iter, True)
            total["iterations"] += st["iterations"]
            total["factorizations"] += st["factorizations"]
            if st["converged"]:
                xs, t, stages, dt = x_try, t_next, stages + 1, 2.0 * dt
            else:
                dt *= 0.5
        final = {**st, "iterations": total["iterations"], "factorizations": total["factorizations"]}
        if t >= 1.0:
            final["converged"] = True
            final["message"] = f"converged with load continuation in {stages} stages"
        else:
            final["converged"] = False
            final["message"] = (f"load continuation stalled at {t:.0%} of the way (a step of "
                                f"{dt * 2:.3f} did not converge): {st['message']}")
        # stages: those of the walk that converged, or (if it stalled) every one tried
        return (xs, final, stages) if t >= 1.0 else (x_try, final, tries)

    def _factor_at(self, res: SolveResult) -> bool:
        """Factor the Hessian at an equilibrium (False if it is not positive
        definite). A warm start from a result whose factor is not the one held does
        this first, so that its first step is the exact implicit-function predictor,
        which saves more than the priming costs (foamlab/sim/README.md, Measurements). A
        fitting loop (simulation-refined IK, posing) that starts several trial solves from
        one equilibrium gets its exact factor back without this (FactorCache.restore)."""
        factors = self._factors
        E, g, axial = self._evaluate_hessian(res.x, res.activations, self._loads(res.forces),
                                             self.tendon_stiffness)
        factors.memory = None
        if g is None or not factors.factorize(self._data, axial):
            factors.valid, factors.owner = False, None
            return False
        factors.mark_exact(res)
        return True

    def _result(self, x, a, f, stats, stages, seconds):
        lengths = self.tendon_lengths(x)
        tensions = np.minimum(self.tendon_stiffness * np.maximum(lengths - self.contracted_lengths(a), 0.0),
                              self.max_tension)
        return SolveResult(
            x=x, activations=a.copy(), forces=None if f is None else f.copy(),
            fingertips=self.fingertips_of(x), converged=bool(stats["converged"]),
            iterations=int(stats["iterations"]), energy=float(stats["energy"]),
            residual=float(stats["residual"]), tendon_lengths=lengths, tendon_tensions=tensions,
            message=stats["message"], factorizations=int(stats["factorizations"]),
            continuation_stages=stages, seconds=seconds,
            fingertip_names=self.hand.fingertip_names)

    def _newton(self, x, a, loads, max_iter, allow_reuse, *, stiffness=None, tol=None):
        """Newton iterations from x; returns (x, stats). ``stiffness`` (N/m) and ``tol``
        (N) are this run's tendon stiffness and convergence threshold (default: the
        simulator's; a soft start's stages soften both).

        Each Newton step factors the exact Hessian. While steps shrink the residual
        fast, the next ones reuse that factor instead: quasi-Newton (L-BFGS) steps
        whose initial inverse Hessian is the factor, so each costs one
        back-substitution and the curvature seen since the factorisation corrects
        the stale matrix. With ``allow_reuse`` (a warm start) this begins with the
        factor left by the previous solve: for a small change of the activations the
        first step is then the implicit-function predictor.
        """
        k = self.tendon_stiffness if stiffness is None else stiffness
        tol = self.force_tol if tol is None else tol
        factors = self._factors
        x = x.copy()
        reuse = allow_reuse and factors.valid
        if reuse:
            E, g = self._evaluate(x, a, loads, k)
            axial = None
        else:
            E, g, axial = self._evaluate_hessian(x, a, loads, k)
        have_hess = not reuse
        res = max_nodal(g)
        stats = {"iterations": 0, "factorizations": 0, "converged": res <= tol,
                 "energy": E, "residual": res, "message": "converged", "projected": 0,
                 "regularized": 0, "stale_steps": 0}
        # curvature pairs belong to the current factor; they stay valid across warm starts
        if factors.memory is None or factors.memory.size != self.lbfgs_memory or not reuse:
            factors.memory = _CurvaturePairs(self.lbfgs_memory)
        memory = factors.memory
        stale_used = False
        quasi_run = 0
        it = 0
        while not stats["converged"] and it < max_iter:
            it += 1
            quasi = reuse
            if reuse:
                p = self._held_step(x, a, g, memory, k)
            else:
                if not have_hess:
                    axial = self._tendons_pins_loads(x, a, loads, np.zeros_like(x), True, k)[1]
                    self._assemble_hessian(x)
                    have_hess = True
                stats["factorizations"] += 1
                if factors.factorize(self._data, axial):
                    memory.clear()
                    stale_used = False
                    p = -factors.current.solve(g.ravel())
                elif factors.valid and not stale_used and self.stale_fallback:
                    # exact Hessian indefinite here: the last positive definite factor
                    # (with its curvature pairs) still gives a descent direction
                    p = self._held_step(x, a, g, memory, k)
                    stale_used = quasi = True
                    stats["stale_steps"] += 1
                else:
                    memory.clear()
                    p = self._regularized_step(x, a, loads, g, stats, axial, k)
                    if p is None:
                        factors.valid = False
                        stats["message"] = "Hessian not positive definite even after projection"
                        break
            x_new, E_new, g_new, alpha = self._line_search(x, E, g, p.reshape(-1, 3), a, loads, res, k)
            if x_new is None:
                if quasi:           # the stale factor gave no progress: refactor
                    reuse = False
                    continue
                stats["message"] = "line search failed to decrease the energy"
                break
            memory.push(x_new - x, g_new - g)
            res_new = max_nodal(g_new)
            # Reuse the factor while steps shrink the residual fast; refactor as
            # soon as they do not.
            quasi_run = quasi_run + 1 if quasi else 0
            reuse = res_new < (self.chord_ratio if quasi else self.newton_ratio) * res \
                and quasi_run < self.max_quasi_steps
            have_hess = False
            x, E, g, res = x_new, E_new, g_new, res_new
            stats["converged"] = res <= tol
        else:
            if not stats["converged"]:
                stats["message"] = f"no convergence in {max_iter} Newton iterations"
        stats.update(iterations=it, energy=E, residual=res)
        if not stats["converged"]:
            factors.valid = False
        return x, stats

    def _regularized_step(self, x, a, loads, g, stats, axial, k):
        """Descent step where the exact Hessian is not positive definite.

        First H + tau diag(H) with tau growing tenfold from the last value that
        worked (Levenberg-Marquardt style, keeps most of the curvature); as a last
        resort the per-element projection of dP/dF (fem._project_element). The
        shifted data are left in self._data so the factor matches them; ``axial`` is
        the taut-tendon mask of the exact Hessian in self._data.
        """
        factors = self._factors
        exact = self._data.copy()
        diag = exact[self._pattern.diag_slots]
        tau = self._tau
        for _ in range(4):
            self._data[:] = exact
            self._data[self._pattern.diag_slots] += tau * np.abs(diag)
            stats["factorizations"] += 1
            if factors.factorize(self._data, axial):
                stats["regularized"] += 1
                self._tau = max(tau / 3.0, 1e-6)
                return -factors.current.solve(g.ravel())
            tau *= 10.0
        axial = self._evaluate_hessian(x, a, loads, k, project=True)[2]
        stats["factorizations"] += 1
        stats["projected"] += 1
        if not factors.factorize(self._data, axial):
            return None
        return -factors.current.solve(g.ravel())

    def _axial_springs(self, lengths, a, k) -> np.ndarray:
        """Which tendons add their axial stiffness k dl/dx dl/dx^T to the Hessian: the
        taut ones below their force limit. These are also the ones whose force depends on
        their activation (the sensitivities' right-hand sides)."""
        stretch = lengths - self.contracted_lengths(a)
        return (stretch > 0) & (k * stretch < self.max_tension)

    def _held_step(self, x, a, g, memory, k):
        """A quasi-Newton step on the held factor, aware of tendons that switched since
        it was factored.

        A tendon that a slider releases is slack at the old pose, but at the new
        equilibrium it is taut again (the foam springs back until it catches): the step
        linearises it on its taut branch, as the implicit-function predictor does, so
        the held factor (which holds it taut) is the right matrix. A tendon that has
        become taut, or reached its force limit, since the factorisation switches its
        axial spring k dl/dx dl/dx^T on or off in the factor by Sherman-Morrison-Woodbury
        (one back-substitution each). The line search then judges the step on the true
        energy; a step that is not downhill there falls back to the plain one."""
        lengths = self._tendon_terms(x, self.contraction_levels(a), np.zeros_like(x), False, k)[1]
        stretch = lengths - self.contracted_lengths(a)
        now = self._axial_springs(lengths, a, k)
        held = self._factors.axial
        g_lin = g.ravel()
        caught = np.nonzero(held & (stretch <= 0))[0]          # released, will catch again
        if caught.size:
            g_lin = g_lin.copy()
            for t in caught:
                g_lin += k * stretch[t] * self._length_gradient(x, t).ravel()
        switched = np.nonzero((now != held) & (stretch > 0))[0]
        solve = self._factors.current.solve
        if switched.size:
            solve = self._woodbury(x, switched, np.where(now[switched], 1.0, -1.0), k) or solve
        p = -memory.apply(g_lin, solve)
        if caught.size and float(g.ravel() @ p) >= 0:
            p = -memory.apply(g.ravel(), solve)
        return p

    def _woodbury(self, x, tendons, signs, k):
        """Solve with the held factor plus signs[j] k dl_j dl_j^T for the given tendons,
        or None if that matrix is not positive definite."""
        U = np.column_stack([self._length_gradient(x, t).ravel() for t in tendons])
        c = signs * k
        factor = self._factors.current
        Z = factor.solve(U)
        S = np.diag(1.0 / c) + U.T @ Z
        # positive definite iff S has as many negative eigenvalues as c has negative
        # entries (Haynsworth inertia additivity)
        if np.count_nonzero(np.linalg.eigvalsh(S) < 0) != np.count_nonzero(c < 0):
            return None

        def solve(b):
            y = factor.solve(b)
            return y - Z @ np.linalg.solve(S, U.T @ y)
        return solve

    def _length_gradient(self, x, t) -> np.ndarray:
        """dl/dx (n_nodes, 3) of tendon t's length (segments shorter than
        fem.SEGMENT_SMOOTHING smoothed as the energy smooths them)."""
        e = self._embedding
        y = e.points(x, t)
        d = np.diff(y, axis=0)
        u = d / np.maximum(np.linalg.norm(d, axis=1), fem.SEGMENT_SMOOTHING)[:, None]
        dly = np.zeros((len(y), 3))
        dly[:-1] -= u
        dly[1:] += u
        lo, hi = e.w_ptr[e.point_ptr[t]], e.w_ptr[e.point_ptr[t + 1]]
        point_of = np.repeat(np.arange(len(y)), np.diff(e.w_ptr[e.point_ptr[t]:e.point_ptr[t + 1] + 1]))
        out = np.zeros((self.n_nodes, 3))
        np.add.at(out, e.nodes[lo:hi], e.weights[lo:hi, None] * dly[point_of])
        return out

    def _line_search(self, x, E, g, p, a, loads, res, k, c=1e-4, min_alpha=1e-10):
        """Backtracking Armijo line search on the energy; an inverted state (J <= 0)
        counts as +inf. Returns (x, E, gradient, alpha), or Nones if no step works.

        Once a step is accepted, one cubic interpolation of E along p (from the
        energies and slopes at both ends) is tried when it predicts a clearly
        better step: an overshoot, or (at alpha = 1) a step that is still going
        downhill. It is kept only if it lowers the energy further.
        """
        slope = float(np.einsum("ij,ij->", g, p))
        alpha = 1.0
        roundoff = 1e-12 * (abs(E) + 1e-12)
        while alpha >= min_alpha:
            x_new = x + alpha * p
            E_new, g_new = self._evaluate(x_new, a, loads, k)
            if g_new is not None:
                if E_new <= E + c * alpha * slope:
                    if self.line_refine:
                        better = self._refine_step(x, E, slope, p, alpha, E_new, g_new, a, loads, k)
                        if better is not None:
                            return better
                    return x_new, E_new, g_new, alpha
                if abs(E_new - E) <= roundoff and max_nodal(g_new) < res:
                    return x_new, E_new, g_new, alpha   # below round-off: judge by the force
            # halving, not the quadratic's minimum: that cut a fifth of the energy
            # evaluations of a dataset but took more iterations, and was slower
            alpha *= 0.5
        return None, None, None, 0.0

    def _refine_step(self, x, E0, d0, p, a1, E1, g1, a, loads, k):
        d1 = float(np.einsum("ij,ij->", g1, p))
        t1 = d0 + d1 - 3.0 * (E1 - E0) / a1
        disc = t1 * t1 - d0 * d1
        if disc < 0:
            return None
        t2 = np.sqrt(disc)
        ac = a1 - a1 * (d1 + t2 - t1) / (d1 - d0 + 2.0 * t2)
        if not np.isfinite(ac):
            return None
        if d1 > 0 and 0.05 * a1 < ac < 0.7 * a1:
            pass                                   # overshoot: the minimum is inside
        elif d1 < 0 and a1 == 1.0 and ac > 1.3:
            ac = min(ac, 2.0)                      # still descending at the full step
        else:
            return None
        x_c = x + ac * p
        E_c, g_c = self._evaluate(x_c, a, loads, k)
        if g_c is not None and E_c < E1:
            return x_c, E_c, g_c, ac
        return None

    # ------------------------------------------------------------ sensitivities
    def fingertip_jacobian(self, res: SolveResult, node_jacobian=None) -> np.ndarray:
        """d(fingertips)/d(activations) at an equilibrium, (3 n_fingers, n_tendons) in m.

        The fingertip rows of :meth:`node_jacobian` (pass ``node_jacobian``, that
        method's result at ``res``, to save its factorisation and solves).

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> J = sim.fingertip_jacobian(sim.solve(np.full(10, 0.2)))
        >>> J.shape
        (12, 10)
        """
        if node_jacobian is None:
            node_jacobian = self.node_jacobian(res)
        return np.asarray(self._tip_op @ self._check_node_jacobian(node_jacobian))

    def tension_jacobian(self, res: SolveResult, node_jacobian=None) -> np.ndarray:
        """d(tendon tensions)/d(activations) at an equilibrium, (n_tendons, n_tendons)
        in N: row t is how tendon t's tension changes with each activation, the foam's
        response included.

        For a taut tendon below its force limit, T_t = k_t (l_t(x) - l_c,t(a_t)) and
        l_c,t = l0_t (1 - a_t max_contraction_t), so dT_t/da = k_t (dl_t/dx dx/da +
        l0_t max_contraction_t e_t), with dx/da from :meth:`node_jacobian` (pass it as
        ``node_jacobian`` if you have it). Rows of slack tendons and of tendons at their
        limit are zero: their tension does not change with a small step. A tendon
        whose predicted tension ``T + G s`` falls below zero goes slack on the step s,
        where the linear model of the fingertips no longer holds.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> G = sim.tension_jacobian(sim.solve(np.full(10, 0.2)))
        >>> G.shape, bool(G[0, 0] > 0)            # pulling a tendon harder tightens it
        ((10, 10), True)
        """
        if node_jacobian is None:
            node_jacobian = self.node_jacobian(res)
        N = self._check_node_jacobian(node_jacobian)
        G = np.zeros((self.hand.n_tendons, self.hand.n_tendons))
        for t in np.nonzero(self._axial_springs(res.tendon_lengths, res.activations, self.tendon_stiffness))[0]:
            G[t] = self.tendon_stiffness * (self._length_gradient(res.x, t).ravel() @ N)
            G[t, t] += self.tendon_stiffness * self.rest_lengths[t] * self.max_contraction[t]
        return G

    def _check_node_jacobian(self, N):
        N = np.asarray(N, dtype=float)
        if N.shape != (3 * self.n_nodes, self.hand.n_tendons):
            raise ValueError(f"node_jacobian must be node_jacobian(res)'s ({3 * self.n_nodes}, "
                             f"{self.hand.n_tendons}) array, got shape {N.shape}")
        return N

    def node_jacobian(self, res: SolveResult, factor: EquilibriumFactor | None = None) -> np.ndarray:
        """d(node positions)/d(activations) at an equilibrium, (3 n_nodes, n_tendons) in m.

        Implicit function theorem: at equilibrium g(x, a) = 0, so
        H dx/da = -dg/da with dg/da_t = k_t l0_t dl_t/dx for a taut tendon (zero for
        a slack one), times d alpha_c / d a = max_contraction_t. One factorisation of H
        (:meth:`factor_at`; pass ``factor``, its result at ``res``, to solve further
        right-hand sides with the same one), one solve per tendon.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> sim.node_jacobian(sim.solve(np.full(10, 0.2))).shape
        (3003, 10)
        """
        if factor is None:
            factor = self.factor_at(res)
        elif not isinstance(factor, EquilibriumFactor) or factor.result is not res:
            raise ValueError("factor must be this simulator's factor_at(res) for this res")
        x, a = res.x, res.activations
        rhs = np.zeros((3 * self.n_nodes, self.hand.n_tendons))
        for t in np.nonzero(self._axial_springs(self.tendon_lengths(x), a, self.tendon_stiffness))[0]:
            col = self._length_gradient(x, t)
            rhs[:, t] = -(self.tendon_stiffness * self.rest_lengths[t] * self.max_contraction[t]) * col.ravel()
        return factor.solve(rhs) if rhs.shape[1] else rhs

    def factor_at(self, res: SolveResult) -> EquilibriumFactor:
        """The Hessian H at the equilibrium ``res``, factorised: ``.solve(rhs)`` gives y with
        H y = rhs, the implicit-function sensitivities dx/dtheta = H^-1 (-dg/dtheta) of any
        parameter theta (the activations: :meth:`node_jacobian`; the material, the tendons'
        slack or their routes: foamlab.validation.identify). Always a fresh factorisation
        at res with the simulator's current settings; it also primes the next warm start
        from ``res``. It serves until the simulator next refactors (a solve, another
        factor_at), then refuses. Raises ValueError for a result that is no converged
        equilibrium, SolverError where H is not positive definite there.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> res = sim.solve(np.full(10, 0.2))
        >>> H = sim.factor_at(res)
        >>> push = sim.gradient(res.x, res.activations, forces={"finger1": (0.0, 0.0, -0.1)})
        >>> dg = push - sim.gradient(res.x, res.activations)
        >>> dx = -H.solve(dg.ravel()).reshape(-1, 3)       # the foam's response to 0.1 N
        >>> bool(dx[sim.hand.fingertips["finger1"], 2].mean() < 0)
        True
        """
        if not isinstance(res, SolveResult):
            raise ValueError("the Jacobians need a SolveResult from Simulator.solve")
        if not res.converged:
            raise ValueError("the Jacobians need a converged equilibrium "
                             f"(this result: {res.message})")
        if not self._factor_at(res):
            raise SolverError("the Hessian at this equilibrium is not positive definite "
                              "(an unstable equilibrium); no sensitivities there")
        return EquilibriumFactor(self._factors, res)

    # ------------------------------------------------------------ input checks
    def _check_activations(self, activations) -> np.ndarray:
        names = self.hand.tendon_names
        if isinstance(activations, dict):
            activations = self._activations_from_dict(activations)
        return np.ascontiguousarray(check_activations(activations, self.hand.n_tendons, names))

    def _activations_from_dict(self, activations: dict) -> np.ndarray:
        """{tendon name: activation}; tendons not named stay slack (0)."""
        names = self.hand.tendon_names
        unknown = [k for k in activations if k not in names]
        if unknown:
            raise ValueError(f"activations name unknown tendon(s) {unknown}; this hand's tendons are "
                             f"{', '.join(names)}")
        a = np.zeros(len(names))
        for k, v in activations.items():
            try:
                a[names.index(k)] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"the activation of tendon {k!r} must be a number in [0, 1], "
                                 f"got {v!r}") from None
        return a

    def _check_forces(self, forces):
        if forces is None:
            return None
        if isinstance(forces, dict):
            return self.hand.nodal_forces(forces)
        try:
            f = np.asarray(forces, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"forces must be an ({self.n_nodes}, 3) array of nodal forces in N or a "
                             f"dict {{fingertip name or node index: (fx, fy, fz)}}, got "
                             f"{type(forces).__name__}") from None
        if f.shape != (self.n_nodes, 3):
            raise ValueError(f"forces must be an ({self.n_nodes}, 3) array of nodal forces in N, "
                             f"got shape {f.shape} (or pass a dict {{fingertip name or node index: "
                             f"(fx, fy, fz)}}; hand.nodal_forces builds the array)")
        if not np.all(np.isfinite(f)):
            raise ValueError("forces contain NaN or infinity")
        return f

    def _check_x(self, x, name="x"):
        x = np.asarray(x, dtype=float)
        if x.shape == (3 * self.n_nodes,):
            x = x.reshape(-1, 3)
        if x.shape != (self.n_nodes, 3):
            raise ValueError(f"{name} must be an ({self.n_nodes}, 3) array of node positions, "
                             f"got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains NaN or infinity")
        return np.ascontiguousarray(x)


class _CurvaturePairs:
    """L-BFGS memory: the inverse Hessian is the factor's inverse, corrected by the
    (step, gradient change) pairs seen since (Nocedal & Wright, Alg. 7.4). Pairs live
    in a ring buffer; the two loops are compiled (fem.lbfgs_*_loop)."""

    def __init__(self, size, n=0):
        self.size = size
        self.S = np.zeros((size, n))
        self.Y = np.zeros((size, n))
        self.rho = np.zeros(size)
        self.alphas = np.zeros(size)
        self.order = []                      # ring slots, oldest first

    def clear(self):
        self.order = []

    def push(self, s, y):
        if not self.size:
            return
        s, y = s.ravel(), y.ravel()
        if self.S.shape[1] != s.size:
            self.S = np.zeros((self.size, s.size))
            self.Y = np.zeros((self.size, s.size))
            self.order = []
        sy = float(s @ y)
        if not sy > 1e-12 * np.sqrt(float(s @ s) * float(y @ y)):
            return                            # no positive curvature: skip the pair
        slot = self.order.pop(0) if len(self.order) == self.size else len(self.order)
        self.S[slot], self.Y[slot], self.rho[slot] = s, y, 1.0 / sy
        self.order.append(slot)

    def apply(self, g, solve):
        if not self.order:
            return solve(g)
        order = np.array(self.order, dtype=np.int64)
        q = g.copy()
        fem.lbfgs_first_loop(self.S, self.Y, self.rho, order, q, self.alphas)
        r = solve(q)
        fem.lbfgs_second_loop(self.S, self.Y, self.rho, order, r, self.alphas)
        return r


#: load continuation gives up when its step falls below 1 / MAX_STAGES of the way
MAX_STAGES = 64
#: tendons that would pull harder than this (N) at a start that is no equilibrium are
#: first softened (Simulator.soft_start_force)
SOFT_START_FORCE = 1000.0
#: the tolerance (N) of the softened stages: only the last solve must be exact
SOFT_STAGE_TOL = 1e-2


def max_nodal(g) -> float:
    return float(fem.max_nodal_norm(g)) if g.size else 0.0


def _number(value, what) -> float:
    if isinstance(value, bool):
        raise TypeError(f"{what} must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be a number, got {value!r}") from None


def _positive(value, name, unit) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number in {unit}, got {value!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number in {unit}, got {value}")
    return value
