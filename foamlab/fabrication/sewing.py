"""Sewing templates: where every tendon goes through the skin, at 1:1 scale.

The paper sews its tendons through a textile skin fitted on the foam core (Sec. III). A
template per finger (:func:`sewing_guide`) shows the finger's faces as seen along each
face's normal (one panel per face direction the finger's tendons run on), the via points
of every tendon on it (numbered from the fingertip end; a point on the edge between two
faces is on both panels), the path between them with a
stitch mark every ``stitch`` metres, and each segment's length in mm. The files are SVG
and/or PDF drawn by matplotlib at 1:1: print at 100 % ("actual size", no fit to page)
and check the 10 mm scale bar with a ruler before marking the skin.

Example
-------
>>> import foamlab, tempfile
>>> guide = sewing_guide(foamlab.hands.four_finger(), tempfile.mkdtemp(), formats=("svg",), fingers=["finger1"])
>>> [p.name for p in guide.files], len(guide.panels["finger1"])
(['sewing_finger1.svg'], 5)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab._util import replacing
from foamlab.hands.catalogue import get
from foamlab.model.hand import Hand

__all__ = ["sewing_guide", "SewingGuide", "Panel", "tendon_fingers"]

_MM_PER_INCH = 25.4


@dataclass
class Panel:
    """One face direction of a finger: 2-D coordinates (mm) in the view along ``normal``."""

    finger: str
    normal: np.ndarray
    u: np.ndarray                   # right, in the view
    v: np.ndarray                   # up, in the view (toward the fingertip)
    outline: list                   # [(k, 2) mm arrays]: boundary loops of the face patch
    edges: np.ndarray               # (e, 2, 2) mm: the patch's mesh edges, drawn light
    points: list                    # [(tendon, number, node, (x, y) mm)]
    segments: list                  # [(tendon, (2, 2) mm, length mm)]
    continues: list                 # [(tendon, number, (x, y) mm)]: the path goes on in another panel

    @property
    def extent(self) -> tuple:
        """(xmin, ymin, xmax, ymax) in mm of everything drawn."""
        pts = [np.asarray(p[3])[None] for p in self.points] + [o for o in self.outline]
        if len(self.edges):
            pts.append(self.edges.reshape(-1, 2))
        allp = np.vstack(pts)
        return (*allp.min(axis=0), *allp.max(axis=0))


@dataclass
class SewingGuide:
    panels: dict                    # finger -> [Panel]
    files: list = field(default_factory=list)
    stitch: float = 0.005


def tendon_fingers(hand: Hand) -> dict:
    """{finger (fingertip) name: [tendon names]}: each tendon goes with the fingertip
    nearest to any of its nodes (all to "hand" if the hand names no fingertips).

    Example
    -------
    >>> import foamlab
    >>> tendon_fingers(foamlab.hands.four_finger())["finger1"]
    ['finger1_flexor', 'finger1_extensor', 'finger1_left', 'finger1_right']
    """
    if not hand.fingertips:
        return {"hand": list(hand.tendons)}
    tips = hand.rest_fingertips()
    groups = {name: [] for name in hand.fingertips}
    names = list(hand.fingertips)
    for tendon, path in hand.tendons.items():
        d = np.linalg.norm(hand.nodes[path][:, None] - tips[None], axis=2).min(axis=0)
        groups[names[int(np.argmin(d))]].append(tendon)
    return {k: v for k, v in groups.items() if v}


def _vertex_normals(hand):
    X = hand.nodes[hand.faces]
    fn = np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])         # area-weighted
    vn = np.zeros_like(hand.nodes)
    for k in range(3):
        np.add.at(vn, hand.faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    unit_fn = fn / np.linalg.norm(fn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0), unit_fn


def _patch(hand, face_normals, seeds, normal, cos_tol):
    """Faces reachable from ``seeds`` across shared edges whose normal is within the
    tolerance of ``normal``: the face of the hand the panel shows."""
    ok = face_normals @ normal >= cos_tol
    edges = {}
    for f, tri in enumerate(hand.faces):
        if ok[f]:
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                edges.setdefault((min(a, b), max(a, b)), []).append(f)
    neighbours = {}
    for fs in edges.values():
        for f in fs:
            neighbours.setdefault(f, set()).update(g for g in fs if g != f)
    todo = [f for f in seeds if ok[f]]
    seen = set(todo)
    while todo:
        f = todo.pop()
        for g in neighbours.get(f, ()):
            if g not in seen:
                seen.add(g)
                todo.append(g)
    return np.array(sorted(seen), dtype=np.int64)


def _loops(edge_list):
    """Boundary edges (pairs of node ids) chained into loops of node ids."""
    nxt = {}
    for a, b in edge_list:
        nxt.setdefault(a, []).append(b)
        nxt.setdefault(b, []).append(a)
    loops, used = [], set()
    for a, b in edge_list:
        if (a, b) in used or (b, a) in used:
            continue
        loop = [a, b]
        used.add((a, b))
        while True:
            cand = [c for c in nxt[loop[-1]] if (loop[-1], c) not in used and (c, loop[-1]) not in used]
            if not cand:
                break
            used.add((loop[-1], cand[0]))
            if cand[0] == loop[0]:
                break
            loop.append(cand[0])
        loops.append(loop)
    return loops


def _panels_of_finger(hand, finger, tendons, fn, angle):
    """Panels of one finger: the faces under its via points grouped by normal (within
    ``angle``), each panel with the via points on its faces (a point on an edge between
    two panels is on both) and the segments whose two ends it holds."""
    cos_tol = math.cos(math.radians(angle))
    tip = hand.rest_fingertips()[list(hand.fingertips).index(finger)] if finger in hand.fingertips \
        else hand.nodes.mean(axis=0)
    node_faces = {}
    for f, tri in enumerate(hand.faces):
        for v in tri:
            node_faces.setdefault(int(v), []).append(f)
    X = hand.nodes[hand.faces]
    area = np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1) / 2
    vias = [(t, k, int(node)) for t in tendons for k, node in enumerate(hand.tendons[t])]
    incident = sorted({f for _, _, node in vias for f in node_faces.get(node, [])}, key=lambda f: -area[f])
    clusters = []                                       # [normal sum (area-weighted), set of faces]
    for f in incident:
        for c in clusters:
            if fn[f] @ (c[0] / np.linalg.norm(c[0])) >= cos_tol:
                c[0] = c[0] + area[f] * fn[f]
                c[1].add(f)
                break
        else:
            clusters.append([area[f] * fn[f], {f}])
    members = [[v for v in vias if set(node_faces.get(v[2], [])) & c[1]] for c in clusters]
    keep = [j for j, m in enumerate(members) if len({v[2] for v in m}) >= 2]
    if not keep:
        keep = [int(np.argmax([len(m) for m in members]))]
    placed = {v for j in keep for v in members[j]}
    for v in vias:                                      # a point only on dropped panels: the best kept one
        if v not in placed:
            j = max(keep, key=lambda j: max(fn[f] @ clusters[j][0] for f in node_faces.get(v[2], [0])))
            members[j].append(v)
    panels = []
    for j in keep:
        normal = clusters[j][0] / np.linalg.norm(clusters[j][0])
        mine = members[j]
        nodes = np.array([m[2] for m in mine])
        axis = tip - hand.nodes[nodes].mean(axis=0)
        axis -= (axis @ normal) * normal
        if np.linalg.norm(axis) < 1e-9:
            axis = np.cross(normal, [1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.cross(normal, [0, 1.0, 0])
        v = axis / np.linalg.norm(axis)
        u = np.cross(v, normal)
        to2 = lambda P: np.column_stack([P @ u, P @ v]) * 1e3
        faces = _patch(hand, fn, sorted(clusters[j][1]), normal, cos_tol)
        tri = hand.faces[faces]
        pairs = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        uniq, counts = np.unique(pairs, axis=0, return_counts=True)
        boundary = [tuple(e) for e in uniq[counts == 1]]
        outline = [to2(hand.nodes[loop + loop[:1]]) for loop in _loops(boundary)]
        edges = to2(hand.nodes[uniq].reshape(-1, 3)).reshape(-1, 2, 2) if len(uniq) else np.zeros((0, 2, 2))
        here = {(m[0], m[1]) for m in mine}
        points = [(t, k + 1, node, tuple(to2(hand.nodes[node][None])[0])) for t, k, node in mine]
        segments, continues = [], []
        for t in dict.fromkeys(m[0] for m in mine):
            path = hand.tendons[t]
            for k in range(len(path) - 1):
                a, b = (t, k) in here, (t, k + 1) in here
                if a and b:
                    seg = to2(hand.nodes[path[k:k + 2]])
                    length = float(np.linalg.norm(hand.nodes[path[k + 1]] - hand.nodes[path[k]])) * 1e3
                    segments.append((t, seg, length))
                elif a != b:
                    k_in = k if a else k + 1
                    continues.append((t, k_in + 1, tuple(to2(hand.nodes[path[k_in]][None])[0])))
        panels.append(Panel(finger, normal, u, v, outline, edges, points, segments, continues))
    return panels


def _layout(sizes, page_w, page_h, gap, top, bottom):
    """Shelf layout of panel sizes (w, h) in mm on pages: [[(index, x, y)]] per page,
    (x, y) the panel's lower left corner. A panel larger than the page gets a page of
    its own, enlarged to fit (said in the file)."""
    pages, page, x, y_top, shelf = [], [], gap, page_h - top, 0.0
    for i, (w, h) in enumerate(sizes):
        if page and x + w + gap > page_w:              # next shelf
            x, y_top, shelf = gap, y_top - shelf - gap, 0.0
        if page and y_top - h < bottom:                # next page
            pages.append(page)
            page, x, y_top, shelf = [], gap, page_h - top, 0.0
        page.append((i, x, y_top - h))
        x += w + gap
        shelf = max(shelf, h)
    if page:
        pages.append(page)
    return pages


def _draw(panels, finger, stitch_mm, path: Path, formats, hand_name, page):
    """Write the panels at 1:1 on pages of ``page`` (w, h) mm; returns the files."""
    import matplotlib
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    margin, gap, top, bottom = 6.0, 8.0, 16.0, 16.0    # mm
    boxes = [p.extent for p in panels]
    sizes = [(b[2] - b[0] + 2 * margin, b[3] - b[1] + 2 * margin) for b in boxes]
    pages = _layout(sizes, page[0], page[1], gap, top, bottom)
    colours = matplotlib.colormaps["tab10"]
    tendon_colour = {}
    figures = []
    for number, placed in enumerate(pages, 1):
        W = max(page[0], max(x + sizes[i][0] + gap for i, x, _ in placed))
        H = max(page[1], max(sizes[i][1] + top + bottom for i, _, _ in placed))
        fig = Figure(figsize=(W / _MM_PER_INCH, H / _MM_PER_INCH))
        where = f", page {number} of {len(pages)}" if len(pages) > 1 else ""
        big = " (ENLARGED PAGE: a panel is larger than the paper)" if (W, H) != tuple(page) else ""
        fig.text(gap / W, 1 - 7.0 / H, f"{hand_name}: {finger} sewing template{where}{big}\n"
                 f"1:1, print at 100 % and check the 10 mm bar; via points numbered from the fingertip end; "
                 f"a tick every {stitch_mm:g} mm; segment lengths in mm", fontsize=6, va="center")
        shift = H - page[1] if H > page[1] else 0.0
        for i, x, y in placed:
            panel, box, (w, h) = panels[i], boxes[i], sizes[i]
            ax = fig.add_axes([x / W, (y + shift) / H, w / W, h / H])
            ax.set_xlim(box[0] - margin, box[0] - margin + w)
            ax.set_ylim(box[1] - margin, box[1] - margin + h)      # 1 data mm = 1 mm on paper
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_linewidth(0.3)
                s.set_color("0.7")
            n = panel.normal
            ax.set_title(f"normal ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f})", fontsize=4, pad=1.5)
            if len(panel.edges):
                ax.add_collection(LineCollection(panel.edges, colors="0.85", linewidths=0.2))
            for loop in panel.outline:
                ax.plot(loop[:, 0], loop[:, 1], color="k", lw=0.5)
            for t, seg, length in panel.segments:
                c = tendon_colour.setdefault(t, colours(len(tendon_colour) % 10))
                ax.plot(seg[:, 0], seg[:, 1], color=c, lw=0.6)
                d = seg[1] - seg[0]
                L = float(np.linalg.norm(d))
                if L > 0:
                    t_hat, n_hat = d / L, np.array([-d[1], d[0]]) / L
                    q = seg[0] + np.arange(stitch_mm, L, stitch_mm)[:, None] * t_hat
                    if len(q):
                        ticks = np.stack([q - 0.8 * n_hat, q + 0.8 * n_hat], axis=1)
                        ax.add_collection(LineCollection(ticks, colors=[c], linewidths=0.3))
                    mid = seg.mean(axis=0) + 1.6 * n_hat
                    ax.text(mid[0], mid[1], f"{length:.1f}", fontsize=3.5, color=c, ha="center", va="center")
            for t, k, node, (px, py) in panel.points:
                c = tendon_colour.setdefault(t, colours(len(tendon_colour) % 10))
                ax.plot([px], [py], "o", ms=1.6, color=c)
                ax.text(px + 1.2, py + 1.2, f"{k}", fontsize=4, color=c)
            for t, k, (px, py) in panel.continues:
                ax.plot([px], [py], "o", ms=3.0, mfc="none", mec="k", mew=0.3)
        bar = fig.add_axes([gap / W, 3.0 / H, (W - 2 * gap) / W, 10.0 / H])
        bar.set_xlim(0, W - 2 * gap)
        bar.set_ylim(0, 10.0)
        bar.axis("off")
        bar.plot([0, 10], [5, 5], color="k", lw=1.0)
        bar.plot([0, 0], [4, 6], color="k", lw=0.5)
        bar.plot([10, 10], [4, 6], color="k", lw=0.5)
        bar.text(12, 5, "10 mm;  open circle: the path goes on in another panel", fontsize=5, va="center")
        lx, ly = 0.0, 1.0
        for t, c in tendon_colour.items():
            bar.plot([lx, lx + 4], [ly, ly], color=c, lw=0.8)
            bar.text(lx + 5, ly, t, fontsize=4.5, va="center")
            lx += 9 + 1.9 * len(t)
        figures.append(fig)
    written = []
    for fmt in formats:
        outs = []
        if fmt == "pdf":
            outs.append((path.with_suffix(".pdf"), figures))
        else:
            for number, fig in enumerate(figures, 1):
                stem = path.name if number == 1 else f"{path.name}_{number}"
                outs.append((path.with_name(f"{stem}.{fmt}"), [fig]))
        for target, figs in outs:
            with replacing(target) as tmp:
                if fmt == "pdf":
                    with PdfPages(tmp) as pdf:
                        for fig in figs:
                            pdf.savefig(fig)
                else:
                    figs[0].savefig(tmp, format=fmt)
            written.append(target)
    return written


def sewing_guide(hand, folder=None, *, stitch: float = 0.005, formats=("svg", "pdf"),
                 angle: float = 30.0, page=(0.210, 0.297), fingers=None) -> SewingGuide:
    """Sewing templates of every tendon's via points, one file per finger, at 1:1.

    Parameters
    ----------
    hand : a :class:`~foamlab.Hand` (or a hand name or file, see :func:`foamlab.hands.get`).
    folder : where to write ``sewing_FINGER.svg`` / ``.pdf`` (created if missing); None
        computes the panels only.
    stitch : spacing of the stitch marks along each tendon's path, m.
    formats : any of "svg", "pdf" (matplotlib's vector formats).
    angle : faces whose normals are within this many degrees share a panel.
    fingers : the fingers (fingertip names) to draw; default all.
    page : paper size (w, h) in m (A4 by default); panels are laid out in rows, on as
        many pages as they need (``sewing_FINGER_2.svg``, ...; one PDF holds them all).

    Returns
    -------
    SewingGuide
        ``panels`` {finger: [Panel]} (2-D coordinates in mm) and the ``files`` written.

    Example
    -------
    >>> import foamlab
    >>> g = sewing_guide(foamlab.hands.four_finger())
    >>> sorted(g.panels), g.files
    (['finger1', 'finger2', 'finger3', 'finger4'], [])
    """
    hand = get(hand)
    if not (isinstance(stitch, (int, float)) and math.isfinite(stitch) and 0 < stitch < 0.1):
        raise ValueError(f"stitch must be a spacing in m between 0 and 0.1 (e.g. 0.005 for 5 mm), got {stitch!r}")
    if isinstance(formats, str):
        formats = (formats,)
    bad = [f for f in formats if f not in ("svg", "pdf")]
    if bad or not formats:
        raise ValueError(f"formats must be a non-empty list of 'svg' and/or 'pdf', got {formats!r}")
    if not 0 < angle < 90:
        raise ValueError(f"angle must be in (0, 90) degrees, got {angle!r}")
    if not hand.tendons:
        raise ValueError("this hand has no tendons: there is nothing to sew")
    try:
        page = tuple(float(x) * 1e3 for x in page)
    except (TypeError, ValueError):
        page = ()
    if len(page) != 2 or not all(50 <= x <= 2000 for x in page):
        raise ValueError("page must be a paper size (w, h) in m, e.g. (0.210, 0.297) for A4")
    _, fn = _vertex_normals(hand)
    guide = SewingGuide(panels={}, stitch=float(stitch))
    groups = tendon_fingers(hand)
    if fingers is not None:
        unknown = [f for f in fingers if f not in groups]
        if unknown:
            raise ValueError(f"no finger {unknown[0]!r} with tendons; this hand's are {', '.join(groups)}")
        groups = {f: groups[f] for f in fingers}
    for finger, tendons in groups.items():
        guide.panels[finger] = _panels_of_finger(hand, finger, tendons, fn, angle)
    if folder is not None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        name = hand.metadata.get("name", "hand")
        for finger, panels in guide.panels.items():
            guide.files += _draw(panels, finger, stitch * 1e3, folder / f"sewing_{finger}", formats, name,
                                 page)
    return guide
