"""Compiled kernels for the foam-hand energy: Neo-Hookean tets, tendons, assembly.

Everything here works on flat float64 arrays so that numba can compile it; the
:class:`foamlab.Simulator` wraps these kernels in a friendly API.

The energy is the paper's (Section V-A)

    E = E_foam + E_contractile + E_pins (+ gravity and external loads)

with, per linear tetrahedron of rest volume V and deformation gradient F = Ds Dm^-1,

    W(F) = mu/2 (tr(F^T F) - 3) - mu ln J + lambda/2 (ln J)^2,   J = det F,

and, per tendon (a polyline through mesh nodes with current length l(x)),

    E_t = k_t/2 max(0, l(x) - l_c)^2,   l_c = l_0 (1 - alpha)

for a contraction level alpha (the Simulator turns normalised activations into
contraction levels: alpha = a * max_contraction).
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "rest_shape_operators",
    "elastic_energy",
    "elastic_gradient_hessian",
    "tendon_terms",
    "embedded_tendon_terms",
    "scatter_add",
]


def rest_shape_operators(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse rest edge matrices Dm^-1 (n_tets, 3, 3) and signed rest volumes (n_tets,).

    Example
    -------
    >>> X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> Dm_inv, vol = rest_shape_operators(X, np.array([[0, 1, 2, 3]]))
    >>> float(vol[0])
    0.16666666666666666
    """
    X = nodes[tets]                                   # (n_tets, 4, 3)
    Dm = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))  # columns are edge vectors
    det = np.linalg.det(Dm)
    vol = det / 6.0
    with np.errstate(divide="ignore", invalid="ignore"):
        Dm_inv = np.linalg.inv(np.where(np.abs(det)[:, None, None] > 0, Dm, np.eye(3)))
    return np.ascontiguousarray(Dm_inv), vol


@njit(cache=True, inline="always")
def _deformation_gradient(x, tet, Dm_inv, F):
    """F = Ds Dm^-1 written into F (no allocation: this runs per element)."""
    a0, a1, a2, a3 = tet[0], tet[1], tet[2], tet[3]
    for i in range(3):
        x0 = x[a0, i]
        d1 = x[a1, i] - x0
        d2 = x[a2, i] - x0
        d3 = x[a3, i] - x0
        for j in range(3):
            F[i, j] = d1 * Dm_inv[0, j] + d2 * Dm_inv[1, j] + d3 * Dm_inv[2, j]


@njit(cache=True, inline="always")
def _det3(F):
    return (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
            - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
            + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))


