"""The paper's validation (Sec. V-B): the protocol on the simulator and on motion capture,
per-finger errors per contraction level (Fig. 6), trajectories in three views (Fig. 7).

The paper contracts each tendon of its four-finger hand from 0 % to 50 % of its rest
length in steps of 10 %, five trials, records the fingertips with Vicon and compares them
with the simulated ones: 0.626 cm mean error over all fingers and levels. Here:

- :class:`Protocol` is that protocol (each tendon in turn up through the levels and, by
  default, back down, with the timing of each hold), :class:`Schedule` which frames of a
  trial hold which station (read from the file, or from the protocol's timing);
- :func:`measure` turns one trial into fingertips per station in the hand's frame:
  registration on the rest frames (:func:`foamlab.validation.registration.register`), the fingertip
  construction on every frame, the median over each hold;
- :func:`simulate` runs the protocol on the simulator (any parameters of
  :mod:`foamlab.validation.identify`'s family; the nominal model by default), warm-starting every
  station from the one before;
- :func:`compare` aligns the two station by station and fingertip by fingertip (measured
  and simulated fingertips are the same marker construction, on the measured markers and
  on the model's markers on the simulated mesh) and gives the errors; :func:`fig6` and
  :func:`fig7` draw the paper's figures.

Command line (writes ``errors.csv``, ``errors.json``, ``fig6.png``, ``fig7.png``)::

    foamlab validate --hand four_finger --trials data/synthetic_mocap/*.c3d --out results/validation

Example
-------
>>> import foamlab
>>> p = Protocol.paper(foamlab.hands.four_finger())
>>> len(p.stations()), p.stations()[3].label
(110, 'finger1_flexor 30% up')
"""
from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab._util import CommandParser
from foamlab.hands.catalogue import get
from foamlab.sim.simulator import Simulator
from foamlab.validation import mocap
from foamlab.validation.identify import HandModel, Parameters
from foamlab.validation.markers import MarkerModel
from foamlab.validation.protocol import Measurement, Protocol, Schedule, Station, aligned
from foamlab.validation.registration import register

__all__ = ["Station", "Protocol", "Schedule", "Measurement", "Simulation", "Errors", "measure",
           "simulate", "compare", "aligned", "rest_pose", "run", "fig6", "fig7", "main", "PAPER_MEAN_ERROR",
           "PAPER_REGISTRATION_RMS"]

#: the paper's mean fingertip error over all fingers and contraction levels (m)
PAPER_MEAN_ERROR = 0.00626
#: the paper's ICP registration RMS (m)
PAPER_REGISTRATION_RMS = 0.00405
# ---------------------------------------------------------------------- protocol
# ------------------------------------------------------------------ measurement
def rest_pose(hand, material=None, **simulator_options) -> np.ndarray:
    """Node positions of the hand at rest under gravity (the pose it has while the
    registration frames are recorded)."""
    res = Simulator(get(hand), material, **simulator_options).solve(np.zeros(get(hand).n_tendons), strict=True)
    return res.x


