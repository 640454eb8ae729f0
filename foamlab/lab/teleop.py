"""The lab bench (paper Sec. IV): pose sets, data-collection sessions, the glove-to-tendon
mapping, teleoperation, and a synthetic operator.

- :class:`PoseSet`: the robot poses an operator imitates (random activations,
  finger oppositions, grasps, one finger at a time, and task poses you add), with
  ``coverage`` of the activation space.
- :class:`Session`: a data-collection session in SQLite (WAL mode). Every recording is
  committed the moment it is taken, so a killed kernel or a pulled cable loses no
  finished sample, and reopening the file resumes where it stopped.
- :func:`collect`: shows each pose on the robot and the virtual hand, waits for the
  operator, records the glove, ``repetitions`` times per pose.
- :class:`GloveMapping`: kernel ridge regression with a linear kernel from glove
  angles to normalised activations, alpha by cross-validation grouped by pose.
- :func:`teleoperate`: glove -> mapping -> servos at a fixed rate, the virtual hand
  mirrored in a background thread; it measures the loop rate and our own time.
- :class:`VirtualOperator`: a documented synthetic operator (no glove recordings ship
  with the paper): person-like, imperfect and noisy. Everything it makes is labelled
  synthetic.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab._util import CommandParser, Pacer, require_file, whole
from foamlab.hands import catalogue as hands
from foamlab.lab.hardware import CALIBRATION_POSES, CyberGlove, CyberGloveEmulator, guided_calibration
from foamlab.lab.hardware.glove import sensor_names
from foamlab.sim.simulator import Simulator

__all__ = ["PoseSet", "Session", "collect", "GloveMapping", "evaluate_mapping", "teleoperate",
           "LoopStats", "VirtualOperator", "synthetic_session", "compare_pose_sets"]


# ----------------------------------------------------------------------- poses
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
        self.activations = np.atleast_2d(np.asarray(self.activations, float))
        if self.activations.size and (not np.all(np.isfinite(self.activations))
                                      or self.activations.min() < 0 or self.activations.max() > 1):
            raise ValueError("pose activations must be finite and within [0, 1]")
        if not (len(self.labels) == len(self.kinds) == len(self.activations)):
            raise ValueError("one label and one kind per pose")
        self.labels, self.kinds = list(self.labels), list(self.kinds)
        self.tendon_names = tuple(self.tendon_names)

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
        from scipy.spatial import cKDTree

        probes = high * np.random.default_rng(seed).random((n_probe, self.activations.shape[1]))
        return float(cKDTree(self.activations).query(probes)[0].mean())


# --------------------------------------------------------------------- storage
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS poses (pose_id INTEGER PRIMARY KEY, label TEXT, kind TEXT,
                                  activations TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS recordings (
    id INTEGER PRIMARY KEY AUTOINCREMENT, pose_id INTEGER NOT NULL REFERENCES poses(pose_id),
    repetition INTEGER NOT NULL, time REAL NOT NULL, raw TEXT NOT NULL, angles TEXT,
    UNIQUE (pose_id, repetition));
"""


_SQLITE_MAGIC = b"SQLite format 3\x00"
_SESSION_REMEDY = ("copy it again from where it came from, or restore a backup (Session.archive "
                   "writes a self-contained copy), or record a new session with Session.create; "
                   "the file was left as it is")


def _check_session_file(path: Path):
    """Refuse, with a message that says what is wrong and what to do, a path that is
    missing, a folder, empty, not SQLite, or cut short; reads the header only."""
    require_file(path, "session database",
                 "to record a new session there, use Session.create(path, poses, sensor_names)")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(100)
    if size == 0:
        raise ValueError(f"{path} is empty (0 bytes), so it is not a foamlab session database (an "
                         f"interrupted copy?): check the path, or {_SESSION_REMEDY}")
    if not head.startswith(_SQLITE_MAGIC):
        raise ValueError(f"{path} is not a SQLite database, so it is not a foamlab session database: "
                         f"check the path (a session is the .sqlite file that Session.create wrote); "
                         f"the file was left as it is")
    page = int.from_bytes(head[16:18], "big") if len(head) >= 18 else 0
    page = 65536 if page == 1 else page
    pages = int.from_bytes(head[28:32], "big") if len(head) == 100 else 0
    header_ok = len(head) == 100 and pages > 0 and head[24:28] == head[92:96]
    wal = Path(str(path) + "-wal")          # committed pages may still wait in the WAL file
    wal_pending = wal.exists() and wal.stat().st_size > 0
    if len(head) < 100 or (header_ok and not wal_pending and size < pages * page):
        expected = f"its header says {pages * page}" if header_ok else "a SQLite header alone has 100"
        raise ValueError(f"{path} is truncated: it has {size} bytes, {expected} (an interrupted copy "
                         f"or download?): {_SESSION_REMEDY}")


