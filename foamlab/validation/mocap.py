"""Motion capture in: C3D and Vicon CSV trials, the fingertip estimate, and registration
of lab markers to the hand (paper Sec. V-B).

The paper tracks its foam hand with a 12-camera Vicon system: four markers around each
fingertip, more on the platform and along each finger. Each fingertip is the mean of its
four markers plus 5 mm along the normal of their plane, toward the tip
(``p_j = 1/4 sum_k p_jk + 0.005 n_j``), and the markers are registered to the mesh by ICP
(RMS 4.05 mm). This module does each step:

- :func:`load` reads a trial (C3D through ezc3d, or a Vicon Nexus/Tracker "Trajectories"
  CSV export with ``,`` or ``;``) into a :class:`MocapTrial`: labels, points in metres
  (frames x markers x 3), rate. Occluded samples (a C3D residual below zero, an empty CSV
  cell) are NaN, never a number; :func:`write_c3d` writes one back (atomically).
- :func:`fingertip` is the paper's estimate; with one marker of four hidden it restores
  it from the cluster's shape, and it says when fewer than three are visible.
- :class:`MarkerModel` says where each marker sits on the hand: on the foam (a point of
  the surface, carried along as the foam deforms, its centre ``height`` off the surface)
  or on the platform (fixed in the hand's frame). :meth:`MarkerModel.for_hand` lays out
  the paper's marker set on any hand; models save to and load from JSON.
- :func:`register` maps lab coordinates into the hand's frame, ``x_hand = R x_lab + t``:
  a rigid fit (Kabsch, no reflection, no scale) and then ICP against the hand's surface
  (point-to-plane), refusing too few markers or a badly conditioned set.

Example
-------
>>> import numpy as np
>>> ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]) * 0.006
>>> fingertip(ring, distal=(0, 0, 1)).round(4).tolist()
[0.0, 0.0, 0.005]
"""
from __future__ import annotations

import csv
import io
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from foamlab._util import read_json, require_file, write_json
from foamlab.hands.catalogue import get
from foamlab.model.hand import Hand

__all__ = ["MocapTrial", "MocapWarning", "MarkerModel", "Registration", "load", "read_c3d",
           "read_vicon_csv", "write_c3d", "fingertip", "kabsch", "register", "UNITS",
           "DEFAULT_MARKER_HEIGHT", "DEFAULT_TIP_OFFSET"]

#: the paper's distal offset of the fingertip from its markers' mean (m)
DEFAULT_TIP_OFFSET = 0.005
#: centre of a 6.4 mm marker on a 0.8 mm base, off the surface it is stuck to (m)
DEFAULT_MARKER_HEIGHT = 0.004
#: length units a trial may be recorded in, and their size in metres
UNITS = {"mm": 1e-3, "millimeters": 1e-3, "millimetres": 1e-3, "cm": 1e-2, "m": 1.0,
         "meters": 1.0, "metres": 1.0}
MARKERS_FORMAT = "foamlab-markers"
#: C3D groups the writer makes itself (from the trial's points, rate and events, or ezc3d's own)
_WRITER_GROUPS = ("POINT", "ANALOG", "FORCE_PLATFORM", "EVENT", "ROTATION", "EZC3D")


class MocapWarning(UserWarning):
    """Something in motion-capture data that is used with care rather than refused
    (a missing unit, fingertips with too few visible markers)."""


# ------------------------------------------------------------------------ trials
@dataclass
class MocapTrial:
    """One recorded trial.

    Attributes
    ----------
    labels : marker names, in column order (as recorded, e.g. ``"hand:finger1_tip1"``)
    points : (n_frames, n_markers, 3) positions in metres; NaN where a marker was occluded
    rate : frames per second
    metadata : where it came from: ``source_file``, ``format``, ``units`` (as recorded),
        ``first_frame``, ``events`` [(label, time in s)], ``parameters`` (C3D groups other
        than POINT/ANALOG/FORCE_PLATFORM), ``synthetic`` (True when the file says it was
        made by a program, not measured)

    Example
    -------
    >>> trial = MocapTrial(["a", "hand:b"], np.zeros((3, 2, 3)), 100.0)
    >>> trial.index("b"), trial.n_frames, trial.duration
    (1, 3, 0.03)
    """

    labels: list
    points: np.ndarray
    rate: float
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.labels = [str(x).strip() for x in self.labels]
        self.points = np.asarray(self.points, dtype=float)
        if self.points.ndim != 3 or self.points.shape[2] != 3 or self.points.shape[1] != len(self.labels):
            raise ValueError(f"points must be (n_frames, n_markers={len(self.labels)}, 3) in metres, "
                             f"got shape {self.points.shape}")
        if np.isinf(self.points).any():
            raise ValueError("points contain infinity; mark occluded samples with NaN")
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be a positive number of frames per second, got {self.rate!r}")
        self.rate = float(self.rate)
        if len(set(self.labels)) != len(self.labels):
            dup = sorted({x for x in self.labels if self.labels.count(x) > 1})
            raise ValueError(f"marker labels must be unique; {dup} appear more than once")

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.points.shape[1])

    @property
    def duration(self) -> float:
        """Length of the trial in seconds (frames / rate)."""
        return self.n_frames / self.rate

    @property
    def synthetic(self) -> bool:
        """True when the file says no instrument recorded it (foamlab's virtual lab)."""
        return bool(self.metadata.get("synthetic", False))

    @property
    def name(self) -> str:
        src = self.metadata.get("source_file")
        return Path(src).stem if src else self.metadata.get("name", "trial")

    def index(self, name: str) -> int:
        """Column of a marker by its label, or by the label without a Vicon subject prefix
        (``"hand:finger1_tip1"`` answers to ``"finger1_tip1"``)."""
        if name in self.labels:
            return self.labels.index(name)
        short = [lab.rsplit(":", 1)[-1] for lab in self.labels]
        hits = [i for i, s in enumerate(short) if s == name.rsplit(":", 1)[-1]]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise ValueError(f"marker {name!r} is ambiguous in this trial: {[self.labels[i] for i in hits]}")
        raise ValueError(f"no marker {name!r} in this trial; it has {', '.join(self.labels[:12])}"
                         f"{' ...' if len(self.labels) > 12 else ''}: check the marker names "
                         f"(the marker model must use the labels of the recording)")

    def select(self, names) -> np.ndarray:
        """(n_frames, len(names), 3) points of the named markers, in that order; a marker
        the trial lacks is all NaN (with a :class:`MocapWarning`)."""
        out = np.full((self.n_frames, len(names), 3), np.nan)
        missing = []
        for j, name in enumerate(names):
            try:
                out[:, j] = self.points[:, self.index(name)]
            except ValueError:
                missing.append(name)
        if missing:
            warnings.warn(f"{self.name}: markers {missing} are not in the recording; treated as "
                          f"occluded throughout", MocapWarning, stacklevel=2)
        return out

    def visible_fraction(self) -> float:
        """Share of (frame, marker) samples that were seen."""
        return float(np.isfinite(self.points[..., 0]).mean()) if self.points.size else 0.0