def measure(trial, markers: MarkerModel, protocol: Protocol | None = None, *, rest=None,
            **register_options) -> Measurement:
    """Fingertips per station of one trial (a path or a :class:`foamlab.validation.mocap.MocapTrial`).

    The markers' mean over the rest frames is registered to the hand (``rest``: its node
    positions then, default :func:`rest_pose`; ``register_options`` go to
    :func:`foamlab.validation.registration.register`), every frame is mapped into the hand's frame, each
    fingertip is the paper's construction (one marker of four may be hidden), and each
    station's fingertip is the median over its hold.
    """
    if not isinstance(trial, mocap.MocapTrial):
        trial = mocap.load(trial)
    schedule = Schedule.from_trial(trial, protocol)
    P = trial.select(markers.names)
    rest = rest_pose(markers.hand) if rest is None else rest
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("ignore", RuntimeWarning)           # all-NaN columns stay NaN
        warnings.simplefilter("always", mocap.MocapWarning)
        rest_lab = np.nanmean(P[schedule.rest_frames], axis=0)
        reg = register(rest_lab, markers, rest=rest, **register_options)
        H = reg.apply(P)
        rest_points = np.nanmean(H[schedule.rest_frames], axis=0)
        # the clusters' own shape at rest (markers are never stuck on exactly where intended)
        shape = np.where(np.isfinite(rest_points), rest_points, markers.positions_at(rest))
        frame_tips = markers.fingertips(H, rest_points=shape)
        frame_patterns = markers.patterns(H)
        n_s, n_f = len(schedule.stations), frame_tips.shape[1]
        tips = np.full((n_s, n_f, 3), np.nan)
        visible = np.zeros((n_s, n_f), int)
        pattern = np.full((n_s, n_f), -1)
        for i in range(n_s):
            hold, pats = frame_tips[schedule.frames(i)], frame_patterns[schedule.frames(i)]
            for f in range(n_f):
                usable = (pats[:, f] >= 0) & np.isfinite(hold[:, f]).all(axis=1)
                if not usable.any():
                    continue
                # the markers seen in most of the hold; the simulated fingertip is built from the same
                values, counts = np.unique(pats[usable, f], return_counts=True)
                mode = int(values[np.argmax(counts)])
                use = usable & (pats[:, f] == mode)
                tips[i, f] = np.median(hold[use, f], axis=0)
                visible[i, f], pattern[i, f] = int(use.sum()), mode
    few = (~np.isfinite(frame_tips).all(axis=2)).sum(axis=0)
    if few.any():                                  # one warning per trial, not per fingertip
        names = markers.hand.fingertip_names
        warnings.warn(f"{trial.name}: frames whose fingertip saw fewer than 3 of its markers (NaN, not used): "
                      + ", ".join(f"{n} {c}" for n, c in zip(names, few) if c) + f" of {len(frame_tips)}",
                      mocap.MocapWarning, stacklevel=2)
    for w in caught:
        if not issubclass(w.category, mocap.MocapWarning) or "fingertip:" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return Measurement(trial.name, trial.synthetic, list(schedule.stations), tips, frame_tips, visible, reg,
                       rest_points, schedule, pattern, trial.rate)


# ------------------------------------------------------------------- simulation
@dataclass
class Simulation:
    """The protocol simulated: ``tips`` (n_stations, n_fingers, 3) in the hand's frame (m),
    the equilibria, and ``own`` (n_tendons, n_fingers): which fingertips each tendon moves
    (more than 5 mm at its top level)."""

    stations: list
    tips: np.ndarray
    results: list
    own: np.ndarray
    params: object
    model: object = field(repr=False, default=None)
    seconds: float = 0.0
    variants: np.ndarray = field(repr=False, default=None)

    def tips_for(self, pattern) -> np.ndarray:
        """(n_stations, n_fingers, 3) simulated fingertips built from the markers a measured
        trial saw (its ``pattern``)."""
        if self.variants is None or pattern is None:
            return self.tips
        idx = np.clip(np.asarray(pattern), 0, self.variants.shape[2] - 1)
        return np.take_along_axis(self.variants, idx[..., None, None], axis=2)[:, :, 0]