def _read_session_meta(con, path: Path):
    """The session's meta table and number of poses; ValueError (naming the file) for a
    SQLite database that is not a session or is damaged."""
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        missing = [t for t in ("meta", "poses", "recordings") if t not in tables]
        if missing:
            tables = f"table{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
            raise ValueError(f"{path} is not a foamlab session database (it is a SQLite database "
                             f"without the {tables}): check the path (a session is the .sqlite file "
                             f"that Session.create wrote); the file was left as it is")
        meta = dict(con.execute("SELECT key, value FROM meta"))
        if meta.get("format") != "foamlab-session":
            raise ValueError(f"{path} is not a foamlab session database (it is a SQLite database "
                             f"whose meta table does not say format = foamlab-session): check the path; "
                             f"the file was left as it is")
        problems = [r[0] for r in con.execute("PRAGMA quick_check(5)")]
        if problems != ["ok"]:
            raise sqlite3.DatabaseError("; ".join(problems))
        n_poses = con.execute("SELECT COUNT(*) FROM poses").fetchone()[0]
    except sqlite3.OperationalError as err:        # locked, unreadable: not the file's content
        raise sqlite3.OperationalError(f"cannot read the session {path}: {err}") from err
    except sqlite3.DatabaseError as err:
        raise ValueError(f"{path} is a damaged or truncated foamlab session database (SQLite: {err}): "
                         f"{_SESSION_REMEDY}") from None
    return meta, int(n_poses)


