"""Motion capture in: C3D and Vicon CSV trials (paper Sec. V-B).

The paper tracks its foam hand with a 12-camera Vicon system. This module reads and writes
its trials; :mod:`foamlab.validation.markers` says where the markers sit on the hand and
estimates the fingertips, :mod:`foamlab.validation.registration` maps the lab's coordinates
into the hand's frame.

- :func:`load` reads a trial (C3D through ezc3d, or a Vicon Nexus/Tracker "Trajectories"
  CSV export with ``,`` or ``;``) into a :class:`MocapTrial`: labels, points in metres
  (frames x markers x 3), rate. Occluded samples (a C3D residual below zero, an empty CSV
  cell) are NaN, never a number; :func:`write_c3d` writes one back (atomically).
- :data:`UNITS`: the length units a trial may be recorded in; a trial without one is read
  as millimetres with a :class:`MocapWarning`.

Example
-------
>>> import numpy as np
>>> trial = MocapTrial(["hand:finger1_tip1"], np.zeros((4, 1, 3)), 100.0)
>>> trial.index("finger1_tip1"), trial.duration
(0, 0.04)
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

from foamlab._util import require_file

__all__ = ["MocapTrial", "MocapWarning", "load", "read_c3d", "read_vicon_csv", "write_c3d", "UNITS"]

#: length units a trial may be recorded in, and their size in metres
UNITS = {"mm": 1e-3, "millimeters": 1e-3, "millimetres": 1e-3, "cm": 1e-2, "m": 1.0,
         "meters": 1.0, "metres": 1.0}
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