def simulate(model, protocol: Protocol | None = None, markers=None, params=None, *,
             own_threshold: float = 0.005) -> Simulation:
    """Run the protocol on the simulator.

    ``model`` is a :class:`foamlab.validation.identify.HandModel`, or a hand (then ``protocol``,
    default the paper's, and ``markers``, default the paper's marker set, build one);
    ``params`` are :class:`foamlab.validation.identify.Parameters` (default: nominal, Table I).

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> sim = simulate(hand, Protocol(("finger2_flexor",), levels=(0.0, 0.3)))
    >>> sim.tips.shape, sim.own[2].tolist()              # finger2_flexor moves finger 2
    ((3, 4, 3), [False, True, False, False])
    """
    if not isinstance(model, HandModel):
        hand = get(model)
        model = HandModel(hand, Protocol.paper(hand) if protocol is None else protocol, markers)
    params = Parameters.nominal(model.hand) if params is None else params
    t0 = time.perf_counter()
    tips = model.fingertips(params)
    variants = model.fingertip_variants(params)
    results = model.solve(params)
    own = np.zeros((model.hand.n_tendons, model.hand.n_fingers), bool)
    rest = tips[0]
    for i, st in enumerate(model.stations):
        moved = np.linalg.norm(tips[i] - rest, axis=1) > own_threshold
        own[model.hand.tendon_names.index(st.tendon)] |= moved
    return Simulation(model.stations, tips, results, own, params, model, time.perf_counter() - t0, variants)


# ---------------------------------------------------------------------- errors
@dataclass
class Errors:
    """Measured against simulated fingertips.

    ``error`` is (n_trials, n_stations, n_fingers) Euclidean distances in m (NaN where not
    measured), ``measured`` and ``simulated`` (.., 3) the positions, in the simulation's
    station order (the simulated fingertip of each trial built from the markers it saw).
    """

    trials: list
    stations: list
    fingers: list
    tendons: list
    error: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray
    own: np.ndarray
    synthetic: bool

    def levels(self) -> list:
        return sorted({s.level for s in self.stations if s.direction == "up"})

    def by_finger_level(self) -> dict:
        """{finger: {level: errors (m)}}: the paper's Fig. 6 samples: each fingertip at each
        loading level, over every trial and every tendon that moves that finger (at level 0:
        the hold before each of those tendons moves)."""
        out = {}
        for f, finger in enumerate(self.fingers):
            own = [t for t, name in enumerate(self.tendons) if self.own[t, f]]
            per = {}
            for lv in self.levels():
                idx = [i for i, s in enumerate(self.stations) if s.direction == "up" and s.level == lv
                       and self.tendons.index(s.tendon) in own]
                vals = self.error[:, idx, f].ravel()
                per[lv] = vals[np.isfinite(vals)]
            out[finger] = per
        return out

    def fig6_table(self) -> list:
        """Rows (finger, level, n, mean, median, q1, q3, max) in mm: the numbers of Fig. 6."""
        rows = []
        for finger, per in self.by_finger_level().items():
            for lv, v in per.items():
                if v.size:
                    q1, med, q3 = np.percentile(v, [25, 50, 75]) * 1e3
                    rows.append({"finger": finger, "level": lv, "n": int(v.size), "mean_mm": float(v.mean() * 1e3),
                                 "median_mm": float(med), "q1_mm": float(q1), "q3_mm": float(q3),
                                 "max_mm": float(v.max() * 1e3)})
                else:
                    rows.append({"finger": finger, "level": lv, "n": 0})
        return rows

    def mean_error(self) -> float:
        """The headline number: mean error (m) over all fingers and loading levels (the
        samples of :meth:`by_finger_level`; the paper: 0.626 cm)."""
        vals = np.concatenate([v for per in self.by_finger_level().values() for v in per.values()])
        return float(vals.mean()) if vals.size else math.nan

    def mean_error_all(self) -> float:
        """Mean error (m) over every station, fingertip and trial measured."""
        return float(np.nanmean(self.error))

    def summary(self) -> dict:
        return {"synthetic": self.synthetic, "trials": self.trials, "mean_error_m": self.mean_error(),
                "mean_error_all_stations_m": self.mean_error_all(),
                "paper_mean_error_m": PAPER_MEAN_ERROR, "fig6": self.fig6_table(),
                "missing": int(np.isnan(self.error).sum()), "samples": int(self.error.size)}

    def to_csv(self, path) -> Path:
        """One row per trial, station and fingertip (atomic write)."""
        path = Path(path)
        rows = [["trial", "tendon", "level", "direction", "finger", "measured_x", "measured_y", "measured_z",
                 "simulated_x", "simulated_y", "simulated_z", "error_m", "synthetic"]]
        for k, trial in enumerate(self.trials):
            for i, st in enumerate(self.stations):
                for f, finger in enumerate(self.fingers):
                    rows.append([trial, st.tendon, st.level, st.direction, finger,
                                 *np.round(self.measured[k, i, f], 9).tolist(),
                                 *np.round(self.simulated[k, i, f], 9).tolist(),
                                 round(float(self.error[k, i, f]), 9), self.synthetic])
        return _atomic_text(path, lambda fh: csv.writer(fh).writerows(rows))


