"""Data-collection sessions that lose nothing (paper Sec. IV).

- :class:`Session`: a data-collection session in SQLite (WAL mode). Every recording is
  committed the moment it is taken, so a killed kernel or a pulled cable loses no
  finished sample, and reopening the file resumes where it stopped. A file that is
  missing, empty, not SQLite, cut short or not a session is refused with a message
  that says what is wrong and what to do, before SQLite touches it.
- :func:`collect`: shows each pose on the robot and the virtual hand, waits for the
  operator, records the glove, ``repetitions`` times per pose.
"""
from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np

from foamlab._util import require_file
from foamlab.lab.poses import PoseSet

__all__ = ["Session", "collect"]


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
    the :class:`~foamlab.lab.operator.VirtualOperator`), then ``samples`` glove records are averaged and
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
