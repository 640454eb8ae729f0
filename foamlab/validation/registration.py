"""Registration of lab markers to the hand, ``x_hand = R x_lab + t`` (paper Sec. V-B).

The paper registers its markers to the mesh by ICP (RMS 4.05 mm).

- :func:`kabsch`: the rigid fit of one point set onto another (no reflection, no scale).
- :func:`register`: a rigid fit (Kabsch) of the lab markers onto a
  :class:`~foamlab.validation.markers.MarkerModel` and then ICP against the hand's surface
  (point-to-plane), refusing too few markers or a badly conditioned set; it returns a
  :class:`Registration`, ``(R, t, rms)`` with the fit's details.

Example
-------
>>> import numpy as np
>>> P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.]])
>>> R, t, rms = register(P + [0, 0, 2], P)                # lab points 2 m up: t brings them down
>>> (t.round(6) + 0.0).tolist(), rms < 1e-9
([0.0, 0.0, -2.0], True)
"""
from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.spatial.transform import Rotation
import trimesh

from foamlab.validation.markers import MarkerModel

__all__ = ["Registration", "kabsch", "register"]


def kabsch(source, target, weights=None):
    """The rotation and translation (R, t) with ``R source + t`` closest to ``target`` in the
    (weighted) least-squares sense: a proper rotation (det R = +1, never a reflection) and
    no scale, unlike ``trimesh.registration.procrustes``'s defaults. Uses scipy's
    ``Rotation.align_vectors`` (the Kabsch/Umeyama solution) on the centred points.

    Example
    -------
    >>> P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.]])
    >>> R, t = kabsch(P, P @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.]]).T + 2)
    >>> (R.round(6) + 0.0).tolist(), t.round(6).tolist()
    ([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], [2.0, 2.0, 2.0])
    """
    P, Q = np.asarray(source, float), np.asarray(target, float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 3:
        raise ValueError(f"kabsch needs two (k >= 3, 3) point sets of the same shape, got {P.shape} "
                         f"and {Q.shape}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    cp = (w[:, None] * P).sum(0) / w.sum()
    cq = (w[:, None] * Q).sum(0) / w.sum()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)     # degenerate sets are refused by callers
        rot, _ = Rotation.align_vectors(Q - cq, P - cp, weights=w)
    R = rot.as_matrix()
    return R, cq - R @ cp


# --------------------------------------------------------------------- registration
class Registration(tuple):
    """``(R, t, rms)`` of :func:`register`, with the details as attributes: ``used``
    (markers in the fit), ``residuals`` (k,) distance of each registered marker from where
    the model puts it (m, NaN if unused), ``surface_rms`` (RMS distance of the foam markers
    from the surface, less their height), ``surface_rms_ignoring_height`` (the same measured
    to the surface itself, as an ICP to the bare mesh sees markers), ``condition`` and
    ``iterations``; :meth:`apply` maps lab points into the hand's frame."""

    def __new__(cls, R, t, rms, **details):
        self = super().__new__(cls, (R, t, rms))
        self.__dict__.update(details)
        return self

    R = property(lambda self: self[0])
    t = property(lambda self: self[1])
    rms = property(lambda self: self[2])

    def apply(self, points) -> np.ndarray:
        """``R p + t`` for lab points (..., 3) (NaN stays NaN)."""
        return np.asarray(points, float) @ self[0].T + self[1]


def _rigid_condition(Y, weights=None):
    """Condition number of the 6-dof rigid least-squares problem on points Y (rotations
    measured at the points' RMS radius, so rotation and translation compare)."""
    c = Y.mean(axis=0)
    r = Y - c
    L = np.sqrt((r ** 2).sum(axis=1).mean()) or 1.0
    rows = []
    for p in r:
        skew = np.array([[0, p[2], -p[1]], [-p[2], 0, p[0]], [p[1], -p[0], 0]]) / L
        rows.append(np.hstack([skew, np.eye(3)]))
    J = np.vstack(rows)
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[0] / max(s[-1], 1e-300))