def compare(measurements, simulation: Simulation) -> Errors:
    """Errors of the simulation against measured trials, station by station (matched by
    label) and fingertip by fingertip."""
    if not measurements:
        raise ValueError("compare needs at least one measured trial")
    n_s, n_f = simulation.tips.shape[:2]
    meas = np.full((len(measurements), n_s, n_f, 3), np.nan)
    sim = np.empty_like(meas)
    for k, m in enumerate(measurements):
        if m.station_tips.shape[1] != n_f:
            raise ValueError(f"{m.name} has {m.station_tips.shape[1]} fingertips, the simulation {n_f}")
        tips, pattern = aligned(m, simulation.stations)
        meas[k], sim[k] = tips, simulation.tips_for(pattern)
    if np.isnan(meas).all():
        raise ValueError("no station of the measurements matches the simulated protocol; were they made "
                         "with the same protocol?")
    err = np.linalg.norm(meas - sim, axis=-1)
    hand = simulation.model.hand
    return Errors([m.name for m in measurements], list(simulation.stations), list(hand.fingertip_names),
                  list(hand.tendon_names), err, meas, sim, simulation.own,
                  any(m.synthetic for m in measurements))


# ---------------------------------------------------------------------- figures
def _synthetic_note(flag: bool) -> str:
    return " (SYNTHETIC data: virtual lab, not measured)" if flag else ""


