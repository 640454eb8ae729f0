"""Drive the workbook as a person would: JupyterLab on a free local port, a notebook
opened in headless Chromium (Debian's package, driven by Playwright's Python client;
no browser is downloaded), Run All or cell by cell, keys, clicks and screenshots.

Used by the browser test (tests/test_browser.py) and by ``foamlab bench
--browser`` for the slider-to-pixel figures. Not part of the teaching API.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

__all__ = ["chromium_path", "JupyterLab", "LabPage"]

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-default-apps", "--disable-extensions"]
TOKEN = "foamlab-test"
#: anywidget's page error when a widget's module took over 2 s to load; foamlab's view
#: recovers from it (relinkModel in handview.js; tests/test_browser.py makes it happen),
#: so :meth:`LabPage.errors` does not count it. The tests that use a view check it works.
ANYWIDGET_GAVE_UP = "[anywidget] Failed to initialize model"


def chromium_path() -> str | None:
    """The system Chromium, if any (Playwright launches it; it downloads nothing)."""
    return next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                 if shutil.which(n)), None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class JupyterLab:
    """A JupyterLab server over ``root`` on a free port, stopped (with its kernels)
    on exit. ``env`` updates the server's (and so the kernels') environment."""

    def __init__(self, root, env=None, startup_timeout: float = 90.0):
        self.root = Path(root)
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(env or {})}
        self.env = {k: v for k, v in self.env.items() if v is not None}
        self.startup_timeout = startup_timeout
        self.proc = None

    def __enter__(self):
        self.log = open(self.root / "jupyterlab.log", "w")
        cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={self.port}",
               "--ip=127.0.0.1", f"--ServerApp.token={TOKEN}", f"--ServerApp.root_dir={self.root}",
               "--LabApp.news_url=", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
               "--ServerApp.shutdown_no_activity_timeout=0", "--allow-root"]
        self.proc = subprocess.Popen(cmd, cwd=self.root, env=self.env, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"JupyterLab exited at start-up; see {self.root / 'jupyterlab.log'}")
            try:
                urllib.request.urlopen(f"{self.url}/api/status?token={TOKEN}", timeout=2).read()
                return self
            except OSError:
                time.sleep(0.5)
        self.__exit__(None, None, None)
        raise TimeoutError(f"JupyterLab did not answer within {self.startup_timeout} s")

    def __exit__(self, *exc):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()

    def stop_kernels(self) -> int:
        """Shut down every kernel of this server (a notebook that ran past its time would
        otherwise go on computing and slow down the next one). Returns how many."""
        kernels = json.loads(urllib.request.urlopen(f"{self.url}/api/kernels?token={TOKEN}", timeout=10).read())
        for k in kernels:
            req = urllib.request.Request(f"{self.url}/api/kernels/{k['id']}?token={TOKEN}", method="DELETE")
            try:
                urllib.request.urlopen(req, timeout=20).read()
            except OSError:
                pass
        return len(kernels)

    def notebook_url(self, name: str) -> str:
        return f"{self.url}/lab/tree/{name}?token={TOKEN}&reset"


class LabPage:
    """One Chromium page on a JupyterLab notebook."""

    def __init__(self, lab: JupyterLab, notebook: str, viewport=(1280, 1000)):
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        self.page = self.browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
        self.console = []
        self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"[:500]))
        self.page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"[:500]))
        self.page.goto(lab.notebook_url(notebook))
        self.page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=90_000)
        self.wait_kernel_idle(120)
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not self.accept_kernel_dialog():
            time.sleep(0.2)
        news = self.page.locator(".jp-toast-button", has_text="No")
        if news.count():
            news.first.click()                  # "get notified about Jupyter news?"

    def close(self):
        self.browser.close()
        self._pw.stop()

    # ------------------------------------------------------------ running
    def accept_kernel_dialog(self) -> bool:
        """Answer JupyterLab's "Select Kernel" dialog with its default (the notebook's
        own Python 3 kernel), as a user would. On a loaded machine JupyterLab 4 can
        open it although the notebook names its kernel: the kernel specs arrive from
        the server after the notebook. True if there was one."""
        dialog = self.page.locator(".jp-Dialog", has_text="Select Kernel")
        if not dialog.count():
            return False
        dialog.first.locator(".jp-Dialog-button.jp-mod-accept").first.click()
        dialog.first.wait_for(state="detached", timeout=10_000)
        return True

    def focus_notebook(self):
        """Make the notebook the current widget (notebook commands are disabled until
        it is) and leave it in command mode."""
        self.accept_kernel_dialog()
        self.page.locator(".jp-Notebook").first.click(position={"x": 5, "y": 5})
        self.page.keyboard.press("Escape")

    def menu(self, menu: str, item: str) -> bool:
        """Click menu > item; False (menu closed again) if the item is disabled."""
        self.page.locator(".lm-MenuBar-itemLabel", has_text=menu).first.click()
        entry = self.page.locator(".lm-Menu-item", has=self.page.locator(".lm-Menu-itemLabel", has_text=item)).first
        entry.wait_for(timeout=10_000)
        if "lm-mod-disabled" in (entry.get_attribute("class") or ""):
            self.page.keyboard.press("Escape")
            return False
        entry.click()
        return True

    def kernel_status(self) -> str:
        return self.page.evaluate(
            "() => document.querySelector('.jp-Notebook-ExecutionIndicator')?.dataset.status || ''")

    def wait_kernel_idle(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.kernel_status() == "idle":
                return
            time.sleep(0.2)
        raise TimeoutError(f"the kernel is not idle after {timeout} s")

    def busy_prompts(self) -> int:
        return self.page.evaluate(
            "() => [...document.querySelectorAll('.jp-InputArea-prompt')].filter(p => p.textContent.includes('*')).length")

    def wait_done(self, timeout: float) -> float:
        """Wait until no cell is queued or running and the kernel is idle; seconds waited."""
        t0 = time.monotonic()
        time.sleep(0.5)
        while time.monotonic() - t0 < timeout:
            if self.busy_prompts() == 0 and self.kernel_status() == "idle":
                time.sleep(0.3)
                if self.busy_prompts() == 0 and self.kernel_status() == "idle":
                    return time.monotonic() - t0
            time.sleep(0.25)
        raise TimeoutError(f"cells still running after {timeout} s")

    def wait_started(self, timeout: float = 10.0) -> bool:
        """Wait until the kernel has started on what was just asked of it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.busy_prompts() or self.kernel_status() == "busy":
                return True
            time.sleep(0.05)
        return False

    def run_all(self, timeout: float = 300.0, tries: int = 3) -> float:
        """Run > Run All Cells, and wait until every cell has run; seconds taken."""
        t0 = time.monotonic()
        for _ in range(tries):
            self.focus_notebook()
            if self.menu("Run", "Run All Cells") and self.wait_started(15.0):
                break
            time.sleep(1.0)
        else:
            raise RuntimeError(f"Run All did not start a cell after {tries} tries")
        self.wait_done(timeout)
        return time.monotonic() - t0

    def restart_and_clear(self):
        self.focus_notebook()
        self.menu("Kernel", "Restart Kernel and Clear Outputs of All Cells")
        self.page.locator(".jp-Dialog-button.jp-mod-accept").click()
        time.sleep(1.0)
        self.wait_kernel_idle(60)

    def run_cell_by_cell(self, timeout_per_cell: float = 120.0) -> int:
        """Select the first cell and press Shift+Enter through the notebook, waiting
        for each cell to finish; returns the number of cells run."""
        cells = self.page.locator(".jp-Notebook .jp-Cell")
        n = cells.count()
        cells.first.locator(".jp-InputPrompt").first.click()
        self.page.keyboard.press("Escape")                 # command mode on the first cell
        for _ in range(n):
            self.page.keyboard.press("Shift+Enter")
            self.wait_started(2.0)
            self.wait_done(timeout_per_cell)
        return n

    def errors(self) -> list[str]:
        """Texts of error outputs (tracebacks), widgets that failed to display, and
        failures of a 3D view's own page code or of a widget's state (from the console)."""
        outputs = self.page.evaluate("""() => {
            const out = [];
            for (const o of document.querySelectorAll('.jp-OutputArea-output')) {
              // textContent, not innerText: innerText is empty for cells laid out off screen
              const t = (o.textContent || '').trim();
              if (o.querySelector('.jupyter-widgets-error-widget'))   // ipywidgets 8's failed view
                out.push('Error displaying widget: ' + t.slice(0, 2000));
              else if (o.dataset.mimeType === 'application/vnd.jupyter.error' || /Traceback|Error displaying widget/.test(t))
                out.push(t.slice(0, 2000));
            }
            return out; }""")
        console = [c for c in self.console
                   if (c.startswith("pageerror") and ANYWIDGET_GAVE_UP not in c)
                   or c.startswith("error: view:") or "Error setting state" in c]
        return outputs + console

    # ---------------------------------------------------------- the 3D view
    def n_views(self) -> int:
        return self.page.evaluate("() => (globalThis.__foamlabViews || []).length")

    def scroll_to_cell(self, text: str):
        """Bring the first cell whose source contains ``text`` into view (JupyterLab
        renders only the cells near the viewport, widgets included)."""
        cells = self.page.locator(".jp-Notebook .jp-Cell")
        for i in range(cells.count()):
            cell = cells.nth(i)
            cell.scroll_into_view_if_needed()
            if text in cell.locator(".jp-InputArea").inner_text():
                time.sleep(0.5)
                return cell
        raise LookupError(f"no cell contains {text!r}")

    def view_locator(self, k: int = -1):
        views = self.page.locator(".foamlab-view")
        return views.nth(views.count() - 1 if k == -1 else k)

    def view_screenshot(self, path, k: int = -1):
        loc = self.view_locator(k)
        loc.scroll_into_view_if_needed()
        loc.screenshot(path=str(path))
        return Path(path)

    def layer_positions(self, k: int = -1, layer: str = "foamlab"):
        return self.page.evaluate(
            "([k, id]) => Array.from(globalThis.__foamlabViews.at(k).layers.get(id).X)", [k, layer])

    def frames(self, k: int = -1):
        return self.page.evaluate("(k) => globalThis.__foamlabViews.at(k).frameLog.slice()", k)

    def now_ms(self) -> float:
        return self.page.evaluate("() => performance.timeOrigin + performance.now()")

    def screen_of(self, point, k: int = -1, layer: str = "foamlab"):
        """Page coordinates of a point (3,) m in the layer's frame."""
        return self.page.evaluate("""([k, p]) => {
            const v = globalThis.__foamlabViews.at(k), T = v.THREE;
            const foam = [...v.layers.values()][0].foam;
            const w = foam.localToWorld(new T.Vector3(p[0], p[1], p[2]));
            w.project(v.viewer.camera);
            const r = v.viewer.renderer.domElement.getBoundingClientRect();
            return [r.left + (w.x + 1) / 2 * r.width, r.top + (1 - w.y) / 2 * r.height]; }""", [k, list(point)])

    def slider_box(self, description: str):
        """The ipywidgets slider with that description (its label, track, handle, readout)."""
        return self.page.locator(".widget-slider",
                                 has=self.page.locator(".widget-label", has_text=description)).first

    def slider(self, description: str):
        """The handle of the ipywidgets slider with that description."""
        return self.slider_box(description).locator(".noUi-handle").first

    def slider_readout(self, description: str) -> str:
        """The value that slider shows, as text."""
        return self.slider_box(description).locator(".widget-readout").inner_text().strip()

    def drag_slider(self, description: str, seconds: float = 2.0) -> dict:
        """Drag a slider's handle to its right end in ``seconds``, as a mouse would (see
        _PAGE_DRAG). Returns the page times (ms) of the press and release, the moves, and
        the fraction of the drag the page's main thread was too busy to run a timer."""
        return self.page.evaluate(_PAGE_DRAG, [description, float(seconds)])

    def status_text(self) -> str:
        loc = self.page.locator(".foamlab-status")
        texts = [t for t in loc.all_inner_texts() if t.strip()]
        return texts[-1] if texts else ""


