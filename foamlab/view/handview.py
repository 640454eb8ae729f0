"""The workbook's 3D view: meshcat's viewer in a Jupyter widget, extended with in-place
pose updates, picking and dragging.

Why this design (measured on the 2-core machine, headless Chromium, the four-finger
hand): the meshcat server shown in an IFrame took 120-310 ms and 15 commands per pose
(the whole surface re-sent, one command per tendon and fingertip), could not move the
vertices of an existing mesh nor report a click back, and died when a notebook's last
cell stopped the server. :class:`HandView` keeps meshcat's viewer (the three.js bundle
inside meshcat-python, so nothing new ships) but talks to it over the kernel's own
widget channel (anywidget): the faces travel once per hand, each pose is one binary
message of float32 node positions and tendon colours (12 bytes per drawn node plus 12
per tendon: 9.7 kB, 12.2 bytes per surface vertex, for the four-finger hand), drawn
about 15 ms after Python sends it; clicks come back as the node, face and barycentric
coordinates under the cursor, and shift+drag as a stream of 3D points. With no server
there is nothing for a later cell to stop; the view lives as long as the kernel.
Static pages (:func:`static_html`) run the same JavaScript in a page of their own.

Most users meet this through :class:`foamlab.view.scene.HandScene`, which draws a hand in a
view; :class:`HandView` is the canvas several scenes can share.
"""
from __future__ import annotations

import base64
import json
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import anywidget
import numpy as np
import traitlets as t

__all__ = ["HandView", "Pick", "Drag", "static_html"]

_ESM = Path(__file__).with_name("handview.js")


@lru_cache(maxsize=1)
def _meshcat_bundle() -> str:
    from meshcat.servers.zmqserver import VIEWER_ROOT

    return (Path(VIEWER_ROOT) / "main.min.js").read_text()


def _u32(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.uint32).tobytes()


def _f32(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float32).tobytes()


@dataclass
class Pick:
    """A click on a hand's surface: ``node`` (the face corner nearest the click),
    ``face`` (row of ``hand.faces``), ``bary`` (barycentric coordinates in that face),
    ``point`` (3,) in metres in the hand's frame, and the ``layer`` (scene) hit."""

    layer: str
    node: int
    face: int
    bary: np.ndarray
    point: np.ndarray
    face_nodes: np.ndarray = field(default_factory=lambda: np.zeros(3, int))


@dataclass
class Drag:
    """One event of a shift+drag that started on a node: ``phase`` is "start", "move"
    or "end"; ``point`` (3,) m is on the plane facing the camera through the picked
    point (None at "end"); ``surface`` is the hand's surface point under the cursor
    during a move (None where the cursor is off the hand)."""

    layer: str
    phase: str
    node: int
    point: np.ndarray | None
    #: at "move": the hand's surface point under the cursor (3,) m, or None off the hand
    surface: np.ndarray | None = None


def tendon_points_of(hand):
    """The hand's tendon embedding if some tendon point is not simply a node (then the
    view draws the tendons through those points), else None."""
    if not hasattr(hand, "embedding"):           # a plain surface (e.g. a mould part)
        return None
    emb = hand.embedding()
    on_nodes = (np.array_equal(np.diff(emb.w_ptr), np.ones(emb.w_ptr.size - 1, np.int64))
                and np.all(emb.weights == 1.0) and not np.any(emb.offsets))
    return None if on_nodes else emb


