"""The tendon design studio: edit a routing by clicking on the hand (paper Sec. V-A).

"Users can pick sets of nodes to create tendon routings", and "add, alter and remove
tendons". :class:`RoutingStudio` puts a :class:`foamlab.model.routing.Routing` behind the 3D view:
a click on the hand adds a via point to the selected tendon, a shift+drag that starts on a
via point moves it over the surface, and every change re-solves the hand at once (each
tendon has its slider; rest length, contraction and tension are shown). Undo and redo cover
every edit; an edit the routing refuses (a segment that leaves the body, points too close)
is undone and the status line says why. Helpers mirror a tendon across its finger's
mid-plane, copy it to another finger and lay "straight up the palm / back side" presets
(finger frames from :mod:`foamlab.model.anatomy`). Two drag modes pose the hand: *poke* pulls
the foam with a soft spring (feel its compliance), *reach* lets go into the activations
that bring the dragged node closest to where it was let go (:func:`foamlab.design.posing.reach`).
A recorder keeps poses as tendon keyframes, plays them in the view and saves the JSON
that ``Keyframes.play(servos)`` plays on the bench. Everything the buttons do is a
method too, so a notebook (or a test) can script a design.
"""
from __future__ import annotations

from pathlib import Path

import ipywidgets as w
import numpy as np

from foamlab._util import positive, widget_action
from foamlab.design.motions import Recorder, play
from foamlab.design.posing import poke, reach
from foamlab.model.anatomy import finger_frames, frame_map
from foamlab.model.hand import Hand
from foamlab.model.routing import MAX_PATCH_RADIUS, Routing
from foamlab.sim.simulator import Simulator
from foamlab.view.live import LiveSolver
from foamlab.view.scene import HandScene

__all__ = ["RoutingStudio", "tendon_report"]

#: a shift+drag that starts this close to a via point of the selected tendon moves it (m)
GRAB_RADIUS = 0.006
#: a preset starts this far below the fingertip and runs this fraction of the finger's length
PRESET_TIP_GAP, PRESET_LENGTH = 0.004, 0.75
_TWINS = (("left", "right"), ("right", "left"), ("radial", "ulnar"), ("ulnar", "radial"))


def tendon_report(hand: Hand, **simulator_options):
    """Per tendon: via points, rest length, maximum contraction, patch radius, the
    tension with that tendon alone at activation 1, and its column of the fingertip
    Jacobian at rest (moment arms: how far each fingertip moves per unit activation,
    mm, for the fingertip it moves most). A pandas DataFrame indexed by tendon.

    Example
    -------
    >>> import foamlab
    >>> report = tendon_report(foamlab.hands.four_finger())
    >>> report.loc["finger1_flexor", "moves most"]
    'finger1'
    """
    import pandas as pd

    sim = Simulator(hand, **simulator_options)
    routing = Routing.from_hand(hand)
    small = np.full(hand.n_tendons, 0.02)          # just taut: a slack tendon has no moment arm
    J = sim.fingertip_jacobian(sim.solve(small)).reshape(hand.n_fingers, 3, hand.n_tendons)
    rows = []
    for t, name in enumerate(hand.tendon_names):
        route = routing.route(name)
        alone = np.zeros(hand.n_tendons)
        alone[t] = 1.0
        res = sim.solve(alone)
        arm = np.linalg.norm(J[:, :, t], axis=1)
        rows.append({"tendon": name, "via points": len(route.via),
                     "rest length (mm)": 1e3 * hand.tendon_rest_lengths[t],
                     "max contraction": route.max_contraction, "patch (mm)": 1e3 * route.patch_radius,
                     "tension at 1, alone (N)": res.tendon_tensions[t] if res.converged else np.nan,
                     "moves most": hand.fingertip_names[int(np.argmax(arm))],
                     "fingertip mm per activation": 1e3 * arm.max()})
    return pd.DataFrame(rows).set_index("tendon")