def fig6(errors: Errors, axes=None, title: str | None = None):
    """The paper's Fig. 6: box plots of each fingertip's error (mm) per contraction level
    (``title`` replaces the default heading; the SYNTHETIC label is kept)."""
    import matplotlib.pyplot as plt

    data = errors.by_finger_level()
    if axes is None:
        fig, axes = plt.subplots(1, len(data), figsize=(3.0 * len(data), 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    fig = axes[0].figure
    for ax, (finger, per) in zip(axes, data.items()):
        levels = list(per)
        ax.boxplot([per[lv] * 1e3 if per[lv].size else [np.nan] for lv in levels],
                   tick_labels=[f"{100 * lv:g}" for lv in levels], widths=0.6, showfliers=True)
        ax.set_title(finger)
        ax.set_xlabel("contraction (%)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fingertip error (mm)")
    heading = title or "Fig. 6: simulated vs captured fingertips"
    fig.suptitle(f"{heading}, mean {1e3 * errors.mean_error():.2f} mm{_synthetic_note(errors.synthetic)}",
                 fontsize=10)
    fig.tight_layout()
    return fig


_VIEWS = (("front", 0, 2), ("side", 1, 2), ("top", 0, 1))


def fig7(measurements, simulation: Simulation, tendon: str, levels=(0.1, 0.3, 0.5)):
    """The paper's Fig. 7: the simulated hand with ``tendon`` at ``levels`` (rows) in three
    views (front x-z, side y-z, top x-y), the captured fingertip trajectories of that
    tendon's part of every trial (dotted), the captured fingertips at each level averaged
    over the trials (large green dots) and the simulated ones (red circles)."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    hand = simulation.model.hand
    if tendon not in hand.tendon_names:
        raise ValueError(f"unknown tendon {tendon!r}; the hand's are {', '.join(hand.tendon_names)}")
    labels = [s.label for s in simulation.stations]
    fig, axes = plt.subplots(len(levels), 3, figsize=(10, 3.2 * len(levels)))
    axes = np.atleast_2d(axes)
    faces = hand.faces
    synthetic = any(m.synthetic for m in measurements)
    for r, lv in enumerate(levels):
        lab = Station(tendon, round(lv, 6), "up").label
        if lab not in labels:
            raise ValueError(f"the protocol has no station {lab!r}")
        i = labels.index(lab)
        x = simulation.results[i].x * 1e3
        sim_tips = simulation.tips[i] * 1e3
        captured = []
        for m in measurements:
            mine = [s.label for s in m.stations]
            if lab in mine:
                captured.append(m.station_tips[mine.index(lab)])
        cap = np.nanmean(np.array(captured), axis=0) * 1e3 if captured else None
        for c, (view, a, b) in enumerate(_VIEWS):
            ax = axes[r, c]
            depth = 3 - a - b
            order = np.argsort(x[faces][:, :, depth].mean(axis=1))
            polys = x[faces[order]][:, :, [a, b]]
            ax.add_collection(PolyCollection(polys, facecolor="#f0c987", edgecolor="#d9a441", lw=0.1))
            for m in measurements:
                seg = _tendon_frames(m, tendon)
                if seg is not None:
                    tr = m.frame_tips[seg] * 1e3
                    for f in range(tr.shape[1]):
                        ax.plot(tr[:, f, a], tr[:, f, b], ":", color="#2b7a2b", lw=0.8)
            if cap is not None:
                ax.plot(cap[:, a], cap[:, b], "o", color="#2ca02c", ms=8, label="captured (mean of trials)")
            ax.plot(sim_tips[:, a], sim_tips[:, b], "o", mfc="none", mec="#d62728", mew=1.8, ms=10,
                    label="simulated")
            ax.set_aspect("equal")
            ax.autoscale_view()
            ax.set_xlabel("xyz"[a] + " (mm)")
            ax.set_ylabel("xyz"[b] + " (mm)")
            ax.set_title(f"{view}, {100 * lv:g} %", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Fig. 7: {tendon} from {100 * levels[0]:g} % to {100 * levels[-1]:g} %"
                 f"{_synthetic_note(synthetic)}", fontsize=10)
    fig.tight_layout()
    return fig


def _tendon_frames(m: Measurement, tendon: str):
    idx = [i for i, s in enumerate(m.stations) if s.tendon == tendon]
    if not idx:
        return None
    return slice(int(m.schedule.first[idx[0]]), int(m.schedule.last[idx[-1]]) + 1)


# ------------------------------------------------------------------------- files
def _atomic_text(path: Path, write) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", newline="") as fh:
            write(fh)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _atomic_figure(fig, path: Path) -> Path:
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def run(trials, hand="four_finger", out=None, *, markers=None, protocol=None, calibrate: bool = True,
        fig7_tendon: str | None = None, tips: str = "markers", progress: bool = False) -> dict:
    """The whole validation on trial files: measure, calibrate the markers on the rest
    frames, simulate the nominal model, compare; with ``out`` write ``errors.csv``,
    ``errors.json``, ``fig6.png`` and ``fig7.png`` there. Returns the summary dict (plus
    ``errors``, ``measurements``, ``simulation`` objects under those keys)."""

    hand = get(hand)
    markers = MarkerModel.for_hand(hand) if markers is None else markers
    protocol = Protocol.paper(hand) if protocol is None else protocol
    rest = rest_pose(hand)
    measurements = [measure(t, markers, protocol, rest=rest) for t in trials]
    used = markers
    if calibrate:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            used = markers.calibrated(np.nanmean([m.rest_points for m in measurements], axis=0), rest=rest)
    model = HandModel(hand, protocol, used, tips=tips)
    simulation = simulate(model)
    errors = compare(measurements, simulation)
    summary = errors.summary()
    summary.update({"hand": hand.metadata.get("name", "hand"), "hand_digest": hand.digest(),
                    "registration_rms_m": {m.name: m.registration.rms for m in measurements},
                    "registration_surface_rms_m": {m.name: m.registration.surface_rms for m in measurements},
                    "registration_surface_rms_ignoring_height_m":
                        {m.name: m.registration.surface_rms_ignoring_height for m in measurements},
                    "paper_registration_rms_m": PAPER_REGISTRATION_RMS, "calibrated_markers": calibrate,
                    "tips": tips, "protocol": {"tendons": list(protocol.tendons), "levels": list(protocol.levels),
                                               "unload": protocol.unload}})
    if out is not None:
        import matplotlib.pyplot as plt
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        errors.to_csv(out / "errors.csv")
        _atomic_text(out / "errors.json", lambda fh: json.dump(summary, fh, indent=1))
        f6 = fig6(errors)
        _atomic_figure(f6, out / "fig6.png")
        plt.close(f6)
        tendon = fig7_tendon or next((t for t in hand.tendon_names if "extensor" in t), hand.tendon_names[0])
        lv = [v for v in (0.1, 0.3, 0.5) if v in protocol.levels] or list(protocol.levels[1:])
        f7 = fig7(measurements, simulation, tendon, levels=lv)
        _atomic_figure(f7, out / "fig7.png")
        plt.close(f7)
    return {**summary, "errors": errors, "measurements": measurements, "simulation": simulation}


def main(argv=None) -> int:
    """``foamlab validate --hand four_finger --trials FILES... --out DIR``."""
    parser = CommandParser(prog="foamlab validate",
                           description="The paper's validation (Sec. V-B) on motion-capture trials: "
                           "error table (CSV, JSON) and Figs. 6 and 7 (PNG).")
    parser.add_argument("--hand", default="four_finger", help="built-in hand name or hand file (.json)")
    parser.add_argument("--trials", nargs="+", required=True, help="C3D or Vicon CSV files of the protocol")
    parser.add_argument("--out", required=True, help="folder for errors.csv, errors.json, fig6.png, fig7.png")
    parser.add_argument("--markers", help="marker model JSON (default: the paper's set on the hand)")
    parser.add_argument("--tips", choices=("markers", "nodes"), default="markers",
                        help="simulated fingertips: the marker construction on the model (default) or the "
                             "hand's fingertip node sets")
    parser.add_argument("--no-calibrate", action="store_true",
                        help="use the marker model as given, not moved to where the rest frames show them")
    parser.add_argument("--fig7-tendon", help="tendon drawn in Fig. 7 (default: the first extensor)")
    parser.add_argument("--rest-s", type=float, default=Protocol.rest_s,
                        help="for trials without a schedule: rest before the first move (s)")
    parser.add_argument("--hold-s", type=float, default=Protocol.hold_s, help="... hold of each level (s)")
    parser.add_argument("--move-s", type=float, default=Protocol.move_s, help="... move between levels (s)")
    args = parser.parse_args(argv)
    try:
        hand = get(args.hand)
        markers = MarkerModel.load(args.markers, hand) if args.markers else None
        protocol = Protocol.paper(hand, rest_s=args.rest_s, hold_s=args.hold_s, move_s=args.move_s)
        result = run(args.trials, hand, args.out, markers=markers, protocol=protocol,
                     calibrate=not args.no_calibrate, fig7_tendon=args.fig7_tendon, tips=args.tips)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    note = " (SYNTHETIC data)" if result["synthetic"] else ""
    print(f"{len(args.trials)} trials{note}: mean fingertip error {1e3 * result['mean_error_m']:.2f} mm "
          f"(paper: {1e3 * PAPER_MEAN_ERROR:.2f} mm); registration RMS "
          + ", ".join(f"{1e3 * v:.2f}" for v in result["registration_rms_m"].values()) + " mm")
    print(f"wrote {Path(args.out) / 'errors.csv'}, errors.json, fig6.png, fig7.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
