"""Open-loop motions from tendon keyframes (paper Fig. 3, right).

A :class:`Keyframes` motion is a list of times and activation vectors. Between keys it
interpolates linearly or smoothly (a cubic ease with zero speed at every key, which
never leaves the range spanned by its two keys, so a motion stays within [0, 1] and
servos start and stop gently). ``preview`` solves it on the virtual hand;
``play`` sends it to servos at a fixed rate and releases them at the end.
File format (JSON)::

    {"format": "foamlab-keyframes", "version": 1, "tendons": ["finger1_flexor", ...],
     "keyframes": [{"t": 0.0, "activations": [0.0, ...]}, ...]}
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foamlab._util import positive, read_json, write_json
from foamlab.model.activations import check_activations

__all__ = ["Keyframes"]


@dataclass
class Keyframes:
    """Tendon keyframes: ``times`` (k,) in seconds, strictly increasing, and
    ``activations`` (k, n_tendons) in [0, 1].

    Example
    -------
    >>> kf = Keyframes([0.0, 1.0], [[0.0, 0.0], [0.4, 0.2]], ("a", "b"))
    >>> kf.at(0.5, "linear").tolist(), kf.at(0.5, "smooth").tolist()
    ([0.2, 0.1], [0.2, 0.1])
    """

    times: np.ndarray
    activations: np.ndarray
    tendon_names: tuple = ()

    def __post_init__(self):
        self.times = np.asarray(self.times, float).ravel()
        names = tuple(self.tendon_names)
        self.activations = check_activations(np.atleast_2d(self.activations), len(names) or None, names or None,
                                             "keyframe activations", ndim=2)
        if len(self.times) != len(self.activations) or len(self.times) < 1:
            raise ValueError(f"one activation vector per keyframe time, got {len(self.times)} times and "
                             f"{len(self.activations)} vectors")
        if not np.all(np.isfinite(self.times)):
            raise ValueError("keyframe times must be finite numbers")
        if np.any(np.diff(self.times) <= 0):
            raise ValueError(f"keyframe times must increase strictly, got {self.times.tolist()}")
        self.tendon_names = names or tuple(f"tendon{i}" for i in range(self.activations.shape[1]))

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def add(self, t, activations):
        """Insert a keyframe (kept in time order); returns self."""
        a = np.asarray(activations, float).reshape(1, -1)
        if a.shape[1] != len(self.tendon_names):
            raise ValueError(f"a keyframe needs {len(self.tendon_names)} activations (one per tendon: "
                             f"{', '.join(self.tendon_names)}), got {a.shape[1]}")
        times = np.append(self.times, float(t))
        acts = np.vstack([self.activations, a])
        order = np.argsort(times, kind="stable")
        new = Keyframes(times[order], acts[order], self.tendon_names)
        self.times, self.activations = new.times, new.activations
        return self

    def at(self, t, kind="smooth") -> np.ndarray:
        """Activations at time(s) ``t`` (held constant before the first and after the
        last key): (n_tendons,) for a scalar, (len(t), n_tendons) for an array."""
        if kind not in ("linear", "smooth"):
            raise ValueError(f"kind must be 'linear' or 'smooth', got {kind!r}")
        scalar = np.ndim(t) == 0
        t = np.clip(np.atleast_1d(np.asarray(t, float)), self.times[0], self.times[-1])
        if len(self.times) == 1:
            out = np.repeat(self.activations, len(t), axis=0)
            return out[0] if scalar else out
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        u = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        if kind == "smooth":
            u = u * u * (3 - 2 * u)
        out = self.activations[i] + u[:, None] * (self.activations[i + 1] - self.activations[i])
        return out[0] if scalar else out

    def sample(self, rate_hz=50.0, kind="smooth"):
        """(times, activations) at ``rate_hz`` over the whole motion."""
        positive(rate_hz, "rate_hz", "frames per second")
        n = max(int(np.floor(self.duration * rate_hz)) + 1, 1)
        t = self.times[0] + np.arange(n) / rate_hz
        return t, self.at(t, kind)

    # ------------------------------------------------------------------ files
    def save(self, path) -> Path:
        return write_json(path, "foamlab-keyframes", {
            "tendons": list(self.tendon_names),
            "keyframes": [{"t": float(t), "activations": a.tolist()}
                          for t, a in zip(self.times, self.activations)]})

    @classmethod
    def load(cls, path):
        def build(doc):
            keys = doc["keyframes"]
            return cls([k["t"] for k in keys], [k["activations"] for k in keys], tuple(doc["tendons"]))

        return read_json(path, "foamlab-keyframes", "keyframes", build,
                         remedy="make the keyframes again (Keyframes, or foamlab.lab.widgets.KeyframeEditor) "
                                "and save them with Keyframes.save, or restore the file from a backup")

    # ------------------------------------------------------------------ output
    def preview(self, simulator, scene=None, rate_hz=10.0, kind="smooth"):
        """Solve the motion on the virtual hand (warm-started frame to frame); with a
        :class:`~foamlab.view.scene.HandScene`, draw each frame. Returns the SolveResults."""
        results, prev = [], None
        for a in self.sample(rate_hz, kind)[1]:
            res = simulator.solve(a, x0=prev)
            prev = res if res.converged else None
            if scene is not None:
                scene.update(res)
            results.append(res)
        return results

    def play(self, servos, rate_hz=100.0, kind="smooth", speed=1.0, release=True) -> dict:
        """Send the motion to servos in real time (``speed`` > 1 plays faster). The
        servos' own rate limit still applies; with ``release`` (default) the tendons
        go slack at the end. Returns timing figures."""
        if not (np.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        positive(rate_hz, "rate_hz", "commands per second")
        start, sent, late = time.monotonic(), 0, 0
        try:
            while True:
                elapsed = (time.monotonic() - start) * speed
                servos.set_activations(self.at(self.times[0] + min(elapsed, self.duration), kind))
                sent += 1
                if elapsed >= self.duration:
                    break
                delay = start + sent / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    late += 1
        finally:
            if release:
                servos.release()
        seconds = time.monotonic() - start
        return {"commands": sent, "seconds": seconds, "rate_hz": sent / seconds if seconds else 0.0,
                "late": late}
