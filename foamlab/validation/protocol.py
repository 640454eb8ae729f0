"""The paper's validation protocol (Sec. V-B) and what a measured trial is made of: the
stations (a tendon held at a contraction level, going up or down), the schedule that finds
them in a capture, and a trial's measured fingertips at each station.

Both the comparison (:mod:`foamlab.validation.compare`) and the identification
(:mod:`foamlab.validation.identify`) build on these.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from foamlab.hands.catalogue import get
from foamlab.model.hand import Hand
from foamlab.validation import mocap
from foamlab.validation.registration import Registration

__all__ = ["Station", "Protocol", "Schedule", "Measurement", "aligned"]

_LABEL = re.compile(r"^(?P<tendon>.+) (?P<level>\d+(?:\.\d+)?)% (?P<dir>up|down)$")


@dataclass(frozen=True)
class Station:
    """One hold of the protocol: ``tendon`` commanded to contraction ``level`` (a fraction
    of its rest length), reached while loading (``"up"``) or unloading (``"down"``); every
    other tendon is at 0."""

    tendon: str
    level: float
    direction: str = "up"

    @property
    def label(self) -> str:
        return f"{self.tendon} {100 * self.level:g}% {self.direction}"

    @classmethod
    def parse(cls, label: str) -> "Station":
        m = _LABEL.match(label.strip())
        if not m:
            raise ValueError(f"{label!r} is not a station label like 'finger1_flexor 30% up'")
        return cls(m["tendon"], round(float(m["level"]) / 100, 6), m["dir"])


@dataclass(frozen=True)
class Protocol:
    """The validation protocol: each tendon in ``tendons`` in turn, commanded up through
    ``levels`` (contraction, fraction of rest length) and, with ``unload``, back down to 0,
    the others at 0.

    Timing (for trials that do not carry their schedule): ``rest_s`` at rest before the
    first move (the registration frames), then for every station a move of ``move_s`` and
    a hold of ``hold_s`` seconds.

    Example
    -------
    >>> p = Protocol(("a", "b"), levels=(0.0, 0.25, 0.5))
    >>> [s.label for s in p.stations()]
    ['a 0% up', 'a 25% up', 'a 50% up', 'a 25% down', 'a 0% down', 'b 0% up', 'b 25% up', 'b 50% up', 'b 25% down', 'b 0% down']
    """

    tendons: tuple
    levels: tuple = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    unload: bool = True
    rest_s: float = 0.2
    hold_s: float = 0.04
    move_s: float = 0.02

    def __post_init__(self):
        object.__setattr__(self, "tendons", tuple(self.tendons))
        object.__setattr__(self, "levels", tuple(round(float(v), 6) for v in self.levels))
        if not self.tendons:
            raise ValueError("a protocol needs at least one tendon")
        lv = np.array(self.levels)
        if len(lv) < 2 or lv[0] != 0 or np.any(np.diff(lv) <= 0) or lv[-1] > 1:
            raise ValueError(f"levels must rise from 0 within [0, 1] (contraction as a fraction of rest "
                             f"length), got {self.levels}")
        for name in ("rest_s", "hold_s", "move_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be a positive time in s, got {getattr(self, name)}")

    @classmethod
    def paper(cls, hand, **options) -> "Protocol":
        """The paper's protocol on a hand: every tendon, 0 to 50 % in 10 % steps (or to the
        tendons' smallest maximum contraction if that is below 50 %)."""
        hand = get(hand)
        top = min(0.5, float(np.min(hand.max_contraction)))
        levels = tuple(np.round(np.arange(0, top + 1e-9, 0.1), 6)) if top >= 0.1 else (0.0, top)
        return cls(tuple(hand.tendon_names), levels, **options)

    def stations(self) -> list:
        up = list(self.levels)
        down = up[-2::-1] if self.unload else []
        out = []
        for t in self.tendons:
            out += [Station(t, lv, "up") for lv in up] + [Station(t, lv, "down") for lv in down]
        return out

    def check(self, hand: Hand):
        """ValueError unless every tendon is the hand's and every level within its maximum."""
        unknown = [t for t in self.tendons if t not in hand.tendon_names]
        if unknown:
            raise ValueError(f"the protocol names tendon(s) {unknown} the hand does not have "
                             f"({', '.join(hand.tendon_names)})")
        for t in self.tendons:
            m = hand.max_contraction[hand.tendon_names.index(t)]
            if self.levels[-1] > m + 1e-9:
                raise ValueError(f"tendon {t!r} contracts at most {m:g} (its max_contraction); the protocol "
                                 f"asks {self.levels[-1]:g}")

    def commanded(self, hand: Hand) -> np.ndarray:
        """(n_stations, n_tendons) commanded contraction of every tendon at every station."""
        self.check(hand)
        out = np.zeros((len(self.stations()), hand.n_tendons))
        for i, st in enumerate(self.stations()):
            out[i, hand.tendon_names.index(st.tendon)] = st.level
        return out

    def schedule(self, rate: float) -> "Schedule":
        """Which frames hold which station, at ``rate`` frames per second (frame 0 starts
        the rest period)."""
        rest = max(1, round(self.rest_s * rate))
        hold = max(1, round(self.hold_s * rate))
        move = max(1, round(self.move_s * rate))
        stations = self.stations()
        first, last = [0], [rest - 1]
        t = rest
        for _ in stations[1:]:
            first.append(t + move)
            last.append(t + move + hold - 1)
            t += move + hold
        return Schedule(stations, np.array(first), np.array(last), t)


