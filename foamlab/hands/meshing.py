"""Surface meshes (STL/OBJ, scans, procedural shapes) to quality tet meshes with TetGen.

The input is checked before TetGen ever sees it (holes, winding, units, faces that
cross each other), so that a broken surface gives a clear :class:`ValueError` rather
than a crash deep inside TetGen. TetGen itself runs in a child Python process: should
it still crash (abort, segfault), only that process dies, :func:`tetrahedralize` raises
a :class:`ValueError` saying so, and your session (a Jupyter kernel, say) carries on.
"""
from __future__ import annotations

import atexit
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from foamlab._util import check_extent
from foamlab.model.hand import boundary_faces

__all__ = ["check_surface", "tetrahedralize", "MeshQuality", "mesh_quality", "box_mesh"]

#: Default ``max_volume`` is the enclosed volume divided by this (a few thousand tets).
DEFAULT_TETS = 2000
#: TetGen's own dihedral bound is capped here: above about 20 degrees its refinement
#: runs away (100,000 Steiner points for a cube at 25). Node smoothing does the rest.
_TETGEN_MAX_DIHEDRAL = 15.0
#: Faces closer than this times the surface's size count as touching.
_CONTACT = 1e-6


@dataclass
class MeshQuality:
    """Shape statistics of a tet mesh.

    Example
    -------
    >>> print(MeshQuality(4, 1, 1e-9, 0.61, 70.5, 70.5))
    4 nodes, 1 tets, dihedral angles 70.5..70.5 deg, worst radius-edge ratio 0.61
    """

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


def as_trimesh(surface) -> trimesh.Trimesh:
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
    raise TypeError("surface must be a trimesh.Trimesh, a (vertices, faces) pair or an STL/OBJ path, "
                     f"got {type(surface).__name__}")


