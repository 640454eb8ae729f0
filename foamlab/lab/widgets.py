"""Notebook widgets for the lab bench (ipywidgets): tendon calibration by jogging, a
keyframe editor and a loop-rate display. Each works with or without hardware and can
be driven from code (set ``.value``, call ``.click()``), which the tests do."""
from __future__ import annotations

import time
import threading

import numpy as np

from foamlab._util import status_html, widget_action
from foamlab.lab.hardware import TendonCalibration
from foamlab.model.keyframes import Keyframes

__all__ = ["TendonCalibrationPanel", "KeyframeEditor", "LoopMonitor"]


class TendonCalibrationPanel:
    """Jog each tendon's servo with a slider; mark where the tendon is just slack and
    where it reaches its maximum; save. ``calibration`` is the result (a
    :class:`~foamlab.lab.hardware.TendonCalibration`) once every tendon is marked."""

    def __init__(self, servos, names, path=None, start=None):
        import ipywidgets as w

        self.servos, self.names, self.path = servos, tuple(names), path
        lo, hi = servos.limits
        mid = (lo + hi) // 2 if start is None else int(start)
        self.slack = [None] * len(names)
        self.full = [None] * len(names)
        self.tendon = w.Dropdown(options=[(n, i) for i, n in enumerate(self.names)], description="tendon")
        self.position = w.IntSlider(mid, lo, hi, description=servos.units[:12], continuous_update=True)
        self.mark_slack = w.Button(description="mark slack")
        self.mark_full = w.Button(description="mark full")
        self.save = w.Button(description="save", disabled=True)
        self.status = w.HTML()
        self.message = ""
        self.position.observe(widget_action(lambda ch: servos.jog(self.tendon.value, ch["new"]), self._error),
                              names="value")
        self.mark_slack.on_click(widget_action(lambda _: self._mark(self.slack), self._error))
        self.mark_full.on_click(widget_action(lambda _: self._mark(self.full), self._error))
        self.save.on_click(widget_action(lambda _: self._save(), self._error))
        self.widget = w.VBox([w.HBox([self.tendon, self.position]),
                              w.HBox([self.mark_slack, self.mark_full, self.save]), self.status])
        self.calibration = None
        self._show()

    def _mark(self, which):
        which[self.tendon.value] = int(self.position.value)
        self._show()

    def _show(self, note="", error=False):
        done = all(s is not None and f is not None for s, f in zip(self.slack, self.full))
        self.save.disabled = not done
        rows = "".join(f"<tr><td>{n}</td><td>{s if s is not None else '-'}</td><td>{f if f is not None else '-'}"
                       f"</td></tr>" for n, s, f in zip(self.names, self.slack, self.full))
        self.message = note
        self.status.value = (f"<table><tr><th>tendon</th><th>slack</th><th>full</th></tr>{rows}</table>"
                             + (f"<p>{status_html(note, error)}</p>" if note else ""))

    def _error(self, text):
        self._show(text, error=True)

    def _save(self):
        bad = [n for n, s, f in zip(self.names, self.slack, self.full) if s == f]
        if bad:
            self._error(f"slack and full are equal for {bad}: move them apart")
            return
        self.calibration = TendonCalibration(self.slack, self.full, self.names, self.servos.units)
        self.servos.calibration = self.calibration
        try:
            if self.path is not None:
                self.calibration.save(self.path)
        except OSError as err:
            self._error(f"could not save to {self.path}: {err}. The calibration is kept: "
                        f"panel.calibration.save(path) writes it elsewhere. Tendons released.")
            return
        finally:
            self.servos.release()           # slack, whether or not the file was written
        self._show(f"saved{' to ' + str(self.path) if self.path else ''}; tendons released")


class KeyframeEditor:
    """One slider per tendon, a time box, and buttons to add a keyframe at that time
    and to preview the motion on the virtual hand (``preview(keyframes)``)."""

    def __init__(self, names, preview=None):
        import ipywidgets as w

        self.names = tuple(names)
        self.sliders = [w.FloatSlider(0.0, min=0.0, max=1.0, step=0.01, description=n[:14]) for n in names]
        self.time = w.FloatText(0.0, description="time (s)")
        self.add = w.Button(description="add keyframe")
        self.show = w.Button(description="preview")
        self.table = w.HTML()
        self.keyframes = None
        self._Keyframes, self._preview = Keyframes, preview
        self.add.on_click(widget_action(lambda _: self._add(), self._error))
        self.show.on_click(widget_action(lambda _: self._show_motion(), self._error))
        self.widget = w.VBox([w.GridBox(self.sliders, layout=w.Layout(grid_template_columns="repeat(2, 1fr)")),
                              w.HBox([self.time, self.add, self.show]), self.table])

    def _add(self):
        a = [s.value for s in self.sliders]
        try:
            if self.keyframes is None:
                self.keyframes = self._Keyframes([self.time.value], [a], self.names)
            else:
                self.keyframes.add(self.time.value, a)
        except ValueError as err:
            self._error(str(err))
            return
        self._list()
        self.time.value = float(self.time.value) + 1.0

    def _show_motion(self):
        if self.keyframes is None:
            self._error("no keyframes yet: add one first")
        elif self._preview is not None:
            self._preview(self.keyframes)

    def _list(self, note=""):
        rows = [] if self.keyframes is None else [
            f"t = {t:.2f} s: " + ", ".join(f"{v:.2f}" for v in row)
            for t, row in zip(self.keyframes.times, self.keyframes.activations)]
        self.table.value = "<br>".join(rows) + note

    def _error(self, text):
        # the keyframes so far stay listed: an error never hides what was added
        self._list(f"<p>{status_html(text, error=True)}</p>")


class LoopMonitor:
    """A line of text with the loop's rate and our own time per cycle. Pass
    ``monitor.on_cycle`` as teleoperate's ``on_cycle``: it only stores the latest
    figures; a background thread redraws the text a few times a second (a widget
    update from inside the loop can block it for many milliseconds)."""

    def __init__(self, every=50, refresh_s=0.25):
        import ipywidgets as w

        self.every, self.refresh_s = every, refresh_s
        self.widget = w.HTML("waiting for the loop ...")
        self._latest, self._thread = None, None

    def on_cycle(self, stats, activations):
        if stats.cycles % self.every == 0:
            self._latest = (stats.cycles, list(stats.own_ms[-self.every:]),
                            list(stats.glove_ms[-self.every:]), np.array(activations))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._redraw, daemon=True)
                self._thread.start()

    def _redraw(self):
        shown, idle = None, 0.0
        while idle < 2.0:
            latest = self._latest
            if latest is not None and latest is not shown:
                cycles, own, glove, a = latest
                self.widget.value = (f"cycle {cycles}: our code {np.median(own):.2f} ms, glove "
                                     f"{np.median(glove):.2f} ms, activations "
                                     + " ".join(f"{v:.2f}" for v in a))
                shown, idle = latest, 0.0
            time.sleep(self.refresh_s)
            idle += self.refresh_s