@dataclass
class Schedule:
    """Frames (first, last, inclusive, 0-based) of each station's hold in a trial."""

    stations: list
    first: np.ndarray
    last: np.ndarray
    n_frames: int

    @property
    def rest_frames(self) -> slice:
        """The frames of the first hold (at rest before anything moves): registration."""
        return slice(int(self.first[0]), int(self.last[0]) + 1)

    def frames(self, i: int) -> slice:
        return slice(int(self.first[i]), int(self.last[i]) + 1)

    def to_parameters(self, hand_tendons) -> dict:
        """The schedule as C3D parameters (group FOAMLAB)."""
        return {"TENDONS": list(hand_tendons),
                "STATION_TENDON": [hand_tendons.index(s.tendon) for s in self.stations],
                "STATION_LEVEL": [s.level for s in self.stations],
                "STATION_DIRECTION": [1 if s.direction == "up" else -1 for s in self.stations],
                "STATION_FIRST": self.first.tolist(), "STATION_LAST": self.last.tolist()}

    @classmethod
    def from_trial(cls, trial: mocap.MocapTrial, protocol: Protocol | None = None) -> "Schedule":
        """A trial's schedule: from its FOAMLAB parameters (written by the virtual lab), else
        from its events labelled like ``finger1_flexor 30% up`` at each hold's start (the hold
        lasting ``protocol.hold_s``, the first, at rest, ``protocol.rest_s``), else from
        ``protocol``'s timing from frame 0."""
        fl = trial.metadata.get("parameters", {}).get("FOAMLAB", {})
        if "STATION_FIRST" in fl:
            names = list(fl["TENDONS"])
            stations = [Station(names[int(round(t))], round(float(lv), 6), "up" if d > 0 else "down")
                        for t, lv, d in zip(fl["STATION_TENDON"], fl["STATION_LEVEL"], fl["STATION_DIRECTION"])]
            return cls(stations, np.round(fl["STATION_FIRST"]).astype(int),
                       np.round(fl["STATION_LAST"]).astype(int), trial.n_frames)
        events = [(lab, t) for lab, t in trial.metadata.get("events", []) if _LABEL.match(lab.strip())]
        if events:
            if protocol is None:
                raise ValueError(f"{trial.name}: its events mark the holds' starts; give the protocol "
                                 f"(its hold_s says how long each hold lasts)")
            hold = max(1, round(protocol.hold_s * trial.rate))
            stations = [Station.parse(lab) for lab, _ in events]
            first = np.array([round(t * trial.rate) for _, t in events])
            last = first + hold - 1
            last[0] = first[0] + max(1, round(protocol.rest_s * trial.rate)) - 1   # the rest hold
            return cls(stations, first, np.minimum(last, trial.n_frames - 1), trial.n_frames)
        if protocol is None:
            raise ValueError(f"{trial.name} carries no schedule (no FOAMLAB parameters, no station events); "
                             f"give the protocol whose timing it followed (Protocol(rest_s=, hold_s=, move_s=))")
        sched = protocol.schedule(trial.rate)
        if sched.n_frames > trial.n_frames:
            raise ValueError(f"{trial.name} has {trial.n_frames} frames; the protocol's timing needs "
                             f"{sched.n_frames} at {trial.rate:g} Hz: check rest_s, hold_s and move_s")
        return sched


@dataclass
class Measurement:
    """Fingertips of one trial per protocol station, in the hand's frame.

    Attributes
    ----------
    name : the trial's name; synthetic : whether the file says it is synthetic
    stations : the :class:`Station` of each row
    station_tips : (n_stations, n_fingers, 3) median fingertip over each hold (m; NaN if no
        frame of the hold had a fingertip), over the frames that saw the hold's most common
        set of the fingertip's markers
    frame_tips : (n_frames, n_fingers, 3) the fingertip at every frame (m)
    visible : (n_stations, n_fingers) frames of each hold the station's fingertip is from
    pattern : (n_stations, n_fingers) which markers those frames saw: 0 all, j + 1 all but the
        cluster's j-th (see :meth:`foamlab.validation.markers.MarkerModel.fingertip_variants`), -1 none
    registration : the :class:`foamlab.validation.registration.Registration` (lab -> hand)
    rest_points : (n_markers, 3) the markers at rest in the hand's frame (m), the marker
        model's order
    schedule : the :class:`Schedule`
    """

    name: str
    synthetic: bool
    stations: list
    station_tips: np.ndarray
    frame_tips: np.ndarray
    visible: np.ndarray
    registration: Registration
    rest_points: np.ndarray
    schedule: Schedule
    pattern: np.ndarray = None
    rate: float = 100.0


def aligned(measurement: Measurement, stations) -> tuple:
    """A measurement's station fingertips (n, n_fingers, 3) and marker patterns (n,
    n_fingers) in the order of ``stations`` (matched by label; NaN and -1 where missing)."""
    mine = {s.label: i for i, s in enumerate(measurement.stations)}
    n_f = measurement.station_tips.shape[1]
    tips = np.full((len(stations), n_f, 3), np.nan)
    pattern = np.full((len(stations), n_f), -1)
    for i, st in enumerate(stations):
        j = mine.get(st.label)
        if j is not None:
            tips[i] = measurement.station_tips[j]
            if measurement.pattern is not None:
                pattern[i] = measurement.pattern[j]
            else:
                pattern[i] = 0
    return tips, pattern