@njit(cache=True, inline="always")
def _inv_transpose(F, J, C):
    """F^-T (cofactor matrix / J) written into C."""
    r = 1.0 / J
    C[0, 0] = (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]) * r
    C[0, 1] = (F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]) * r
    C[0, 2] = (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]) * r
    C[1, 0] = (F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]) * r
    C[1, 1] = (F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]) * r
    C[1, 2] = (F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]) * r
    C[2, 0] = (F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]) * r
    C[2, 1] = (F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]) * r
    C[2, 2] = (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * r


@njit(cache=True, inline="always")
def _energy_density(F, logJ, mu, lam):
    """W(F) = mu/2 (tr(F^T F) - 3) - mu ln J + lambda/2 (ln J)^2."""
    I1 = 0.0
    for i in range(3):
        for j in range(3):
            I1 += F[i, j] * F[i, j]
    return 0.5 * mu * (I1 - 3.0) - mu * logJ + 0.5 * lam * logJ * logJ


@njit(cache=True, nogil=True)
def elastic_energy(x, tets, Dm_inv, vol, mu, lam):
    """Total Neo-Hookean energy, or +inf if any element is inverted (J <= 0)."""
    total = 0.0
    F = np.empty((3, 3))
    for e in range(tets.shape[0]):
        _deformation_gradient(x, tets[e], Dm_inv[e], F)
        J = _det3(F)
        if J <= 0.0:
            return np.inf
        total += vol[e] * _energy_density(F, np.log(J), mu, lam)
    return total


@njit(cache=True, inline="always")
def _shape_gradients(Dm_inv, g):
    """Rows g_a with dF/dx_a = e_i g_a^T (a = 0..3), written into g."""
    for j in range(3):
        g[1, j] = Dm_inv[0, j]
        g[2, j] = Dm_inv[1, j]
        g[3, j] = Dm_inv[2, j]
        g[0, j] = -(Dm_inv[0, j] + Dm_inv[1, j] + Dm_inv[2, j])


@njit(cache=True, nogil=True)
def _project_psd(H):
    w, Q = np.linalg.eigh(H)
    for k in range(w.shape[0]):
        if w[k] < 0.0:
            w[k] = 0.0
    return (Q * w) @ Q.T


@njit(cache=True, nogil=True)
def _project_element(He, F, g, V, mu, lam, c):
    """Clamp the negative eigenvalues of the stress derivative dP/dF to zero, in place.

    In the SVD frame F = U S V^T the Neo-Hookean dP/dF = mu I + lambda f f^T + c T
    (f = vec F^-T, T(dF) = F^-T dF^T F^-T) has, for c > 0 and lambda >= 0, only
    three possibly negative eigenvalues: the twist modes Q_ij = U (e_i e_j^T -
    e_j e_i^T) V^T / sqrt 2 with eigenvalue mu - c / (s_i s_j). Removing them is a
    rank-one update of the element Hessian each; other cases use a dense eigh.
    """
    if c <= 0.0 or lam < 0.0:
        He[:, :] = _project_psd(He)
        return
    U, S, Vt = np.linalg.svd(F)
    for i in range(3):
        for j in range(i + 1, 3):
            ev = mu - c / (S[i] * S[j])
            if ev >= 0.0:
                continue
            Q = np.empty((3, 3))
            for r in range(3):
                for q in range(3):
                    Q[r, q] = (U[r, i] * Vt[j, q] - U[r, j] * Vt[i, q]) / np.sqrt(2.0)
            w = np.empty(12)
            for a in range(4):
                for r in range(3):
                    w[3 * a + r] = Q[r, 0] * g[a, 0] + Q[r, 1] * g[a, 1] + Q[r, 2] * g[a, 2]
            for r in range(12):
                for q in range(12):
                    He[r, q] -= V * ev * w[r] * w[q]


@njit(cache=True, nogil=True)
def elastic_gradient_hessian(x, tets, Dm_inv, vol, mu, lam, grad, data, slots, want_hess, project):
    """Energy; adds the gradient into ``grad`` (n_nodes, 3) and, with ``want_hess``,
    the element Hessians into the sparse matrix values ``data``: entry (r, c) of
    element e goes to ``data[slots[144 e + 12 r + c]]`` (skipped where the slot is -1,
    i.e. in the lower triangle). Returns +inf (and stops) if an element is inverted.

    With dF = sum_a dx_a g_a^T, h_a = F^-T g_a and c = mu - lambda ln J, the exact
    Neo-Hookean Hessian block between element nodes a and b is

        V [ mu (g_a . g_b) I + lambda h_a h_b^T + c h_b h_a^T ],

    a few dozen flops per block instead of a 9x9 tensor contraction. With
    ``project`` the element Hessian is clamped to positive semi-definite (slow path,
    used only when the exact global Hessian is not positive definite).
    """
    total = element_forces(x, tets, Dm_inv, vol, mu, lam, grad)
    if not want_hess or not np.isfinite(total):
        return total
    F = np.empty((3, 3))
    FinvT = np.empty((3, 3))
    g = np.empty((4, 3))
    h = np.empty((4, 3))
    He = np.empty((12, 12))
    for e in range(tets.shape[0]):
        J = _kinematics(x, tets[e], Dm_inv[e], F, FinvT, g, h)
        c = mu - lam * np.log(J)
        _element_hessian(g, h, vol[e], mu, lam, c, He)
        if project:
            _project_element(He, F, g, vol[e], mu, lam, c)
        base = 144 * e
        for r in range(12):
            for q in range(12):
                slot = slots[base + 12 * r + q]
                if slot >= 0:
                    data[slot] += He[r, q]
    return total


@njit(cache=True, inline="always")
def _kinematics(x, tet, Dm_inv_e, F, FinvT, g, h):
    """F, F^-T, the shape gradients g_a and h_a = F^-T g_a of one element (into the
    given arrays); returns J = det F (the rest is unset if J <= 0)."""
    _deformation_gradient(x, tet, Dm_inv_e, F)
    J = _det3(F)
    if J <= 0.0:
        return J
    _inv_transpose(F, J, FinvT)
    _shape_gradients(Dm_inv_e, g)
    for a in range(4):
        for i in range(3):
            h[a, i] = FinvT[i, 0] * g[a, 0] + FinvT[i, 1] * g[a, 1] + FinvT[i, 2] * g[a, 2]
    return J


@njit(cache=True, inline="always")
def _hessian_entry(h, a, b, i, k, gg, lam, c):
    """Entry (i, k) of the Hessian block between element nodes a and b, divided by V:
    mu (g_a . g_b) delta_ik + lambda h_ai h_bk + c h_bi h_ak (gg = mu g_a . g_b)."""
    v = lam * h[a, i] * h[b, k] + c * h[b, i] * h[a, k]
    if i == k:
        v += gg
    return v


@njit(cache=True, inline="always")
def _element_hessian(g, h, V, mu, lam, c, He):
    """Full 12x12 element Hessian (see elastic_gradient_hessian) into He."""
    for a in range(4):
        for b in range(4):
            gg = mu * (g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1] + g[a, 2] * g[b, 2])
            for i in range(3):
                for k in range(3):
                    He[3 * a + i, 3 * b + k] = V * _hessian_entry(h, a, b, i, k, gg, lam, c)


