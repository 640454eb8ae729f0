"""The workbook as a person uses it: JupyterLab in headless Chromium, notebooks run by
Run All (and notebook 03 cell by cell), the 3D view drawn, a slider moved by the
keyboard, a fingertip clicked. Default mode (FOAMLAB_QUICK unset), as users run them."""
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import foamlab

pytest.importorskip("playwright.sync_api", reason="playwright is not installed (see environment.txt)")
from foamlab.browser import JupyterLab, LabPage, chromium_path  # noqa: E402

from conftest import foam_fraction  # noqa: E402

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
pytestmark = pytest.mark.skipif(chromium_path() is None,
                                reason="no Chromium installed (apt-get install chromium); CI installs it")
#: the issue's bound for a notebook's Run All in default mode on the 2-core machine
RUN_ALL_LIMIT_S = 180


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("workbook")
    for nb in NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"):
        shutil.copy(nb, root / nb.name)
    with JupyterLab(root, env={"FOAMLAB_QUICK": None, "MPLBACKEND": None}) as server:
        yield server


def test_notebook_03_run_all_then_slider_and_click(lab, tmp_path):
    page = LabPage(lab, "03_simulation.ipynb")
    try:
        seconds = page.run_all(RUN_ALL_LIMIT_S)
        assert page.errors() == [], page.errors()
        assert seconds < RUN_ALL_LIMIT_S
        page.scroll_to_cell("TendonPanel")
        page.page.wait_for_function("() => (globalThis.__foamlabViews || []).length > 0", timeout=30_000)
        shot = page.view_screenshot(tmp_path / "view.png")
        assert foam_fraction(shot) > 0.02, "the view shows the hand"
        assert page.status_text().startswith("converged")

        # a slider moved by the keyboard changes the drawn hand
        handle = page.slider("finger1_flexor")
        handle.click()
        before = np.array(page.layer_positions())
        n_frames = len(page.frames())
        for _ in range(10):
            page.page.keyboard.press("ArrowRight")
            time.sleep(0.05)
        deadline = time.time() + 20
        while time.time() < deadline and not page.status_text().startswith("converged"):
            time.sleep(0.1)
        time.sleep(1.0)
        after = np.array(page.layer_positions())
        assert len(page.frames()) > n_frames
        assert np.abs(after - before).max() > 1e-3, "finger 1 moved on screen"
        assert page.status_text().startswith("converged")
        shot2 = page.view_screenshot(tmp_path / "view2.png")
        assert np.asarray(Image.open(shot2)).tobytes() != np.asarray(Image.open(shot)).tobytes()

        # a drag across a slider, one move per frame as a mouse's reach the page: the view
        # follows while it goes (poses drawn before the release) and ends at the maximum
        n_frames = len(page.frames())
        drag = page.drag_slider("finger3_flexor", seconds=1.0)
        deadline = time.time() + 20
        while time.time() < deadline and page.frames()[-1]["t_drawn"] < drag["t_release"]:
            time.sleep(0.1)
        during = [f for f in page.frames()[n_frames:] if f["t_drawn"] <= drag["t_release"]]
        assert len(during) >= 3, f"{len(during)} poses drawn during a 1 s drag of {drag['moves']} moves"
        _wait_starting(page.status_text, "converged")
        assert page.slider_readout("finger3_flexor") == "1.00"

        # a click on a fingertip selects that fingertip's node
        hand = foamlab.hands.four_finger()
        tip_nodes = hand.fingertips["finger2"]
        view_nodes = page.page.evaluate(
            "() => Array.from(globalThis.__foamlabViews.at(-1).layers.get('foamlab').nodes)")
        X = np.array(page.layer_positions()).reshape(-1, 3)
        tip = X[[view_nodes.index(n) for n in tip_nodes]].mean(axis=0)
        x, y = page.screen_of(tip + [0, 0, -0.001])
        page.page.mouse.click(x, y)
        deadline = time.time() + 10
        while time.time() < deadline and "picked node" not in page.status_text():
            time.sleep(0.1)
        assert "(fingertip finger2)" in page.status_text(), page.status_text()
        assert page.errors() == []
    finally:
        page.close()
        lab.stop_kernels()


def _edit_line(page) -> str:
    texts = [t for t in page.page.locator(".foamlab-edit").all_inner_texts() if t.strip()]
    return texts[-1] if texts else ""