class HandView(anywidget.AnyWidget):
    """A 3D canvas for one or more hands (each a *layer*), shown by displaying it.

    Scenes (:class:`foamlab.view.scene.HandScene`) add layers and send poses; picks and drags
    reach the callbacks given to :meth:`on_pick` and :meth:`on_drag`. A callback that
    raises is reported on the view's status line, never dropped silently.

    Example
    -------
    >>> import foamlab
    >>> view = HandView(height=300)
    >>> scene = foamlab.view.scene.HandScene(foamlab.hands.four_finger(), view=view)
    >>> [layer["id"] for layer in view.layers]
    ['foamlab']
    """

    _esm = _ESM
    _meshcat_js = t.Unicode("").tag(sync=True)
    layers = t.List(t.Dict()).tag(sync=True)
    markers = t.List(t.Dict()).tag(sync=True)
    picked = t.List(t.Dict()).tag(sync=True)
    foam_opacity = t.Float(1.0).tag(sync=True)
    height = t.Int(420).tag(sync=True)
    status = t.Unicode("").tag(sync=True)
    _key = t.Unicode("").tag(sync=True)
    _serial = t.Int(0).tag(sync=True)

    def __init__(self, **kwargs):
        # in the model's first state, not in an update: a page can drop updates (_on_ready)
        super().__init__(_meshcat_js=_meshcat_bundle(), _key=uuid.uuid4().hex, **kwargs)
        self._seq = 0
        self._revision = 0           # of the layers' specs: the page redraws a layer whose revision changed
        self._lock = threading.Lock()
        #: acknowledgements of drawn poses: dicts with seq, layer, t_send, t_recv,
        #: t_drawn (ms since the epoch, browser clock) and bytes
        self.frames: deque = deque(maxlen=2000)
        #: failures of the page's own drawing code, as the page reported them (also shown
        #: on the view); a test asserts there are none
        self.errors: list = []
        self._pick_callbacks, self._drag_callbacks = [], []
        self.ready = threading.Event()
        self.on_msg(self._on_msg)

    # ------------------------------------------------------------- layers
    def add_layer(self, layer_id: str, hand, *, color: int, tip_radius: float, positions,
                  replace: bool = False) -> np.ndarray:
        """Add a hand; returns the node indices the view draws (surface, tendon and
        fingertip nodes), in the order :meth:`send_pose` must give them. With
        ``replace`` a hand drawn as ``layer_id`` is redrawn in one change of
        :attr:`layers` (its revision goes up), so the page never sees the view without
        it: a drag on it goes on through a routing edit."""
        if layer_id in self._layer_ids() and not replace:
            raise ValueError(f"this view already has a hand drawn as {layer_id!r}; give the scene another prefix")
        emb = tendon_points_of(hand)
        tendons = [] if emb is not None else list(hand.tendons.values())
        tips = list(hand.fingertips.values())
        drawn = np.unique(np.concatenate([hand.faces.ravel(), *tendons, *tips]))
        local = np.full(hand.n_nodes, -1, np.int64)
        local[drawn] = np.arange(drawn.size)
        cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0, np.int64)
        if emb is None:
            tendon_vertices, offsets = local[cat(tendons)], np.cumsum([0] + [len(p) for p in tendons])
            shown = positions[drawn]
        else:                     # tendon points between nodes follow as extra vertices
            tendon_vertices, offsets = drawn.size + np.arange(emb.point_ptr[-1]), emb.point_ptr
            shown = np.vstack([positions[drawn], emb.points(positions)])
        spec = {"id": layer_id, "nodes": _u32(drawn), "faces": _u32(local[hand.faces]),
                "tendon_nodes": _u32(tendon_vertices), "tendon_offsets": _u32(offsets),
                "tip_nodes": _u32(local[cat(tips)]),
                "tip_offsets": _u32(np.cumsum([0] + [len(p) for p in tips])),
                "positions": _f32(shown), "tendon_rgb": _f32(np.full((len(hand.tendons), 3), 0.55)),
                "color": int(color), "tip_radius": float(tip_radius)}
        with self._lock:
            self._revision += 1
            spec["rev"] = self._revision
            layers, ids = list(self.layers), self._layer_ids()
            if layer_id in ids:
                layers[ids.index(layer_id)] = spec
            else:
                layers.append(spec)
            self.layers = layers
        return drawn

    def _layer_ids(self) -> list:
        return [layer["id"] for layer in self.layers]

    def remove_layer(self, layer_id: str) -> None:
        """Take a hand off the view (a no-op if it is not there)."""
        with self._lock:
            self.layers = [layer for layer in self.layers if layer["id"] != layer_id]

    def send_pose(self, layer_id: str, positions, tendon_rgb) -> int:
        """Draw a pose of one layer: one message, float32 positions of its drawn nodes
        and tendon colours. Safe to call from a worker thread. Returns its sequence
        number (see :attr:`frames`)."""
        pos, rgb = _f32(positions), _f32(tendon_rgb)
        with self._lock:
            self._seq += 1
            seq = self._seq
            for layer in self.layers:      # kept silently, for views opened later
                if layer["id"] == layer_id:
                    layer["positions"], layer["tendon_rgb"] = pos, rgb
        self._send_pose_message(layer_id, seq, pos, rgb)
        return seq

    def set_markers(self, name: str, points, color: int = 0x2CA02C, radius: float = 0.0025) -> None:
        """Marker spheres at ``points`` (k, 3) m, replacing an earlier set of that name."""
        points = np.asarray(points, float).reshape(-1, 3)
        kept = [m for m in self.markers if m["name"] != name]
        self.markers = kept + [{"name": name, "points": _f32(points), "color": int(color), "radius": float(radius)}]

    def reset_camera(self) -> None:
        """Frame every hand in the view again (as the view's "reset view" button)."""
        self.send({"type": "reset_camera"})

    # ---------------------------------------------------------- callbacks
    def on_pick(self, callback) -> None:
        """Call ``callback(pick: Pick)`` for every click on a hand (``Pick.layer`` says which)."""
        self._pick_callbacks.append(callback)

    def on_drag(self, callback) -> None:
        """Call ``callback(drag: Drag)`` for every event of a shift+drag on a hand."""
        self._drag_callbacks.append(callback)

    def _on_msg(self, _, content, buffers):
        kind = content.get("type")
        if kind == "frame":
            self.frames.append(content)
        elif kind == "ready":
            self._on_ready(content)
            self.ready.set()
        elif kind == "error":
            self.errors.append(str(content.get("message", "")))
        elif kind == "pick" and content.get("face", -1) >= 0:
            pick = Pick(content["layer"], int(content["node"]), int(content["face"]),
                        np.asarray(content["bary"], float), np.asarray(content["point"], float),
                        np.asarray(content["face_nodes"], int))
            self._dispatch(self._pick_callbacks, pick)
        elif kind == "drag":
            point = content.get("point")
            surface = content.get("surface")
            drag = Drag(content.get("layer"), content["phase"], int(content.get("node") or 0),
                        None if point is None else np.asarray(point, float),
                        None if surface is None else np.asarray(surface, float))
            self._dispatch(self._drag_callbacks, drag)

    @t.observe("_meshcat_js", "layers", "markers", "picked", "foam_opacity", "height", "status")
    def _count_change(self, _change):
        self._serial += 1

    def _on_ready(self, content):
        """A view was drawn: send again what it missed. Its state is behind when the page
        dropped updates (anywidget drops a model's messages when its module took over 2 s
        to load; see relinkModel in handview.js); its pose is behind then, and in any view
        opened after poses were sent (a pose lives only in messages)."""
        state_behind = content.get("serial", self._serial) != self._serial
        if state_behind:
            self.send_state()
        latest = []
        if content.get("seq", self._seq) != self._seq:
            with self._lock:
                latest = [(layer["id"], layer["positions"], layer["tendon_rgb"]) for layer in self.layers]
                seq = self._seq
            for layer_id, pos, rgb in latest:
                self._send_pose_message(layer_id, seq, pos, rgb)
        if state_behind or latest:
            self.send({"type": "resent", "state": state_behind, "poses": len(latest)})

    def _send_pose_message(self, layer_id, seq, pos, rgb):
        self.send({"type": "pose", "layer": layer_id, "seq": seq, "t_send": time.time() * 1e3},
                  buffers=[pos, rgb])

    def _dispatch(self, callbacks, event):
        for callback in callbacks:
            try:
                callback(event)
            except Exception as err:       # shown on the view, and the next event tries again
                self.status = f"{getattr(callback, '__name__', 'callback')} failed: {type(err).__name__}: {err}"

    # ------------------------------------------------------------- output
    def static_html(self, animation=None, fps: float = 30.0, title: str = "foamlab") -> str:
        """This view as a self-contained HTML page (no server, no network); see
        :func:`static_html`."""
        return static_html(self, animation=animation, fps=fps, title=title)