#: Segments shorter than this (m) use a smooth length (|d|^2 + delta^2) / (2 delta): |d|
#: has a kink at d = 0, which a tendon can reach when the surface under it folds. The
#: two agree in value and slope at |d| = delta; longer segments are exactly |d|.
SEGMENT_SMOOTHING = 1e-6


def tendon_terms(x, path_nodes, path_ptr, rest_lengths, contractions, k, grad, hess_out, want_hess,
                 max_tension):
    """Unilateral tendon springs with a force limit. Returns (energy, lengths); adds
    into ``grad``.

    With stretch s = l - l_c and the limit s* = T_max / k (``max_tension[t]``, inf for
    none), a tendon stores E = k s^2 / 2 for 0 < s <= s* and continues linearly,
    E = T_max (s - s*/2), beyond: the tension min(k s, T_max) is continuous (C1
    energy), as a servo that stalls at its torque limit pulls with a constant force.

    Tendon t runs through ``path_nodes[path_ptr[t]:path_ptr[t+1]]``. With
    ``want_hess`` its dense Hessian block (3m x 3m for m path nodes, row-major) is
    written to ``hess_out``, the blocks of all tendons one after another; a slack
    tendon writes zeros so that the sparsity pattern never changes. The block is
    T' (dl/dx)(dl/dx)^T + T d2l/dx2 with T the tension and T' = k below the limit, 0
    at it: positive semi-definite while taut.
    """
    n = path_nodes.shape[0]
    local = np.arange(n) - np.repeat(path_ptr[:-1], np.diff(path_ptr))   # position along its path
    return embedded_tendon_terms(x, path_ptr, np.arange(n + 1), path_nodes, np.ones(n), local,
                                 np.zeros((n, 3)), path_ptr, path_nodes, rest_lengths, contractions,
                                 k, grad, hess_out, want_hess, max_tension)