def _wait_edit(page, before: str, timeout: float = 20.0) -> str:
    deadline = time.time() + timeout
    while time.time() < deadline:
        text = _edit_line(page)
        if text and text != before:
            return text
        time.sleep(0.1)
    raise AssertionError(f"no edit reported (last: {before!r}; status: {page.status_text()!r})")


def _wait_starting(read, prefix: str, timeout: float = 20.0) -> str:
    """Poll ``read()`` until its text starts with ``prefix``; return that text."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        text = read()
        if text.startswith(prefix):
            return text
        time.sleep(0.1)
    raise AssertionError(f"never said {prefix!r} (last: {read()!r})")


def _wait_edit_starting(page, prefix: str, timeout: float = 20.0) -> str:
    return _wait_starting(lambda: _edit_line(page), prefix, timeout)


def _mm_point(text: str) -> np.ndarray:
    inside = text[text.rindex("(") + 1:text.rindex(")")]
    return np.array([float(v) for v in inside.split(",")]) * 1e-3


def _studio_status(page) -> str:
    texts = page.page.locator(".foamlab-studio-status").all_inner_texts()
    return texts[0] if texts else ""


def _wait_studio_status(page, prefix: str, timeout: float = 20.0) -> str:
    return _wait_starting(lambda: _studio_status(page), prefix, timeout)


def _shift_drag(page, start, end, steps: int = 10, release: bool = True):
    page.page.keyboard.down("Shift")
    page.page.mouse.move(*start)
    page.page.mouse.down()
    for k in range(1, steps + 1):
        page.page.mouse.move(start[0] + (end[0] - start[0]) * k / steps, start[1] + (end[1] - start[1]) * k / steps)
        time.sleep(0.05)
    if release:
        page.page.mouse.up()
        page.page.keyboard.up("Shift")


def test_studio_click_adds_a_via_point_drag_moves_it_undo_restores(lab):
    page = LabPage(lab, "07_tendon_design_studio.ipynb")
    try:
        seconds = page.run_all(RUN_ALL_LIMIT_S + 60)
        assert page.errors() == [], page.errors()
        assert seconds < RUN_ALL_LIMIT_S, f"07: Run All took {seconds:.0f} s"   # its promptness test
        print(json.dumps({"notebook": "07_tendon_design_studio.ipynb", "run_all_s": round(seconds, 1)}))
        page.scroll_to_cell("RoutingStudio(hand)")
        page.page.wait_for_function("() => (globalThis.__foamlabViews || []).length > 0", timeout=30_000)
        hand = foamlab.hands.four_finger()
        top = hand.nodes[hand.fingertips["finger2"]].mean(axis=0)       # finger 2's top face
        target = top + [0.003, -0.002, 0.0]
        before = _edit_line(page)
        # the studio's view: the live one in the cell that makes the studio (a motion player follows it)
        studio_view = page.page.evaluate("""() => globalThis.__foamlabViews.findIndex(v =>
            v.el.isConnected && (v.el.closest('.jp-Cell')?.innerText || '').includes('RoutingStudio(hand)'))""")
        assert studio_view >= 0, "the studio's view is on the page"
        # the notebook's later cells selected other tendons: pick finger2_short in the list
        cell = page.scroll_to_cell("RoutingStudio(hand)")
        cell.locator("select", has=page.page.locator("option", has_text="finger2_short")).first \
            .select_option("finger2_short")
        time.sleep(0.5)
        page.scroll_to_cell("RoutingStudio(hand)")
        page.page.mouse.click(*page.screen_of(target, k=studio_view))
        added = _wait_edit(page, before)
        assert "finger2_short: via point 3 added" in added, added
        assert np.linalg.norm(_mm_point(added) - target) < 1e-3, (added, target)

        # shift+drag from that via point across the top face: it follows on the surface
        goal = top + [-0.003, 0.003, 0.0]
        start, end = page.screen_of(target, k=studio_view), page.screen_of(goal, k=studio_view)
        page.page.keyboard.down("Shift")
        page.page.mouse.move(*start)
        page.page.mouse.down()
        for k in range(1, 11):
            page.page.mouse.move(start[0] + (end[0] - start[0]) * k / 10, start[1] + (end[1] - start[1]) * k / 10)
            time.sleep(0.05)
        page.page.mouse.up()
        page.page.keyboard.up("Shift")
        _wait_edit(page, added)
        moved, stable_since = _edit_line(page), time.time()
        deadline = time.time() + 20
        while time.time() < deadline and time.time() - stable_since < 1.5:   # the drag's last move
            time.sleep(0.1)
            if _edit_line(page) != moved:
                moved, stable_since = _edit_line(page), time.time()
        assert "via point 3 moved" in moved, moved
        assert np.linalg.norm(_mm_point(moved) - goal) < 1.5e-3, (moved, goal)
        assert abs(_mm_point(moved)[2] - top[2]) < 1e-3, "it stays on the top face"

        # undo: the drag is one step, then the click
        page.page.locator("button", has_text="undo").first.click()
        undone = _wait_edit_starting(page, "undone")
        assert np.linalg.norm(_mm_point(undone) - _mm_point(added)) < 1e-6, undone
        page.page.locator("button", has_text="undo").first.click()
        undone2 = _wait_edit(page, undone)
        assert "has 3 via points" in undone2, undone2

        # poke: shift+drag finger 2's tip sideways, the foam follows and the force is said
        tip = top + [0.0, 0.0, -0.001]
        page.page.locator("button", has_text="shift+drag pokes the foam").first.click()
        before_poke = np.array(page.layer_positions(k=studio_view))
        _shift_drag(page, page.screen_of(tip, k=studio_view), page.screen_of(tip + [0.015, 0, 0], k=studio_view),
                    release=False)
        poked = _wait_studio_status(page, "poke: node")
        assert " N, " in poked and "short of the cursor" in poked, poked
        deadline, moved_by = time.time() + 15, 0.0
        while time.time() < deadline and moved_by <= 3e-3:        # the frames follow the status
            time.sleep(0.2)
            moved_by = np.abs(np.array(page.layer_positions(k=studio_view)) - before_poke).max()
        assert moved_by > 3e-3, f"the foam follows the cursor (it moved {moved_by * 1e3:.1f} mm)"
        page.page.mouse.up()
        page.page.keyboard.up("Shift")

        # reach: drag finger 1's tip inward and let go: the tendons take over
        page.page.locator("button", has_text="shift+drag poses by the tendons").first.click()
        # finger 1 is where the notebook left it (its flexor at 0.5): aim at the drawn tip
        view_nodes = page.page.evaluate(
            "(k) => Array.from(globalThis.__foamlabViews.at(k).layers.get('foamlab').nodes)", studio_view)
        X = np.array(page.layer_positions(k=studio_view)).reshape(-1, 3)
        tip1 = X[[view_nodes.index(n) for n in hand.fingertips["finger1"]]].mean(axis=0) + [0.0, 0.0, -0.001]
        _shift_drag(page, page.screen_of(tip1, k=studio_view),
                    page.screen_of(tip1 + [-0.012, 0, -0.004], k=studio_view))
        reached = _wait_edit_starting(page, "reach: this routing ", timeout=30)
        assert "closest is" in reached, reached
        assert float(page.slider_readout("finger1_flexor")) > 0.05, "the flexor pulls"
        assert page.errors() == []
    finally:
        page.close()
        lab.stop_kernels()


def test_notebook_03_cell_by_cell(lab):
    page = LabPage(lab, "03_simulation.ipynb")
    try:
        page.restart_and_clear()
        n = page.run_cell_by_cell()
        assert n > 20
        assert page.errors() == [], page.errors()
        page.scroll_to_cell("TendonPanel")
        assert page.status_text().startswith("converged")
    finally:
        page.close()
        lab.stop_kernels()


#: 03 and 07 are run by Run All in their own tests above, which check the same
@pytest.mark.parametrize("name", sorted(p.name for p in NOTEBOOKS.glob("[0-9][0-9]_*.ipynb")
                                        if not p.name.startswith(("03_", "07_"))))
def test_every_notebook_runs_all_promptly(lab, name):
    page = LabPage(lab, name)
    try:
        seconds = page.run_all(RUN_ALL_LIMIT_S + 60)
        assert page.errors() == [], page.errors()
        assert seconds < RUN_ALL_LIMIT_S, f"{name}: Run All took {seconds:.0f} s"
        print(json.dumps({"notebook": name, "run_all_s": round(seconds, 1)}))
    finally:
        page.close()
        lab.stop_kernels()


BROKEN_WIDGET = '''import ipywidgets
from traitlets import Unicode

class NoSuchWidget(ipywidgets.DOMWidget):
    """A widget whose JavaScript module does not exist: the page cannot display it."""
    _model_module = Unicode("no-such-module").tag(sync=True)
    _view_module = Unicode("no-such-module").tag(sync=True)
    _model_name = Unicode("NoSuchModel").tag(sync=True)
    _view_name = Unicode("NoSuchView").tag(sync=True)

NoSuchWidget()'''

#: how a callback's failure is often logged: its traceback printed into an Output widget
LOGGED_TRACEBACK = '''import traceback
import ipywidgets

log = ipywidgets.Output()
with log:
    try:
        1 / 0
    except ZeroDivisionError:
        traceback.print_exc()
log'''


def test_errors_finds_a_failed_widget_scrolled_far_out_of_view(lab):
    """JupyterLab lays out only the cells near the viewport (content-visibility), so a
    failure must be found by the outputs' text content, not by what is drawn."""
    import nbformat

    long_output = "print('\\n'.join(f'line {i}' for i in range(40)))"
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(BROKEN_WIDGET),
                                         nbformat.v4.new_code_cell(LOGGED_TRACEBACK)]
                                  + [nbformat.v4.new_code_cell(long_output) for _ in range(30)])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, lab.root / "zz_failed_widget.ipynb")
    page = LabPage(lab, "zz_failed_widget.ipynb")
    try:
        page.run_all(120)
        page.page.locator(".jp-Notebook .jp-Cell").last.scroll_into_view_if_needed()
        time.sleep(1.0)
        first_cell_top = page.page.evaluate(
            "() => document.querySelector('.jp-Notebook .jp-Cell').getBoundingClientRect().top")
        assert first_cell_top < -2000, "the failed cells are far out of view"
        errors = page.errors()
        assert any("Error displaying widget" in e for e in errors), errors
        assert any("ZeroDivisionError" in e for e in errors), errors
    finally:
        page.close()
        lab.stop_kernels()