# A drag as the page sees a real mouse: Chromium hands a page a mouse's moves once per
# animation frame (coalesced), so the page gets one move per frame, at the point
# the mouse has reached by then. Playwright's mouse.move instead waits for each event to
# be acknowledged, and with WebGL composited in software that ack waits for a frame to
# be drawn: its moves come at the rate the page draws, not the rate a hand moves a mouse.
_PAGE_DRAG = """async ([label, seconds]) => {
  const box = [...document.querySelectorAll('.widget-slider')]
    .find(s => (s.querySelector('.widget-label') || {}).textContent === label);
  if (!box) throw new Error(`no slider labelled ${label} on this page`);
  const handle = box.querySelector('.noUi-handle'), track = box.querySelector('.noUi-target');
  const h = handle.getBoundingClientRect(), r = track.getBoundingClientRect();
  const y = h.top + h.height / 2, x0 = h.left + h.width / 2, x1 = r.right;
  // a mouse gives a page both pointer and mouse events (noUiSlider listens to the latter)
  const fire = (kind, x, target) => {
    const at = target || document.elementFromPoint(x, y) || document.documentElement;
    const init = {bubbles: true, cancelable: true, composed: true, clientX: x, clientY: y, button: 0,
                  buttons: kind === 'up' ? 0 : 1, view: window};
    at.dispatchEvent(new PointerEvent('pointer' + kind, {...init, pointerId: 1, pointerType: 'mouse', isPrimary: true}));
    at.dispatchEvent(new MouseEvent('mouse' + kind, init));
  };
  const frame = () => new Promise(done => requestAnimationFrame(done));
  const now = () => performance.timeOrigin + performance.now();
  // how much of the drag the page's main thread had no time for a 4 ms timer
  let late = 0, last = performance.now();
  const probe = setInterval(() => { const t = performance.now(); late += Math.max(0, t - last - 4); last = t; }, 4);
  fire('down', x0, handle);
  const t_start = now();
  let moves = 0;
  for (let t = now(); t - t_start < 1e3 * seconds; t = now()) {
    fire('move', x0 + (x1 - x0) * (t - t_start) / (1e3 * seconds));
    moves += 1;
    await frame();
  }
  fire('move', x1);
  const t_release = now();
  fire('up', x1);
  clearInterval(probe);
  return {t_start, t_release, moves: moves + 1, main_thread_busy: late / (t_release - t_start)};
}"""
