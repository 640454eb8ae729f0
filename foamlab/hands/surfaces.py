"""Smooth hand surfaces from signed distance functions (SDFs) of rounded primitives.

An organic shape (a palm, phalanges with narrower joints, a thenar pad) is the smooth
union of simple SDFs; :func:`surface_from_sdf` extracts its zero level set with
manifold3d's marching tetrahedra and then relaxes the triangles (each vertex moves toward
the mean of its neighbours within the surface and is projected back onto the level set),
so that TetGen gets well-shaped triangles of about the requested edge length. Marching
tetrahedra alone leaves slivers (smallest angle 0.2 degrees at 6.5 mm on the
anthropomorphic hand, 1st percentile 17.6 degrees; TetGen then refines such a surface
into several times the nodes); relaxed, the smallest angle is 10.3 degrees and the 1st
percentile 27.3.

Conventions: SDFs take a point (x, y, z) in metres and return the signed distance in
metres, negative inside. Primitives are plain callables, so they compose with
:func:`smooth_union` and :func:`cut_below`.

Example
-------
>>> ball = sphere((0.0, 0.0, 0.02), 0.02)
>>> s = surface_from_sdf(cut_below(ball, 0.0), [(-0.03, -0.03, -0.001), (0.03, 0.03, 0.05)], 0.004)
>>> s.is_watertight, bool(abs(s.bounds[0, 2]) < 1e-9)
(True, True)
"""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import trimesh
import manifold3d as mf

__all__ = ["sphere", "ellipsoid", "rounded_box", "finger", "smooth_union", "cut_below",
           "surface_from_sdf"]


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def sphere(center, radius):
    """SDF of a ball."""
    cx, cy, cz = (float(c) for c in center)
    r = float(radius)
    return lambda x, y, z: math.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) - r


def ellipsoid(center, radii):
    """Approximate SDF of an axis-aligned ellipsoid (exact on its surface)."""
    cx, cy, cz = (float(c) for c in center)
    a, b, c = (float(r) for r in radii)
    scale = min(a, b, c)
    return lambda x, y, z: (math.sqrt(((x - cx) / a) ** 2 + ((y - cy) / b) ** 2 + ((z - cz) / c) ** 2)
                            - 1.0) * scale


def rounded_box(center, half_sizes, radius):
    """SDF of an axis-aligned box with edges rounded to ``radius``."""
    cx, cy, cz = (float(c) for c in center)
    hx, hy, hz = (float(h) - radius for h in half_sizes)

    def f(x, y, z):
        qx, qy, qz = abs(x - cx) - hx, abs(y - cy) - hy, abs(z - cz) - hz
        outside = math.sqrt(max(qx, 0.0) ** 2 + max(qy, 0.0) ** 2 + max(qz, 0.0) ** 2)
        return outside + min(max(qx, qy, qz), 0.0) - radius
    return f


def finger(base, axis, lengths, radii, palm=(0.0, 1.0, 0.0), flatness=0.84, neck=0.16,
           neck_width=0.0045, base_neck=0.006, base_neck_depth=None):
    """SDF of a finger: a tapered, rounded-tip rod from ``base`` along ``axis`` whose
    phalanges (``lengths``, base to tip, m) meet at joints where it narrows by ``neck``
    (a fraction of the radius, over about ``neck_width`` m): the foam bends there.
    ``radii`` = (at the base, at the tip); the cross-section is an ellipse
    ``flatness`` times as deep (along ``palm``, the flexion side) as it is wide. A neck
    ``base_neck`` m from the base marks the knuckle (``base_neck_depth``: its own
    narrowing, default ``neck``). Beyond the tip the rod ends in a
    half-ellipsoid; behind the base it continues (hide it in the palm)."""
    b0 = np.asarray(base, float)
    u = _unit(axis)
    n = np.asarray(palm, float)
    n = _unit(n - (n @ u) * u)
    w = np.cross(u, n)
    total = float(sum(lengths))
    joints = [float(base_neck)] + list(np.cumsum(lengths)[:-1])
    depths = [neck if base_neck_depth is None else float(base_neck_depth)] + [neck] * (len(joints) - 1)
    r0, r1 = (float(r) for r in radii)
    (bx, by, bz), (ux, uy, uz), (nx, ny, nz), (wx, wy, wz) = b0, u, n, w

    def f(x, y, z):
        px, py, pz = x - bx, y - by, z - bz
        s = px * ux + py * uy + pz * uz
        if s < -0.03:
            return 1.0            # far behind the base (inside the palm): not this part
        sc = min(max(s, 0.0), total)
        r = r0 + (r1 - r0) * sc / total
        for j, depth in zip(joints, depths):
            t = (sc - j) / neck_width
            r *= 1.0 - depth * math.exp(-t * t)
        pn = (px * nx + py * ny + pz * nz) / flatness
        pw = px * wx + py * wy + pz * wz
        over = max(s - (total - r), 0.0)
        return math.sqrt(pn * pn + pw * pw + over * over) - r
    return f