SLOW_MODULE_VIEW = '''import time
import numpy as np
import foamlab
from foamlab.view.handview import HandView, _ESM
from foamlab.view.scene import HandScene

class SlowToLoad(HandView):
    """The view's module made to take 3 s to load, as on a busy page: anywidget gives a
    module 2 s, then drops the model's messages from Python."""
    _esm = "await new Promise(done => setTimeout(done, 3000));\\n" + _ESM.read_text()

hand = foamlab.hands.four_finger()
scene = HandScene(hand, view=SlowToLoad(height=300))   # the hand: an update of the new model
scene.update(hand.nodes + [0.0, 0.0, 0.01])             # a pose while the module still loads
scene.view'''

#: after the view is drawn (anywidget's wait given up): one more pose, lifted 20 mm
LATER_POSE = '''time.sleep(5.0)
scene.update(hand.nodes + [0.0, 0.0, 0.02])'''


def test_a_view_whose_module_loads_slowly_still_draws_every_later_pose(lab):
    """anywidget (0.9-0.11) gives up on a model whose module takes over 2 s to load and
    drops its messages from Python; the view relinks the model's messages and Python
    sends again what the view missed (HandView._on_ready)."""
    import nbformat

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(SLOW_MODULE_VIEW),
                                         nbformat.v4.new_code_cell(LATER_POSE)])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, lab.root / "zz_slow_view.ipynb")
    page = LabPage(lab, "zz_slow_view.ipynb")
    try:
        page.run_all(120)
        drawn_z = """() => { const v = (globalThis.__foamlabViews || [])[0];
            const layer = v && v.layers.get("foamlab");
            return layer ? Array.from(layer.X.subarray(0, 3 * layer.nV)).filter((_, i) => i % 3 == 2) : null; }"""
        page.page.wait_for_function(f"() => ({drawn_z})() !== null", timeout=30_000)
        hand = foamlab.hands.four_finger()
        nodes = np.frombuffer(bytes(page.page.evaluate(
            "() => Array.from(new Uint8Array(globalThis.__foamlabViews[0].layers.get('foamlab').nodes.buffer))")),
            np.uint32)
        deadline = time.time() + 20
        while time.time() < deadline:
            z = np.array(page.page.evaluate(drawn_z))
            if np.allclose(z, hand.nodes[nodes, 2] + 0.02, atol=1e-6):
                break
            time.sleep(0.2)
        np.testing.assert_allclose(z, hand.nodes[nodes, 2] + 0.02, atol=1e-6)
        resent = page.page.evaluate("() => globalThis.__foamlabResent || []")
        assert [r["state"] for r in resent] == [True], \
            f"the page dropped no update ({resent}): does anywidget still give up on a slow module?"
        assert page.errors() == [], page.errors()
    finally:
        page.close()
        lab.stop_kernels()
