"""Motions: record poses as tendon keyframes, play them back in the 3D view, export
them for the bench and as an animated page (paper Sec. V-A: "create, record and play
back motions").

A :class:`Recorder` collects time-stamped activation vectors: poses set with a
:class:`foamlab.view.live.TendonPanel`'s sliders (one per click of "record pose", or every
slider change while it follows the panel), poses found by dragging
(:func:`foamlab.design.posing.reach` results) or plain calls. It turns them into
:class:`foamlab.model.keyframes.Keyframes` (optionally thinned: keys that straight-line
interpolation reproduces are dropped), whose JSON file ``Keyframes.play(servos)``
plays on the bench. :func:`play` solves a motion on the virtual hand (warm-started
frame to frame, with ``Keyframes.preview``) and draws it in a
:class:`foamlab.view.scene.HandScene`; :func:`save_html` writes it as a self-contained
animated HTML page.

Example
-------
>>> import foamlab
>>> hand = foamlab.hands.four_finger()
>>> rec = Recorder(hand)
>>> rec.record({"finger1_flexor": 0.0}, t=0.0)
>>> rec.record({"finger1_flexor": 0.6, "finger1_left": 0.3}, t=1.5)
>>> kf = rec.keyframes()
>>> kf.times.tolist(), kf.at(1.5)[[0, 8]].tolist()
([0.0, 1.5], [0.6, 0.3])
"""
from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from foamlab._util import positive, replacing, status_html, widget_action
from foamlab.design.posing import PokeResult
from foamlab.model.hand import Hand
from foamlab.model.activations import check_activations
from foamlab.model.keyframes import Keyframes

__all__ = ["Recorder", "thin", "frames", "play", "save_html"]


def _tendon_names(source) -> tuple:
    """Tendon names of a Hand, Simulator, TendonPanel or a list of names."""
    if isinstance(source, Hand):
        return tuple(source.tendon_names)
    hand = getattr(source, "hand", None)          # a Simulator or a TendonPanel
    if isinstance(hand, Hand):
        return tuple(hand.tendon_names)
    if isinstance(source, (list, tuple)) and source and all(isinstance(n, str) for n in source):
        if len(set(source)) != len(source):
            raise ValueError(f"tendon names must differ, got {list(source)}")
        return tuple(source)
    raise TypeError(f"a Recorder records the tendons of a Hand, a Simulator, a TendonPanel or a list of "
                     f"tendon names, got {type(source).__name__}")