def load(path) -> MocapTrial:
    """Read a motion-capture trial: ``.c3d`` (any C3D, via ezc3d) or ``.csv``/``.txt``
    (a Vicon Nexus/Tracker export with a "Trajectories" block). The file is only read.

    Example
    -------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
    >>> _ = path.write_text("Trajectories\\n100\\n,,M1,,\\nFrame,Sub Frame,X,Y,Z\\n,,mm,mm,mm\\n1,0,1,2,3\\n2,0,,,\\n")
    >>> trial = load(path)
    >>> trial.labels, trial.points[0, 0].tolist(), bool(np.isnan(trial.points[1, 0]).all())
    (['M1'], [0.001, 0.002, 0.003], True)
    """
    path = require_file(path, "motion-capture trial", "export the trial from your capture software "
                        "as C3D or as a Trajectories CSV")
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        return read_c3d(path)
    if suffix in (".csv", ".txt"):
        return read_vicon_csv(path)
    raise ValueError(f"{path}: foamlab reads motion capture as .c3d or as a Vicon Trajectories "
                     f".csv, not {suffix or 'a file without a suffix'}; export it in one of those")


def _unit_factor(unit: str, where: str) -> float:
    key = str(unit).strip().lower()
    if key in UNITS:
        return UNITS[key]
    if not key:
        warnings.warn(f"{where} gives no length unit; assuming millimetres (Vicon's unit)",
                      MocapWarning, stacklevel=3)
        return 1e-3
    raise ValueError(f"{where} is in unit {unit!r}, which foamlab does not know; it reads "
                     f"{', '.join(sorted(set(UNITS)))}")


def read_c3d(path) -> MocapTrial:
    """Read a C3D file with ezc3d; occluded samples (residual < 0) become NaN.

    Example
    -------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.c3d"
    >>> pts = np.array([[[0.1, 0.2, 0.3]], [[np.nan] * 3]])
    >>> _ = write_c3d(path, MocapTrial(["M1"], pts, 50.0))
    >>> back = read_c3d(path)
    >>> back.points[0, 0].round(6).tolist(), bool(np.isnan(back.points[1, 0, 0])), back.rate
    ([0.1, 0.2, 0.3], True, 50.0)
    """
    import ezc3d

    path = require_file(path, "C3D file", "export the trial as C3D")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as err:  # ezc3d raises OSError / RuntimeError for damaged files
        raise ValueError(f"{path} is not a readable C3D file ({type(err).__name__}: {err}); it is "
                         f"truncated or damaged: export it again; the file was left as it is") from None
    params = c["parameters"]
    point = params["POINT"]
    labels = list(point["LABELS"]["value"])
    for extra in ("LABELS2", "LABELS3", "LABELS4"):
        if extra in point:
            labels += list(point[extra]["value"])
    pts = np.asarray(c["data"]["points"], dtype=float)          # (4, n_markers, n_frames)
    n_markers = pts.shape[1]
    labels = [str(x).strip() for x in labels[:n_markers]]
    labels += [f"marker{i + 1}" for i in range(len(labels), n_markers)]
    units = point["UNITS"]["value"][0] if len(point["UNITS"]["value"]) else ""
    scale = _unit_factor(units, f"{path} (POINT:UNITS)")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * scale                # (frames, markers, 3)
    residuals = np.asarray(c["data"]["meta_points"]["residuals"], dtype=float)
    if residuals.size:
        occluded = np.transpose(residuals[0], (1, 0)) < 0
        xyz[occluded] = np.nan
    rate = float(c["header"]["points"]["frame_rate"])
    meta = {"source_file": str(path), "format": "c3d", "units": units or "mm",
            "first_frame": int(c["header"]["points"]["first_frame"]),
            "events": _c3d_events(params), "parameters": _c3d_parameters(params)}
    meta["synthetic"] = _says_synthetic(meta["parameters"])
    return MocapTrial(labels, xyz, rate, meta)


def _c3d_events(params) -> list:
    if "EVENT" not in params or "LABELS" not in params["EVENT"]:
        return []
    ev = params["EVENT"]
    labels = [str(x).strip() for x in ev["LABELS"]["value"]]
    times = np.asarray(ev["TIMES"]["value"], dtype=float).reshape(2, -1) if "TIMES" in ev else np.zeros((2, 0))
    seconds = 60.0 * times[0] + times[1]
    return [(lab, float(s)) for lab, s in zip(labels, seconds)]


def _c3d_parameters(params) -> dict:
    out = {}
    for group, entries in params.items():
        if group in ("POINT", "ANALOG", "FORCE_PLATFORM") or not isinstance(entries, dict):
            continue
        values = {}
        for name, entry in entries.items():
            if name == "__METADATA__" or not isinstance(entry, dict):
                continue
            v = entry.get("value")
            if isinstance(v, np.ndarray):
                v = v.tolist()
            values[name] = v
        out[group] = _join_long(values)
    return out