@njit(cache=True, nogil=True)
def embedded_tendon_terms(x, point_ptr, w_ptr, w_nodes, w_vals, w_local, offsets, union_ptr,
                          union_nodes, rest_lengths, contractions, k, grad, hess_out, want_hess,
                          max_tension):
    """Tendons through embedded points (foamlab.model.embedding.Embedding): point p is
    y_p = sum_j w_j x_j + c_p; the length is the polyline through the points. The same
    force-limited unilateral spring as :func:`tendon_terms`, whose node-path tendons are
    the case of one node per point with weight 1. Returns (energy, lengths); adds into
    ``grad``; with ``want_hess`` writes each tendon's dense block over its distinct nodes
    (``union_nodes[union_ptr[t]:union_ptr[t+1]]``; ``w_local`` is each weight's index in
    that list), 3u x 3u row-major:
    T' (dl/dx)(dl/dx)^T + T W^T (d2l/dy2) W."""
    n_t = rest_lengths.shape[0]
    lengths = np.zeros(n_t)
    energy = 0.0
    off = 0
    for t in range(n_t):
        p0, p1 = point_ptr[t], point_ptr[t + 1]
        m = p1 - p0
        u_count = union_ptr[t + 1] - union_ptr[t]
        y = np.zeros((m, 3))
        for p in range(m):
            for i in range(3):
                y[p, i] = offsets[p0 + p, i]
            for j in range(w_ptr[p0 + p], w_ptr[p0 + p + 1]):
                node = w_nodes[j]
                for i in range(3):
                    y[p, i] += w_vals[j] * x[node, i]
        dly = np.zeros((m, 3))
        seg_len = np.empty(max(m - 1, 0))
        u = np.empty((max(m - 1, 0), 3))
        length = 0.0
        for q in range(m - 1):
            d0 = y[q + 1, 0] - y[q, 0]
            d1 = y[q + 1, 1] - y[q, 1]
            d2 = y[q + 1, 2] - y[q, 2]
            L = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if L >= SEGMENT_SMOOTHING:
                seg_len[q] = L
                length += L
                u[q, 0], u[q, 1], u[q, 2] = d0 / L, d1 / L, d2 / L
            else:
                seg_len[q] = -1.0
                length += (L * L + SEGMENT_SMOOTHING * SEGMENT_SMOOTHING) / (2 * SEGMENT_SMOOTHING)
                u[q, 0] = d0 / SEGMENT_SMOOTHING
                u[q, 1] = d1 / SEGMENT_SMOOTHING
                u[q, 2] = d2 / SEGMENT_SMOOTHING
            for i in range(3):
                dly[q, i] -= u[q, i]
                dly[q + 1, i] += u[q, i]
        lengths[t] = length
        lc = rest_lengths[t] * (1.0 - contractions[t])
        stretch = length - lc
        limit = max_tension[t]
        tension = k * stretch
        axial = k
        if tension > limit:
            tension = limit
            axial = 0.0
            energy += limit * (stretch - 0.5 * limit / k)
        elif stretch > 0.0:
            energy += 0.5 * k * stretch * stretch
        size = 3 * u_count
        if stretch <= 0.0:
            if want_hess:
                hess_out[off:off + size * size] = 0.0
                off += size * size
            continue
        dlx = np.zeros((u_count, 3))          # dl/dx over the tendon's distinct nodes
        for p in range(m):
            for j in range(w_ptr[p0 + p], w_ptr[p0 + p + 1]):
                a = w_local[j]
                for i in range(3):
                    dlx[a, i] += w_vals[j] * dly[p, i]
        base = union_ptr[t]
        for a in range(u_count):
            node = union_nodes[base + a]
            for i in range(3):
                grad[node, i] += tension * dlx[a, i]
        if want_hess:
            block = hess_out[off:off + size * size].reshape((size, size))
            block[:, :] = 0.0
            flat = dlx.ravel()
            for r in range(size):
                for c in range(size):
                    block[r, c] = axial * flat[r] * flat[c]
            for q in range(m - 1):
                smoothed = seg_len[q] < 0.0
                coef = tension / (SEGMENT_SMOOTHING if smoothed else seg_len[q])
                G = np.empty((3, 3))
                for i in range(3):
                    for j in range(3):
                        G[i, j] = coef * ((1.0 if i == j else 0.0) - (0.0 if smoothed else u[q, i] * u[q, j]))
                # d2l/dy_a dy_b = +G for a = b, -G for a != b (points q and q + 1)
                for pa in (q, q + 1):
                    for pb in (q, q + 1):
                        sign = 1.0 if pa == pb else -1.0
                        for ja in range(w_ptr[p0 + pa], w_ptr[p0 + pa + 1]):
                            la, wa = w_local[ja], w_vals[ja]
                            for jb in range(w_ptr[p0 + pb], w_ptr[p0 + pb + 1]):
                                lb, wb = w_local[jb], w_vals[jb]
                                s = sign * wa * wb
                                for i in range(3):
                                    for j in range(3):
                                        block[3 * la + i, 3 * lb + j] += s * G[i, j]
        off += size * size
    return energy, lengths