def thin(keyframes: Keyframes, tolerance: float) -> Keyframes:
    """The keyframes without those that straight lines between the kept ones
    reproduce to within ``tolerance`` (activation units, the largest over tendons):
    Ramer-Douglas-Peucker in time. The first and last keys stay.

    Example
    -------
    >>> kf = Keyframes([0, 1, 2, 3], [[0.0], [0.5], [1.0], [0.0]])
    >>> thin(kf, 0.01).times.tolist()
    [0.0, 2.0, 3.0]
    """
    if not isinstance(keyframes, Keyframes):
        raise TypeError(f"thin needs a foamlab.model.keyframes.Keyframes (e.g. a Recorder's keyframes()), "
                         f"got {type(keyframes).__name__}")
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a number >= 0 (activation units), got {tolerance!r}")
    t, a = keyframes.times, keyframes.activations
    keep = np.zeros(len(t), bool)
    keep[[0, -1]] = True
    stack = [(0, len(t) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        u = (t[i + 1:j] - t[i]) / (t[j] - t[i])
        line = a[i] + u[:, None] * (a[j] - a[i])
        err = np.abs(a[i + 1:j] - line).max(axis=1)
        k = int(np.argmax(err))
        if err[k] > tolerance:
            keep[i + 1 + k] = True
            stack += [(i, i + 1 + k), (i + 1 + k, j)]
    return Keyframes(t[keep], a[keep], keyframes.tendon_names)


class Recorder:
    """Records poses (activations with times) and makes keyframes of them.

    Parameters
    ----------
    source : a Hand, Simulator, TendonPanel or list of tendon names: which tendons.
    clock : seconds, for poses recorded without a time (default time.monotonic);
        the first pose is at t = 0.

    ``record`` takes activations (an array in the hand's tendon order, a {tendon: value}
    dict, the others 0), or anything with ``.activations`` (a SolveResult, a
    :class:`foamlab.design.posing.ReachResult`). ``follow(panel)`` records the panel's sliders
    as they move; ``snapshot(panel)`` records them once; ``widget(panel)`` gives
    buttons for both.

    Example
    -------
    >>> import foamlab
    >>> from foamlab.view.live import TendonPanel
    >>> hand = foamlab.hands.four_finger()
    >>> panel = TendonPanel(foamlab.Simulator(hand))
    >>> ticks = iter([0.0, 0.5, 1.0])
    >>> rec = Recorder(panel, clock=lambda: next(ticks))
    >>> rec.snapshot(panel)
    >>> panel.sliders[2].value = 0.7
    >>> rec.snapshot(panel)
    >>> len(rec), float(rec.keyframes().activations[-1, 2])
    (2, 0.7)
    >>> panel.live.close()
    """

    def __init__(self, source, *, clock=time.monotonic):
        self.tendon_names = _tendon_names(source)
        self.clock = clock
        self.times: list = []
        self.poses: list = []
        self._t0 = None
        self._followed = None
        self._min_interval = 0.0
        self._coalescing = None          # index of the pose a slider event may still update

    def __len__(self) -> int:
        return len(self.times)

    # ----------------------------------------------------------- recording
    def record(self, activations, t=None) -> None:
        """Add a pose at time ``t`` (s; default: the clock, 0 at the first pose).
        Times must increase (a pose timed by the clock at the instant of the last one
        replaces it)."""
        a = self._activations(activations)
        if t is None:
            now = float(self.clock())
            if self._t0 is None:
                self._t0 = now
            t = now - self._t0
            if self.times and t <= self.times[-1]:
                self.poses[-1] = a          # the same instant as the last pose: it replaces it
                return
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"a pose's time must be a finite number of seconds, got {t!r}")
        if self.times and t <= self.times[-1]:
            raise ValueError(f"poses are recorded in time order: t = {t} s is not after the last pose "
                             f"(t = {self.times[-1]} s); give a later time or leave it out")
        self.times.append(t)
        self.poses.append(a)

    def snapshot(self, panel, t=None) -> None:
        """Record a TendonPanel's slider values now."""
        self.record(self._panel_activations(panel), t)

    def follow(self, panel, min_interval: float = 0.05) -> None:
        """Record every change of the panel's sliders (until :meth:`stop`): a change
        within ``min_interval`` seconds of the pose it started updates that pose, so a
        fast drag keeps one pose per interval (its latest value), not every event."""
        self._panel_activations(panel)
        if not (np.isfinite(min_interval) and min_interval >= 0):
            raise ValueError(f"min_interval must be a number of seconds >= 0, got {min_interval!r}")
        self.stop()
        self._followed, self._min_interval = panel, float(min_interval)
        for s in panel.sliders:
            s.observe(self._on_slider, names="value")

    def stop(self) -> None:
        """Stop following a panel (recorded poses stay)."""
        if self._followed is not None:
            for s in self._followed.sliders:
                s.unobserve(self._on_slider, names="value")
        self._followed = None

    @property
    def following(self) -> bool:
        return self._followed is not None

    def _on_slider(self, _change):
        a = self._activations(self._followed.activations())
        now = float(self.clock())
        if self._t0 is None:
            self._t0 = now
        t = now - self._t0
        last = len(self.times) - 1
        if self.times and (t <= self.times[-1] or
                           (last == self._coalescing and t - self.times[-1] < self._min_interval)):
            self.poses[-1] = a                   # the latest value of this interval
        else:
            self.times.append(t)
            self.poses.append(a)
            self._coalescing = len(self.times) - 1

    def clear(self) -> None:
        """Forget every pose (the clock starts again at the next one)."""
        self.times, self.poses, self._t0, self._coalescing = [], [], None, None

    def widget(self, panel):
        """Buttons beside a TendonPanel: "record pose", "follow sliders" (a toggle),
        "clear", and a line saying how many poses are held."""
        import ipywidgets as w

        snap = w.Button(description="record pose")
        follow = w.ToggleButton(description="follow sliders", value=False)
        clear = w.Button(description="clear")
        count = w.HTML()

        def show(*_):
            count.value = f"{len(self)} poses, {self.times[-1] if self.times else 0:.1f} s"

        def failed(text):
            count.value = status_html(text, error=True)

        def doing(action):
            return widget_action(lambda *args: (action(*args), show()), failed)

        snap.on_click(doing(lambda _: self.snapshot(panel)))
        clear.on_click(doing(lambda _: self.clear()))
        follow.observe(doing(lambda ch: self.follow(panel) if ch["new"] else self.stop()), names="value")
        show()
        box = w.HBox([snap, follow, clear, count])
        box.record, box.follow, box.clear, box.count = snap, follow, clear, count
        return box

    # ------------------------------------------------------------- output
    def keyframes(self, tolerance: float = 0.0) -> Keyframes:
        """The poses as :class:`~foamlab.model.keyframes.Keyframes` from t = 0; with
        ``tolerance`` > 0 thinned by :func:`thin`."""
        if not self.times:
            raise ValueError("nothing recorded yet: record a pose first (record, snapshot or follow)")
        t = np.asarray(self.times) - self.times[0]
        kf = Keyframes(t, np.array(self.poses), self.tendon_names)
        return thin(kf, tolerance) if tolerance > 0 else kf

    def save(self, path, tolerance: float = 0.0) -> Path:
        """Write the keyframe JSON that ``Keyframes.load(path).play(servos)`` plays
        (atomically, via Keyframes.save)."""
        return self.keyframes(tolerance).save(path)

    # ------------------------------------------------------------ internals
    def _panel_activations(self, panel):
        if not (hasattr(panel, "sliders") and hasattr(panel, "activations")):
            raise TypeError(f"expected a foamlab.view.live.TendonPanel, got {type(panel).__name__}")
        names = tuple(s.description for s in panel.sliders)
        if names != self.tendon_names:
            raise ValueError(f"the panel's tendons {list(names)} are not this recorder's "
                             f"{list(self.tendon_names)}: make the Recorder from the panel")
        return panel.activations()

    def _activations(self, activations) -> np.ndarray:
        if isinstance(activations, PokeResult):
            raise ValueError("a poke holds the tendons where they are (its pose comes from the spring, not "
                             "from the tendons): record the activations that reach that pose instead, "
                             "foamlab.design.posing.reach(sim, {node: target})")
        if hasattr(activations, "activations"):
            activations = activations.activations
        names = self.tendon_names
        if isinstance(activations, dict):
            unknown = [k for k in activations if k not in names]
            if unknown:
                raise ValueError(f"unknown tendon(s) {unknown}; the tendons are {', '.join(names)}")
            a = np.zeros(len(names))
            for k, v in activations.items():
                a[names.index(k)] = float(v)
        else:
            a = activations
        return check_activations(a, len(names), names)


def _check_motion(keyframes, sim):
    if not isinstance(keyframes, Keyframes):
        raise TypeError(f"expected foamlab.model.keyframes.Keyframes (Recorder.keyframes() makes them), "
                         f"got {type(keyframes).__name__}")
    if tuple(keyframes.tendon_names) != tuple(sim.hand.tendon_names):
        raise ValueError(f"the motion's tendons {list(keyframes.tendon_names)} are not the hand's "
                         f"{list(sim.hand.tendon_names)}")


def frames(keyframes: Keyframes, sim, rate_hz: float = 30.0, kind: str = "smooth") -> list:
    """The motion solved at ``rate_hz`` frames per second (warm-started frame to
    frame: ``Keyframes.preview``): a list of SolveResults.

    Example
    -------
    >>> import foamlab
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> kf = Keyframes([0.0, 0.5], [[0.0] * 10, [0.4] + [0.0] * 9], sim.hand.tendon_names)
    >>> [round(float(r.activations[0]), 3) for r in frames(kf, sim, rate_hz=4)]
    [0.0, 0.2, 0.4]
    """
    _check_motion(keyframes, sim)
    positive(rate_hz, "rate_hz", "frames per second")
    return keyframes.preview(sim, None, rate_hz=rate_hz, kind=kind)


def play(keyframes: Keyframes, sim, scene, rate_hz: float = 30.0, kind: str = "smooth", *,
         realtime: bool = True, speed: float = 1.0) -> dict:
    """Play a motion in a :class:`foamlab.view.scene.HandScene`: every frame is solved first
    (so drawing is never held up by a slow solve), then drawn at ``rate_hz`` x
    ``speed`` (or as fast as the view takes them with ``realtime=False``). Returns
    {"frames", "unconverged", "solve_seconds", "play_seconds"}; an unconverged frame
    is drawn as the best state its solve reached and counted."""
    if not (np.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a positive number, got {speed!r}")
    t0 = time.perf_counter()
    results = frames(keyframes, sim, rate_hz, kind)
    solved = time.perf_counter()
    period = 1.0 / (rate_hz * speed)
    for i, res in enumerate(results):
        if realtime:
            delay = solved + i * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        scene.update(res)
    return {"frames": len(results), "unconverged": sum(not r.converged for r in results),
            "solve_seconds": solved - t0, "play_seconds": time.perf_counter() - solved}


def save_html(keyframes: Keyframes, sim, scene, path, fps: float = 30.0, kind: str = "smooth") -> Path:
    """Write the motion as a self-contained animated HTML page (the scene's view,
    this hand playing the frames in a loop at ``fps``); written atomically. Warns if
    a frame did not converge.

    Example
    -------
    >>> import foamlab, tempfile, pathlib
    >>> hand = foamlab.hands.four_finger()
    >>> sim, scene = foamlab.Simulator(hand), foamlab.view.scene.HandScene(hand)
    >>> kf = Keyframes([0.0, 0.3], [[0.0] * 10, [0.3] * 10], hand.tendon_names)
    >>> page = save_html(kf, sim, scene, pathlib.Path(tempfile.mkdtemp()) / "motion.html", fps=10)
    >>> page.name, page.read_text().startswith("<!DOCTYPE html>")
    ('motion.html', True)
    """
    positive(fps, "fps", "frames per second")
    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"an animated page is an .html file, got {path.name!r}")
    if not path.parent.is_dir():
        raise ValueError(f"cannot save {path}: the folder {path.parent} does not exist; create it first")
    results = frames(keyframes, sim, fps, kind)
    bad = sum(not r.converged for r in results)
    if bad:
        warnings.warn(f"{bad} of {len(results)} frames did not converge; they show the best state reached")
    html = scene.static_html(frames=results, fps=fps)
    with replacing(path) as tmp:
        Path(tmp).write_text(html)
    return path
