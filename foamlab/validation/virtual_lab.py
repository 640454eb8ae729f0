"""A virtual lab: a SYNTHETIC "physical" hand in a simulated Vicon capture, so that the
validation chapter runs without a motion-capture system.

Nothing here was measured. The "physical" hand is the model with documented differences
(:class:`Perturbations`), each one the paper names as a source of error (Sec. V-B) or a
fact of motion capture:

- the foam is softer or stiffer (Young's modulus times ``stiffness_factor``) and heavier
  (density times ``density_factor``);
- each tendon's route runs a few mm to the side of the model's (``via``, m: the model
  family of :func:`foamlab.validation.identify.via_fields`);
- each tendon has slack (``slack``, a fraction of its rest length), and friction gives
  it a little hysteresis between loading and unloading (``hysteresis``, a play operator,
  :func:`foamlab.validation.identify.play`); each hold's contraction scatters by ``servo_jitter``;
- the markers are stuck on up to a few mm off their intended places (``placement``), the
  cameras add noise to every coordinate (``noise``, of the order a calibrated Vicon system
  reports: a few tenths of a millimetre; an assumption, not a measurement), the hand stands
  somewhere in the lab (a random rotation about the vertical, a tilt of a degree or two, a
  translation), and markers are occluded: a marker needs two of the twelve cameras (a ring
  30 degrees above the hand) to face it, and there are short random gaps and, now and
  then, two markers of one fingertip hidden for a whole hold.

:meth:`VirtualLab.trial` records the validation protocol as a :class:`foamlab.validation.mocap.MocapTrial`
and :meth:`VirtualLab.write_session` writes real C3D files (labelled SYNTHETIC in their
parameters: FOAMLAB:SOURCE, MANUFACTURER:SOFTWARE) and ``session.json`` with the truth
(the parameters an identification should find). The shipped session was made with::

    foamlab virtual-lab --hand four_finger --trials 5 --seed 0 --out data/synthetic_mocap

Example
-------
>>> import foamlab
>>> lab = VirtualLab(foamlab.hands.four_finger(), seed=0)
>>> lab.truth.youngs_modulus, round(lab.truth.density, 1)
(2400000.0, 192.0)
>>> bool(0.01 <= lab.truth.slack.min() and lab.truth.slack.max() <= 0.03)
True
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from foamlab import __version__
from foamlab._util import CommandParser, read_json, whole, write_json
from foamlab.hands.catalogue import get
from foamlab.validation import mocap
from foamlab.validation.compare import Protocol
from foamlab.validation.identify import HandModel, Parameters, VIA_LIMIT, via_fields
from foamlab.validation.markers import MarkerModel, attach_points, place_points

__all__ = ["Perturbations", "VirtualLab", "SYNTHETIC", "SESSION_FORMAT", "load_truth", "main"]

#: the label every file and figure of the virtual lab carries
SYNTHETIC = "SYNTHETIC: made by foamlab.validation.virtual_lab; no instrument measured it"
SESSION_FORMAT = "foamlab-virtual-lab-session"
COMMAND = "foamlab virtual-lab --hand {hand} --trials {trials} --seed {seed} --out {out}"


@dataclass
class Perturbations:
    """How the virtual lab differs from the model; ``None`` entries are drawn from the seed.

    Attributes
    ----------
    stiffness_factor : the foam's Young's modulus over the model's
    density_factor : its density over the model's
    slack : per tendon, a fraction of its rest length (default: uniform in [0.01, 0.03])
    via : per tendon, the route's sideways offset in m (default: 1 to 2 mm, either way)
    hysteresis : the tendons' play half-width (fraction of rest length)
    servo_jitter : standard deviation of each hold's contraction (fraction of rest length)
    placement : standard deviation of each marker's placement along the surface (m, per axis)
    noise : standard deviation of each captured coordinate (m)
    gap_rate : random occlusion gaps per marker per second; gap_frames: their length range
    cluster_dropout : chance per hold and fingertip that two of its markers are hidden
    cameras, camera_elevation_deg : a ring of cameras around the hand, this far above it
    min_cameras, view_cos : a marker is seen when at least ``min_cameras`` cameras lie within
        arccos(view_cos) of its surface normal
    tilt_deg : standard deviation of the mount's tilt (degrees)
    """

    stiffness_factor: float = 0.8
    density_factor: float = 1.2
    slack: list | None = None
    via: list | None = None
    hysteresis: float = 0.003
    servo_jitter: float = 0.0005
    placement: float = 0.001
    noise: float = 0.0003
    gap_rate: float = 0.5
    gap_frames: tuple = (2, 12)
    cluster_dropout: float = 0.02
    cameras: int = 12
    camera_elevation_deg: float = 30.0
    min_cameras: int = 2
    view_cos: float = 0.1
    tilt_deg: float = 1.5

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("slack", "via"):
            if d[k] is not None:
                d[k] = [float(v) for v in d[k]]
        d["gap_frames"] = list(self.gap_frames)
        return d


class VirtualLab:
    """The SYNTHETIC physical hand, its markers and a capture system.

    Parameters
    ----------
    hand : the model's hand (name, file or Hand)
    perturbations : :class:`Perturbations` (default values)
    seed : draws the undetermined perturbations, the marker placement and the lab frame
        (each trial draws its own noise, jitter and occlusions from (seed, trial))
    material : the model's material (default Table I); the physical foam is it, perturbed
    markers : the intended marker set (default :meth:`foamlab.validation.markers.MarkerModel.for_hand`)
    protocol : the protocol it runs (default :meth:`foamlab.validation.Protocol.paper`)
    rate : capture rate (frames per second)
    subject : the Vicon subject name prefixed to every marker label
    """

    def __init__(self, hand="four_finger", perturbations: Perturbations | None = None, *, seed: int = 0,
                 material=None, markers=None, protocol: Protocol | None = None, rate: float = 100.0,
                 subject: str | None = None):
        self.hand = get(hand)
        self.perturbations = Perturbations() if perturbations is None else perturbations
        self.seed = int(seed)
        self.rate = float(rate)
        self.protocol = Protocol.paper(self.hand) if protocol is None else protocol
        self.markers = MarkerModel.for_hand(self.hand) if markers is None else markers
        self.subject = subject or str(self.hand.metadata.get("name", "hand"))
        rng = np.random.default_rng(self.seed)
        pert, n_t = self.perturbations, self.hand.n_tendons
        nominal = Parameters.nominal(self.hand, material)
        slack = rng.uniform(0.01, 0.03, n_t) if pert.slack is None else np.asarray(pert.slack, float)
        if pert.via is None:
            via = rng.choice([-1.0, 1.0], n_t) * rng.uniform(0.001, 0.002, n_t)
        else:
            via = np.asarray(pert.via, float)
        if np.any(np.abs(via) > VIA_LIMIT):
            raise ValueError(f"via offsets beyond +-{VIA_LIMIT * 1e3:g} mm would invert the mesh")
        #: the physical hand's parameters in the identification's terms: what a fit should find
        self.truth = Parameters(nominal.youngs_modulus * pert.stiffness_factor, nominal.poisson_ratio,
                                nominal.density * pert.density_factor, slack, pert.hysteresis, via)
        self.nominal = nominal
        # where the markers really are: off their intended place along the surface
        self.placed = self._place_markers(rng)
        self.physical = HandModel(self.hand, self.protocol, self.placed)
        # the hand's frame in the lab: x_lab = R x_hand + t
        tilt = rng.normal(0.0, pert.tilt_deg, 2)
        self.lab_R = Rotation.from_euler("zyx", [rng.uniform(0, 360), tilt[0], tilt[1]], degrees=True).as_matrix()
        self.lab_t = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), 0.75])

    def _place_markers(self, rng) -> MarkerModel:
        pos = self.markers.positions.copy()
        on = self.markers.on_surface
        hand_nodes = self.physical_hand_nodes()
        jitter = rng.normal(0.0, self.perturbations.placement, pos.shape)
        face, bary, _ = attach_points(hand_nodes, self.hand.faces, pos[on] + jitter[on])
        pos[on] = place_points(hand_nodes, self.hand.faces[face], bary, np.full(int(on.sum()), self.markers.height))
        return MarkerModel(self.hand, self.markers.names, self.markers.kinds, self.markers.fingers, pos,
                                 height=self.markers.height, metadata={"placed_by": "foamlab.validation.virtual_lab",
                                                                       "source": SYNTHETIC})

    def physical_hand_nodes(self) -> np.ndarray:
        """Rest nodes of the physical hand (the model's, routes offset by the truth's via)."""
        return self.hand.nodes + np.tensordot(self.truth.via, via_fields(self.hand), axes=1)

    # ------------------------------------------------------------- recording
    def trial(self, index: int = 0, progress=None) -> mocap.MocapTrial:
        """Record the protocol once (trial ``index`` draws its own noise and occlusions)."""
        pert = self.perturbations
        rng = np.random.default_rng([self.seed, int(index) + 1])
        stations = self.physical.stations
        commanded = self.physical.commanded.copy()
        moving = commanded > 0
        commanded[moving] += rng.normal(0.0, pert.servo_jitter, int(moving.sum()))
        results = self.physical.solve(self.truth, commanded=np.clip(commanded, 0.0, None), progress=progress)
        X = np.stack([r.x for r in results])
        pos = self.physical.marker_positions(X, self.truth.via)            # (s, k, 3) hand frame
        nrm = self.physical.normals_of(X, self.truth.via)
        sched = self.protocol.schedule(self.rate)
        n, k = sched.n_frames, pos.shape[1]
        points = np.empty((n, k, 3))
        normals = np.empty((n, k, 3))
        for i in range(len(stations)):
            hold = sched.frames(i)
            points[hold], normals[hold] = pos[i], nrm[i]
            if i:                                       # the move from the last hold to this one
                start, stop = int(sched.last[i - 1]) + 1, int(sched.first[i])
                w = (np.arange(start, stop) - start + 1)[:, None, None] / (stop - start + 1)
                points[start:stop] = (1 - w) * pos[i - 1] + w * pos[i]
                normals[start:stop] = (1 - w) * nrm[i - 1] + w * nrm[i]
        lab = points @ self.lab_R.T + self.lab_t + rng.normal(0.0, pert.noise, points.shape)
        seen = self._visibility(normals @ self.lab_R.T, sched, rng)
        lab[~seen] = np.nan
        labels = [f"{self.subject}:{name}" for name in self.markers.names]
        params = {"FOAMLAB": {"SOURCE": SYNTHETIC, "GENERATOR": "foamlab.validation.virtual_lab.VirtualLab.trial",
                              "COMMAND": self.command(), "SEED": self.seed, "TRIAL": int(index) + 1,
                              "HAND": str(self.hand.metadata.get("name", "hand")),
                              "HAND_DIGEST": self.hand.digest(),
                              **sched.to_parameters(self.hand.tendon_names)},
                  "MANUFACTURER": {"COMPANY": "foamlab (SYNTHETIC data)",
                                   "SOFTWARE": "foamlab.validation.virtual_lab: SYNTHETIC, not measured"},
                  "SUBJECTS": {"NAMES": [self.subject], "IS_STATIC": [0]}}
        events = [(st.label, float(sched.first[i]) / self.rate) for i, st in enumerate(stations)]
        meta = {"name": f"trial_{int(index) + 1}", "format": "synthetic", "synthetic": True,
                "source": SYNTHETIC, "parameters": params, "events": events[:255]}
        return mocap.MocapTrial(labels, lab, self.rate, meta)

    def _visibility(self, normals_lab, sched, rng) -> np.ndarray:
        """(frames, markers) True where the cameras see a marker."""
        pert = self.perturbations
        n, k = normals_lab.shape[:2]
        az = np.arange(pert.cameras) * 2 * np.pi / pert.cameras
        el = np.radians(pert.camera_elevation_deg)
        towards = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], 1)
        seen = (np.einsum("fkd,cd->fkc", normals_lab, towards) > pert.view_cos).sum(axis=2) >= pert.min_cameras
        seen[:, ~self.markers.on_surface] = True          # platform markers face up
        lo, hi = pert.gap_frames
        for j in range(k):                                 # random short gaps
            starts = np.nonzero(rng.random(n) < pert.gap_rate / self.rate)[0]
            for s in starts:
                seen[s:s + int(rng.integers(lo, hi + 1)), j] = False
        groups = list(self.markers.tip_groups().values())
        for i in range(1, len(sched.stations)):           # two markers of a fingertip for a hold
            for g in groups:
                if rng.random() < pert.cluster_dropout:
                    hidden = rng.choice(g, 2, replace=False)
                    seen[sched.frames(i), hidden] = False
        return seen

    def command(self, out="OUT", trials=5) -> str:
        return COMMAND.format(hand=self.hand.metadata.get("name", "HAND"), trials=trials, seed=self.seed, out=out)

    def truth_dict(self) -> dict:
        return {"parameters": self.truth.to_dict(self.hand.tendon_names),
                "nominal": self.nominal.to_dict(self.hand.tendon_names),
                "perturbations": self.perturbations.to_dict(),
                "lab_frame": {"R": self.lab_R.tolist(), "t": self.lab_t.tolist(),
                              "meaning": "x_lab = R x_hand + t (m)"},
                "marker_placement_m": {n: p.tolist() for n, p in zip(self.markers.names, self.placed.positions)}}

    def write_session(self, folder, n_trials: int = 5, progress: bool = False, out_label=None) -> list:
        """Record ``n_trials`` trials into ``folder`` as ``trial_K.c3d`` (SYNTHETIC) plus
        ``session.json`` (what was made, how, and the truth). Returns the C3D paths."""
        n_trials = whole(n_trials, "n_trials", what=" (the paper recorded 5)")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=n_trials * len(self.physical.stations), desc="virtual lab solves", unit="station")
        paths = []
        t0 = time.perf_counter()
        for i in range(int(n_trials)):
            trial = self.trial(i, progress=bar)
            paths.append(mocap.write_c3d(folder / f"trial_{i + 1}.c3d", trial, residual=self.perturbations.noise))
        if bar is not None:
            bar.close()
        write_json(folder / "session.json", SESSION_FORMAT, {
            "source": SYNTHETIC, "command": self.command(out_label or str(folder), n_trials),
            "foamlab_version": __version__, "seed": self.seed, "hand": self.hand.metadata.get("name", "hand"),
            "hand_digest": self.hand.digest(), "rate": self.rate, "trials": [p.name for p in paths],
            "protocol": {"tendons": list(self.protocol.tendons), "levels": list(self.protocol.levels),
                         "unload": self.protocol.unload, "rest_s": self.protocol.rest_s,
                         "hold_s": self.protocol.hold_s, "move_s": self.protocol.move_s},
            "seconds": round(time.perf_counter() - t0, 1),
            "truth": self.truth_dict()})
        return paths


def load_truth(folder, hand) -> tuple:
    """(truth Parameters, the session dict) of a session written by :meth:`VirtualLab.write_session`."""
    hand = get(hand)
    doc = read_json(Path(folder) / "session.json", SESSION_FORMAT, "virtual-lab session", lambda d: d,
                    remedy="write the session again with foamlab virtual-lab")
    return Parameters.from_dict(doc["truth"]["parameters"], hand.tendon_names), doc


def main(argv=None) -> int:
    parser = CommandParser(prog="foamlab virtual-lab",
                           description="Record the validation protocol in the virtual lab: SYNTHETIC "
                           "C3D trials and session.json (with the truth).")
    parser.add_argument("--hand", default="four_finger", help="built-in hand name or hand file")
    parser.add_argument("--trials", type=int, default=5, help="number of trials (default 5, as in the paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="folder for trial_K.c3d and session.json")
    args = parser.parse_args(argv)
    try:
        lab = VirtualLab(args.hand, seed=args.seed)
        paths = lab.write_session(args.out, args.trials, progress=True, out_label=args.out)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in paths)
    print(f"wrote {len(paths)} SYNTHETIC trials ({size / 1e6:.2f} MB) and session.json to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
