"""Tendon points bound into the mesh: what the simulator reads of a routing.

An :class:`Embedding` holds, for every tendon, its points as affine combinations of node
positions, y = sum_j w_j x_j + c, in flat arrays the compiled kernels read
(:mod:`foamlab.sim.fem`). A :class:`foamlab.model.routing.Routing` computes it from its via
points; a hand without a routing has one point per node of its node paths
(:meth:`Embedding.from_node_paths`).

Example
-------
>>> e = Embedding.from_node_paths({"flexor": [3, 5, 8]})
>>> e.n_tendons, e.tendon_nodes(0).tolist()
(1, [3, 5, 8])
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Embedding"]


@dataclass
class Embedding:
    """Tendon points bound into the mesh, flat arrays for the kernels: tendon t has
    points ``point_ptr[t]:point_ptr[t+1]``; point p is sum_j w_j x_j + offsets[p] over
    ``nodes[w_ptr[p]:w_ptr[p+1]]`` with weights ``weights[...]``."""

    point_ptr: np.ndarray
    w_ptr: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    names: list = field(default_factory=list)

    @classmethod
    def from_node_paths(cls, paths: dict) -> "Embedding":
        """Every point on one node, weight 1 (the paper's node-bound tendons)."""
        lists = [np.asarray(p, np.int64) for p in paths.values()]
        nodes = np.concatenate(lists) if lists else np.zeros(0, np.int64)
        return cls(np.concatenate([[0], np.cumsum([len(p) for p in lists])]).astype(np.int64),
                   np.arange(nodes.size + 1, dtype=np.int64), nodes, np.ones(nodes.size),
                   np.zeros((nodes.size, 3)), list(paths))

    @classmethod
    def from_points(cls, names, per_tendon) -> "Embedding":
        """``per_tendon``: for each tendon a list of (nodes, weights, offset) points."""
        point_ptr, w_ptr, nodes, weights, offsets = [0], [0], [], [], []
        for points in per_tendon:
            for n, w, c in points:
                nodes.append(np.asarray(n, np.int64))
                weights.append(np.asarray(w, float))
                offsets.append(np.asarray(c, float))
                w_ptr.append(w_ptr[-1] + len(n))
            point_ptr.append(point_ptr[-1] + len(points))
        cat = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)
        return cls(np.asarray(point_ptr, np.int64), np.asarray(w_ptr, np.int64), cat(nodes, np.int64),
                   cat(weights, float), np.asarray(offsets, float).reshape(-1, 3), list(names))

    @property
    def n_tendons(self) -> int:
        return self.point_ptr.size - 1

    def tendon_nodes(self, t: int) -> np.ndarray:
        """The distinct nodes tendon t pulls on, in first-use order."""
        lo, hi = self.w_ptr[self.point_ptr[t]], self.w_ptr[self.point_ptr[t + 1]]
        nodes = self.nodes[lo:hi]
        _, first = np.unique(nodes, return_index=True)
        return nodes[np.sort(first)]

    def points(self, x, t: int | None = None) -> np.ndarray:
        """Positions (k, 3) of tendon t's points (all tendons' with t=None) at node positions x."""
        x = np.asarray(x, float)
        contrib = self.weights[:, None] * x[self.nodes]
        sums = np.add.reduceat(contrib, self.w_ptr[:-1], axis=0) if self.nodes.size else np.zeros((0, 3))
        y = sums + self.offsets
        if t is None:
            return y
        return y[self.point_ptr[t]:self.point_ptr[t + 1]]

    def lengths(self, x) -> np.ndarray:
        """Rest-frame polyline length of each tendon at node positions x (m)."""
        y = self.points(x)
        seg = np.linalg.norm(np.diff(y, axis=0), axis=1)
        return np.array([seg[self.point_ptr[t]:self.point_ptr[t + 1] - 1].sum()
                         for t in range(self.n_tendons)])

    def local_index(self):
        """For the kernels: ``union_ptr`` (per tendon, into ``union_nodes``) and, for each
        weight, the index of its node in its tendon's distinct-node list."""
        unions, local = [], np.zeros(self.nodes.size, np.int64)
        for t in range(self.n_tendons):
            lo, hi = self.w_ptr[self.point_ptr[t]], self.w_ptr[self.point_ptr[t + 1]]
            u = self.tendon_nodes(t)
            where = {int(n): i for i, n in enumerate(u)}
            local[lo:hi] = [where[int(n)] for n in self.nodes[lo:hi]]
            unions.append(u)
        union_ptr = np.concatenate([[0], np.cumsum([u.size for u in unions])]).astype(np.int64)
        union_nodes = np.concatenate(unions).astype(np.int64) if unions else np.zeros(0, np.int64)
        return union_ptr, union_nodes, local