def _join_long(values: dict) -> dict:
    """Undo the C3D convention NAME, NAME2, NAME3 ... for lists longer than 255."""
    out = {}
    for name, v in values.items():
        stem = name.rstrip("0123456789")
        if stem != name and stem in values and isinstance(v, list):
            continue
        if isinstance(v, list):
            k = 2
            while f"{name}{k}" in values and isinstance(values[f"{name}{k}"], list):
                v = v + values[f"{name}{k}"]
                k += 1
        out[name] = v
    return out


def _says_synthetic(parameters: dict) -> bool:
    for group in parameters.values():
        for v in group.values():
            texts = v if isinstance(v, list) else [v]
            if any(isinstance(s, str) and "SYNTHETIC" in s.upper() for s in texts):
                return True
    return False


def write_c3d(path, trial: MocapTrial, *, residual=None) -> Path:
    """Write a trial as a C3D file (millimetres, float), atomically: to a temporary file
    beside ``path`` that then replaces it. NaN samples are written as occluded
    (residual -1). ``trial.metadata["parameters"]`` ({group: {name: value}}: strings, lists
    of strings or numbers) and ``trial.metadata["events"]`` [(label, time s)] are written
    too; ``residual`` (m, default 0) is the reconstruction residual stored for seen samples.

    Example
    -------
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> trial = MocapTrial(["M1"], np.ones((2, 1, 3)), 100.0,
    ...                    {"parameters": {"FOAMLAB": {"SOURCE": "SYNTHETIC demo"}}})
    >>> read_c3d(write_c3d(folder / "t.c3d", trial)).synthetic
    True
    """
    import ezc3d

    path = Path(path)
    if path.suffix.lower() != ".c3d":
        raise ValueError(f"write_c3d writes .c3d files; {path} has suffix {path.suffix!r}")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: the folder {path.parent} does not exist")
    if trial.n_markers > 255 or any(len(lab) > 64 for lab in trial.labels):
        raise ValueError("write_c3d writes up to 255 markers with labels of up to 64 characters")
    c = ezc3d.c3d()
    point = c["parameters"]["POINT"]
    point["RATE"]["value"] = [trial.rate]
    point["LABELS"]["value"] = list(trial.labels)
    point["DESCRIPTIONS"]["value"] = [""] * trial.n_markers
    point["UNITS"]["value"] = ["mm"]
    seen = np.isfinite(trial.points).all(axis=2)                  # (frames, markers)
    pts = np.zeros((4, trial.n_markers, trial.n_frames))
    pts[:3] = np.transpose(np.where(seen[..., None], trial.points, 0.0), (2, 1, 0)) * 1e3
    pts[3] = 1.0
    c["data"]["points"] = pts
    res = np.where(seen, 0.0 if residual is None else float(residual) * 1e3, -1.0)
    c["data"]["meta_points"] = {"residuals": res.T[None].astype(float),
                                "camera_masks": np.zeros((7, trial.n_markers, trial.n_frames), dtype=bool)}
    events = trial.metadata.get("events") or []
    if events:
        if len(events) > 255:
            raise ValueError(f"C3D stores at most 255 events; this trial has {len(events)}")
        seconds = np.array([float(t) for _, t in events])
        c.add_parameter("EVENT", "USED", len(events))
        c.add_parameter("EVENT", "LABELS", [str(lab)[:64] for lab, _ in events])
        c.add_parameter("EVENT", "CONTEXTS", ["General"] * len(events))
        c.add_parameter("EVENT", "TIMES", np.vstack([np.floor(seconds / 60.0), seconds % 60.0]))
    for group, entries in (trial.metadata.get("parameters") or {}).items():
        if group.upper() in _WRITER_GROUPS:
            continue                       # written from the trial itself, or by ezc3d
        for name, value in entries.items():
            _add_parameter(c, group.upper(), name.upper(), value)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.c3d")
    try:
        c.write(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _add_parameter(c, group: str, name: str, value):
    """One C3D parameter; lists longer than 255 entries are split into NAME, NAME2, ... (the
    C3D convention for LABELS) and strings are kept under 255 characters."""
    if isinstance(value, (str, bytes)):
        value = [value.decode() if isinstance(value, bytes) else value]
    if isinstance(value, (bool, int, float, np.integer, np.floating)):
        c.add_parameter(group, name, [float(value)])
        return
    value = list(np.asarray(value).ravel().tolist()) if isinstance(value, np.ndarray) else list(value)
    if not value:
        return
    texts = all(isinstance(v, str) for v in value)
    if texts and any(len(v) > 255 for v in value):
        raise ValueError(f"C3D parameter {group}:{name}: strings hold at most 255 characters; "
                         f"split the text into lines")
    if not texts:
        value = [float(v) for v in value]
    for k in range(0, len(value), 255):
        part = value[k:k + 255]
        c.add_parameter(group, name if k == 0 else f"{name}{k // 255 + 1}", part)


# ---------------------------------------------------------------------- Vicon CSV
def _sniff_delimiter(lines) -> str:
    head = "\n".join(lines[:6])
    return ";" if head.count(";") > head.count(",") else ","


def _number(cell: str, decimal_comma: bool) -> float:
    cell = cell.strip()
    if not cell:
        return math.nan
    if decimal_comma:
        cell = cell.replace(",", ".")
    return float(cell)


def read_vicon_csv(path) -> MocapTrial:
    """Read the "Trajectories" block of a Vicon Nexus/Tracker CSV export.

    The block is: a row ``Trajectories``, the frame rate, the marker names (each over its
    X, Y, Z columns; blank cells continue the name on their left), ``Frame, Sub Frame, X,
    Y, Z, ...``, the units (mm), then one row per frame until a blank row. Other blocks
    (Devices, Model Outputs, ...) are skipped; ``;`` files may use decimal commas. Empty
    cells are occluded samples (NaN); missing frame numbers become all-NaN frames.

    Example
    -------
    >>> import tempfile, pathlib
    >>> text = ("Devices\\n1000\\n;;Plate\\nFrame;Sub Frame;Fx\\n;;N\\n1;0;0,5\\n\\n"
    ...         "Trajectories\\n100\\n;;hand:M1;;\\nFrame;Sub Frame;X;Y;Z\\n;;mm;mm;mm\\n1;0;1,5;2;3\\n3;0;;;\\n")
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
    >>> _ = path.write_text(text)
    >>> t = read_vicon_csv(path)
    >>> t.labels, t.n_frames, t.points[0, 0].tolist()
    (['hand:M1'], 3, [0.0015, 0.002, 0.003])
    """
    path = require_file(path, "Vicon CSV export", "export the trial's trajectories as CSV")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines)
                  if line.strip().strip(",;").strip().lower() == "trajectories"), None)
    if start is None:
        blocks = [ln.strip(",; ") for i, ln in enumerate(lines)
                  if ln.strip(",; ") and (i == 0 or not lines[i - 1].strip(",; "))]
        raise ValueError(f"{path} has no 'Trajectories' block (blocks found: {blocks[:6]}); export "
                         f"the trajectories (marker positions) from Nexus or Tracker; the file was left "
                         f"as it is")
    delim = _sniff_delimiter(lines[start:start + 6])
    decimal_comma = delim == ";"
    block = []
    for line in lines[start + 1:]:
        if not line.strip().strip(delim).strip():
            if len(block) >= 4:
                break
            continue
        block.append(line)
    rows = list(csv.reader(io.StringIO("\n".join(block)), delimiter=delim))
    if len(rows) < 4:
        raise ValueError(f"{path}: the Trajectories block is cut short (it needs a rate, marker "
                         f"names, a Frame/Sub Frame/X/Y/Z header and units before the data)")
    try:
        rate = _number(rows[0][0], decimal_comma)
    except (ValueError, IndexError):
        raise ValueError(f"{path}: the row after 'Trajectories' must be the frame rate, got "
                         f"{rows[0][:3]}") from None
    names, header, units, body = rows[1], rows[2], rows[3], rows[4:]
    lower = [h.strip().lower() for h in header]
    if "frame" not in lower:
        raise ValueError(f"{path}: the Trajectories header must start 'Frame, Sub Frame, X, Y, Z', "
                         f"got {header[:5]}")
    frame_col = lower.index("frame")
    sub_col = lower.index("sub frame") if "sub frame" in lower else None
    labels, columns = [], []
    starts = [j for j, n in enumerate(names) if n.strip()]
    for k, j in enumerate(starts):
        stop = starts[k + 1] if k + 1 < len(starts) else len(header)
        cols = {}
        for jj in range(j, stop):
            h = header[jj].strip().upper() if jj < len(header) else ""
            if h in ("X", "Y", "Z") and h not in cols:
                cols[h] = jj
        if len(cols) != 3:
            raise ValueError(f"{path}: marker {names[j].strip()!r} has no X, Y and Z columns under it "
                             f"(found {sorted(cols)})")
        labels.append(names[j].strip())
        columns.append([cols["X"], cols["Y"], cols["Z"]])
    if not labels:
        raise ValueError(f"{path}: the Trajectories block names no markers")
    scale = np.array([[_unit_factor(units[c] if c < len(units) else "", f"{path} (column {c + 1})")
                       for c in cols] for cols in columns])
    frames, values, sub_nonzero = [], [], False
    for r, row in enumerate(body):
        if not row or not row[frame_col].strip():
            continue
        try:
            frames.append(int(float(row[frame_col])))
            if sub_col is not None and sub_col < len(row) and row[sub_col].strip() not in ("", "0"):
                sub_nonzero = True
            values.append([[_number(row[c], decimal_comma) if c < len(row) else math.nan for c in cols]
                           for cols in columns])
        except ValueError as err:
            raise ValueError(f"{path}: data row {r + 1} of the Trajectories block is not numbers "
                             f"({err}); the file was left as it is") from None
    if not frames:
        raise ValueError(f"{path}: the Trajectories block has no data rows")
    values = np.asarray(values, dtype=float) * scale[None]
    if sub_nonzero:
        warnings.warn(f"{path}: rows with non-zero Sub Frame found; every row is kept as a frame",
                      MocapWarning, stacklevel=2)
        pts = values
    else:
        frames = np.asarray(frames)
        if len(np.unique(frames)) != len(frames):
            raise ValueError(f"{path}: frame numbers repeat in the Trajectories block")
        first = int(frames.min())
        pts = np.full((int(frames.max()) - first + 1, len(labels), 3), np.nan)
        pts[frames - first] = values
        frames = [first]
    meta = {"source_file": str(path), "format": "vicon-csv", "delimiter": delim,
            "units": sorted({units[c].strip() for cols in columns for c in cols if c < len(units)}),
            "first_frame": int(frames[0]), "events": [], "parameters": {}, "synthetic": "SYNTHETIC" in text[:2000].upper()}
    return MocapTrial(labels, pts, rate, meta)