def register(points, model, *, rest=None, icp: bool = True, noise: float = 0.0005,
             placement: float = 0.002, surface: float = 0.0005, min_markers: int = 4,
             max_condition: float = 100.0, max_iter: int = 50) -> Registration:
    """Register lab markers to the hand: ``x_hand = R x_lab + t``; returns ``(R, t, rms)``.

    Parameters
    ----------
    points : (k, 3) lab positions of the model's markers in its order (m; NaN = not seen),
        e.g. the mean over a trial's rest frames.
    model : a :class:`MarkerModel`, or (k, 3) marker positions in the hand's frame (then only
        the rigid fit runs: there is no surface).
    rest : node positions the hand has while the points were recorded (default: the
        undeformed mesh; the simulator's rest equilibrium under gravity is better).
    icp : after the rigid fit, refine by ICP against the hand's surface: each foam marker's
        distance from the surface (closest point, point-to-plane) must equal its height, as
        well as the capture noise (``noise``, m) and the model's surface (``surface``, m: how
        far the mesh may be from the real foam) allow; along the surface it is held to its
        model place only as well as it was placed there (``placement``, m); platform markers
        are held to their places (``noise``). This is the maximum-likelihood fit when markers
        sit ``height`` off the surface but may be stuck on a few mm off their spot.
    min_markers : refuse fewer visible markers (a rigid fit needs 3 not on a line).
    max_condition : refuse a marker set whose rigid fit is this badly conditioned (nearly on
        a line: some rotation barely moves the markers).
    max_iter : ICP iterations at most.

    ``rms`` is the RMS distance between the registered markers and where the model puts
    them; see :class:`Registration` for the other figures.

    Example
    -------
    >>> model = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.1, 0.1, 0.1]])
    >>> R_true = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    >>> lab = (model - [1, 2, 0.7]) @ R_true                 # x_hand = R_true x_lab + (1, 2, 0.7)
    >>> R, t, rms = register(lab, model)
    >>> np.allclose(R, R_true), t.round(6).tolist(), rms < 1e-9
    (True, [1.0, 2.0, 0.7], True)
    """
    P = np.asarray(points, dtype=float)
    if isinstance(model, MarkerModel):
        nodes = model.hand.nodes if rest is None else np.asarray(rest, float)
        M = model.positions_at(nodes)
        names = model.names
        on_foam = model.on_surface
    else:
        M = np.asarray(model, dtype=float)
        names = [f"marker {i}" for i in range(len(M))]
        on_foam = np.zeros(len(M), bool)
    if P.shape != M.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be ({len(M)}, 3): one lab position per marker of the model, in "
                         f"its order (NaN for markers not seen), got {P.shape}")
    used = np.isfinite(P).all(axis=1) & np.isfinite(M).all(axis=1)
    min_markers = max(3, int(min_markers))
    if used.sum() < min_markers:
        missing = [n for n, u in zip(names, used) if not u]
        raise ValueError(f"registration needs at least {min_markers} visible markers, {int(used.sum())} of "
                         f"{len(M)} are seen (not seen: {', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}); "
                         f"register on frames where more markers are visible (the trial's rest frames)")
    cond = _rigid_condition(M[used])
    if not cond <= max_condition:
        raise ValueError(f"the {int(used.sum())} visible markers are nearly on a line (condition number "
                         f"{cond:.3g} > max_condition={max_condition:g}): a rotation about that line is not "
                         f"determined; add markers off the line (e.g. on the platform)")
    R, t = kabsch(P[used], M[used])
    R0, t0 = R.copy(), t.copy()
    iterations = 0
    mesh = None
    if icp and isinstance(model, MarkerModel) and (on_foam & used).any():
        mesh = trimesh.Trimesh(nodes, model.hand.faces, process=False)
        R, t, iterations = _icp(P, M, used, on_foam, model._heights, mesh, R, t, noise, placement, surface,
                                max_iter)
    Y = P @ R.T + t
    resid = np.full(len(M), np.nan)
    resid[used] = np.linalg.norm(Y[used] - M[used], axis=1)
    rms = float(np.sqrt(np.mean(resid[used] ** 2)))
    surf_rms = surf_bare = math.nan
    if isinstance(model, MarkerModel) and (on_foam & used).any():
        mesh = mesh or trimesh.Trimesh(nodes, model.hand.faces, process=False)
        sel = on_foam & used
        q, dist, face = trimesh.proximity.closest_point(mesh, Y[sel])
        signed = np.einsum("ij,ij->i", Y[sel] - q, mesh.face_normals[face])
        surf_rms = float(np.sqrt(np.mean((signed - model._heights[sel]) ** 2)))
        surf_bare = float(np.sqrt(np.mean(dist ** 2)))
    return Registration(R, t, rms, used=used, residuals=resid, surface_rms=surf_rms,
                        surface_rms_ignoring_height=surf_bare, condition=cond, iterations=iterations,
                        kabsch=(R0, t0), names=list(names))


def _icp(P, M, used, on_foam, heights, mesh, R, t, noise, placement, surface, max_iter):
    """Gauss-Newton ICP: point-to-plane for foam markers (plus their tangential distance
    from the model place, weighted by the placement uncertainty), point-to-point for the
    platform. Small rotations about the markers' centroid; correspondences re-found each
    iteration."""
    idx = np.nonzero(used)[0]
    foam = on_foam[idx]
    w_p = 1.0 / noise
    w_n = 1.0 / math.sqrt(noise ** 2 + surface ** 2)
    w_t = 1.0 / math.sqrt(noise ** 2 + placement ** 2)
    it = 0
    for it in range(1, max_iter + 1):
        Y = P[idx] @ R.T + t
        c = Y.mean(axis=0)
        L = np.sqrt(((Y - c) ** 2).sum(axis=1).mean()) or 1.0
        rows, res = [], []
        if foam.any():
            q, _, face = trimesh.proximity.closest_point(mesh, Y[foam])
            n = mesh.face_normals[face]
        fi = 0
        for j, y in enumerate(Y):
            r = y - c
            # d(y)/d(omega, tau) for y' = c + exp(omega)(y - c) + tau, omega scaled by L
            Jy = np.hstack([np.array([[0, r[2], -r[1]], [-r[2], 0, r[0]], [r[1], -r[0], 0]]) / L, np.eye(3)])
            e = y - M[idx[j]]
            if foam[j]:
                nj = n[fi]
                rows.append(w_n * (nj @ Jy))
                res.append(w_n * (nj @ (y - q[fi]) - heights[idx[j]]))
                T = np.eye(3) - np.outer(nj, nj)
                rows.extend(w_t * (T @ Jy))
                res.extend(w_t * (T @ e))
                fi += 1
            else:
                rows.extend(w_p * Jy)
                res.extend(w_p * e)
        J, r = np.asarray(rows), np.asarray(res)
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        omega, tau = step[:3] / L, step[3:]
        dR = Rotation.from_rotvec(omega).as_matrix()
        R = dR @ R
        t = dR @ (t - c) + c + tau
        if np.linalg.norm(omega) * L + np.linalg.norm(tau) < 1e-10:
            break
    return R, t, it