class Session:
    """A data-collection session stored in one SQLite file (WAL mode, full sync).

    ``Session.create(path, poses, ...)`` starts one; ``Session(path)`` reopens it
    (resuming). ``todo()`` lists the (pose, repetition) pairs still to record;
    ``record`` commits one recording at once.

    Example
    -------
    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "s.sqlite")
    >>> poses = PoseSet.random(["a", "b"], 2, seed=0)
    >>> s = Session.create(path, poses, sensor_names=["s0", "s1"], repetitions=2)
    >>> s.record(0, 0, [10, 20], [0.1, 0.2]); len(s.todo())
    3
    """

    def __init__(self, path, readonly=False):
        self.path, self.readonly = Path(path), bool(readonly)
        _check_session_file(self.path)            # before SQLite touches the file
        target = self.path.resolve().as_uri() + "?mode=ro" if readonly else str(self.path)
        con = sqlite3.connect(target, timeout=10.0, isolation_level=None, check_same_thread=False,
                              uri=readonly)
        try:
            meta, self._n_poses = _read_session_meta(con, self.path)
            try:
                self.metadata = json.loads(meta["metadata"])
                self.repetitions = int(meta["repetitions"])
                self.tendon_names = tuple(json.loads(meta["tendon_names"]))
                self.sensor_names = tuple(json.loads(meta["sensor_names"]))
            except (KeyError, ValueError, TypeError) as err:
                raise ValueError(f"{self.path} is a damaged foamlab session database (its meta table "
                                 f"has a missing or invalid entry: {err}): {_SESSION_REMEDY}") from None
            if not readonly:                      # only now, for a file known to be a session
                con.execute("PRAGMA journal_mode=WAL")
                con.execute("PRAGMA synchronous=FULL")
        except BaseException:
            con.close()
            raise
        self._con = con

    @classmethod
    def create(cls, path, poses: PoseSet, sensor_names, repetitions=5, metadata=None):
        path = Path(path)
        if path.exists():
            raise ValueError(f"{path} already exists: open it with Session(path) to resume, or "
                             f"choose a new file")
        if int(repetitions) < 1:
            raise ValueError(f"repetitions must be >= 1, got {repetitions}")
        if len(poses) == 0:
            raise ValueError("a session needs at least one pose")
        path.parent.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(path, isolation_level=None)
        con.execute("PRAGMA journal_mode=WAL")
        con.executescript(_SCHEMA)
        meta = {"format": "foamlab-session", "version": "1", "repetitions": str(int(repetitions)),
                "tendon_names": json.dumps(list(poses.tendon_names)),
                "sensor_names": json.dumps(list(sensor_names)),
                "metadata": json.dumps({"created": time.strftime("%Y-%m-%dT%H:%M:%S"), **(metadata or {})})}
        with con:
            con.execute("BEGIN")
            con.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
            con.executemany("INSERT INTO poses VALUES (?, ?, ?, ?)",
                            [(i, poses.labels[i], poses.kinds[i], json.dumps(poses.activations[i].tolist()))
                             for i in range(len(poses))])
        con.close()
        return cls(path)

    def close(self):
        self._con.close()

    def archive(self, path):
        """Write a self-contained copy (no WAL side files), e.g. to ship or share."""
        path = Path(path)
        if path.exists():
            raise ValueError(f"{path} exists; choose a new file")
        if not path.parent.is_dir():
            raise FileNotFoundError(f"cannot archive to {path}: the folder {path.parent} does not exist; "
                                    f"create it first or check the path")
        dest = sqlite3.connect(path)
        self._con.backup(dest)
        dest.execute("PRAGMA journal_mode=DELETE")
        dest.close()
        return path

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -------------------------------------------------------------- content
    def poses(self) -> PoseSet:
        rows = self._con.execute("SELECT label, kind, activations FROM poses ORDER BY pose_id").fetchall()
        return PoseSet(np.array([json.loads(r[2]) for r in rows]), [r[0] for r in rows],
                       [r[1] for r in rows], self.tendon_names)

    def todo(self) -> list:
        n = self._con.execute("SELECT COUNT(*) FROM poses").fetchone()[0]
        done = set(self._con.execute("SELECT pose_id, repetition FROM recordings"))
        return [(p, r) for r in range(self.repetitions) for p in range(n) if (p, r) not in done]

    def n_recorded(self) -> int:
        return self._con.execute("SELECT COUNT(*) FROM recordings").fetchone()[0]

    def record(self, pose_id, repetition, raw, angles=None):
        """Store one recording and commit it before returning."""
        if self.readonly:
            raise ValueError(f"{self.path} is open read-only (a shipped session): copy it to record more")
        n = len(self.sensor_names)
        raw = np.asarray(raw, float).ravel()
        if raw.size != n or not np.all(np.isfinite(raw)):
            raise ValueError(f"a recording needs {n} finite glove values")
        if angles is not None:
            angles = np.asarray(angles, float).ravel()
            if angles.size != n or not np.all(np.isfinite(angles)):
                raise ValueError(f"a recording's angles must be {n} finite numbers (one per glove sensor), "
                                 f"got {angles.size}")
        if not (0 <= int(pose_id) < self._n_poses):
            raise ValueError(f"pose_id must be 0..{self._n_poses - 1} (the session's poses), got {pose_id}")
        if not (0 <= int(repetition) < self.repetitions):
            raise ValueError(f"repetition must be 0..{self.repetitions - 1}, got {repetition}")
        ang = None if angles is None else json.dumps(angles.tolist())
        try:
            with self._con:
                self._con.execute("BEGIN IMMEDIATE")
                self._con.execute("INSERT INTO recordings (pose_id, repetition, time, raw, angles) "
                                  "VALUES (?, ?, ?, ?, ?)",
                                  (int(pose_id), int(repetition), time.time(), json.dumps(raw.tolist()), ang))
        except sqlite3.IntegrityError:
            raise ValueError(f"pose {int(pose_id)} repetition {int(repetition)} is already recorded in "
                             f"{self.path}; todo() lists the recordings still to make") from None

    def arrays(self) -> dict:
        """Recordings as numpy arrays: ``angles`` (or ``raw`` where uncalibrated),
        ``activations`` of the imitated pose, ``pose_id`` (the group) and ``repetition``."""
        rows = self._con.execute(
            "SELECT r.pose_id, r.repetition, r.raw, r.angles, p.activations FROM recordings r "
            "JOIN poses p USING (pose_id) ORDER BY r.id").fetchall()
        if not rows:
            return {"angles": np.zeros((0, len(self.sensor_names))), "raw": np.zeros((0, len(self.sensor_names))),
                    "activations": np.zeros((0, len(self.tendon_names))), "pose_id": np.zeros(0, int),
                    "repetition": np.zeros(0, int)}
        raw = np.array([json.loads(r[2]) for r in rows])
        angles = np.array([json.loads(r[3]) if r[3] else [np.nan] * raw.shape[1] for r in rows])
        return {"angles": angles, "raw": raw, "activations": np.array([json.loads(r[4]) for r in rows]),
                "pose_id": np.array([r[0] for r in rows]), "repetition": np.array([r[1] for r in rows])}

    def dataframe(self):
        """The recordings as a pandas DataFrame (one row per recording)."""
        import pandas as pd

        d = self.arrays()
        cols = {"pose_id": d["pose_id"], "repetition": d["repetition"]}
        cols.update({f"angle_{n}": d["angles"][:, j] for j, n in enumerate(self.sensor_names)})
        cols.update({f"activation_{n}": d["activations"][:, j] for j, n in enumerate(self.tendon_names)})
        return pd.DataFrame(cols)


