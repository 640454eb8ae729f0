"""Views of a foam hand: the deformed surface, tendons coloured by tension, fingertip
markers, picked nodes; live in JupyterLab and as self-contained HTML pages.

A :class:`HandScene` draws one hand in a :class:`foamlab.view.handview.HandView` (meshcat's
viewer in a Jupyter widget, see that module for why): the faces go to the browser
once, each :meth:`HandScene.update` is one binary message of node positions and
tendon colours, clicks and shift+drags on the hand come back to Python
(:meth:`HandScene.on_pick`, :meth:`HandScene.on_drag`). Several scenes can share one
view (side by side, with ``offset``). Display the scene (or ``scene.view``) in a cell
to see it; :meth:`HandScene.save_html` writes a page that needs no server.

    >>> import foamlab, numpy as np
    >>> hand = foamlab.hands.four_finger()
    >>> scene = foamlab.view.scene.HandScene(hand)
    >>> res = foamlab.Simulator(hand).solve(np.full(10, 0.2))
    >>> scene.update(res)
    >>> html = scene.static_html()
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from foamlab._util import positive, whole
from foamlab.model.hand import Hand
from foamlab.view.handview import Drag, HandView, Pick, tendon_points_of

__all__ = ["HandScene", "HandView", "Pick", "Drag", "tension_colors"]

FOAM_COLOR = 0xE8B04A
TIP_COLOR = 0xD62728


def tension_colors(tensions, max_tension=None) -> np.ndarray:
    """RGB in [0, 1] per tendon: grey when slack, blue (low) to red (high tension).

    Example
    -------
    >>> tension_colors([0.0, 5.0, 10.0]).round(2).tolist()[0]
    [0.55, 0.55, 0.55]
    """
    t = np.asarray(tensions, float)
    top = max_tension if max_tension is not None else max(float(t.max(initial=0.0)), 1e-12)
    s = np.clip(t / top, 0.0, 1.0)[:, None]
    cold, hot = np.array([0.12, 0.35, 0.95]), np.array([0.95, 0.1, 0.1])
    rgb = (1 - s) * cold + s * hot
    rgb[t <= 0] = 0.55
    return rgb


class HandScene:
    """One hand drawn in a 3D view.

    Parameters
    ----------
    hand : Hand
    view : the :class:`HandView` to draw in (share one between scenes to show hands
        side by side); a new one by default (``scene.view``).
    prefix : the name of this hand in the view (unique per view).
    color, opacity : foam colour (0xRRGGBB) and opacity (the view's "see-through"
        button toggles it too); tendons are drawn through the foam either way.
    max_tension : tension (N) that maps to full red; None scales to the largest.
    offset : (3,) translation in m applied to everything drawn.
    height : height of a new view in pixels.

    Example
    -------
    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> left = HandScene(hand, prefix="left", offset=(-0.06, 0, 0))
    >>> right = HandScene(hand, view=left.view, prefix="right", offset=(0.06, 0, 0))
    >>> len(left.view.layers)
    2
    """

    def __init__(self, hand: Hand, view: HandView | None = None, *, prefix: str = "foamlab",
                 color: int = FOAM_COLOR, opacity: float = 1.0, max_tension: float | None = None,
                 tip_radius: float = 0.003, offset=(0.0, 0.0, 0.0), height: int = 420):
        if not isinstance(hand, Hand):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        if view is not None and not isinstance(view, HandView):
            raise TypeError(f"view must be a foamlab.view.scene.HandView (scenes no longer use a meshcat "
                             f"server), got {type(view).__name__}; leave it out for a new view")
        self.hand = hand
        self.offset = np.asarray(offset, dtype=float)
        if self.offset.shape != (3,) or not np.all(np.isfinite(self.offset)):
            raise ValueError(f"offset must be three finite numbers in m, got {offset!r}")
        if not 0.0 < float(opacity) <= 1.0:
            raise ValueError(f"opacity must lie in (0, 1], got {opacity!r}")
        positive(tip_radius, "tip_radius", "m; 0.003 is 3 mm")
        self.view = HandView(height=whole(height, "height", 50, " (pixels)")) if view is None else view
        if opacity < 1.0:
            self.view.foam_opacity = float(opacity)
        self.prefix = prefix.strip("/")
        self.max_tension = max_tension
        self.color, self.tip_radius = int(color), float(tip_radius)
        self.update_seconds: list[float] = []
        self.x = hand.nodes.copy()
        self.tensions = np.zeros(hand.n_tendons)
        self._drawn = self.view.add_layer(self.prefix, hand, color=color, tip_radius=tip_radius,
                                          positions=hand.nodes + self.offset)
        self._tendon_points = tendon_points_of(hand)

    # ------------------------------------------------------------ drawing
    def draw(self, x=None, tensions=None):
        """Draw the hand at positions x (default: rest), tendons and fingertips."""
        self.update(self.hand.nodes if x is None else x, tensions=tensions)

    def _pose(self, state, tensions=None):
        if hasattr(state, "x") and hasattr(state, "tendon_tensions"):
            x, tensions = state.x, state.tendon_tensions if tensions is None else tensions
        else:
            x = state
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            x = np.empty(0)
        if x.shape != (self.hand.n_nodes, 3):
            shape = f" of shape {x.shape}" if isinstance(state, (np.ndarray, list, tuple)) else ""
            raise ValueError(f"a pose is a SolveResult or node positions ({self.hand.n_nodes}, 3) in m, "
                             f"got {type(state).__name__}{shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("positions contain NaN or infinity")
        tensions = np.zeros(self.hand.n_tendons) if tensions is None else np.asarray(tensions, float)
        if tensions.shape != (self.hand.n_tendons,):
            raise ValueError(f"tensions must have length {self.hand.n_tendons}, got {tensions.shape}")
        return x, tensions

    def update(self, state, tensions=None):
        """Show a pose: a SolveResult, or node positions (n_nodes, 3) with optional
        tendon tensions (N). One message: the drawn nodes' positions (float32) and
        the tendons' colours."""
        t0 = time.perf_counter()
        x, tensions = self._pose(state, tensions)
        self.x, self.tensions = x, tensions
        self.view.send_pose(self.prefix, self._shown(x + self.offset), tension_colors(tensions, self.max_tension))
        self.update_seconds.append(time.perf_counter() - t0)

    def set_hand(self, hand: Hand):
        """Draw another hand of the same mesh in this scene's place (e.g. after a
        routing edit: the tendons change, the camera stays)."""
        if not isinstance(hand, Hand):
            raise TypeError(f"set_hand takes a foamlab.Hand, got {type(hand).__name__}")
        if hand.nodes.shape != self.hand.nodes.shape:
            raise ValueError("set_hand takes a hand of the same mesh; make a new HandScene for another hand")
        self.hand = hand
        self._drawn = self.view.add_layer(self.prefix, hand, color=self.color, tip_radius=self.tip_radius,
                                          positions=self.x + self.offset, replace=True)
        self._tendon_points = tendon_points_of(hand)
        self.tensions = np.zeros(hand.n_tendons)

    def _shown(self, x):
        """The positions the view draws: its nodes, then any tendon points between nodes."""
        if self._tendon_points is None:
            return x[self._drawn]
        return np.vstack([x[self._drawn], self._tendon_points.points(x)])

    def show_points(self, name, points, color=0x2CA02C, radius=0.0025):
        """Markers (e.g. target fingertips) at ``points`` (k, 3) m."""
        points = np.asarray(points, float).reshape(-1, 3) + self.offset
        self.view.set_markers(f"{self.prefix}/{name}", points, color=color, radius=radius)

    def mark_nodes(self, nodes):
        """Mark nodes (e.g. the ones picked) with green spheres that follow the pose."""
        others = [p for p in self.view.picked if p["layer"] != self.prefix]
        self.view.picked = others + [{"layer": self.prefix, "node": int(n)} for n in np.atleast_1d(nodes)]

    def reset_camera(self):
        """Frame the view on its hands again."""
        self.view.reset_camera()

    # ---------------------------------------------------------- interaction
    def on_pick(self, callback):
        """Call ``callback(pick)`` when this hand is clicked: a :class:`Pick` with the
        node, face (row of ``hand.faces``), barycentric coordinates and the point in
        the hand's own frame (m)."""
        def mine(pick):
            if pick.layer == self.prefix:
                pick.point = pick.point - self.offset
                callback(pick)
        mine.__name__ = getattr(callback, "__name__", "pick callback")
        self.view.on_pick(mine)

    def on_drag(self, callback):
        """Call ``callback(drag)`` for a shift+drag that starts on this hand: a
        :class:`Drag` (phase "start", "move" or "end", the node, the target point in
        the hand's frame, on the plane facing the camera through the picked point)."""
        def mine(drag):
            if drag.layer == self.prefix:
                if drag.point is not None:
                    drag.point = drag.point - self.offset
                if drag.surface is not None:
                    drag.surface = drag.surface - self.offset
                callback(drag)
        mine.__name__ = getattr(callback, "__name__", "drag callback")
        self.view.on_drag(mine)

    # ------------------------------------------------------------ output
    def static_html(self, frames=None, fps: float = 30.0) -> str:
        """A self-contained HTML page of the view (every hand in it); with ``frames``
        (SolveResults or (n_nodes, 3) positions) this hand plays them in a loop."""
        animation = None
        if frames is not None:
            poses = [self._pose(f) for f in frames]
            if not poses:
                raise ValueError("frames is empty: give at least one pose to animate")
            animation = {self.prefix: (np.stack([self._shown(x + self.offset) for x, _ in poses]),
                                       np.stack([tension_colors(t, self.max_tension) for _, t in poses]))}
        return self.view.static_html(animation=animation, fps=fps,
                                     title=f"foamlab: {self.hand.metadata.get('name', 'hand')}")

    def save_html(self, path, frames=None, fps: float = 30.0) -> Path:
        """Write :meth:`static_html` to a file and return its path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.static_html(frames=frames, fps=fps))
        return path

    def jupyter_cell(self, height: int | None = None):
        """The live view, for display in a notebook cell."""
        if height is not None:
            self.view.height = int(height)
        return self.view

    def _repr_mimebundle_(self, **kwargs):
        return self.view._repr_mimebundle_(**kwargs)
