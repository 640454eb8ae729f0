"""meshcat views of a foam hand: the deformed surface, tendons coloured by tension,
fingertip markers.

A :class:`HandScene` keeps its own copy of the scene, so it can write a static,
self-contained HTML snapshot without a meshcat server; given a live
``meshcat.Visualizer`` (see :func:`start_visualizer`) it also streams every update to
the browser or JupyterLab cell.

    >>> import foamlab, numpy as np
    >>> hand = foamlab.hands.four_finger()
    >>> scene = foamlab.viz.HandScene(hand)          # offline: snapshots only
    >>> res = foamlab.Simulator(hand).solve(np.full(10, 0.2))
    >>> scene.update(res)
    >>> html = scene.static_html()
"""
from __future__ import annotations

import atexit
import time
from pathlib import Path

import numpy as np
import umsgpack
from meshcat import geometry as g
from meshcat import transformations as tf

from .hand import Hand

__all__ = ["HandScene", "start_visualizer", "close_visualizer", "tension_colors"]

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


class _MeshGeometry(g.Geometry):
    """Indexed triangle mesh whose index buffer is packed once; each update packs
    only the vertex positions."""

    def __init__(self, packed_index, vertices):
        super().__init__()
        self.packed_index = packed_index
        self.vertices = vertices

    def lower(self, object_data):
        return {"uuid": self.uuid, "type": "BufferGeometry",
                "data": {"attributes": {"position": g.pack_numpy_array(self.vertices.T)},
                         "index": self.packed_index}}


class _Command:
    """A lowered meshcat command that a Visualizer's window can send."""

    def __init__(self, data):
        self.data = data

    def lower(self):
        return self.data