class RoutingStudio:
    """Design a hand's tendons in the 3D view.

    Parameters
    ----------
    hand : the hand to design on (its routing, or its node-bound tendons, is the start).
    patch_radius : new tendons spread each via point's pull over this radius (m).
    max_contraction : activation 1 of a new tendon.
    simulator_options : keyword arguments for every :class:`foamlab.Simulator` the
        studio makes (e.g. ``max_tension``).
    height : of the view, in pixels.

    Example
    -------
    >>> import foamlab
    >>> studio = RoutingStudio(foamlab.hands.four_finger())
    >>> studio.new_tendon("finger2_short")
    >>> studio.add_point((0.0, 0.0215, 0.07)); studio.add_point((0.0, 0.0205, 0.045))
    >>> "finger2_short" in studio.hand.tendon_names, len(studio.sliders)
    (True, 11)
    >>> studio.undo(); "finger2_short" in studio.hand.tendon_names
    False
    >>> studio.close()
    """

    def __init__(self, hand: Hand, *, patch_radius: float = 0.003, max_contraction: float = 0.5,
                 simulator_options=None, height: int = 460):
        if not isinstance(hand, Hand):
            raise TypeError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        self.routing = Routing.from_hand(hand)
        # a design binds its patches affinely; a hand file of the offset model (the shipped
        # patched hands) is converted, and the status line says so (foamlab.model.routing)
        converted = self.routing.patch_model == "offset" and any(
            self.routing.route(n).patch_radius > 0 for n in self.routing.names)
        if converted:
            self.routing = self.routing.with_patch_model("affine")
        self._base = hand
        self.patch_radius = positive(patch_radius, "patch_radius", "m; 0.003 is 3 mm") if patch_radius else 0.0
        if self.patch_radius > MAX_PATCH_RADIUS:
            raise ValueError(f"patch_radius must be 0..{MAX_PATCH_RADIUS} m (0.003 is 3 mm), got {patch_radius!r}")
        self.max_contraction = positive(max_contraction, "max_contraction", "a fraction of the rest length")
        if self.max_contraction > 1:
            raise ValueError(f"max_contraction must lie in (0, 1], got {max_contraction!r}")
        self.simulator_options = dict(simulator_options or {})
        self.hand = hand.with_routing(self.routing) if hand.routing is None or converted else hand
        self.scene = HandScene(self.hand, height=height)
        self.selected = self.hand.tendon_names[0] if self.hand.n_tendons else None
        self.pending: dict = {}                 # new tendons with fewer than two via points
        self.mode = "add"
        self.message = "ready"
        self._drag = None
        self._poke = None
        self._reach_target = None
        self._quiet = False
        self.activations = {}

        self.frames = finger_frames(self.hand)
        self.recorder = Recorder(self.hand.tendon_names)
        self.recordings: list = []                  # earlier motions, kept when the tendons change
        self._make_controls()
        self._connect()
        self.live = None
        self.simulator = None
        self._rebuild()
        if converted:                           # on the edit line, which the solves leave alone
            self._edited("this hand's patches used the offset model, whose rest offsets do not turn with "
                         "the fingers; the studio binds them affinely (foamlab.model.routing, its README)")
        self.widget = self._arrange()

    # ------------------------------------------------------------ the panel
    def _make_controls(self) -> None:
        """The panel's widgets: the tendon list, edit and mode buttons, helpers, motion
        controls, the status and edit lines (the sliders come with each rebuild)."""
        self.tendon_list = w.Select(options=self.hand.tendon_names, value=self.selected, rows=8,
                                    description="tendons")
        self.name_box = w.Text(placeholder="name of a new tendon", layout=w.Layout(width="180px"))
        self.buttons = {label: w.Button(description=label, layout=w.Layout(width="auto"))
                        for label in ("new tendon", "rename", "remove", "undo", "redo")}
        self.mode_buttons = w.ToggleButtons(options=[("click adds a via point", "add"),
                                                     ("click selects", "select"),
                                                     ("shift+drag pokes the foam", "poke"),
                                                     ("shift+drag poses by the tendons", "reach")],
                                            value="add")
        self.segment_kind = w.ToggleButtons(options=["straight", "geodesic"], value="straight",
                                            description="new segments")
        self.finger_choice = w.Dropdown(options=list(self.frames), description="finger",
                                        layout=w.Layout(width="190px"))
        self.helper_buttons = {label: w.Button(description=label, layout=w.Layout(width="auto"))
                               for label in ("mirror", "copy to finger", "palm-side preset", "back-side preset")}
        self.hold = w.BoundedFloatText(value=1.0, min=0.05, max=600.0, step=0.1, description="s to pose",
                                       layout=w.Layout(width="160px"))
        self.motion_path = w.Text(value="motion.json", description="file", layout=w.Layout(width="230px"))
        self.motion_buttons = {label: w.Button(description=label, layout=w.Layout(width="auto"))
                               for label in ("record pose", "play", "save motion", "clear poses")}
        self.motion_line = w.HTML("no poses recorded")
        self.motion_line.add_class("foamlab-motion")
        self.info = w.HTML()
        self.status = w.HTML("ready", layout=w.Layout(min_height="1.5em"))
        self.status.add_class("foamlab-status")
        self.status.add_class("foamlab-studio-status")
        self.edit_line = w.HTML("")                  # the last edit, kept while solves report
        self.edit_line.add_class("foamlab-edit")
        self.slider_box = w.VBox()
        self.sliders = {}

    def _connect(self) -> None:
        """Every widget and view callback; the buttons act through :meth:`_ui`, so a
        failure is said on the status line."""
        self.helper_buttons["mirror"].on_click(lambda _: self._ui(self.mirror))
        self.helper_buttons["copy to finger"].on_click(lambda _: self._ui(self.copy_to, self.finger_choice.value))
        self.helper_buttons["palm-side preset"].on_click(
            lambda _: self._ui(self.add_preset, self.finger_choice.value, "palm"))
        self.helper_buttons["back-side preset"].on_click(
            lambda _: self._ui(self.add_preset, self.finger_choice.value, "back"))
        self.motion_buttons["record pose"].on_click(lambda _: self._ui(self.record_pose))
        self.motion_buttons["play"].on_click(lambda _: self._ui(self.play_motion))
        self.motion_buttons["save motion"].on_click(lambda _: self._ui(self.save_motion, self.motion_path.value))
        self.motion_buttons["clear poses"].on_click(lambda _: self._ui(self.clear_poses))
        self.tendon_list.observe(self._on_select, names="value")
        self.mode_buttons.observe(lambda c: setattr(self, "mode", c["new"]), names="value")
        self.buttons["new tendon"].on_click(lambda _: self._ui(self.new_tendon, self.name_box.value))
        self.buttons["rename"].on_click(lambda _: self._ui(self.rename, self.name_box.value))
        self.buttons["remove"].on_click(lambda _: self._ui(self.remove))
        self.buttons["undo"].on_click(lambda _: self._ui(self.undo))
        self.buttons["redo"].on_click(lambda _: self._ui(self.redo))
        self.scene.on_pick(self._on_pick)
        self.scene.on_drag(self._on_drag)

    def _arrange(self):
        """The layout: the view on top at full width, the controls and sliders below."""
        # (in an HBox a width:100% canvas gets no width)
        return w.VBox([self.scene.view, self.status, w.HBox([
            w.VBox([self.tendon_list, w.HBox([self.name_box, *self.buttons.values()]), self.mode_buttons,
                    self.segment_kind, w.HBox([self.finger_choice, *self.helper_buttons.values()]),
                    self.info, self.edit_line,
                    w.HBox([self.hold, *self.motion_buttons.values()]), w.HBox([self.motion_path, self.motion_line])]),
            self.slider_box])])

    # ------------------------------------------------------------ editing
    def new_tendon(self, name: str) -> None:
        """Start a tendon: the next two clicks (or :meth:`add_point` calls) are its
        anchor and its next via point; later ones extend it toward its exit."""
        name = (name or "").strip()
        if not name:
            raise ValueError("give the new tendon a name (the text box next to 'new tendon')")
        if name in self.routing.names or name in self.pending:
            raise ValueError(f"there is already a tendon {name!r}")
        self.pending[name] = []
        self.selected = name
        self._say(f"{name}: click its anchor (the distal end, where it is tied), then its next via points")

    def add_point(self, where) -> None:
        """Add a via point (a 3D point on or near the surface, a node index, or a
        :class:`foamlab.view.scene.Pick`) at the exit end of the selected tendon."""
        if self.selected is None:
            raise ValueError("select a tendon or start a new one first")
        if hasattr(where, "face") and hasattr(where, "bary"):
            where = self.routing.via_point(np.asarray(where.point, float))
        name = self.selected
        if name in self.pending:
            points = self.pending[name] + [self.routing.via_point(where)]
            if len(points) < 2:
                self.pending[name] = points
                self._say(f"{name}: anchor placed; click its next via point")
                return
            self._change(lambda: self.routing.add_tendon(
                name, points, self.segment_kind.value, max_contraction=self.max_contraction,
                patch_radius=self.patch_radius))
            del self.pending[name]
        else:
            route = self.routing.route(name)
            self._change(lambda: self.routing.insert_via(name, len(route.via), where, self.segment_kind.value))
        via = self.routing.positions(name)
        self._edited(f"{name}: via point {len(via) - 1} added at {_mm(via[-1])}")

    def move_point(self, index: int, where) -> None:
        """Move via point ``index`` of the selected tendon to ``where`` (projected onto the surface)."""
        name = self._selected_route()
        self._change(lambda: self.routing.move_via(name, index, where))
        self._edited(f"{name}: via point {index} moved to {_mm(self.routing.positions(name)[index])}")

    def delete_point(self, index: int) -> None:
        self._change(lambda: self.routing.delete_via(self._selected_route(), index))

    def rename(self, new: str) -> None:
        old = self._selected_route()
        self._change(lambda: self.routing.rename_tendon(old, (new or "").strip()))
        self.selected = (new or "").strip()
        self._refresh_list()

    def remove(self) -> None:
        name = self.selected
        if name in self.pending:
            del self.pending[name]
            self.selected = self.routing.names[0] if self.routing.names else None
            self._say(f"dropped the unfinished tendon {name!r}")
            return
        self._change(lambda: self.routing.remove_tendon(self._selected_route()))

    def undo(self) -> None:
        self._change(self.routing.undo, undoable=False)
        self._edited("undone: " + self._summary())

    def redo(self) -> None:
        self._change(self.routing.redo, undoable=False)
        self._edited("redone: " + self._summary())

    def _summary(self) -> str:
        name = self.selected
        if name in self.routing.names:
            via = self.routing.positions(name)
            return f"{name} has {len(via)} via points, the last at {_mm(via[-1])}"
        return f"{len(self.routing.names)} tendons"

    # ------------------------------------------------------------ helpers
    def finger_of(self, name: str) -> str:
        """The finger a tendon belongs to: the one whose tip is nearest its anchor."""
        anchor = self.routing.positions(name)[0]
        return min(self.frames, key=lambda f: np.linalg.norm(self.frames[f].tip - anchor))

    def mirror(self, new_name: str | None = None) -> str:
        """Add the selected tendon's mirror image across its finger's mid-plane (the
        plane through the finger's axis and its palm side): a left lateral tendon's
        right twin. Named by swapping left/right (or radial/ulnar), else ``<name>_mirrored``.
        Returns the new tendon's name, which becomes the selected one."""
        name = self._selected_route()
        new = self._free_name(new_name or _twin(name))
        point, normal = self.frames[self.finger_of(name)].mid_plane()
        self._change(lambda: self.routing.mirror_tendon(name, new, point, normal))
        return self._select_new(new, f"{new}: {name} mirrored across {self.finger_of(name)}'s mid-plane")

    def copy_to(self, finger: str, new_name: str | None = None) -> str:
        """Add a copy of the selected tendon on ``finger``: carried by the rigid map
        between the two fingers' frames (so a flexor stays on the palm side even where
        the fingers face different ways) and projected onto the skin."""
        name = self._selected_route()
        source = self.finger_of(name)
        if finger not in self.frames:
            raise ValueError(f"no finger {finger!r}; the fingers are {', '.join(self.frames)}")
        if finger == source:
            raise ValueError(f"{name} is already on {finger}: pick another finger (or use mirror)")
        R, t = frame_map(self.frames[source], self.frames[finger])
        new = self._free_name(new_name or (name.replace(source, finger) if source in name else f"{finger}_{name}"))
        self._change(lambda: self.routing.copy_tendon(name, new, t, R))
        return self._select_new(new, f"{new}: {name} copied from {source} to {finger}")

    def add_preset(self, finger: str, side: str = "palm", name: str | None = None, n_via: int = 6) -> str:
        """A tendon "straight up" ``finger``'s palm side (a flexor) or back side (an
        extensor): anchored 4 mm below the tip, ``n_via`` via points along 75 % of the
        finger's length, segments of the kind chosen for new segments."""
        if finger not in self.frames:
            raise ValueError(f"no finger {finger!r}; the fingers are {', '.join(self.frames)}")
        if side not in ("palm", "back"):
            raise ValueError(f"side must be 'palm' or 'back', got {side!r}")
        f = self.frames[finger]
        new = self._free_name(name or f"{finger}_{'flexor' if side == 'palm' else 'extensor'}")
        start = f.tip - PRESET_TIP_GAP * f.axis
        end = f.tip - PRESET_LENGTH * f.length * f.axis
        self._change(lambda: self.routing.add_straight_tendon(
            new, start, end, f.palm if side == "palm" else -f.palm, n_via=n_via,
            segments=self.segment_kind.value, max_contraction=self.max_contraction,
            patch_radius=self.patch_radius))
        return self._select_new(new, f"{new}: straight up {finger}'s {side} side, {n_via} via points")

    def _free_name(self, name: str) -> str:
        taken = set(self.routing.names) | set(self.pending)
        if name not in taken:
            return name
        k = 2
        while f"{name}_{k}" in taken:
            k += 1
        return f"{name}_{k}"

    def _select_new(self, name: str, text: str) -> str:
        self.selected = name
        self._refresh_list()
        self._edited(text)
        return name

    # ------------------------------------------------------------ motions
    def record_pose(self, t: float | None = None) -> None:
        """Keep the current activations as a keyframe, ``t`` s into the motion (default:
        the hold time after the last pose; the first is at 0)."""
        if t is None:
            t = self.recorder.times[-1] + float(self.hold.value) if len(self.recorder) else 0.0
        self.recorder.record(self._activation_array(), t)
        self._show_motion(f"pose {len(self.recorder)} recorded at {t:.2f} s")

    def motion(self):
        """The recorded poses as :class:`foamlab.model.keyframes.Keyframes`."""
        return self.recorder.keyframes()

    def play_motion(self, rate_hz: float = 15.0) -> dict:
        """Play the recorded motion in the view (solved first, then drawn at
        ``rate_hz``), then go back to the sliders' pose."""
        self.live.wait(30.0)                        # not drawing over a solve in flight
        stats = play(self.motion(), self.simulator, self.scene, rate_hz=rate_hz)
        self._solve()
        bad = f", {stats['unconverged']} frames unconverged" if stats["unconverged"] else ""
        self._show_motion(f"played {stats['frames']} frames in {stats['play_seconds']:.1f} s{bad}")
        return stats

    def save_motion(self, path) -> Path:
        """Save the motion as the keyframe JSON that ``Keyframes.load(path).play(servos)``
        plays on the bench (written atomically)."""
        path = Path(str(path).strip())
        if path.suffix.lower() != ".json":
            raise ValueError(f"a motion is saved as a .json file, got {path.name!r}")
        if not path.parent.is_dir():
            raise ValueError(f"cannot save {path}: the folder {path.parent} does not exist; create it first")
        out = self.motion().save(path)
        self._show_motion(f"saved {len(self.recorder)} poses to {out}")
        return out

    def clear_poses(self) -> None:
        """Start a new motion; the one cleared is kept in ``studio.recordings``."""
        if len(self.recorder):
            self.recordings.append(self.motion())
        self.recorder.clear()
        self._show_motion(f"cleared (the previous motion is studio.recordings[{len(self.recordings) - 1}])"
                          if self.recordings else "no poses recorded")

    def _show_motion(self, text: str) -> None:
        span = f", {self.recorder.times[-1]:.2f} s" if len(self.recorder) else ""
        self.motion_line.value = f"{text} ({len(self.recorder)} poses{span})"

    def _carry_motion(self) -> None:
        """The tendons changed: the recorded poses carry over by tendon name (a new
        tendon at 0); the motion as it was is kept in ``recordings``."""
        names = self.hand.tendon_names
        if tuple(names) == tuple(self.recorder.tendon_names):
            return
        old = self.recorder
        self.recorder = Recorder(names)
        if len(old):
            kept = old.keyframes()
            self.recordings.append(kept)
            for t, a in zip(old.times, old.poses):
                by_name = dict(zip(old.tendon_names, a))
                self.recorder.record({n: by_name[n] for n in names if n in by_name}, t)
            self._show_motion(f"the tendons changed: poses carried over by name; the motion as it was is "
                              f"studio.recordings[{len(self.recordings) - 1}]")

    def _activation_array(self) -> np.ndarray:
        return np.array([self.activations[n] for n in self.hand.tendon_names])

    def set_activations(self, activations: dict) -> None:
        """Pose the hand: {tendon name: activation}; tendons not named keep theirs."""
        unknown = [k for k in activations if k not in self.hand.tendon_names]
        if unknown:
            raise ValueError(f"no tendon(s) {unknown}; this design has {self.hand.tendon_names}")
        self.activations.update({k: float(v) for k, v in activations.items()})
        self._quiet = True                          # one solve for all the sliders, not one each
        try:
            for k, v in activations.items():
                self.sliders[k].value = float(v)
        finally:
            self._quiet = False
        self._solve()

    def wait(self, timeout: float = 30.0):
        """The equilibrium of the current design and activations (blocks until solved)."""
        return self.live.wait(timeout)

    def report(self):
        """:func:`tendon_report` of the current design."""
        return tendon_report(self.hand, **self.simulator_options)

    def save(self, path):
        """Save the designed hand (its routing inside the hand file)."""
        return self.hand.save(path)

    def close(self) -> None:
        if self.live is not None:
            self.live.close()

    # ------------------------------------------------------------ internals
    def _selected_route(self) -> str:
        if self.selected is None or self.selected not in self.routing.names:
            raise ValueError("select a tendon (with at least two via points) first")
        return self.selected

    def _change(self, edit, undoable: bool = True) -> None:
        """Apply a routing edit and re-solve; an edit the hand refuses is undone."""
        edit()
        try:
            hand = self._base.with_routing(self.routing) if self.routing.names else None
            if hand is None:
                raise ValueError("a hand needs at least one tendon")
        except ValueError:
            self.routing.undo() if undoable else self.routing.redo()
            raise
        self.hand = hand
        if self.selected not in self.routing.names and self.selected not in self.pending:
            self.selected = self.routing.names[0]
        self._rebuild()

    def _rebuild(self) -> None:
        if self.live is not None:
            self.live.close()
        self.scene.set_hand(self.hand)
        # an edit keeps the mesh: the new simulator takes the old one's mesh precomputation
        self.simulator = (Simulator(self.hand, **self.simulator_options) if self.simulator is None
                          else self.simulator.with_hand(self.hand, **self.simulator_options))
        self.live = LiveSolver(self.simulator, self.scene, on_status=self._solved)
        self.activations = {n: self.activations.get(n, 0.0) for n in self.hand.tendon_names}
        self._carry_motion()
        if list(self.sliders) != self.hand.tendon_names:       # a tendon came, went or was renamed
            self.sliders = {n: self.sliders.get(n) or self._slider(w, n) for n in self.hand.tendon_names}
            self.slider_box.children = list(self.sliders.values())
        self._refresh_list()
        self._solve()

    def _slider(self, w, name):
        # not continuous: a continuous ipywidgets slider whose value the kernel sets while it
        # is scrolled out of view (studio.reach, set_activations, a Run All) keeps showing
        # its old value (measured in JupyterLab 4 / Chromium); the hand re-solves on release
        slider = w.FloatSlider(value=self.activations[name], min=0.0, max=1.0, step=0.01, description=name,
                               continuous_update=False, readout_format=".2f",
                               style={"description_width": "120px"})
        slider.observe(lambda c: self._ui(self._on_slider, slider.description, c["new"]), names="value")
        return slider

    def _refresh_list(self) -> None:
        names = self.routing.names + [n for n in self.pending if n not in self.routing.names]
        self.tendon_list.unobserve(self._on_select, names="value")
        self.tendon_list.options = names
        self.tendon_list.value = self.selected if self.selected in names else None
        self.tendon_list.observe(self._on_select, names="value")
        self._show_info()

    def _solve(self) -> None:
        self.live.request(self._activation_array())

    def _on_slider(self, name, value) -> None:
        self.activations[name] = float(value)
        if not self._quiet:
            self._solve()

    def _solved(self, text: str) -> None:
        self._show_info()
        self._say(text if not text.startswith("converged") else f"{self.selected or 'design'}: {text}",
                  error=not text.startswith("converged"))

    def _show_info(self) -> None:
        name = self.selected
        if name is None or name not in self.routing.names:
            self.info.value = f"<i>{name}: {len(self.pending.get(name, []))} via point(s) so far</i>" if name else ""
            return
        route = self.routing.route(name)
        t = self.hand.tendon_names.index(name)
        res = self.live.result if self.live is not None else None
        tension = f"{res.tendon_tensions[t]:.1f} N" if res is not None and res.converged else "-"
        self.info.value = (f"<b>{name}</b>: {len(route.via)} via points, rest length "
                           f"{self.hand.tendon_rest_lengths[t] * 1e3:.1f} mm, max contraction "
                           f"{route.max_contraction:.2f}, patch {route.patch_radius * 1e3:.1f} mm, "
                           f"tension {tension}")

    def _on_select(self, change) -> None:
        self.selected = change["new"]
        self._show_info()

    def _on_pick(self, pick) -> None:
        if self.mode == "select":
            near = self._nearest_tendon(pick.point)
            if near is not None:
                self.selected = near
                self._refresh_list()
            return
        self._ui(self.add_point, pick)

    def poke(self, node, target):
        """Pull ``node`` (or a fingertip name) toward ``target`` (3,) m with a soft spring
        (:func:`foamlab.design.posing.poke`) at the current activations; the foam follows and the
        spring's force is reported. Warm-started from the previous poke of a drag."""
        start = self._poke if self._poke is not None and self._poke.where == node else self.live.result
        res = poke(self.simulator, node, np.asarray(target, float), x0=start,
                   activations=np.array([self.activations[n] for n in self.hand.tendon_names]))
        self._poke = res
        self.scene.update(res.result)
        self._say(f"poke: node {node} pulled with {np.linalg.norm(res.force):.2f} N, "
                  f"{res.distance * 1e3:.1f} mm short of the cursor", error=not res.converged)
        return res

    def reach(self, targets, **options):
        """Pose the hand by its tendons: the activations that bring nodes (or
        fingertips) as close as they get to ``targets`` ({node or fingertip: (x, y, z)
        m}, :func:`foamlab.design.posing.reach`, warm-started from the pose shown) become the
        sliders' values. Returns the :class:`foamlab.design.posing.ReachResult`; the status
        line says whether this routing can reach the pose, and how close it gets."""
        start = self.live.wait(30.0)
        res = reach(self.simulator, targets, x0=start if start is not None and start.converged else None,
                    **options)
        self.set_activations(dict(zip(self.hand.tendon_names, res.activations)))
        self._edited(f"reach: {res.message} ({res.seconds:.2f} s)", error=not res.reachable)   # kept
        return res

    def _on_drag(self, drag) -> None:
        if self.mode in ("poke", "reach"):
            if drag.phase == "start":
                self._poke, self._reach_target = None, None
            elif drag.phase == "move":
                self._reach_target = (int(drag.node), np.asarray(drag.point, float))
                self._ui(self.poke, int(drag.node), drag.point)       # the foam follows the cursor
            elif self.mode == "reach" and self._reach_target is not None:
                node, target = self._reach_target
                self._poke = None
                self._ui(self.reach, {node: target})   # let go: the tendons take over
            else:
                self._poke = None
                self._solve()                      # let go: back to the tendons' own pose
            return
        if drag.phase == "start":
            self._drag = None
            if self.selected in self.routing.names:
                rest = self.routing.positions(self.selected)
                grabbed = self.hand.nodes[drag.node] if drag.point is None else drag.point
                d = np.linalg.norm(rest - grabbed, axis=1)
                if d.min() < GRAB_RADIUS:
                    self._drag = (int(np.argmin(d)), self.routing.to_dict())
                    self._grouped = self.routing.grouped()
                    self._grouped.__enter__()
            if self._drag is None:
                self._say("shift+drag a via point of the selected tendon to move it")
        elif drag.phase == "move" and self._drag is not None:
            # slide over the skin under the cursor; off the hand, the nearest skin point
            self._ui(self.move_point, self._drag[0], drag.point if drag.surface is None else drag.surface)
        elif drag.phase == "end" and self._drag is not None:
            self._grouped.__exit__(None, None, None)
            self._drag = None

    def _nearest_tendon(self, point):
        best, name = np.inf, None
        for n in self.routing.names:
            d = np.linalg.norm(self.routing.positions(n) - point, axis=1).min()
            if d < best:
                best, name = d, n
        return name if best < GRAB_RADIUS else None

    def _ui(self, action, *args) -> None:
        """Run a widget action; a failure goes to the status line, never silently."""
        widget_action(action, lambda text: self._say(text, error=True))(*args)

    def _edited(self, text: str, error: bool = False) -> None:
        self.edit_line.value = text
        self._say(text, error)

    def _say(self, text: str, error: bool = False) -> None:
        self.message = text
        colour = "#a00" if error else "#333"
        self.status.value = f"<span style='color:{colour}'>{text}</span>"

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)


def _twin(name: str) -> str:
    for a, b in _TWINS:
        if a in name:
            return name.replace(a, b)
    return f"{name}_mirrored"


def _mm(point) -> str:
    return "(" + ", ".join(f"{1e3 * c:.1f}" for c in point) + ") mm"