def collect(session: Session, glove, ready, servos=None, show=None, samples=10, on_record=None):
    """Run (or resume) a data-collection session.

    For each (pose, repetition) still to do: the pose goes to the robot (``servos``,
    ramped at its rate limit) and to ``show(activations)`` (e.g. the virtual hand),
    then ``ready(pose_id, repetition, label)`` waits for the operator (a button, or
    the :class:`VirtualOperator`), then ``samples`` glove records are averaged and
    committed. The tendons are released when it ends, however it ends.
    Returns the number of recordings made.
    """
    if not (isinstance(samples, (int, np.integer)) and samples >= 1):
        raise ValueError(f"samples must be a whole number >= 1 (glove records averaged per recording), "
                         f"got {samples!r}")
    poses = session.poses()
    made = 0
    try:
        for pose_id, rep in session.todo():
            a = poses.activations[pose_id]
            if servos is not None:
                servos.move_to(a)
            if show is not None:
                show(a)
            ready(pose_id, rep, poses.labels[pose_id])
            recs = [glove.record() for _ in range(samples)]
            raw = np.mean([r.raw for r in recs], axis=0)
            angles = None if recs[0].angles is None else np.mean([r.angles for r in recs], axis=0)
            session.record(pose_id, rep, raw, angles)
            made += 1
            if on_record is not None:
                on_record(made, pose_id, rep)
    finally:
        if servos is not None:
            servos.release()
    return made


# --------------------------------------------------------------------- mapping
class GloveMapping:
    """Glove joint angles -> normalised tendon activations: kernel ridge regression
    with a linear kernel (paper Sec. IV), alpha chosen by cross-validation that holds
    out whole poses (``groups``), predictions clipped to [0, 1].

    Example
    -------
    >>> import numpy as np
    >>> X = np.random.default_rng(0).random((40, 5)); Y = np.clip(X[:, :2] * 0.8, 0, 1)
    >>> m = GloveMapping().fit(X, Y)
    >>> float(np.sqrt(np.mean((m.predict(X) - Y) ** 2))) < 0.01
    True
    """

    def __init__(self, alphas=tuple(np.logspace(-6, 2, 17)), cv=5, low=0.0, high=1.0):
        self.alphas, self.cv, self.low, self.high = alphas, cv, low, high

    def fit(self, angles, activations, groups=None):
        from sklearn.kernel_ridge import KernelRidge
        from threadpoolctl import threadpool_limits

        X, Y = np.asarray(angles, float), np.asarray(activations, float)
        if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y) or len(X) < 3:
            raise ValueError(f"need (n, n_sensors) angles and (n, n_tendons) activations with n >= 3, "
                             f"got {X.shape} and {Y.shape}")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise ValueError("angles and activations must be finite (is the glove calibrated?)")
        with threadpool_limits(1):      # small problems: extra BLAS threads only contend
            self.alpha_, self.cv_mse_ = _cv_alpha(X, Y, groups, np.asarray(self.alphas, float), self.cv)
            # the linear kernel has no intercept: centre the angles, fit the mean activation
            self.mean_, self.offset_ = X.mean(axis=0), Y.mean(axis=0)
            self.model_ = KernelRidge(kernel="linear", alpha=self.alpha_).fit(X - self.mean_, Y - self.offset_)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, angles) -> np.ndarray:
        X = np.atleast_2d(np.asarray(angles, float))
        if not hasattr(self, "model_"):
            raise ValueError("fit the mapping first")
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"expected {self.n_features_in_} glove angles, got {X.shape[1]}")
        return np.clip(self.model_.predict(X - self.mean_) + self.offset_, self.low, self.high)


def _cv_alpha(X, Y, groups, alphas, cv):
    """The alpha with the least cross-validated squared error (folds hold out whole
    groups). A linear-kernel ridge model equals primal ridge regression, so each
    fold needs one SVD of its centred angles for every alpha at once."""
    from sklearn.model_selection import GroupKFold, KFold

    n_groups = len(np.unique(groups)) if groups is not None else len(X)
    folds = max(2, min(int(cv), n_groups))
    splitter = GroupKFold(folds) if groups is not None else KFold(folds, shuffle=True, random_state=0)
    sse = np.zeros(len(alphas))
    for tr, te in splitter.split(X, Y, groups):
        mx, my = X[tr].mean(axis=0), Y[tr].mean(axis=0)
        U, sv, Vt = np.linalg.svd(X[tr] - mx, full_matrices=False)
        UtY = U.T @ (Y[tr] - my)
        Xte = (X[te] - mx) @ Vt.T
        for k, alpha in enumerate(alphas):
            pred = Xte @ ((sv / (sv ** 2 + alpha))[:, None] * UtY) + my
            sse[k] += np.sum((np.clip(pred, 0, 1) - Y[te]) ** 2)
    mse = sse / Y.size
    return float(alphas[int(np.argmin(mse))]), mse