_BYTE_FIELDS = ("nodes", "faces", "tendon_nodes", "tendon_offsets", "tip_nodes", "tip_offsets",
                "positions", "tendon_rgb", "points")


def _b64(value):
    if isinstance(value, (bytes, bytearray, memoryview)):
        return {"__b64__": base64.b64encode(bytes(value)).decode()}
    if isinstance(value, dict):
        return {k: _b64(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_b64(v) for v in value]
    return value


def static_html(view: HandView, animation=None, fps: float = 30.0, title: str = "foamlab") -> str:
    """A self-contained HTML page of ``view``: the same view (orbit, zoom, pick,
    see-through), meshcat's viewer inlined, no server and no network.

    ``animation`` plays in a loop: {layer id: (positions (k, n_drawn, 3), tendon
    colours (k, n_tendons, 3))}, all layers with the same number of frames k.

    Example
    -------
    >>> import foamlab
    >>> scene = foamlab.view.scene.HandScene(foamlab.hands.four_finger())
    >>> page = static_html(scene.view)
    >>> page.startswith("<!DOCTYPE html>") and "foamlab" in page
    True
    """
    state = {"layers": _b64([dict(layer) for layer in view.layers]), "markers": _b64(list(view.markers)),
             "picked": list(view.picked), "foam_opacity": view.foam_opacity, "height": 0, "status": ""}
    frames = None
    if animation:
        counts = set()
        frames = {}
        for layer_id, (positions, colours) in animation.items():
            positions = np.asarray(positions, np.float32)
            colours = np.asarray(colours, np.float32)
            counts.add(len(positions))
            frames[layer_id] = {"positions": _b64(positions.tobytes()), "rgb": _b64(colours.tobytes()),
                                "n": len(positions)}
        if len(counts) != 1:
            raise ValueError(f"every layer of an animation needs the same number of frames, got {sorted(counts)}")
    return _PAGE.format(title=title, bundle=base64.b64encode(view._meshcat_js.encode()).decode(),
                        state=json.dumps(state), frames=json.dumps(frames), fps=float(fps),
                        esm=_ESM.read_text().replace("</script", "<\\/script"))


_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>body {{margin: 0; font: 13px sans-serif}} #view {{width: 100vw; height: 100vh}}</style></head>
<body><div id="view"></div>
<script id="meshcat-bundle" type="text/plain">{bundle}</script>
<script id="view-esm" type="text/plain">{esm}</script>
<script type="module">
const bytes = s => Uint8Array.from(atob(s), c => c.charCodeAt(0));
const unpack = v => Array.isArray(v) ? v.map(unpack)
  : (v && typeof v === "object") ? ("__b64__" in v ? bytes(v.__b64__) : Object.fromEntries(Object.entries(v).map(([k, x]) => [k, unpack(x)])))
  : v;
const state = unpack({state});
state.height = window.innerHeight;
state._meshcat_js = new TextDecoder().decode(bytes(document.getElementById("meshcat-bundle").textContent));
const handlers = {{}};
const model = {{
  get: k => state[k],
  set: (k, v) => {{ state[k] = v; (handlers["change:" + k] || []).forEach(f => f()); }},
  on: (e, f) => (handlers[e] ||= []).push(f),
  off: (e, f) => {{ handlers[e] = (handlers[e] || []).filter(g => g !== f); }},
  send: m => {{
    (globalThis.__foamlabSent ||= []).push(m);
    if (m.type === "pick" && m.face >= 0) model.set("picked", [...state.picked, {{layer: m.layer, node: m.node}}]);
  }},
  save_changes: () => {{}},
}};
const esm = document.getElementById("view-esm").textContent;
const mod = await import(URL.createObjectURL(new Blob([esm], {{type: "text/javascript"}})));
await mod.default.render({{model, el: document.getElementById("view")}});
const FRAMES = unpack({frames});
if (FRAMES) {{
  const ids = Object.keys(FRAMES), n = FRAMES[ids[0]].n;
  const per = Object.fromEntries(ids.map(id => [id, [new Float32Array(FRAMES[id].positions.buffer), new Float32Array(FRAMES[id].rgb.buffer)]]));
  let k = 0;
  setInterval(() => {{
    for (const id of ids) {{
      const [P, C] = per[id], np = P.length / n, nc = C.length / n;
      (handlers["msg:custom"] || []).forEach(f => f({{type: "pose", layer: id, seq: k, t_send: 0}},
        [P.subarray(k * np, (k + 1) * np), C.subarray(k * nc, (k + 1) * nc)]));
    }}
    k = (k + 1) % n;
  }}, 1000 / {fps});
}}
</script>
</body></html>
"""