class HandScene:
    """A meshcat scene of one hand.

    Parameters
    ----------
    hand : Hand
    vis : optional ``meshcat.Visualizer``; without one the scene is recorded only
        (for :meth:`static_html`), which is what tests and headless runs use.
    prefix : scene-tree path under which everything is drawn.
    max_tension : tension (N) that maps to full red; None scales to the largest.
    offset : (3,) translation in m applied to everything drawn, to show several hands
        side by side in one viewer (each with its own ``prefix``).
    record : share another scene's recording (``other.record``) so that one static
        snapshot holds all the hands.
    """

    def __init__(self, hand: Hand, vis=None, *, prefix: str = "foamlab", color: int = FOAM_COLOR,
                 opacity: float = 1.0, max_tension: float | None = None, tip_radius: float = 0.003,
                 camera=(0.15, -0.18, 0.15), offset=(0.0, 0.0, 0.0), record=None):
        if not isinstance(hand, Hand):
            raise ValueError(f"hand must be a foamlab.Hand, got {type(hand).__name__}")
        self.hand = hand
        self.vis = vis
        self.prefix = "/" + prefix.strip("/")
        self.max_tension = max_tension
        self.offset = np.asarray(offset, dtype=float)
        if self.offset.shape != (3,) or not np.all(np.isfinite(self.offset)):
            raise ValueError(f"offset must be three finite numbers in m, got {offset!r}")
        self._surface_nodes = np.unique(hand.faces)
        remap = np.full(hand.n_nodes, -1)
        remap[self._surface_nodes] = np.arange(self._surface_nodes.size)
        faces = remap[hand.faces].astype(np.uint32)
        self._packed_index = g.pack_numpy_array(faces.T)
        self._material = g.MeshLambertMaterial(color=color, opacity=opacity, transparent=opacity < 1)
        self._tip_material = g.MeshLambertMaterial(color=TIP_COLOR)
        self._tip_radius = tip_radius
        self._scene: dict[str, dict] = {} if record is None else record
        self.update_seconds: list[float] = []
        self._set_camera(camera)
        self.draw()

    @property
    def record(self) -> dict:
        """The recorded scene tree (share it with ``HandScene(..., record=...)``)."""
        return self._scene

    # ----------------------------------------------------------- low level
    def _send(self, data):
        path = data["path"]
        node = self._scene.setdefault(path, {"object": None, "transform": None, "properties": {}})
        packed = umsgpack.packb(data)
        if data["type"] == "set_object":
            node["object"] = packed
        elif data["type"] == "set_transform":
            node["transform"] = packed
        elif data["type"] == "set_property":
            node["properties"][data["property"]] = packed
        if self.vis is not None:
            self.vis.window.send(_Command(data))

    def _set_object(self, path, obj):
        self._send({"type": "set_object", "object": obj.lower(), "path": path})

    def _set_transform(self, path, matrix):
        self._send({"type": "set_transform", "path": path,
                    "matrix": np.asarray(matrix, dtype=float).T.flatten().tolist()})

    def _set_camera(self, position):
        # meshcat's camera lives in a frame rotated +90 deg about x (y up)
        x, y, z = position
        self._send({"type": "set_property", "path": "/Cameras/default/rotated/<object>",
                    "property": "position", "value": [float(x), float(z), float(-y)]})

    # ------------------------------------------------------------ drawing
    def draw(self, x=None, tensions=None):
        """Draw the hand at positions x (default: rest), tendons and fingertips."""
        self.update(self.hand.nodes if x is None else x, tensions=tensions)

    def update(self, state, tensions=None):
        """Show a pose: a SolveResult, or node positions (n_nodes, 3) with optional
        tendon tensions (N). Sends vertex positions (the face index was packed once),
        tendon polylines coloured by tension, and fingertip transforms."""
        t0 = time.perf_counter()
        if hasattr(state, "x") and hasattr(state, "tendon_tensions"):
            x, tensions = state.x, state.tendon_tensions if tensions is None else tensions
        else:
            x = state
        x = np.asarray(x, dtype=float)
        if x.shape != (self.hand.n_nodes, 3):
            raise ValueError(f"positions must be ({self.hand.n_nodes}, 3), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("positions contain NaN or infinity")
        x = x + self.offset
        if tensions is None:
            tensions = np.zeros(self.hand.n_tendons)
        tensions = np.asarray(tensions, float)
        if tensions.shape != (self.hand.n_tendons,):
            raise ValueError(f"tensions must have length {self.hand.n_tendons}, got {tensions.shape}")
        mesh = g.Mesh(_MeshGeometry(self._packed_index, x[self._surface_nodes]), self._material)
        self._set_object(f"{self.prefix}/foam", mesh)
        colors = tension_colors(tensions, self.max_tension)
        for (name, path), rgb in zip(self.hand.tendons.items(), colors):
            pts = x[path].T.astype(np.float32)
            line = g.Line(g.PointsGeometry(pts, color=np.tile(rgb[:, None], (1, pts.shape[1])).astype(np.float32)),
                          g.LineBasicMaterial(vertexColors=True, linewidth=3))
            self._set_object(f"{self.prefix}/tendons/{name}", line)
        for name, idx in self.hand.fingertips.items():
            path = f"{self.prefix}/fingertips/{name}"
            if self._scene.get(path, {}).get("object") is None:
                self._set_object(path, g.Mesh(g.Sphere(self._tip_radius), self._tip_material))
            self._set_transform(path, tf.translation_matrix(x[idx].mean(axis=0)))
        self.update_seconds.append(time.perf_counter() - t0)

    # ------------------------------------------------------------ output
    def show_points(self, name, points, color=0x2CA02C, radius=0.0025):
        """Markers (e.g. target fingertips) at ``points`` (k, 3) m, under prefix/name."""
        points = np.asarray(points, float).reshape(-1, 3) + self.offset
        material = g.MeshLambertMaterial(color=color)
        for k, p in enumerate(points):
            path = f"{self.prefix}/{name}/{k}"
            if self._scene.get(path, {}).get("object") is None:
                self._set_object(path, g.Mesh(g.Sphere(radius), material))
            self._set_transform(path, tf.translation_matrix(p))

    def static_html(self) -> str:
        """A self-contained HTML page (meshcat's viewer inlined) of the current scene."""
        from meshcat.servers.zmqserver import VIEWER_ROOT, create_command

        commands = []
        for node in self._scene.values():
            for key in ("object",):
                if node[key] is not None:
                    commands.append(create_command(node[key]))
            commands += [create_command(p) for p in node["properties"].values()]
            if node["transform"] is not None:
                commands.append(create_command(node["transform"]))
        js = (Path(VIEWER_ROOT) / "main.min.js").read_text()
        return _HTML.format(mainminjs=js, commands="".join(commands),
                            title=self.hand.metadata.get("name", "hand"))

    def save_html(self, path) -> Path:
        """Write :meth:`static_html` to a file and return its path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.static_html())
        return path

    def jupyter_cell(self, height: int = 420):
        """The live viewer (needs ``vis``) or, without one, an embedded static snapshot."""
        from IPython.display import HTML

        if self.vis is not None:
            return self.vis.jupyter_cell(height=height)
        doc = self.static_html().replace("&", "&amp;").replace('"', "&quot;")
        return HTML(f'<div style="height:{height}px;width:100%"><iframe srcdoc="{doc}" '
                    f'style="width:100%;height:100%;border:none"></iframe></div>')


_HTML = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>foamlab: {title}</title></head>
<body>
<div id="meshcat-pane"></div>
<script>
{mainminjs}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{commands}
</script>
<style>body {{margin: 0;}} #meshcat-pane {{width: 100vw; height: 100vh; overflow: hidden;}}</style>
</body>
</html>
"""

_servers = []


def start_visualizer():
    """Start a meshcat server (a subprocess) and return a ``meshcat.Visualizer``.

    Use :func:`close_visualizer` to stop it (``Visualizer.close()`` is broken in
    meshcat 0.3.2); servers still running are stopped when Python exits.
    """
    import meshcat

    vis = meshcat.Visualizer()
    proc = getattr(vis.window, "server_proc", None)
    if proc is not None:
        _servers.append(proc)
    return vis


def close_visualizer(vis) -> None:
    """Stop the meshcat server behind ``vis`` (works around meshcat 0.3.2's close())."""
    proc = getattr(vis.window, "server_proc", None)
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except Exception:
            proc.kill()
    try:
        vis.window.zmq_socket.close(linger=0)
    except Exception:
        pass


@atexit.register
def _stop_servers():
    for proc in _servers:
        if proc.poll() is None:
            proc.kill()