def evaluate_mapping(angles, activations, groups, n_splits=5, **params) -> dict:
    """RMS error on normalised activations, two ways: ``train_rms`` (fit on all,
    predict the same recordings, as the paper's 0.0026 most likely is) and
    ``heldout_rms`` (each pose predicted by a mapping that never saw any of its
    repetitions: GroupKFold by pose)."""
    from sklearn.model_selection import GroupKFold

    X, Y, groups = np.asarray(angles, float), np.asarray(activations, float), np.asarray(groups)
    full = GloveMapping(**params).fit(X, Y, groups)
    train = float(np.sqrt(np.mean((full.predict(X) - Y) ** 2)))
    pred = np.zeros_like(Y)
    for tr, te in GroupKFold(min(n_splits, len(np.unique(groups)))).split(X, Y, groups):
        pred[te] = GloveMapping(**params).fit(X[tr], Y[tr], groups[tr]).predict(X[te])
    return {"train_rms": train, "heldout_rms": float(np.sqrt(np.mean((pred - Y) ** 2))),
            "alpha": full.alpha_, "n_recordings": int(len(X)), "n_poses": int(len(np.unique(groups)))}


# ----------------------------------------------------------------------- operator
#: robot finger names that a human finger of the glove imitates directly
_HUMAN_NAMES = {"thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring", "little": "pinkie",
                "pinkie": "pinkie"}
#: (human finger, tendon role): the glove sensors that role moves, with their weights
_ROLE_SENSORS = {
    ("thumb", "abductor"): (("thumb_index_abduction", 0.9),),
    ("thumb", "adductor"): (("thumb_index_abduction", -0.6),),
    ("thumb", "opponens"): (("thumb_rotation", 1.0), ("thumb_index_abduction", 0.3)),
    ("index", "abductor"): (("middle_index_abduction", 0.8),),
    ("pinkie", "abductor"): (("pinkie_ring_abduction", 0.8),),
    ("pinkie", "opponens"): (("palm_arch", 0.9), ("pinkie_mcp", 0.3)),
}