def _segments_meet_triangles(p, q, tri, eps):
    """Which segments p-q (k, 3) touch or pass through triangles tri (k, 3, 3) that they do
    not lie in (within ``eps``), and where (k, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    unit = n / np.sqrt(nn)[:, None]
    dp = np.einsum("ij,ij->i", p - a, unit)
    dq = np.einsum("ij,ij->i", q - a, unit)
    apart = ((dp > eps) & (dq > eps)) | ((dp < -eps) & (dq < -eps))
    along = np.abs(dp - dq) <= eps                 # the segment lies in the triangle's plane
    t = np.clip(dp / np.where(along, 1.0, dp - dq), 0.0, 1.0)
    x = p + t[:, None] * (q - p)
    wa = np.einsum("ij,ij->i", np.cross(b - x, c - x), n) / nn
    wb = np.einsum("ij,ij->i", np.cross(c - x, a - x), n) / nn
    inside = (wa >= -1e-9) & (wb >= -1e-9) & (1.0 - wa - wb >= -1e-9)
    return ~apart & ~along & inside, x


def _side(o, u, w):
    """Signed distance of 2-D points w from the lines through o and u (all (k, 2)), + on the left."""
    d = u - o
    return (d[:, 0] * (w[:, 1] - o[:, 1]) - d[:, 1] * (w[:, 0] - o[:, 0])) / np.linalg.norm(d, axis=1)


def _inside_2d(tri, x, eps):
    """Whether 2-D points x (k, 2) lie in the closed triangles tri (k, 3, 2), within eps."""
    sign = np.sign(_side(tri[:, 0], tri[:, 1], tri[:, 2]))
    return np.all([sign * _side(tri[:, e], tri[:, (e + 1) % 3], x) >= -eps for e in range(3)], axis=0)


def _segments_meet_2d(p0, p1, q0, q1, eps):
    """Whether 2-D segments p0-p1 and q0-q1 (all (k, 2)) touch or cross, within eps."""
    a, b = _side(p0, p1, q0), _side(p0, p1, q1)
    c, d = _side(q0, q1, p0), _side(q0, q1, p1)
    apart = ((a > eps) & (b > eps)) | ((a < -eps) & (b < -eps)) | \
        ((c > eps) & (d > eps)) | ((c < -eps) & (d < -eps))
    collinear = ((np.abs(a) <= eps) & (np.abs(b) <= eps)) | ((np.abs(c) <= eps) & (np.abs(d) <= eps))
    length = np.linalg.norm(p1 - p0, axis=1)
    u = (p1 - p0) / length[:, None]
    s, t = np.einsum("ij,ij->i", q0 - p0, u), np.einsum("ij,ij->i", q1 - p0, u)
    overlap = (np.maximum(s, t) >= -eps) & (np.minimum(s, t) <= length + eps)
    return ~apart & (~collinear | overlap)


def _segments_meet_triangles_2d(p, q, tri, eps):
    """Whether 2-D segments p-q (k, 2) touch or enter the closed triangles tri (k, 3, 2)."""
    hit = _inside_2d(tri, p, eps) | _inside_2d(tri, q, eps)
    for e in range(3):
        hit |= _segments_meet_2d(p, q, tri[:, e], tri[:, (e + 1) % 3], eps)
    return hit


def crossing_faces(vertices, faces):
    """Pairs of faces of a surface that pass through or touch each other away from the
    vertices and edges they share: (pairs (k, 2) sorted, points (k, 3) where they meet).

    Candidate pairs come from a k-d tree on the face centroids (two faces can only meet
    when their centroids are closer than the sum of their bounding radii; each pair is
    looked up from its larger face, so a few big faces among many small ones stay cheap),
    then their bounding boxes. Faces that share no vertex meet when one of their six
    edges meets the other face; faces that share one vertex, when the edge opposite it
    does (their common part is a segment from that vertex whose far end lies on one of
    those two edges); faces that share an edge, only when folded flat onto each other.
    Coplanar faces are tested in their plane. Distances under 1e-6 of the surface's size
    count as contact (STL files store float32 coordinates, good to about 6e-8). Not
    detected: an edge lying exactly in the plane of a face it meets, where the faces'
    planes differ (TetGen still runs in a child process for such cases).
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    T = v[f]
    eps = _CONTACT * float(np.ptp(v, axis=0).max())
    centre = T.mean(axis=1)
    radius = np.linalg.norm(T - centre[:, None], axis=2).max(axis=1)
    found = cKDTree(centre).query_ball_point(centre, 2.0 * radius + eps, return_sorted=False)
    counts = np.fromiter(map(len, found), np.int64, len(found))
    i = np.repeat(np.arange(len(f)), counts)
    j = np.concatenate([np.asarray(x, np.int64) for x in found])
    keep = (radius[j] < radius[i]) | ((radius[j] == radius[i]) & (j > i))
    i, j = i[keep], j[keep]
    keep = np.linalg.norm(centre[i] - centre[j], axis=1) <= radius[i] + radius[j] + eps
    lo, hi = T.min(axis=1) - eps, T.max(axis=1) + eps
    keep &= np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    i, j = i[keep], j[keep]

    shared = f[i][:, :, None] == f[j][:, None, :]            # (pairs, corner of i, corner of j)
    n_shared = shared.sum(axis=(1, 2))
    corner_i = shared.any(axis=2).argmax(axis=1)             # a shared corner, if any
    corner_j = shared.any(axis=1).argmax(axis=1)
    normal = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    off_i = np.einsum("pkj,pj->pk", T[j] - T[i, :1], normal[i])   # j's corners off i's plane
    off_j = np.einsum("pkj,pj->pk", T[i] - T[j, :1], normal[j])
    coplanar = (np.abs(off_i).max(axis=1) <= eps) & (np.abs(off_j).max(axis=1) <= eps)
    met = np.zeros(len(i), bool)
    point = (centre[i] + centre[j]) / 2

    def record(rows, hit, x=None):
        first = hit & ~met[rows]
        if x is not None:
            point[rows[first]] = x[first]
        met[rows[first]] = True

    # in 3-D: faces in different planes
    s0 = np.nonzero((n_shared == 0) & ~coplanar)[0]
    for a, b in ((i, j), (j, i)):
        for e in range(3):
            record(s0, *_segments_meet_triangles(T[a[s0], e], T[a[s0], (e + 1) % 3], T[b[s0]], eps))
    s1 = np.nonzero((n_shared == 1) & ~coplanar)[0]
    for a, b, k in ((i, j, corner_i), (j, i, corner_j)):
        record(s1, *_segments_meet_triangles(T[a[s1], (k[s1] + 1) % 3], T[a[s1], (k[s1] + 2) % 3],
                                             T[b[s1]], eps))
    # in 2-D: coplanar faces, projected along the largest component of their normal
    flat = np.nonzero(coplanar & (n_shared < 3))[0]
    if flat.size:
        drop = np.abs(normal[i[flat]]).argmax(axis=1)
        axes = np.array([[1, 2], [0, 2], [0, 1]])[drop][:, None, :]
        P = np.take_along_axis(T[i[flat]], axes, axis=2)
        Q = np.take_along_axis(T[j[flat]], axes, axis=2)
        ns, ki, kj = n_shared[flat], corner_i[flat], corner_j[flat]
        r = np.arange(len(flat))
        hit = np.zeros(len(flat), bool)
        z = ns == 0
        for e in range(3):
            hit[z] |= _segments_meet_triangles_2d(P[z, e], P[z, (e + 1) % 3], Q[z], eps)
            hit[z] |= _inside_2d(P[z], Q[z, e], eps)
        o = ns == 1
        for A, B, k in ((P, Q, ki), (Q, P, kj)):
            hit[o] |= _segments_meet_triangles_2d(A[r[o], (k[o] + 1) % 3], A[r[o], (k[o] + 2) % 3], B[o], eps)
        t = ns == 2                                           # folded flat: far corners on one side
        if t.any():
            lone_i = (~shared[flat[t]].any(axis=2)).argmax(axis=1)
            lone_j = (~shared[flat[t]].any(axis=1)).argmax(axis=1)
            rt = r[t]
            p0, p1 = P[rt, (lone_i + 1) % 3], P[rt, (lone_i + 2) % 3]
            a, b = _side(p0, p1, P[rt, lone_i]), _side(p0, p1, Q[rt, lone_j])
            hit[t] |= ((a > eps) & (b > eps)) | ((a < -eps) & (b < -eps))
        record(flat, hit)
    pairs = np.sort(np.stack([i[met], j[met]], axis=1), axis=1)
    order = np.lexsort(pairs.T[::-1])
    return pairs[order], point[met][order]


