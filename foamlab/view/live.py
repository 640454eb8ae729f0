"""Interactive solving: sliders that never queue, and a status line that never hides
a failure.

A slider dragged across its range sends dozens of values; solving each in the widget
callback (15 ms) queued them all, so the view lagged a drag by seconds. A
:class:`LiveSolver` keeps only the latest request: a worker thread solves it with a
warm start from the last equilibrium, draws the converged pose, and takes the next
latest request, dropping the stale ones. :class:`TendonPanel` puts one slider per
tendon, a status line and a "relax" button on top of it.
"""
from __future__ import annotations

import threading
import time

import numpy as np

__all__ = ["LiveSolver", "TendonPanel"]


class LiveSolver:
    """Solve the latest requested activations in a worker thread; stale requests
    are dropped, every converged pose is drawn (``scene.update``) and reported.

    Parameters
    ----------
    simulator : foamlab.Simulator; the worker solves on its own copy, so the
        notebook can go on using this one.
    scene : optional :class:`foamlab.view.scene.HandScene` to draw each converged pose in.
    on_status : optional callback(text) with a one-line status after every solve
        ("converged in 12 ms, ..." or what went wrong and what to do).
    on_result : optional callback(result) after every converged solve.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> live = LiveSolver(sim)
    >>> for value in np.linspace(0, 0.5, 20):          # a drag: 20 values at once
    ...     live.request({"finger1_flexor": value})
    >>> res = live.wait()
    >>> bool(res.converged), float(res.activations[0]), live.solved < 20
    (True, 0.5, True)
    >>> live.close()
    """

    def __init__(self, simulator, scene=None, on_status=None, on_result=None):
        self.simulator = simulator.copy()
        self.scene = scene
        self.on_status = on_status
        self.on_result = on_result
        self.result = self.simulator.solve(np.zeros(simulator.hand.n_tendons))
        self.status = "ready"
        self.requested = self.solved = self.dropped = self.failed = 0
        self.solve_ms: list[float] = []
        self._pending = None
        self._busy = False
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="foamlab-live-solver", daemon=True)
        self._thread.start()

    def request(self, activations) -> None:
        """Ask for a pose (array or {tendon name: activation}); returns at once. A
        request not yet started when the next one comes is dropped."""
        with self._cond:
            if self._closed:
                raise RuntimeError("this LiveSolver is closed; make a new one")
            if self._pending is not None:
                self.dropped += 1
            self._pending = activations
            self.requested += 1
            self._cond.notify()

    def wait(self, timeout: float = 30.0):
        """Block until every request is solved; returns the latest result."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"the live solver is still busy after {timeout} s")
                self._cond.wait(left)
        return self.result

    def close(self) -> None:
        """Stop the worker thread (it also stops with the kernel)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=5)

    def _work(self):
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                activations, self._pending = self._pending, None
                self._busy = True
            try:
                self._solve(activations)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _solve(self, activations):
        start = self.result if self.result.converged else None
        t0 = time.perf_counter()
        try:
            res = self.simulator.solve(activations, x0=start)
        except Exception as err:      # bad input or a solver error: say so, keep the last pose
            self.failed += 1
            self._report(f"could not solve: {type(err).__name__}: {err} (the view keeps the last pose; "
                         f"move a slider to try again)")
            return
        ms = 1e3 * (time.perf_counter() - t0)
        self.solve_ms.append(ms)
        self.solved += 1
        if not res.converged:
            self.failed += 1
            self._report(f"NOT converged: {res.message} (residual {res.residual:.1e} N after "
                         f"{res.iterations} iterations); the view keeps the last converged pose")
            return
        self.result = res
        try:
            if self.scene is not None:
                self.scene.update(res)
            if self.on_result is not None:
                self.on_result(res)
        except Exception as err:
            self.failed += 1
            self._report(f"solved, but drawing failed: {type(err).__name__}: {err}")
            return
        self._report(f"converged in {ms:.0f} ms ({res.iterations} iterations, {res.factorizations} "
                     f"factorisations, residual {res.residual:.1e} N)")

    def _report(self, text):
        self.status = text
        if self.on_status is not None:
            try:
                self.on_status(text)
            except Exception:
                pass                  # a broken status callback must not stop the solver


class TendonPanel:
    """One slider per tendon driving a :class:`LiveSolver`, a status line, a "relax"
    button; clicks on the hand mark the picked node and name it on the status line.
    Display ``panel.widget`` (or the panel itself) next to ``scene``.

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> panel = TendonPanel(foamlab.Simulator(hand), foamlab.view.scene.HandScene(hand))
    >>> panel.sliders[0].value = 0.4
    >>> bool(panel.live.wait().converged), panel.message.startswith("converged")
    (True, True)
    """

    def __init__(self, simulator, scene=None, *, step: float = 0.01):
        import ipywidgets as w

        if isinstance(step, bool) or not isinstance(step, (int, float)) or not 0 < step <= 1:
            raise ValueError(f"step must be an activation step in (0, 1], got {step!r}")
        self.hand = simulator.hand
        self.scene = scene
        self.message = "ready"
        self.status = w.HTML("ready", layout=w.Layout(min_height="1.5em"))
        self.sliders = [w.FloatSlider(value=0.0, min=0.0, max=1.0, step=step, description=name,
                                      style={"description_width": "120px"}, continuous_update=True,
                                      readout_format=".2f") for name in self.hand.tendon_names]
        self.relax = w.Button(description="relax (all slack)")
        self.live = LiveSolver(simulator, scene, on_status=self._show)
        for s in self.sliders:
            s.observe(self._on_slider, names="value")
        self.relax.on_click(self._on_relax)
        if scene is not None:
            scene.on_pick(self._on_pick)
        self.widget = w.VBox([*self.sliders, w.HBox([self.relax]), self.status])

    def activations(self) -> np.ndarray:
        return np.array([s.value for s in self.sliders])

    def _on_slider(self, _change):
        try:
            self.live.request(self.activations())
        except Exception as err:
            self._show(f"could not ask for that pose: {type(err).__name__}: {err}")

    def _on_relax(self, _button):
        for s in self.sliders:
            s.unobserve(self._on_slider, names="value")
            s.value = 0.0
            s.observe(self._on_slider, names="value")
        self._on_slider(None)

    def _on_pick(self, pick):
        tips = [name for name, idx in self.hand.fingertips.items() if pick.node in idx]
        where = f" (fingertip {tips[0]})" if tips else ""
        self.scene.mark_nodes([pick.node])
        self._show(f"picked node {pick.node}{where} at ({', '.join(f'{1e3 * v:.1f}' for v in pick.point)}) mm")

    def _show(self, text):
        self.message = text
        colour = "#a00" if text.startswith(("could not", "NOT", "solved, but")) else "#333"
        self.status.value = f'<span style="color:{colour}" class="foamlab-status">{text}</span>'

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)