class VirtualOperator:
    """A synthetic operator wearing a glove: shown robot activations, it forms a hand
    pose the way a person might, imperfectly.

    Model (documented so that nobody mistakes its output for measurements): each
    robot finger k is imitated with one human finger: by name where the robot's fingers
    have human names (thumb, index, middle, ring, little), otherwise in order (the first
    robot finger by the thumb, the next by index, middle and ring; the pinkie follows the
    ring finger). Abductors, adductors and opponens tendons move the glove's abduction,
    thumb-rotation and palm-arch sensors.
    A flexor activation a drives that finger's joints to ``theta_max tanh(g a)``, with
    a person-specific gain g; extensors straighten it; side tendons abduct the thumb.
    Flexing one finger drags its neighbours along (``coupling``, as human fingers are
    coupled), and every repetition differs (gain jitter ``rep_jitter``, joint noise
    ``noise`` rad). The saturation and coupling make the mapping nonlinear, which is
    why poses that move one finger at a time generalise badly to coupled ones.
    """

    def __init__(self, tendon_names, n_sensors=22, coupling=0.25, rep_jitter=0.05, noise=0.01, seed=0):
        self.tendon_names = tuple(tendon_names)
        self.sensors = sensor_names(n_sensors)
        self.coupling, self.rep_jitter, self.noise = coupling, rep_jitter, noise
        self.rng = np.random.default_rng(seed)
        self.gain = self.rng.uniform(1.2, 1.8, len(self.tendon_names))
        fingers = PoseSet._fingers(self.tendon_names)
        human = ["thumb", "index", "middle", "ring"]
        # a robot hand whose fingers have human names (the anthropomorphic hand) is
        # imitated finger by finger; any other by order (the pinkie follows the ring)
        named = set(fingers) <= set(_HUMAN_NAMES)
        if named:
            human = ["thumb", "index", "middle", "ring", "pinkie"]
        self._drive = []                     # (tendon index, joint index, weight)
        for k, (finger, tendons) in enumerate(fingers.items()):
            h = _HUMAN_NAMES[finger] if named else human[min(k, 3)]
            joints = [j for j, s in enumerate(self.sensors) if s.startswith(h + "_") and "abduction" not in s
                      and "rotation" not in s]
            if h == "ring" and not named:
                joints += [j for j, s in enumerate(self.sensors) if s.startswith("pinkie_") and "abduction" not in s]
            # a flexor curls the finger (distal joints most), an extensor opens its base
            # joint and a little of the rest: two different signatures in the joints
            flex_w = {"mcp": 0.6, "pip": 1.0, "dip": 0.8, "ip": 1.0}
            ext_w = {"mcp": -0.9, "pip": -0.2, "dip": -0.1, "ip": -0.2}
            for role, t in tendons.items():
                kind = lambda j: self.sensors[j].rsplit("_", 1)[1]
                if role == "flexor":
                    self._drive += [(t, j, flex_w.get(kind(j), 0.5)) for j in joints]
                    if h == "thumb":
                        self._drive.append((t, self.sensors.index("thumb_rotation"), 0.8))
                elif role == "extensor":
                    self._drive += [(t, j, ext_w.get(kind(j), -0.2)) for j in joints]
                elif role in ("left", "right") and h == "thumb":
                    self._drive.append((t, self.sensors.index("thumb_index_abduction"),
                                        0.9 if role == "left" else -0.5))
                else:
                    self._drive += [(t, self.sensors.index(sensor), w)
                                    for sensor, w in _ROLE_SENSORS.get((h, role), ())
                                    if sensor in self.sensors]
        self._neighbours = {}
        for k, h in enumerate(human):
            self._neighbours[h] = [n for n in human[max(k - 1, 1):k + 2] if n != h and h != "thumb"]

    def angles(self, activations, repetition_seed=None) -> np.ndarray:
        """The glove joint angles (rad) this operator makes for robot activations."""
        a = np.clip(np.asarray(activations, float), 0, 1)
        rng = self.rng if repetition_seed is None else np.random.default_rng(repetition_seed)
        gain = self.gain * (1 + self.rep_jitter * rng.standard_normal(self.gain.size))
        drive = np.zeros(len(self.sensors))
        for t, j, w in self._drive:
            drive[j] += w * gain[t] * a[t]
        # neighbouring fingers are dragged along (human finger coupling)
        coupled = drive.copy()
        for h, nbrs in self._neighbours.items():
            own = [j for j, s in enumerate(self.sensors) if s.startswith(h + "_")]
            for n in nbrs:
                other = [j for j, s in enumerate(self.sensors) if s.startswith(n + "_")]
                for jo, jn in zip(own, other):
                    coupled[jn] += self.coupling * max(drive[jo], 0)
        theta = 1.5 * np.tanh(coupled / 1.5)          # joints saturate near 1.5 rad
        return theta + self.noise * rng.standard_normal(theta.size)


def synthetic_session(path, tendon_names, poses: PoseSet | None = None, repetitions=5, seed=0,
                      operator=None, glove_seed=0, samples=5):
    """Make a complete synthetic session file: a :class:`VirtualOperator` imitates
    each pose while a :class:`~foamlab.lab.hardware.CyberGloveEmulator` (with its own
    sensor gains and noise) is read through the real driver and a glove calibration
    made with :func:`~foamlab.lab.hardware.guided_calibration`. Labelled synthetic in the
    file's metadata. Returns the open :class:`Session`."""
    poses = PoseSet.paper_default(tendon_names, seed=seed) if poses is None else poses
    operator = VirtualOperator(tendon_names, seed=seed) if operator is None else operator
    with CyberGloveEmulator(seed=glove_seed) as emu, CyberGlove(emu.port) as glove:
        targets = {p[0]: p[2] for p in CALIBRATION_POSES}
        cal = guided_calibration(glove, samples=10, ready=lambda name, text: emu.set_angles(targets[name]))
        session = Session.create(path, poses, cal.names, repetitions,
                                 metadata={"synthetic": True,
                                           "source": "SYNTHETIC: foamlab.lab.teleop.VirtualOperator with "
                                                     "foamlab.lab.hardware.CyberGloveEmulator; no person "
                                                     "or instrument made these recordings",
                                           "operator": {"coupling": operator.coupling,
                                                        "rep_jitter": operator.rep_jitter,
                                                        "noise": operator.noise, "seed": seed},
                                           "glove_calibration": {"gain": cal.gain.tolist(),
                                                                 "offset": cal.offset.tolist(),
                                                                 "names": list(cal.names)}})

        def ready(pose_id, rep, label):
            emu.set_angles(operator.angles(poses.activations[pose_id],
                                           repetition_seed=seed * 1_000_003 + pose_id * 101 + rep))

        collect(session, glove, ready, samples=samples)
    return session