def check_surface(surface, *, area_tol: float = 1e-14, scale: float = 1.0,
                  _check_crossings: bool = True) -> trimesh.Trimesh:
    """Validate a closed surface for meshing; returns a cleaned, outward-wound copy in metres.

    Raises ValueError naming the problem: empty, NaN vertices, faces indexing missing
    vertices, a size that suggests other units (over 1 m or under 1 mm across), degenerate
    (zero-area) triangles, holes (not watertight), inconsistent winding, faces that
    pass through each other (self-intersection), zero volume or several parts.

    Parameters
    ----------
    surface : trimesh.Trimesh, (vertices, faces) or path to an STL/OBJ file.
    area_tol : triangles smaller than ``area_tol`` times the squared size count as degenerate.
    scale : factor applied to the coordinates first, e.g. ``scale=1e-3`` for a file in mm.

    Returns
    -------
    trimesh.Trimesh
        The surface in metres, duplicate vertices merged, normals pointing out.

    Example
    -------
    >>> check_surface(trimesh.creation.box((0.01, 0.01, 0.01))).is_watertight
    True
    >>> check_surface(trimesh.creation.box((20.0, 20.0, 20.0)), scale=1e-3).extents
    array([0.02, 0.02, 0.02])
    """
    mesh = as_trimesh(surface)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if len(v) < 4 or len(f) < 4:
        raise ValueError(f"surface is empty or too small to enclose a volume "
                         f"({len(v)} vertices, {len(f)} faces)")
    if not np.all(np.isfinite(v)):
        raise ValueError("surface has NaN or infinite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"surface faces index vertices outside 0..{len(v) - 1}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive factor (e.g. 1e-3 for millimetres), got {scale}")
    used = np.unique(f)
    size = float(np.ptp(v[used] * scale, axis=0).max())
    check_extent(size, scale, what="the surface")
    mesh = trimesh.Trimesh(v * scale, f, process=True)  # merges duplicate vertices
    areas = mesh.area_faces
    degenerate = np.nonzero(areas <= area_tol * size ** 2)[0]
    if degenerate.size:
        raise ValueError(f"surface has {degenerate.size} degenerate (zero-area) triangle(s), "
                         f"e.g. face {degenerate[:5].tolist()}; repair the mesh first")
    if not mesh.is_watertight:
        _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
        if np.any(counts == 1):
            raise ValueError(f"surface is not watertight: {int(np.sum(counts == 1))} boundary edge(s) border "
                             f"holes; close the holes (e.g. trimesh.repair.fill_holes) before meshing")
        raise ValueError(f"surface is not a manifold: {int(np.sum(counts > 2))} edge(s) are shared by more "
                         f"than two faces (two parts touch along an edge or at a point); move the parts "
                         f"apart or union them (e.g. with manifold3d) before meshing")
    if not mesh.is_winding_consistent:
        raise ValueError("surface winding is inconsistent (some faces point inward); "
                         "fix normals (trimesh.repair.fix_normals) before meshing")
    if _check_crossings:
        pairs, points = crossing_faces(mesh.vertices, mesh.faces)
        if len(pairs):
            x, y, z = points[0] * 1e3
            many = (f"{len(pairs)} pairs of faces cross or touch" if len(pairs) > 1
                    else "1 pair of faces crosses or touches")
            raise ValueError(f"surface intersects itself: {many}, e.g. faces {pairs[0, 0]} and {pairs[0, 1]} "
                             f"near ({x:.1f}, {y:.1f}, {z:.1f}) mm; repair the surface (remesh it, or "
                             f"union its overlapping parts, e.g. with manifold3d) before meshing")
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.volume > 1e-12 * size ** 3:
        raise ValueError("surface encloses zero volume")
    if len(mesh.split(only_watertight=False)) > 1:
        raise ValueError("surface has several disconnected parts; mesh one solid at a time")
    return mesh


# --- TetGen in a child process --------------------------------------------------------------

# The child imports numpy and tetgen only (not foamlab: that would cost a second per start).
# Requests and replies are pickles on its stdin and on a copy of its stdout; its own stdout
# and stderr (TetGen's messages, glibc's "malloc(): ..." before an abort) go to a log file.
_CHILD_SOURCE = r"""
import os, pickle, sys
reply = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
requests = sys.stdin.buffer
sys.path[:] = pickle.load(requests)

def tetgen_job(vertices, faces, options):
    import numpy as np
    import tetgen
    nodes, tets = tetgen.TetGen(vertices, faces).tetrahedralize(**options)[:2]
    return np.asarray(nodes, float), np.asarray(tets, np.int64)

while True:
    try:
        job, args = pickle.load(requests)
    except EOFError:
        break
    try:
        result = ("ok", (tetgen_job if job == "tetgen" else job)(*args))
    except Exception as err:
        result = ("error", f"{type(err).__name__}: {err}")
    pickle.dump(result, reply, protocol=pickle.HIGHEST_PROTOCOL)
    reply.flush()
"""


class _ChildCrashed(Exception):
    """The child process died while running a job: exit status and the end of its log."""

    def __init__(self, returncode: int, log: str):
        if returncode < 0:
            try:
                how = f"killed by signal {signal.Signals(-returncode).name}"
            except ValueError:
                how = f"killed by signal {-returncode}"
        else:
            how = f"exit status {returncode}"
        lines = [line.strip() for line in log.splitlines() if line.strip()]
        self.returncode, self.how, self.last_line = returncode, how, lines[-1] if lines else ""
        super().__init__(how + (f": {self.last_line}" if self.last_line else ""))


class _ChildError(Exception):
    """A Python exception inside the child, as 'Type: message'."""


class _Child:
    """One long-lived child Python process running jobs for this one, started on first use.

    Starting it costs about 0.1 s once; a call then costs the pickling of its arguments and
    result. If the child dies in a job, :meth:`call` raises :class:`_ChildCrashed` and the
    next call starts a fresh child. If the caller is interrupted (Ctrl-C, a Jupyter
    interrupt) while the child works, the child is killed rather than left running.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._proc = self._log = self._dir = self._owner = None

    def _start(self):
        self._log = tempfile.TemporaryFile()
        self._dir = tempfile.mkdtemp(prefix="foamlab-tetgen-")  # TetGen may write files there
        env = dict(os.environ, LIBC_FATAL_STDERR_="1")   # glibc: abort messages to stderr, not the tty
        self._proc = subprocess.Popen([sys.executable, "-c", _CHILD_SOURCE], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=self._log, env=env,
                                      cwd=self._dir)
        self._owner = os.getpid()
        pickle.dump([os.path.abspath(p) for p in sys.path], self._proc.stdin)  # '' is our cwd
        self._proc.stdin.flush()

    def _stop(self, kill: bool):
        """End the child (kill it, or close its input and let it finish) and close its files."""
        proc, log, folder = self._proc, self._log, self._dir
        self._proc = self._log = self._dir = None
        if proc is None or self._owner != os.getpid():
            return
        try:
            if kill:
                proc.kill()
            else:
                proc.stdin.close()
            proc.wait(timeout=None if kill else 5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        for stream in (proc.stdin, proc.stdout, log):
            try:
                stream.close()
            except OSError:
                pass
        shutil.rmtree(folder, ignore_errors=True)

    def call(self, job, *args):
        """Run ``job(*args)`` in the child ("tetgen" names its built-in TetGen job)."""
        with self._lock:
            if self._proc is None or self._owner != os.getpid() or self._proc.poll() is not None:
                self._stop(kill=True)
                self._start()
            proc, log = self._proc, self._log
            log_start = os.fstat(log.fileno()).st_size
            try:
                pickle.dump((job, args), proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                proc.stdin.flush()
                status, value = pickle.load(proc.stdout)
            except (EOFError, OSError, pickle.UnpicklingError):
                try:
                    returncode = proc.wait(timeout=10)
                except subprocess.TimeoutExpired:     # alive but talking nonsense
                    proc.kill()
                    returncode = proc.wait()
                log.seek(log_start)
                text = log.read().decode(errors="replace")
                self._stop(kill=True)
                raise _ChildCrashed(returncode, text) from None
            except BaseException:             # interrupted: do not leave TetGen running
                self._stop(kill=True)
                raise
        if status == "error":
            raise _ChildError(value)
        return value

    def close(self):
        with self._lock:
            self._stop(kill=False)


_child = _Child()
atexit.register(_child.close)


def _run_tetgen(vertices, faces, options):
    """TetGen's (nodes, tets) for a surface, computed in the child process."""
    return _child.call("tetgen", np.asarray(vertices, float), np.asarray(faces, np.int32), options)


def tetrahedralize(surface, *, max_volume: float | None = None, min_ratio: float = 1.5,
                   min_dihedral: float = 10.0, scale: float = 1.0, open_slivers: bool = True,
                   _check_crossings: bool = True):
    """Quality tet mesh of a closed surface: (nodes (n, 3), tets (m, 4), MeshQuality).

    The surface is checked first (:func:`check_surface`). TetGen then meshes it in a child
    process, refining to ``max_volume`` and ``min_ratio``; afterwards the nodes of tets with
    a dihedral angle under ``min_dihedral`` are moved to open those angles up (interior
    nodes freely, surface nodes only within flat parts of the surface, so the shape stays
    exactly the same). A :class:`UserWarning` names the bound and the angle reached when
    it cannot be met.

    Parameters
    ----------
    surface : trimesh.Trimesh, (vertices, faces) or path to an STL/OBJ file, in metres
        (or in other units, with ``scale``).
    max_volume : largest tet volume in m^3; None: the enclosed volume / 2000, which gives
        a few thousand tets (more where the surface triangles are small).
    min_ratio : TetGen's radius-edge quality bound (-q), > 1; TetGen aims for it but may
        exceed it next to sharp features of the surface.
    min_dihedral : smallest dihedral angle wanted, degrees, in [0, 70) (0: no bound); up to
        about 20 degrees is usually met.
    scale : factor applied to the surface's coordinates first (1e-3 for a file in mm).
    open_slivers : move nodes to open dihedral angles under ``min_dihedral`` (False: keep
        TetGen's nodes as they are, as the shipped four-finger hand was made).

    Returns
    -------
    nodes : (n, 3) float array, metres.
    tets : (m, 4) int array, positively oriented.
    quality : MeshQuality of the result.

    Example
    -------
    >>> nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)), max_volume=1e-7)
    >>> q.min_volume > 0, q.min_dihedral_deg >= 10
    (True, True)
    >>> tetrahedralize(trimesh.creation.box((20.0, 20.0, 20.0)), scale=1e-3)[2].n_tets > 500
    True
    """
    import tetgen  # noqa: F401  (fail here, not in the child, when it is missing)

    mesh = check_surface(surface, scale=scale, _check_crossings=_check_crossings)
    if max_volume is None:
        max_volume = float(mesh.volume) / DEFAULT_TETS
    elif not (np.isfinite(max_volume) and max_volume > 0):
        raise ValueError(f"max_volume must be a positive volume in m^3, got {max_volume}")
    if not min_ratio > 1.0:
        raise ValueError(f"min_ratio must be > 1, got {min_ratio}")
    if not 0.0 <= min_dihedral < 70.0:
        raise ValueError(f"min_dihedral must be in [0, 70) degrees (a regular tet has 70.5), "
                         f"got {min_dihedral}")
    options = dict(quality=True, minratio=float(min_ratio),
                   mindihedral=float(min(min_dihedral, _TETGEN_MAX_DIHEDRAL)),
                   maxvolume=float(max_volume), fixedvolume=True, quiet=True)
    try:
        nodes, tets = _run_tetgen(mesh.vertices, mesh.faces, options)
    except _ChildCrashed as err:
        raise ValueError(f"TetGen crashed ({err}) while meshing this surface; this Python session is "
                         f"unaffected. The surface is probably broken in a way check_surface does not "
                         f"detect (faces that touch or nearly coincide, very thin slivers): repair or "
                         f"remesh it, or try other settings (max_volume, min_ratio, min_dihedral)") from None
    except _ChildError as err:  # TetGen reports self-intersections this way
        raise ValueError(f"TetGen could not mesh this surface ({err}); it may intersect itself") from None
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
    if min_dihedral > 0 and open_slivers:
        nodes = _open_small_dihedrals(nodes, tets, min_dihedral, max_volume)
    quality = mesh_quality(nodes, tets)
    if quality.min_volume <= 1e-12 * np.ptp(nodes, axis=0).max() ** 3:
        raise ValueError("meshing produced degenerate tets; refine or repair the surface")
    if quality.min_dihedral_deg < min_dihedral and open_slivers:
        below = int((dihedral_angles(nodes[tets]).min(axis=1) < min_dihedral).sum())
        warnings.warn(f"min_dihedral={min_dihedral:g} deg could not be met: the smallest dihedral angle "
                      f"reached is {quality.min_dihedral_deg:.1f} deg ({below} of {len(tets)} tets "
                      f"below the bound); slivers whose corners all lie on edges, corners or curved parts of "
                      f"the surface cannot be opened up without changing its shape",
                      UserWarning, stacklevel=2)
    return nodes, tets, quality


# --- sliver removal by node smoothing -------------------------------------------------------

_DIRECTIONS = np.random.default_rng(0).normal(size=(48, 3))
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)
_STEPS = np.array([0.2, 0.08, 0.03, 0.01])     # times the node's mean distance to its tets' far corners