# ------------------------------------------------------------------ rigid geometry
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


def plane_normals(points):
    """Unit normals (..., 3) of the best-fit planes of (..., k, 3) points, and the ratio of
    the two largest spreads (small: the points are nearly on a line)."""
    centred = points - points.mean(axis=-2, keepdims=True)
    _, s, vt = np.linalg.svd(centred)
    return vt[..., 2, :], s[..., 1] / np.maximum(s[..., 0], 1e-300)


def fingertip(points, offset: float = DEFAULT_TIP_OFFSET, *, distal, reference=None,
              min_visible: int = 3):
    """The paper's fingertip estimate: the mean of a fingertip's markers plus ``offset``
    (m, 5 mm by default) along the normal of their best-fit plane, the normal's sign
    taken so that it points along ``distal`` (the finger's proximal-to-distal direction).

    Parameters
    ----------
    points : (k, 3) marker positions of one fingertip, or (n_frames, k, 3); NaN rows are
        occluded markers.
    offset : distal offset in m.
    distal : (3,) or (n_frames, 3) direction the fingertip points (only its sign against
        the normal is used; e.g. from a marker further down the finger to these ones).
    reference : (k, 3) the cluster's shape (e.g. a frame with every marker seen). A frame
        that misses some markers but sees at least ``min_visible`` (3) gets the missing ones
        back by fitting this shape rigidly to the visible ones, so its mean is still the
        mean of all k. Default: the mean shape of the frames that see every marker.
    min_visible : fewer visible markers than this give NaN, and a :class:`MocapWarning`
        says how many frames that was.

    Returns (3,) or (n_frames, 3) in the points' frame.

    Example
    -------
    >>> ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]) * 0.006 + [0, 0, 0.09]
    >>> fingertip(ring, distal=(0, 0, 1)).round(4).tolist()      # 5 mm beyond the ring
    [0.0, 0.0, 0.095]
    >>> frames = np.stack([ring, ring])
    >>> frames[1, 2] = np.nan                                       # one of four hidden
    >>> fingertip(frames, distal=(0, 0, 1))[1].round(4).tolist()
    [0.0, 0.0, 0.095]
    """
    P = np.asarray(points, dtype=float)
    single = P.ndim == 2
    if single:
        P = P[None]
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[1] < 3:
        raise ValueError(f"points must be (k >= 3, 3) or (n_frames, k, 3) marker positions, got "
                         f"{np.shape(points)}")
    n, k = P.shape[:2]
    min_visible = int(min_visible)
    if not 3 <= min_visible <= k:
        raise ValueError(f"min_visible must lie in 3..{k} (a plane needs three markers)")
    d = np.broadcast_to(np.asarray(distal, dtype=float), (n, 3))
    if not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=1) == 0):
        raise ValueError("distal must be a finite, non-zero direction (3,) or (n_frames, 3)")
    seen = np.isfinite(P).all(axis=2)
    count = seen.sum(axis=1)
    full = count == k
    P = P.copy()
    partial = np.nonzero((count >= min_visible) & ~full)[0]
    if partial.size:
        ref = _cluster_reference(P[full]) if reference is None else np.asarray(reference, float)
        if ref is None:
            warnings.warn(f"fingertip: {partial.size} frames miss a marker and no frame sees all {k} "
                          f"to learn the cluster's shape from; pass reference= (their NaN is kept)",
                          MocapWarning, stacklevel=2)
        else:
            if ref.shape != (k, 3):
                raise ValueError(f"reference must be ({k}, 3), got {ref.shape}")
            for i in partial:
                R, t = kabsch(ref[seen[i]], P[i, seen[i]])
                P[i, ~seen[i]] = ref[~seen[i]] @ R.T + t
    ok = np.isfinite(P).all(axis=(1, 2))
    out = np.full((n, 3), np.nan)
    if ok.any():
        normals, spread = plane_normals(P[ok])
        sign = np.where(np.einsum("ij,ij->i", normals, d[ok]) < 0, -1.0, 1.0)
        tips = P[ok].mean(axis=1) + offset * sign[:, None] * normals
        tips[spread < 1e-3] = np.nan                      # markers on a line: no plane
        out[ok] = tips
    few = int((count < min_visible).sum())
    if few:
        warnings.warn(f"fingertip: {few} of {n} frames see fewer than {min_visible} of the {k} markers "
                      f"(first at frame {int(np.nonzero(count < min_visible)[0][0])}); their fingertip is "
                      f"NaN", MocapWarning, stacklevel=2)
    return out[0] if single else out


