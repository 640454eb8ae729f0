"""Surface meshes (STL/OBJ, scans, procedural shapes) to quality tet meshes with TetGen.

The input is checked before TetGen ever sees it, so that a broken surface gives a
clear :class:`ValueError` rather than a crash deep inside TetGen.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["check_surface", "tetrahedralize", "MeshQuality", "mesh_quality", "box_mesh"]


@dataclass
class MeshQuality:
    """Shape statistics of a tet mesh."""

    n_nodes: int
    n_tets: int
    min_volume: float          # m^3
    max_radius_edge: float     # circumradius / shortest edge (1 / sqrt(6) * 3 = 0.61 is ideal)
    min_dihedral_deg: float
    max_dihedral_deg: float

    def __str__(self):
        return (f"{self.n_nodes} nodes, {self.n_tets} tets, dihedral angles "
                f"{self.min_dihedral_deg:.1f}..{self.max_dihedral_deg:.1f} deg, "
                f"worst radius-edge ratio {self.max_radius_edge:.2f}")


def _as_trimesh(surface) -> trimesh.Trimesh:
    if isinstance(surface, (str, Path)):
        path = Path(surface)
        if not path.exists():
            raise ValueError(f"surface file {path} does not exist")
        loaded = trimesh.load(path, force="mesh", process=False)
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise ValueError(f"{path} holds no triangle mesh")
        return loaded
    if isinstance(surface, trimesh.Trimesh):
        return surface.copy()
    if isinstance(surface, tuple) and len(surface) == 2:
        vertices, faces = surface
        vertices = np.asarray(vertices, float)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"surface vertices must be (n, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"surface faces must be (m, 3) triangles, got {faces.shape}")
        return trimesh.Trimesh(vertices, faces, process=False)
    raise ValueError("surface must be a trimesh.Trimesh, a (vertices, faces) pair or an STL/OBJ path, "
                     f"got {type(surface).__name__}")


def check_surface(surface, *, area_tol: float = 1e-14) -> trimesh.Trimesh:
    """Validate a closed surface for meshing; returns a cleaned, outward-wound copy.

    Raises ValueError naming the problem: empty, NaN vertices, faces indexing missing
    vertices, degenerate (zero-area) triangles, holes (not watertight), inconsistent
    winding, self-overlapping or zero volume.

    Example
    -------
    >>> check_surface(trimesh.creation.box((0.01, 0.01, 0.01))).is_watertight
    True
    """
    mesh = _as_trimesh(surface)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) < 4 or len(f) < 4:
        raise ValueError(f"surface is empty or too small to enclose a volume "
                         f"({len(v)} vertices, {len(f)} faces)")
    if not np.all(np.isfinite(v)):
        raise ValueError("surface has NaN or infinite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"surface faces index vertices outside 0..{len(v) - 1}")
    mesh = trimesh.Trimesh(v, f, process=True)  # merges duplicate vertices
    scale = float(np.ptp(mesh.vertices, axis=0).max())
    areas = mesh.area_faces
    degenerate = np.nonzero(areas <= area_tol * scale ** 2)[0]
    if degenerate.size:
        raise ValueError(f"surface has {degenerate.size} degenerate (zero-area) triangle(s), "
                         f"e.g. face {degenerate[:5].tolist()}; repair the mesh first")
    if not mesh.is_watertight:
        edges = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
        raise ValueError(f"surface is not watertight: {len(edges)} boundary edge(s) border holes; "
                         f"close the holes (e.g. trimesh.repair.fill_holes) before meshing")
    if not mesh.is_winding_consistent:
        raise ValueError("surface winding is inconsistent (some faces point inward); "
                         "fix normals (trimesh.repair.fix_normals) before meshing")
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.volume > 1e-12 * scale ** 3:
        raise ValueError("surface encloses zero volume")
    if len(mesh.split(only_watertight=False)) > 1:
        raise ValueError("surface has several disconnected parts; mesh one solid at a time")
    return mesh


def tetrahedralize(surface, *, max_volume: float | None = None, min_ratio: float = 1.5,
                   min_dihedral: float = 10.0):
    """Quality tet mesh of a closed surface: (nodes (n, 3), tets (m, 4), MeshQuality).

    Parameters
    ----------
    surface : trimesh.Trimesh, (vertices, faces) or path to an STL/OBJ file, in metres.
    max_volume : largest tet volume in m^3 (None: TetGen's choice from the surface).
    min_ratio : TetGen's radius-edge quality bound (-q), > 1.
    min_dihedral : smallest dihedral angle TetGen aims for, degrees.

    Example
    -------
    >>> nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)), max_volume=1e-7)
    >>> q.min_volume > 0
    True
    """
    import tetgen

    mesh = check_surface(surface)
    if max_volume is not None and not (np.isfinite(max_volume) and max_volume > 0):
        raise ValueError(f"max_volume must be a positive volume in m^3, got {max_volume}")
    if not min_ratio > 1.0:
        raise ValueError(f"min_ratio must be > 1, got {min_ratio}")
    tg = tetgen.TetGen(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32))
    try:
        nodes, tets = tg.tetrahedralize(
            quality=True, minratio=min_ratio, mindihedral=min_dihedral,
            maxvolume=-1.0 if max_volume is None else float(max_volume),
            fixedvolume=max_volume is not None, quiet=True)[:2]
    except Exception as err:  # TetGen reports self-intersections this way
        raise ValueError(f"TetGen could not mesh this surface ({err}); it may intersect itself") from err
    nodes = np.asarray(nodes, float)
    tets = np.asarray(tets, np.int64)
    if tets.size == 0:
        raise ValueError("TetGen produced no tetrahedra for this surface")
    used = np.unique(tets)
    if used.size != len(nodes):                      # drop nodes TetGen left unused
        remap = -np.ones(len(nodes), np.int64)
        remap[used] = np.arange(used.size)
        nodes, tets = nodes[used], remap[tets]
    vol = _volumes(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    quality = mesh_quality(nodes, tets)
    if quality.min_volume <= 1e-12 * np.ptp(nodes, axis=0).max() ** 3:
        raise ValueError("meshing produced degenerate tets; refine or repair the surface")
    return nodes, tets, quality


def _volumes(nodes, tets):
    X = nodes[tets]
    e = X[:, 1:] - X[:, :1]
    return np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0


def mesh_quality(nodes, tets) -> MeshQuality:
    """Volumes, radius-edge ratios and dihedral angles of a tet mesh."""
    nodes, tets = np.asarray(nodes, float), np.asarray(tets)
    X = nodes[tets]
    vol = np.abs(_volumes(nodes, tets))
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    edges = np.stack([np.linalg.norm(X[:, j] - X[:, i], axis=1) for i, j in pairs], axis=1)
    # circumradius: R = sqrt((aA+bB+cC)(aA+bB-cC)(aA-bB+cC)(-aA+bB+cC)) / (24 V)
    a, b, c = edges[:, 0] * edges[:, 5], edges[:, 1] * edges[:, 4], edges[:, 2] * edges[:, 3]
    prod = np.clip((a + b + c) * (a + b - c) * (a - b + c) * (-a + b + c), 0, None)
    R = np.sqrt(prod) / (24.0 * np.maximum(vol, 1e-300))
    ratio = R / edges.min(axis=1)
    # dihedral angle at edge (i, j): angle between the normals of the two faces sharing it
    faces = [(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]
    normals = []
    for f in faces:
        n = np.cross(X[:, f[1]] - X[:, f[0]], X[:, f[2]] - X[:, f[0]])
        inward = X[:, ({0, 1, 2, 3} - set(f)).pop()] - X[:, f[0]]
        n *= -np.sign(np.einsum("ij,ij->i", n, inward))[:, None]
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    angles = []
    for i, j in pairs:
        k, m = [q for q in range(4) if q not in (i, j)]
        cosang = -np.einsum("ij,ij->i", normals[k], normals[m])
        angles.append(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    angles = np.stack(angles, axis=1)
    return MeshQuality(len(nodes), len(tets), float(vol.min()), float(ratio.max()),
                       float(angles.min()), float(angles.max()))


def box_mesh(size=(0.1, 0.01, 0.01), divisions=(10, 1, 1), origin=(0.0, 0.0, 0.0)):
    """Structured tet mesh of a box: each cell split into six tets (Kuhn split, so
    neighbouring cells match). Returns (nodes (n, 3), tets (m, 4)), positively oriented.

    Example
    -------
    >>> nodes, tets = box_mesh((0.1, 0.01, 0.01), (10, 1, 1))
    >>> nodes.shape, tets.shape
    ((44, 3), (60, 4))
    """
    nx, ny, nz = (int(d) for d in divisions)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"divisions must be positive integers, got {divisions}")
    size = np.asarray(size, float)
    if size.shape != (3,) or not np.all(size > 0):
        raise ValueError(f"size must be three positive lengths in m, got {size}")
    grid = np.stack(np.meshgrid(np.linspace(0, 1, nx + 1), np.linspace(0, 1, ny + 1),
                                np.linspace(0, 1, nz + 1), indexing="ij"), axis=-1)
    nodes = grid.reshape(-1, 3) * size + np.asarray(origin, float)
    index = np.arange(nodes.shape[0]).reshape(nx + 1, ny + 1, nz + 1)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corner = lambda di, dj, dk: index[i + di, j + dj, k + dk]
    c = [corner(0, 0, 0), corner(1, 0, 0), corner(0, 1, 0), corner(1, 1, 0),
         corner(0, 0, 1), corner(1, 0, 1), corner(0, 1, 1), corner(1, 1, 1)]
    # six tets around the main diagonal c0 -> c7
    paths = [(1, 3), (3, 2), (2, 6), (6, 4), (4, 5), (5, 1)]
    tets = np.concatenate([np.stack([c[0], c[a], c[b], c[7]], axis=1) for a, b in paths])
    vol = _volumes(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return nodes, tets