def _open_small_dihedrals(nodes, tets, target, max_volume, sweeps=10):
    """Nodes moved so that tets with a dihedral angle under ``target`` degrees improve.

    Each node of such a tet that may move tries 192 nearby positions (48 fixed directions,
    4 step lengths) and takes the one that most raises the smallest dihedral angle of the
    tets around it, keeping them positive, no larger than ``max_volume`` (or than they are,
    if larger) and no worse in radius-edge ratio than the mesh's worst (likewise). Interior
    nodes move freely; a surface node moves only within the plane of its surface faces
    when they are all coplanar; nodes on edges, corners and curved parts of the surface
    stay, so the surface is unchanged. Sweeps repeat until the bound is met, the total
    shortfall stops falling by 1 %, or ``sweeps`` is reached. Deterministic.
    """
    nodes = np.array(nodes, float)
    n = len(nodes)
    surface = boundary_faces(tets)
    corners = nodes[surface]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    corner, face = surface.ravel(), np.repeat(np.arange(len(surface)), 3)
    plane = np.zeros((n, 3))
    plane[corner] = normal[face]                   # one of each surface node's face normals
    bent = np.zeros(n, bool)
    bent[corner[np.abs(np.einsum("ij,ij->i", normal[face], plane[corner])) < 1 - 1e-9]] = True
    on_surface = np.zeros(n, bool)
    on_surface[corner] = True
    flat = on_surface & ~bent
    movable = ~on_surface | flat
    order = np.argsort(tets.ravel(), kind="stable")
    tet_of = order // 4                            # node -> its tets, in CSR form
    start = np.searchsorted(tets.ravel()[order], np.arange(n + 1))
    worst_ratio = radius_edge_ratio(nodes[tets]).max()
    deficit = np.inf
    for _ in range(sweeps):
        worst = dihedral_angles(nodes[tets]).min(axis=1)
        now = float(np.clip(target - worst, 0, None).sum())
        if now == 0 or now > 0.99 * deficit:
            break
        deficit = now
        bad = np.unique(tets[worst < target])
        for v in bad[movable[bad]]:
            around = tet_of[start[v]:start[v + 1]]
            X = nodes[tets[around]]
            mine = tets[around] == v
            current = dihedral_angles(X).min()
            reach = np.linalg.norm(X - nodes[v], axis=2).max(axis=1).mean()
            d = _DIRECTIONS - np.outer(_DIRECTIONS @ plane[v], plane[v]) if flat[v] else _DIRECTIONS
            trial = nodes[v] + (_STEPS[:, None, None] * reach * d).reshape(-1, 3)
            XX = np.repeat(X[None], len(trial), axis=0)
            XX[:, mine] = trial[:, None, :]
            vol = _volumes_of(XX)
            ok = np.all((vol > 0) & (vol <= np.maximum(max_volume, _volumes_of(X))), axis=1)
            score = np.where(ok, dihedral_angles(XX).min(axis=(1, 2)), -np.inf)
            ratio_cap = np.maximum(worst_ratio, radius_edge_ratio(X))
            for best in np.argsort(-score)[:8]:          # the best that keeps radius-edge ratios
                if not score[best] > current + 1e-9:
                    break
                if np.all(radius_edge_ratio(XX[best]) <= ratio_cap):
                    nodes[v] = trial[best]
                    break
    return nodes


