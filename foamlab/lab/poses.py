"""Pose sets: the robot poses an operator imitates during data collection (paper Sec. IV).

- :class:`PoseSet`: random activations, finger oppositions, grasps, one finger at a
  time, and task poses you add, with ``coverage`` of the activation space (how far a
  random activation vector lies from the nearest pose: lower covers the space better).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from foamlab._util import whole
from foamlab.model.activations import check_activations

__all__ = ["PoseSet"]


@dataclass
class PoseSet:
    """Robot poses to imitate: activations (n, n_tendons) in [0, 1], a label and a kind
    ("random", "opposition", "grasp", "one-finger", "task") for each.

    Example
    -------
    >>> names = ["f1_flexor", "f1_extensor", "f2_flexor", "f2_extensor"]
    >>> ps = PoseSet.one_finger_at_a_time(names)
    >>> len(ps), ps.kinds[0]
    (4, 'one-finger')
    """

    activations: np.ndarray
    labels: list
    kinds: list
    tendon_names: tuple = ()

    def __post_init__(self):
        self.tendon_names = tuple(self.tendon_names)
        self.activations = check_activations(np.atleast_2d(self.activations), len(self.tendon_names) or None,
                                             self.tendon_names or None, "pose activations", ndim=2)
        if not (len(self.labels) == len(self.kinds) == len(self.activations)):
            raise ValueError("one label and one kind per pose")
        self.labels, self.kinds = list(self.labels), list(self.kinds)

    def __len__(self):
        return len(self.activations)

    def __add__(self, other):
        if self.tendon_names and other.tendon_names and self.tendon_names != other.tendon_names:
            raise ValueError("pose sets for different tendons cannot be joined")
        return PoseSet(np.vstack([self.activations, other.activations]), self.labels + other.labels,
                       self.kinds + other.kinds, self.tendon_names or other.tendon_names)

    def add(self, activations, label, kind="task"):
        """Add a pose (e.g. a task-specific one); returns self."""
        a = np.asarray(activations, float).reshape(1, -1)
        if self.activations.size and a.shape[1] != self.activations.shape[1]:
            raise ValueError(f"a pose needs {self.activations.shape[1]} activations, got {a.shape[1]}")
        joined = self + PoseSet(a, [label], [kind], self.tendon_names)
        self.activations, self.labels, self.kinds = joined.activations, joined.labels, joined.kinds
        return self

    # ------------------------------------------------------------- builders
    @staticmethod
    def _fingers(names):
        fingers = {}
        for i, n in enumerate(names):
            finger = n.split("_")[0]
            fingers.setdefault(finger, {})[n[len(finger) + 1:]] = i
        return fingers

    @classmethod
    def random(cls, tendon_names, n, high=1.0, seed=0):
        n = whole(n, "n", what=" (poses to draw)")
        rng = np.random.default_rng(seed)
        A = high * rng.random((int(n), len(tendon_names)))
        return cls(A, [f"random {i}" for i in range(int(n))], ["random"] * int(n), tendon_names)

    @classmethod
    def one_finger_at_a_time(cls, tendon_names, levels=(0.3, 0.6)):
        """Each flexor (or any tendon, if none is named so) alone at each level: the
        pose set the paper found to generalise badly to coupled motions."""
        idx = [i for i, n in enumerate(tendon_names) if "flexor" in n] or range(len(tendon_names))
        A, labels = [], []
        for i in idx:
            for lv in levels:
                a = np.zeros(len(tendon_names))
                a[i] = lv
                A.append(a)
                labels.append(f"{tendon_names[i]} {lv:.1f}")
        return cls(np.array(A), labels, ["one-finger"] * len(A), tendon_names)

    @classmethod
    def oppositions(cls, tendon_names, level=0.6):
        """The first finger flexed together with each other finger (finger-thumb
        oppositions; the first finger plays the thumb), steered toward it with its
        side tendons where it has them."""
        f = cls._fingers(tendon_names)
        names = list(f)
        if len(names) < 2 or "flexor" not in f[names[0]]:
            return cls(np.zeros((0, len(tendon_names))), [], [], tendon_names)
        A, labels = [], []
        for k, other in enumerate(names[1:]):
            if "flexor" not in f[other]:
                continue
            a = np.zeros(len(tendon_names))
            a[f[names[0]]["flexor"]] = level
            a[f[other]["flexor"]] = level
            side = "left" if k < (len(names) - 1) / 2 else "right"
            if side in f[names[0]]:
                a[f[names[0]][side]] = 0.3
            A.append(a)
            labels.append(f"{names[0]}-{other} opposition")
        return cls(np.array(A), labels, ["opposition"] * len(A), tendon_names)

    @classmethod
    def grasps(cls, tendon_names):
        """Power grasp (every flexor), precision pinch (first two fingers), a hook
        (all but the first), and an open hand (every extensor)."""
        f = cls._fingers(tendon_names)
        names = list(f)
        flex = [f[n]["flexor"] for n in names if "flexor" in f[n]]
        ext = [f[n]["extensor"] for n in names if "extensor" in f[n]]
        poses = []
        for label, idx, lv in (("power grasp", flex, 0.7), ("precision pinch", flex[:2], 0.5),
                               ("hook grasp", flex[1:], 0.6), ("open hand", ext, 0.4)):
            if idx:
                a = np.zeros(len(tendon_names))
                a[idx] = lv
                poses.append((label, a))
        return cls(np.array([p[1] for p in poses]).reshape(-1, len(tendon_names)),
                   [p[0] for p in poses], ["grasp"] * len(poses), tendon_names)

    @classmethod
    def paper_default(cls, tendon_names, n=120, high=0.6, seed=0):
        """As in the paper: oppositions and grasps, filled up with random poses to ``n``."""
        fixed = cls.oppositions(tendon_names) + cls.grasps(tendon_names)
        n = whole(n, "n", len(fixed), f" (this hand's {len(fixed)} oppositions and grasps, filled up with "
                                      f"random poses)")
        return fixed if n == len(fixed) else fixed + cls.random(tendon_names, n - len(fixed), high=high, seed=seed)

    def coverage(self, n_probe=4000, high=1.0, seed=0) -> float:
        """Mean distance from random activation vectors (uniform in [0, high]) to the
        nearest pose of the set: lower means the set covers the space better."""
        probes = high * np.random.default_rng(seed).random((n_probe, self.activations.shape[1]))
        return float(cKDTree(self.activations).query(probes)[0].mean())