def _cluster_reference(frames):
    """Mean shape of fully seen frames (each aligned rigidly to the first), or None."""
    if len(frames) == 0:
        return None
    base = frames[0]
    step = max(1, len(frames) // 200)                 # a couple of hundred frames is plenty
    aligned = []
    for f in frames[::step]:
        R, t = kabsch(f, base)
        aligned.append(f @ R.T + t)
    return np.mean(aligned, axis=0)


# -------------------------------------------------------------------- marker model
MARKER_KINDS = ("tip", "foam", "platform")


class MarkerModel:
    """Where each marker sits on a hand.

    A marker is one of three kinds:

    - ``"tip"``: one of a fingertip's cluster (``finger`` names the fingertip), on the foam;
    - ``"foam"``: elsewhere on the foam (along a finger: ``finger`` may name it);
    - ``"platform"``: on the rigid mount, fixed in the hand's frame.

    ``positions`` are marker centres at rest, in the hand's frame (m). A marker on the foam
    is attached to the point of the surface under its centre (the closest point) and sits
    ``height`` off it along the surface normal; as the foam deforms it goes with that point
    of the surface (:meth:`positions_at`).

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> model = MarkerModel.for_hand(hand)
    >>> len(model.names), model.tip_groups()["finger1"]
    (28, [0, 1, 2, 3])
    >>> bool(np.abs(model.positions_at(hand.nodes) - model.positions).max() < 1e-9)
    True
    """

    def __init__(self, hand: Hand, names, kinds, fingers, positions, *, height=DEFAULT_MARKER_HEIGHT,
                 metadata=None):
        if not isinstance(hand, Hand):
            raise ValueError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        self.hand = hand
        self.names = [str(n) for n in names]
        self.kinds = [str(k) for k in kinds]
        self.fingers = [None if f in (None, "") else str(f) for f in fingers]
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        k = len(self.names)
        if not (len(self.kinds) == len(self.fingers) == self.positions.shape[0] == k) or k == 0:
            raise ValueError("a marker model needs one name, kind, finger (or None) and position per marker")
        if len(set(self.names)) != k:
            raise ValueError("marker names must be unique")
        bad = [kd for kd in self.kinds if kd not in MARKER_KINDS]
        if bad:
            raise ValueError(f"marker kinds must be {MARKER_KINDS}, got {sorted(set(bad))}")
        if not np.all(np.isfinite(self.positions)):
            raise ValueError("marker positions must be finite (m, in the hand's frame)")
        for name, kd, f in zip(self.names, self.kinds, self.fingers):
            if kd == "tip" and f not in hand.fingertips:
                raise ValueError(f"tip marker {name!r} must name one of the hand's fingertips "
                                 f"({', '.join(hand.fingertip_names)}), got {f!r}")
        self.height = float(height)
        self.metadata = dict(metadata or {})
        self.on_surface = np.array([kd != "platform" for kd in self.kinds])
        self._attach(hand.nodes)

    # ------------------------------------------------------------- geometry
    def _attach(self, nodes):
        """Face and barycentric coordinates under each foam marker on the rest surface."""
        self._faces = np.full(len(self.names), -1)
        self._bary = np.zeros((len(self.names), 3))
        self._heights = np.zeros(len(self.names))
        idx = np.nonzero(self.on_surface)[0]
        if idx.size:
            face, bary, height = attach_points(nodes, self.hand.faces, self.positions[idx])
            self._faces[idx], self._bary[idx], self._heights[idx] = face, bary, height

    def positions_at(self, x) -> np.ndarray:
        """Marker centres (k, 3) for node positions x (n_nodes, 3), or (..., k, 3) for a
        stack (..., n_nodes, 3): foam markers follow their surface point and its normal,
        platform markers stay put."""
        x = np.asarray(x, dtype=float)
        out = np.broadcast_to(self.positions, x.shape[:-2] + self.positions.shape).copy()
        idx = np.nonzero(self.on_surface)[0]
        if idx.size:
            out[..., idx, :] = place_points(x, self.hand.faces[self._faces[idx]], self._bary[idx],
                                      self._heights[idx])
        return out

    def tip_groups(self) -> dict:
        """{fingertip name: [marker indices]} of the fingertip clusters, in the hand's order."""
        groups = {f: [i for i, (kd, g) in enumerate(zip(self.kinds, self.fingers)) if kd == "tip" and g == f]
                  for f in self.hand.fingertip_names}
        return {f: g for f, g in groups.items() if g}

    def fingertips(self, points, offset: float = DEFAULT_TIP_OFFSET, rest_points=None,
                   min_visible: int = 3) -> np.ndarray:
        """Fingertip estimates (..., n_fingers, 3) from marker points (..., k, 3) in the
        model's order: :func:`fingertip` per cluster.

        Each cluster is followed as a rigid body from its shape at rest, ``rest_points``
        (k, 3) in the same frame (default: the model's positions): the rotation of its
        visible markers (at least ``min_visible``) from rest turns the finger's rest axis
        into the frame's distal direction (so the normal's sign holds however far the
        finger curls) and puts back a hidden marker where the rest shape has it."""
        P = np.asarray(points, dtype=float)
        flat = P.reshape(-1, P.shape[-2], 3)
        ref_all = self.positions if rest_points is None else np.asarray(rest_points, float)
        axes = self.rest_axes()
        groups = self.tip_groups()
        out = np.full((flat.shape[0], len(groups), 3), np.nan)
        for j, (f, idx) in enumerate(groups.items()):
            cluster = flat[:, idx]
            ref = ref_all[idx]
            R, t, ok = _rigid_batch(ref, cluster, min_visible)
            distal = np.where(ok[:, None], np.einsum("nij,j->ni", R, axes[f]), axes[f])
            seen = np.isfinite(cluster).all(axis=2)
            fill = ok[:, None] & ~seen
            if fill.any():
                restored = np.einsum("nij,kj->nki", R, ref) + t[:, None]
                cluster = np.where(fill[..., None], restored, cluster)
            out[:, j] = fingertip(cluster, offset, distal=distal, min_visible=min_visible)
        return out.reshape(P.shape[:-2] + (len(groups), 3))

    def n_variants(self) -> int:
        """1 + the largest fingertip cluster: the variants of :meth:`fingertip_variants`."""
        return 1 + max((len(g) for g in self.tip_groups().values()), default=0)

    def fingertip_variants(self, points, offset: float = DEFAULT_TIP_OFFSET, rest_points=None) -> np.ndarray:
        """(..., n_fingers, V, 3): :meth:`fingertips` with every marker seen (variant 0) and
        with the j-th marker of each cluster hidden and put back from the rest shape
        (variant j + 1). A measured fingertip that had one marker hidden is compared with the
        simulated one built from the same three markers, so that the cluster's deformation
        (which the rigid put-back misses) is on both sides alike."""
        P = np.asarray(points, dtype=float)
        groups = list(self.tip_groups().values())
        out = [self.fingertips(P, offset, rest_points)]
        for j in range(self.n_variants() - 1):
            Q = P.copy()
            for g in groups:
                if j < len(g):
                    Q[..., g[j], :] = np.nan
            out.append(self.fingertips(Q, offset, rest_points))
        return np.stack(out, axis=-2)

    def patterns(self, points) -> np.ndarray:
        """(..., n_fingers) which variant of :meth:`fingertip_variants` each frame's seen
        markers make: 0 all seen, j + 1 the j-th hidden, -1 more than one hidden."""
        seen = np.isfinite(np.asarray(points, float)).all(axis=-1)
        out = []
        for g in self.tip_groups().values():
            s = seen[..., g]
            hidden = (~s).sum(axis=-1)
            pat = np.where(hidden == 0, 0, np.where(hidden == 1, np.argmin(s, axis=-1) + 1, -1))
            out.append(pat)
        return np.stack(out, axis=-1)

    def rest_axes(self) -> dict:
        """{fingertip: the unit direction it points at rest} (the normal of its node set's
        plane, signed away from the pins): the fallback distal direction."""
        return {f: _tip_axis(self.hand, f) for f in self.tip_groups()}

    def calibrated(self, rest_points, rest=None) -> "MarkerModel":
        """A model whose foam markers sit where ``rest_points`` (k, 3), measured at rest and
        registered into the hand's frame, show them: each moves to the surface point under
        its measurement, ``height`` off it (NaN rows and platform markers keep the model's
        place). ``rest`` is the pose the hand had then (node positions; default the
        undeformed mesh). This takes out the error of markers stuck on a few mm off their
        intended spot, which no simulator parameter could explain.

        Example
        -------
        >>> import foamlab
        >>> model = MarkerModel.for_hand(foamlab.hands.four_finger())
        >>> moved = model.positions + [0, 0.001, 0]              # all stuck on 1 mm along y
        >>> cal = model.calibrated(moved)
        >>> i = model.names.index("finger1_mid1")                # on the flat outer face (normal +x)
        >>> bool(np.abs(cal.positions[i] - moved[i]).max() < 1e-9)
        True
        """
        P = np.asarray(rest_points, dtype=float)
        if P.shape != self.positions.shape:
            raise ValueError(f"rest_points must be {self.positions.shape}, got {P.shape}")
        nodes = self.hand.nodes if rest is None else np.asarray(rest, float)
        new = self.positions.copy()
        use = self.on_surface & np.isfinite(P).all(axis=1)
        if use.any():
            face, bary, _ = attach_points(nodes, self.hand.faces, P[use])
            heights = np.full(int(use.sum()), self.height)
            # the same surface points on the undeformed hand, where attachments live
            new[use] = place_points(self.hand.nodes, self.hand.faces[face], bary, heights)
        return MarkerModel(self.hand, self.names, self.kinds, self.fingers, new, height=self.height,
                           metadata={**self.metadata, "calibrated": True})

    # ----------------------------------------------------------- layouts & files
    @classmethod
    def for_hand(cls, hand, *, height: float = DEFAULT_MARKER_HEIGHT, offset: float = DEFAULT_TIP_OFFSET,
                 along=(0.030, 0.055), platform_margin: float = 0.015) -> "MarkerModel":
        """The paper's marker set on a hand (Sec. V-B, Fig. 5).

        - four markers around each fingertip, one on each side of the finger (outer, left,
          inner, right of the direction away from the hand's centre), placed so that their
          mean plus ``offset`` along their plane's normal comes as close to the hand's
          fingertip at rest as the surface allows (on the four-finger hand 1.2 mm: the marker
          normals tilt where the tip is chamfered, so the estimate jumps across it);
        - one marker per entry of ``along`` on each finger's outer side, that far (m) from the
          tip down the finger, 30 degrees off the middle (clear of an extensor tendon);
        - four markers on the platform, ``height`` above the plane of the pins, at the corners
          of the pins' footprint widened by ``platform_margin`` (one corner moved in, so that
          the set has no symmetry).

        Example
        -------
        >>> import foamlab
        >>> model = MarkerModel.for_hand(foamlab.hands.four_finger())
        >>> tips = model.fingertips(model.positions)          # the construction at rest
        >>> bool(np.abs(tips - foamlab.hands.four_finger().rest_fingertips()).max() < 0.0015)
        True
        """
        import trimesh

        hand = _hand(hand)
        mesh = trimesh.Trimesh(hand.nodes, hand.faces, process=False)
        centre = hand.nodes.mean(axis=0)
        names, kinds, fingers, pos = [], [], [], []

        def hit(origin, direction):
            loc, ray, tri = mesh.ray.intersects_location(origin[None], direction[None], multiple_hits=False)
            if not len(loc):
                raise ValueError(f"could not place a marker: no surface from {origin.round(4)} along "
                                 f"{direction.round(3)}")
            return loc[0] + height * mesh.face_normals[tri[0]]

        for f in hand.fingertip_names:
            tip = hand.nodes[hand.fingertips[f]].mean(axis=0)
            axis = _tip_axis(hand, f)
            u = tip - centre - (tip - centre) @ axis * axis
            if np.linalg.norm(u) < 1e-6:
                u = np.eye(3)[np.argmin(np.abs(axis))]
                u = u - u @ axis * axis
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            dirs = [u, v, -u, -v]
            c = tip - offset * axis
            best = None
            for _ in range(12):                   # bring the ring's estimate onto the tip
                ring = np.array([hit(c, d) for d in dirs])
                est = fingertip(ring, offset, distal=axis)
                if best is None or np.linalg.norm(est - tip) < best[0]:
                    best = (np.linalg.norm(est - tip), ring)
                if best[0] < 1e-9:
                    break
                c = c + (tip - est)
            ring = best[1]
            for k, p in enumerate(ring):
                names.append(f"{f}_tip{k + 1}")
                kinds.append("tip")
                fingers.append(f)
                pos.append(p)
            side = np.cos(np.pi / 6) * u + np.sin(np.pi / 6) * v
            for k, s in enumerate(along):
                names.append(f"{f}_mid{k + 1}")
                kinds.append("foam")
                fingers.append(f)
                pos.append(hit(tip - s * axis, side))
        pins = hand.nodes[hand.pins]
        normal, _ = plane_normals(pins)
        normal = normal * np.sign(normal @ (centre - pins.mean(axis=0)) or 1.0)
        e1 = np.eye(3)[np.argmin(np.abs(normal))]
        e1 = e1 - e1 @ normal * normal
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        rel = pins - pins.mean(axis=0)
        lo = np.array([(rel @ e1).min(), (rel @ e2).min()]) - platform_margin
        hi = np.array([(rel @ e1).max(), (rel @ e2).max()]) + platform_margin
        corners = [(hi[0], hi[1]), (lo[0], hi[1]), (lo[0], lo[1]), (hi[0], 0.5 * (lo[1] + hi[1]) + 0.25 * (hi[1] - lo[1]))]
        base = pins.mean(axis=0) + height * normal
        for k, (a, b) in enumerate(corners):
            names.append(f"platform{k + 1}")
            kinds.append("platform")
            fingers.append(None)
            pos.append(base + a * e1 + b * e2)
        return cls(hand, names, kinds, fingers, np.array(pos), height=height,
                   metadata={"layout": "foamlab.validation.mocap.MarkerModel.for_hand", "offset": offset,
                             "along": list(along), "hand": hand.metadata.get("name", "hand")})

    def table(self) -> list:
        """One dict per marker (name, kind, finger, x/y/z in mm at rest, height in mm): the
        marker model's description, e.g. for ``pandas.DataFrame(model.table())``."""
        return [{"name": n, "kind": k, "finger": f or "", "x_mm": round(1e3 * p[0], 2),
                 "y_mm": round(1e3 * p[1], 2), "z_mm": round(1e3 * p[2], 2),
                 "height_mm": round(1e3 * h, 2) if s else None}
                for n, k, f, p, h, s in zip(self.names, self.kinds, self.fingers, self.positions,
                                            self._heights, self.on_surface)]

    def save(self, path) -> Path:
        """Write the model as JSON (``foamlab-markers``; atomic)."""
        body = {"hand": self.hand.metadata.get("name", "hand"), "hand_digest": self.hand.digest(),
                "units": "m", "height": self.height, "metadata": self.metadata,
                "markers": [{"name": n, "kind": k, "finger": f, "position": p.tolist()}
                            for n, k, f, p in zip(self.names, self.kinds, self.fingers, self.positions)]}
        return write_json(path, MARKERS_FORMAT, body)

    @classmethod
    def load(cls, path, hand) -> "MarkerModel":
        """Read a model written by :meth:`save` (or by hand: ``{"format": "foamlab-markers",
        "markers": [{"name", "kind", "finger", "position": [x, y, z]} or ..., "node": i}]}``;
        a marker given by ``node`` sits ``height`` off the surface at that node)."""
        hand = _hand(hand)

        def build(doc):
            names, kinds, fingers, pos = [], [], [], []
            height = float(doc.get("height", DEFAULT_MARKER_HEIGHT))
            normals = None
            for m in doc["markers"]:
                names.append(m["name"])
                kinds.append(m.get("kind", "foam"))
                fingers.append(m.get("finger"))
                if "position" in m:
                    pos.append(np.asarray(m["position"], float))
                else:
                    if normals is None:
                        import trimesh
                        normals = trimesh.Trimesh(hand.nodes, hand.faces, process=False).vertex_normals
                    node = int(m["node"])
                    if not 0 <= node < hand.n_nodes:
                        raise ValueError(f"marker {m['name']!r} names node {node}; the hand has 0..{hand.n_nodes - 1}")
                    pos.append(hand.nodes[node] + height * normals[node])
            return cls(hand, names, kinds, fingers, np.array(pos), height=height,
                       metadata=doc.get("metadata", {}))
        return read_json(path, MARKERS_FORMAT, "marker model", build,
                         remedy="write it again with MarkerModel.save")

    def __repr__(self):
        counts = {k: self.kinds.count(k) for k in MARKER_KINDS}
        return (f"<MarkerModel of {self.hand.metadata.get('name', 'hand')!r}: {len(self.names)} markers "
                f"({counts['tip']} fingertip, {counts['foam']} on the foam, {counts['platform']} platform)>")


def _hand(spec) -> Hand:
    return get(spec)


def attach_points(nodes, faces, points):
    """(face, barycentric, height) of the surface point closest to each point: the
    point is ``height`` off the surface along that face's outward normal."""
    import trimesh

    mesh = trimesh.Trimesh(nodes, faces, process=False)
    q, _, face = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(nodes[faces[face]], q)
    height = np.einsum("ij,ij->i", points - q, mesh.face_normals[face])
    return face, bary, height


def place_points(x, tri_nodes, bary, heights):
    """Points at barycentric ``bary`` of triangles ``tri_nodes`` (m, 3) of node positions x
    (..., n, 3), ``heights`` off them along their unit normals: (..., m, 3)."""
    tri = x[..., tri_nodes, :]                                   # (..., m, 3, 3)
    p = np.einsum("mj,...mjd->...md", bary, tri)
    n = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return p + heights[:, None] * n


def _rigid_batch(ref, points, min_visible=3):
    """Rigid fits of one shape ``ref`` (k, 3) onto many frames ``points`` (n, k, 3) with
    hidden (NaN) markers left out: (R (n, 3, 3), t (n, 3), ok (n,)) with ``R ref + t`` ~
    points; ok where at least ``min_visible`` markers are seen. The Kabsch solution, in a
    batch (weights 0 for hidden markers) because it runs for every frame and every
    derivative of the identification."""
    seen = np.isfinite(points).all(axis=2)
    w = seen.astype(float)
    cnt = w.sum(axis=1)
    ok = cnt >= min_visible
    Q = np.where(seen[..., None], points, 0.0)
    safe = np.maximum(cnt, 1.0)[:, None]
    cq = (w[..., None] * Q).sum(axis=1) / safe
    cp = (w[..., None] * ref[None]).sum(axis=1) / safe
    H = np.einsum("nk,nki,nkj->nij", w, ref[None] - cp[:, None], Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("nji,nkj->nik", Vt, U)))
    d[d == 0] = 1.0
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.einsum("nji,njk,nlk->nil", Vt, D, U)
    t = cq - np.einsum("nij,nj->ni", R, cp)
    return R, t, ok