@njit(cache=True, nogil=True)
def scatter_add(values, target_index, out):
    """out[target_index[i]] += values[i]; entries with a negative target (the lower
    triangle of a symmetric matrix) are skipped."""
    for i in range(values.shape[0]):
        t = target_index[i]
        if t >= 0:
            out[t] += values[i]


# --------------------------------------------------------------------------------------
# The element kernels of the solver's hot path. They are serial on purpose: numba's
# parallel loops won ~10 % on an idle 2-core machine but lost 2x as soon as another
# process (a browser rendering meshcat, a second Dask worker) shared the cores.

#: Floating-point freedoms for element_forces: reassociation and fused multiply-adds
#: (20 % off a gradient), not numba's full fastmath, whose no-NaN/no-inf assumptions
#: would let LLVM drop the inverted-element test and its +inf energy.
_KERNEL_MATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, nogil=True, fastmath=_KERNEL_MATH)
def element_forces(x, tets, Dm_inv, vol, mu, lam, grad):
    """Neo-Hookean energy (inf if any element is inverted); adds dE_foam/dx into
    ``grad`` (n_nodes, 3).

    Per element, with C = cof F = J F^-T: the first Piola stress is
    P = mu F + (lambda ln J - mu) F^-T, and the forces on nodes 1..3 are the columns of
    V P Dm^-T (node 0 takes minus their sum). Written out in scalars, since this is
    the solver's most frequent call (every line-search point)."""
    total = 0.0
    for e in range(tets.shape[0]):
        a0 = tets[e, 0]
        D = Dm_inv[e]
        x0 = x[a0, 0]
        d1, d2, d3 = x[tets[e, 1], 0] - x0, x[tets[e, 2], 0] - x0, x[tets[e, 3], 0] - x0
        F00 = d1 * D[0, 0] + d2 * D[1, 0] + d3 * D[2, 0]
        F01 = d1 * D[0, 1] + d2 * D[1, 1] + d3 * D[2, 1]
        F02 = d1 * D[0, 2] + d2 * D[1, 2] + d3 * D[2, 2]
        x0 = x[a0, 1]
        d1, d2, d3 = x[tets[e, 1], 1] - x0, x[tets[e, 2], 1] - x0, x[tets[e, 3], 1] - x0
        F10 = d1 * D[0, 0] + d2 * D[1, 0] + d3 * D[2, 0]
        F11 = d1 * D[0, 1] + d2 * D[1, 1] + d3 * D[2, 1]
        F12 = d1 * D[0, 2] + d2 * D[1, 2] + d3 * D[2, 2]
        x0 = x[a0, 2]
        d1, d2, d3 = x[tets[e, 1], 2] - x0, x[tets[e, 2], 2] - x0, x[tets[e, 3], 2] - x0
        F20 = d1 * D[0, 0] + d2 * D[1, 0] + d3 * D[2, 0]
        F21 = d1 * D[0, 1] + d2 * D[1, 1] + d3 * D[2, 1]
        F22 = d1 * D[0, 2] + d2 * D[1, 2] + d3 * D[2, 2]
        C00 = F11 * F22 - F12 * F21
        C01 = F12 * F20 - F10 * F22
        C02 = F10 * F21 - F11 * F20
        J = F00 * C00 + F01 * C01 + F02 * C02
        if J <= 0.0:
            return np.inf
        C10 = F02 * F21 - F01 * F22
        C11 = F00 * F22 - F02 * F20
        C12 = F01 * F20 - F00 * F21
        C20 = F01 * F12 - F02 * F11
        C21 = F02 * F10 - F00 * F12
        C22 = F00 * F11 - F01 * F10
        logJ = np.log(J)
        V = vol[e]
        I1 = (F00 * F00 + F01 * F01 + F02 * F02 + F10 * F10 + F11 * F11 + F12 * F12
              + F20 * F20 + F21 * F21 + F22 * F22)
        total += V * (0.5 * mu * (I1 - 3.0) - mu * logJ + 0.5 * lam * logJ * logJ)
        Vm, Vs = V * mu, V * (lam * logJ - mu) / J
        P00, P01, P02 = Vm * F00 + Vs * C00, Vm * F01 + Vs * C01, Vm * F02 + Vs * C02
        P10, P11, P12 = Vm * F10 + Vs * C10, Vm * F11 + Vs * C11, Vm * F12 + Vs * C12
        P20, P21, P22 = Vm * F20 + Vs * C20, Vm * F21 + Vs * C21, Vm * F22 + Vs * C22
        for b in range(3):
            D0, D1, D2 = D[b, 0], D[b, 1], D[b, 2]
            fx = P00 * D0 + P01 * D1 + P02 * D2
            fy = P10 * D0 + P11 * D1 + P12 * D2
            fz = P20 * D0 + P21 * D1 + P22 * D2
            n = tets[e, b + 1]
            grad[n, 0] += fx
            grad[n, 1] += fy
            grad[n, 2] += fz
            grad[a0, 0] -= fx
            grad[a0, 1] -= fy
            grad[a0, 2] -= fz
    return total