def compare_pose_sets(tendon_names, pose_sets: dict, test_poses: PoseSet, repetitions=5, seed=0):
    """For each named pose set: a synthetic session with the same operator, a mapping
    fitted on it, and its RMS error on ``test_poses`` (coupled poses none of the sets
    contains), with the set's coverage. Returns {name: {...}}."""
    operator = VirtualOperator(tendon_names, seed=seed)
    X_test = np.array([operator.angles(a, repetition_seed=10_000 + i) for i, a in enumerate(test_poses.activations)])
    out = {}
    for name, poses in pose_sets.items():
        X, Y, G = [], [], []
        for i, a in enumerate(poses.activations):
            for r in range(repetitions):
                X.append(operator.angles(a, repetition_seed=seed * 7919 + i * 31 + r))
                Y.append(a)
                G.append(i)
        m = GloveMapping().fit(np.array(X), np.array(Y), np.array(G))
        pred = m.predict(X_test)
        out[name] = {"n_poses": len(poses), "coverage": poses.coverage(high=test_poses.activations.max()),
                     "test_rms": float(np.sqrt(np.mean((pred - test_poses.activations) ** 2))),
                     "train_rms": float(np.sqrt(np.mean((m.predict(np.array(X)) - np.array(Y)) ** 2)))}
    return out


# ------------------------------------------------------------------ teleoperation
@dataclass
class LoopStats:
    """What a teleoperation run measured. Times in milliseconds."""

    cycles: int = 0
    seconds: float = 0.0
    own_ms: list = field(default_factory=list)       # mapping + servo command, per cycle
    glove_ms: list = field(default_factory=list)     # waiting for the glove record
    latency_ms: list = field(default_factory=list)   # glove polled -> servo command sent
    mirror_frames: int = 0
    late_cycles: int = 0                             # cycles that ended after their tick

    @property
    def rate_hz(self) -> float:
        return self.cycles / self.seconds if self.seconds else 0.0

    def summary(self) -> dict:
        p = lambda v, q: float(np.percentile(v, q)) if v else float("nan")
        return {"cycles": self.cycles, "rate_hz": self.rate_hz,
                "own_ms_median": p(self.own_ms, 50), "own_ms_p99": p(self.own_ms, 99),
                "glove_ms_median": p(self.glove_ms, 50), "latency_ms_median": p(self.latency_ms, 50),
                "latency_ms_p99": p(self.latency_ms, 99), "mirror_frames": self.mirror_frames,
                "late_cycles": self.late_cycles}


def _mirror_worker(hand, options, conn):
    """Child process: solve the latest activations it is sent, send back positions.
    It runs at low priority: on a busy machine the control loop comes first."""
    import os

    try:
        os.nice(10)
    except (AttributeError, OSError):
        pass

    sim = Simulator(hand, **options)
    prev = sim.solve(np.zeros(hand.n_tendons))     # compiles and warms up before the loop
    conn.send("ready")
    while True:
        a = conn.recv()
        while conn.poll():                  # only the newest request matters
            a = conn.recv()
        if a is None:
            return
        res = sim.solve(a, x0=prev)
        prev = res if res.converged else None
        conn.send((res.x, res.tendon_tensions, res.converged))


class _Mirror(threading.Thread):
    """The virtual hand beside the control loop: a child process solves the latest
    commanded activations (stale ones are dropped) and this thread draws them.
    The solver runs in another process because it would otherwise hold Python's
    GIL for milliseconds at a time and slow the loop (and in-process emulators)."""

    def __init__(self, simulator, scene):
        import multiprocessing as mp

        super().__init__(daemon=True)
        self.scene, self.frames, self.error = scene, 0, None
        ctx = mp.get_context("spawn")        # no fork: the loop process has threads
        self._conn, child = ctx.Pipe()
        options = {"material": simulator.material, "tendon_stiffness": simulator.tendon_stiffness,
                   "pin_stiffness": simulator.pin_stiffness, "gravity": simulator.gravity,
                   "force_tol": simulator.force_tol}
        self._proc = ctx.Process(target=_mirror_worker, args=(simulator.hand, options, child), daemon=True)
        self._proc.start()
        # wait until the solver is up, so its start-up does not slow the loop's first cycles
        if not self._conn.poll(120.0) or self._conn.recv() != "ready":
            self._proc.terminate()
            raise RuntimeError("the virtual hand's solver process did not start")
        self._halt = threading.Event()
        self._latest = None
        self._lock = threading.Lock()

    def request(self, a):
        with self._lock:
            self._latest = np.array(a)

    def run(self):
        while not self._halt.is_set():
            with self._lock:
                a, self._latest = self._latest, None
            if a is None:
                time.sleep(0.002)
                continue
            try:
                self._conn.send(a)
                waited = 0.0
                while not self._conn.poll(0.1):
                    waited += 0.1
                    if not self._proc.is_alive() or waited > 60.0:
                        raise RuntimeError(f"the virtual hand's solver process stopped "
                                           f"(exit code {self._proc.exitcode})")
                x, tensions, _ = self._conn.recv()
                if self.scene is not None:
                    self.scene.update(x, tensions)
                self.frames += 1
            except Exception as err:              # shown after the loop, never kills it
                self.error = err
                return

    def stop(self):
        self._halt.set()
        self.join(timeout=30.0)
        try:
            self._conn.send(None)
        except Exception:
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()