def _tip_axis(hand: Hand, finger: str) -> np.ndarray:
    """Unit direction a fingertip points at rest: the normal of its node set's plane,
    signed away from the pins (or, for fewer than three nodes, pins -> tip)."""
    nodes = hand.nodes[hand.fingertips[finger]]
    tip = nodes.mean(axis=0)
    away = tip - hand.nodes[hand.pins].mean(axis=0)
    if len(nodes) >= 3:
        n, spread = plane_normals(nodes)
        if spread > 1e-3 and np.linalg.matrix_rank(nodes - tip, tol=1e-9) >= 2:
            return n * (1.0 if n @ away >= 0 else -1.0)
    return away / np.linalg.norm(away)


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
        import trimesh
        mesh = trimesh.Trimesh(nodes, model.hand.faces, process=False)
        R, t, iterations = _icp(P, M, used, on_foam, model._heights, mesh, R, t, noise, placement, surface,
                                max_iter)
    Y = P @ R.T + t
    resid = np.full(len(M), np.nan)
    resid[used] = np.linalg.norm(Y[used] - M[used], axis=1)
    rms = float(np.sqrt(np.mean(resid[used] ** 2)))
    surf_rms = surf_bare = math.nan
    if isinstance(model, MarkerModel) and (on_foam & used).any():
        import trimesh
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
    import trimesh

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