@njit(cache=True, nogil=True)
def element_hessians_upper(x, tets, Dm_inv, vol, mu, lam, slots, data):
    """Adds the 78 entries of each element's exact Neo-Hookean Hessian that land in
    the stored upper triangle (see :func:`elastic_gradient_hessian` for the block
    formula and the ``slots`` layout) into the matrix values ``data``: only those
    entries are computed. Returns False if an element is inverted."""
    F = np.empty((3, 3))
    FinvT = np.empty((3, 3))
    g = np.empty((4, 3))
    h = np.empty((4, 3))
    for e in range(tets.shape[0]):
        tet = tets[e]
        J = _kinematics(x, tet, Dm_inv[e], F, FinvT, g, h)
        if J <= 0.0:
            return False
        c = mu - lam * np.log(J)
        V = vol[e]
        base = 144 * e
        for a in range(4):
            for b in range(4):
                if tet[a] > tet[b]:
                    continue            # block (a, b) is in the lower triangle
                gg = mu * (g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1] + g[a, 2] * g[b, 2])
                for i in range(3):
                    for q in range(i if a == b else 0, 3):
                        slot = slots[base + 12 * (3 * a + i) + 3 * b + q]
                        data[slot] += V * _hessian_entry(h, a, b, i, q, gg, lam, c)
    return True

@njit(cache=True, nogil=True)
def pins_and_loads(x, rest, pins, pin_stiffness, loads, grad):
    """Pin springs k_p/2 |x_i - X_i|^2 and the potential -f . x of constant nodal
    loads (gravity plus external forces): returns their energy, adds their gradient."""
    energy = 0.0
    for p in range(pins.shape[0]):
        i = pins[p]
        for k in range(3):
            d = x[i, k] - rest[i, k]
            energy += 0.5 * pin_stiffness * d * d
            grad[i, k] += pin_stiffness * d
    for i in range(x.shape[0]):
        for k in range(3):
            energy -= loads[i, k] * x[i, k]
            grad[i, k] -= loads[i, k]
    return energy


@njit(cache=True, nogil=True)
def max_nodal_norm(g):
    """max_i |g_i| over the rows of an (n, 3) array."""
    best = 0.0
    for i in range(g.shape[0]):
        v = g[i, 0] * g[i, 0] + g[i, 1] * g[i, 1] + g[i, 2] * g[i, 2]
        if v > best:
            best = v
    return np.sqrt(best)


@njit(cache=True, nogil=True)
def lbfgs_first_loop(S, Y, rho, order, q, alphas):
    """Nocedal & Wright Alg. 7.4, first loop (newest pair first), in place on q."""
    for j in range(order.shape[0] - 1, -1, -1):
        k = order[j]
        al = rho[k] * np.dot(S[k], q)
        alphas[k] = al
        q -= al * Y[k]


@njit(cache=True, nogil=True)
def lbfgs_second_loop(S, Y, rho, order, r, alphas):
    """... and the second loop (oldest pair first), in place on r."""
    for j in range(order.shape[0]):
        k = order[j]
        beta = rho[k] * np.dot(Y[k], r)
        r += (alphas[k] - beta) * S[k]