def _volumes_of(X):
    """Signed volumes of tets given by their corners X (..., 4, 3)."""
    e = X[..., 1:, :] - X[..., :1, :]
    return np.einsum("...i,...i->...", e[..., 0, :], np.cross(e[..., 1, :], e[..., 2, :])) / 6.0


def _volumes(nodes, tets):
    return _volumes_of(nodes[tets])


_EDGES = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def radius_edge_ratio(X):
    """Circumradius / shortest edge (...,) of tets given by their corners X (..., 4, 3)."""
    edges = np.stack([np.linalg.norm(X[..., j, :] - X[..., i, :], axis=-1) for i, j in _EDGES], axis=-1)
    # circumradius: R = sqrt((aA+bB+cC)(aA+bB-cC)(aA-bB+cC)(-aA+bB+cC)) / (24 V)
    a, b, c = edges[..., 0] * edges[..., 5], edges[..., 1] * edges[..., 4], edges[..., 2] * edges[..., 3]
    prod = np.clip((a + b + c) * (a + b - c) * (a - b + c) * (-a + b + c), 0, None)
    R = np.sqrt(prod) / (24.0 * np.maximum(np.abs(_volumes_of(X)), 1e-300))
    return R / edges.min(axis=-1)


def dihedral_angles(X):
    """Dihedral angles (..., 6) in degrees of tets given by their corners X (..., 4, 3), at
    edges (0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)."""
    normals = []
    for k, f in enumerate([(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]):   # face opposite corner k
        n = np.cross(X[..., f[1], :] - X[..., f[0], :], X[..., f[2], :] - X[..., f[0], :])
        inward = X[..., k, :] - X[..., f[0], :]
        n = n * -np.sign(np.einsum("...i,...i->...", n, inward))[..., None]
        normals.append(n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300))
    angles = []
    for i, j in _EDGES:  # the angle at edge (i, j) is between the faces opposite the other two corners
        k, m = [q for q in range(4) if q not in (i, j)]
        cosang = -np.einsum("...i,...i->...", normals[k], normals[m])
        angles.append(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    return np.stack(angles, axis=-1)


def mesh_quality(nodes, tets) -> MeshQuality:
    """Volumes, radius-edge ratios and dihedral angles of a tet mesh.

    Example
    -------
    >>> nodes, tets = box_mesh((0.01, 0.01, 0.01), (1, 1, 1))
    >>> q = mesh_quality(nodes, tets)
    >>> q.n_tets, round(q.min_dihedral_deg, 1), round(q.max_dihedral_deg, 1)
    (6, 45.0, 90.0)
    """
    nodes, tets = np.asarray(nodes, float), np.asarray(tets)
    X = nodes[tets]
    vol = np.abs(_volumes_of(X))
    angles = dihedral_angles(X)
    return MeshQuality(len(nodes), len(tets), float(vol.min()), float(radius_edge_ratio(X).max()),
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