def teleoperate(glove, mapping, servos=None, simulator=None, scene=None, duration=None, cycles=None,
                rate_hz=100.0, on_cycle=None, stop=None) -> LoopStats:
    """Glove -> mapping -> servos at ``rate_hz`` for ``duration`` seconds or ``cycles``
    cycles (or until ``stop()`` returns True), the virtual hand (``simulator`` and
    ``scene``) mirrored in a background thread. The tendons are released at the end,
    however it ends. A cycle that runs late is caught up (see :class:`foamlab._util.Pacer`),
    so a busy machine costs late cycles, not rate, unless it falls behind by over 5
    periods. Returns :class:`LoopStats`."""
    if duration is None and cycles is None and stop is None:
        raise ValueError("give duration, cycles or stop, or the loop would never end")
    if glove.calibration is None:
        raise ValueError("the glove is not calibrated: the mapping needs joint angles")
    pacer = Pacer(rate_hz)                         # checks rate_hz before anything starts
    stats = LoopStats()
    mirror = _Mirror(simulator, scene) if simulator is not None else None
    if mirror is not None:
        mirror.start()
    t_start = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if (duration is not None and now - t_start >= duration) or \
                    (cycles is not None and stats.cycles >= cycles) or (stop is not None and stop()):
                break
            t0 = time.perf_counter()
            rec = glove.record()
            t1 = time.perf_counter()
            a = mapping.predict(rec.angles[None])[0]
            if servos is not None:
                a = servos.set_activations(a)
            t2 = time.perf_counter()
            if mirror is not None:
                mirror.request(a)
            stats.glove_ms.append(1e3 * (t1 - t0))
            stats.own_ms.append(1e3 * (t2 - t1))
            stats.latency_ms.append(1e3 * (t2 - t0))
            stats.cycles += 1
            if on_cycle is not None:
                on_cycle(stats, a)
            pacer.wait()
    finally:
        stats.seconds = time.monotonic() - t_start
        stats.late_cycles = pacer.late
        if servos is not None:
            servos.release()
        if mirror is not None:
            mirror.stop()
            stats.mirror_frames = mirror.frames
            if mirror.error is not None:
                raise RuntimeError(f"the virtual hand stopped: {mirror.error}") from mirror.error
    return stats


def main(argv=None):
    parser = CommandParser(prog="foamlab lab",
                           description="Lab-bench sessions (synthetic ones included).")
    sub = parser.add_subparsers(dest="command", required=True)
    syn = sub.add_parser("synthetic", help="make a SYNTHETIC glove session with the virtual operator")
    syn.add_argument("--out", required=True, help="session file to write (.sqlite)")
    syn.add_argument("--hand", default="four_finger")
    syn.add_argument("--poses", type=int, default=120)
    syn.add_argument("--repetitions", type=int, default=5)
    syn.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    out = Path(args.out)
    if out.exists():
        parser.error(f"{out} exists; choose a new file")
    try:
        names = getattr(hands, args.hand)().tendon_names
    except AttributeError:
        parser.error(f"unknown hand {args.hand!r}")
    try:
        poses = PoseSet.paper_default(names, n=args.poses, seed=args.seed)
    except ValueError as err:
        parser.error(f"--poses: {err}")
    if args.repetitions < 1:
        parser.error(f"--repetitions must be a whole number >= 1, got {args.repetitions}")
    work = out.with_name(out.stem + ".work.sqlite")
    session = synthetic_session(work, names, poses, repetitions=args.repetitions, seed=args.seed)
    session.archive(out)
    session.close()
    for suffix in ("", "-wal", "-shm"):
        Path(str(work) + suffix).unlink(missing_ok=True)
    d = Session(out, readonly=True).arrays()
    print(f"wrote {out}: {len(d['pose_id'])} SYNTHETIC recordings of {len(np.unique(d['pose_id']))} poses")


if __name__ == "__main__":
    main()
