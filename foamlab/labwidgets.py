"""Notebook widgets for the lab bench (ipywidgets): tendon calibration by jogging, a
keyframe editor and a loop-rate display. Each works with or without hardware and can
be driven from code (set ``.value``, call ``.click()``), which the tests do."""
from __future__ import annotations

import numpy as np

__all__ = ["TendonCalibrationPanel", "KeyframeEditor", "LoopMonitor"]


class TendonCalibrationPanel:
    """Jog each tendon's servo with a slider; mark where the tendon is just slack and
    where it reaches its maximum; save. ``calibration`` is the result (a
    :class:`~foamlab.hardware.TendonCalibration`) once every tendon is marked."""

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
        self.position.observe(lambda ch: servos.jog(self.tendon.value, ch["new"]), names="value")
        self.mark_slack.on_click(lambda _: self._mark(self.slack))
        self.mark_full.on_click(lambda _: self._mark(self.full))
        self.save.on_click(lambda _: self._save())
        self.widget = w.VBox([w.HBox([self.tendon, self.position]),
                              w.HBox([self.mark_slack, self.mark_full, self.save]), self.status])
        self.calibration = None
        self._show()

    def _mark(self, which):
        which[self.tendon.value] = int(self.position.value)
        self._show()

    def _show(self):
        done = all(s is not None and f is not None for s, f in zip(self.slack, self.full))
        self.save.disabled = not done
        rows = "".join(f"<tr><td>{n}</td><td>{s if s is not None else '-'}</td><td>{f if f is not None else '-'}"
                       f"</td></tr>" for n, s, f in zip(self.names, self.slack, self.full))
        self.status.value = f"<table><tr><th>tendon</th><th>slack</th><th>full</th></tr>{rows}</table>"

    def _save(self):
        from .hardware import TendonCalibration

        bad = [n for n, s, f in zip(self.names, self.slack, self.full) if s == f]
        if bad:
            self.status.value += f"<b>slack and full are equal for {bad}: move them apart</b>"
            return
        self.calibration = TendonCalibration(self.slack, self.full, self.names, self.servos.units)
        self.servos.calibration = self.calibration
        if self.path is not None:
            self.calibration.save(self.path)
        self.servos.release()
        self.status.value += f"<p>saved{' to ' + str(self.path) if self.path else ''}; tendons released</p>"


class KeyframeEditor:
    """One slider per tendon, a time box, and buttons to add a keyframe at that time
    and to preview the motion on the virtual hand (``preview(keyframes)``)."""

    def __init__(self, names, preview=None):
        import ipywidgets as w

        from .keyframes import Keyframes

        self.names = tuple(names)
        self.sliders = [w.FloatSlider(0.0, min=0.0, max=1.0, step=0.01, description=n[:14]) for n in names]
        self.time = w.FloatText(0.0, description="time (s)")
        self.add = w.Button(description="add keyframe")
        self.show = w.Button(description="preview")
        self.table = w.HTML()
        self.keyframes = None
        self._Keyframes, self._preview = Keyframes, preview
        self.add.on_click(lambda _: self._add())
        self.show.on_click(lambda _: self._preview and self.keyframes and self._preview(self.keyframes))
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
            self.table.value = f"<b>{err}</b>"
            return
        self.table.value = "<br>".join(f"t = {t:.2f} s: " + ", ".join(f"{v:.2f}" for v in row)
                                       for t, row in zip(self.keyframes.times, self.keyframes.activations))
        self.time.value = float(self.time.value) + 1.0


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
                import threading

                self._thread = threading.Thread(target=self._redraw, daemon=True)
                self._thread.start()

    def _redraw(self):
        import time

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