def smooth_union(parts, blend):
    """The union of SDFs with a fillet about ``blend`` m wide where they meet (the cubic
    smooth minimum, continuous in its first and second derivatives)."""
    parts = list(parts)
    k = float(blend)

    def f(x, y, z):
        d = parts[0](x, y, z)
        for p in parts[1:]:
            e = p(x, y, z)
            h = max(k - abs(d - e), 0.0) / k
            d = min(d, e) - h * h * h * k / 6.0
        return d
    return f


def cut_below(sdf, z0):
    """The shape above the plane z = z0 (a flat wrist, base or mounting face)."""
    z0 = float(z0)

    def f(x, y, z):
        return max(sdf(x, y, z), z0 - z)
    f.uncut, f.cut_z = sdf, z0        # surface_from_sdf relaxes the rest onto the uncut shape
    return f


def _values(sdf, points):
    return np.fromiter((sdf(*p) for p in points), float, len(points))


def _project(sdf, points, iterations=3, h=1e-6):
    """Newton steps of each point onto the zero level set along the SDF's gradient."""
    for _ in range(iterations):
        d = _values(sdf, points)
        g = np.stack([(_values(sdf, points + h * e) - d) / h for e in np.eye(3)], axis=1)
        points = points - (d / np.maximum((g * g).sum(axis=1), 1e-12))[:, None] * g
    return points


def surface_from_sdf(sdf, bounds, edge_length, *, iterations=15, step=0.6):
    """Watertight triangle surface of {sdf < 0} inside ``bounds`` ((lo, hi) corners, m)
    with edges of about ``edge_length`` m, relaxed for TetGen (see the module's text).

    A shape cut flat by :func:`cut_below` keeps its flat face: vertices on it and next
    to it stay put and the others are projected onto the uncut shape, so the relaxation
    cannot fold the crease where the flat face meets the rest."""
    lo, hi = (np.asarray(c, float) for c in bounds)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"bounds must be two corners (lo, hi) of a box, lo < hi, got {bounds!r}")
    if not edge_length > 0:
        raise ValueError(f"edge_length must be a positive length in m, got {edge_length!r}")
    solid = mf.Manifold.level_set(lambda x, y, z: -sdf(x, y, z), [*lo, *hi], float(edge_length))
    if solid.is_empty():
        raise ValueError("the SDF has no inside within bounds")
    mesh = solid.to_mesh()
    V = np.asarray(mesh.vert_properties, float)[:, :3].copy()
    F = np.asarray(mesh.tri_verts, np.int64)
    flat_z = getattr(sdf, "cut_z", None)
    on_surface = getattr(sdf, "uncut", sdf)
    fixed = np.zeros(len(V), bool) if flat_z is None else np.abs(V[:, 2] - flat_z) < 1e-9
    edges = trimesh.Trimesh(V, F, process=False).edges_unique
    A = sp.coo_matrix((np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())),
                      shape=(len(V), len(V))).tocsr()
    degree = np.asarray(A.sum(axis=1)).ravel()
    if fixed.any():
        fixed |= (A @ fixed.astype(float)) > 0      # and their neighbours: the crease's triangles stay
    free = ~fixed
    for _ in range(int(iterations)):
        normals = trimesh.Trimesh(V, F, process=False).vertex_normals
        d = (A @ V) / degree[:, None] - V
        d -= (d * normals).sum(axis=1)[:, None] * normals          # tangential only
        V[free] = _project(on_surface, V[free] + step * d[free])
    out = trimesh.Trimesh(V, F, process=True)
    if not out.is_watertight:
        raise ValueError("the level set is not a closed surface within bounds (does the shape touch "
                         "the bounds, or two parts touch each other?)")
    return out
