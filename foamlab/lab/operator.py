"""A synthetic operator for the lab bench (no glove recordings ship with the paper).

- :class:`VirtualOperator`: a documented synthetic operator: person-like, imperfect
  and noisy. Everything it makes is labelled synthetic.
- :func:`synthetic_session`: a whole session file, the operator imitating each pose
  through an emulated glove read by the real driver.
- :func:`compare_pose_sets`: how well mappings fitted on different pose sets
  generalise to coupled poses none of them contains.
"""
from __future__ import annotations

import numpy as np

from foamlab.lab.hardware import CALIBRATION_POSES, CyberGlove, CyberGloveEmulator, guided_calibration
from foamlab.lab.hardware.glove import sensor_names
from foamlab.lab.mapping import GloveMapping
from foamlab.lab.poses import PoseSet
from foamlab.lab.session import Session, collect

__all__ = ["VirtualOperator", "synthetic_session", "compare_pose_sets"]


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
                                           "source": "SYNTHETIC: foamlab.lab.operator.VirtualOperator with "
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
