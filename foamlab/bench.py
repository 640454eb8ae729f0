"""Benchmark of the equilibrium solver on the four-finger hand (or another: --hand).

    foamlab bench                 # full run (about a minute)
    foamlab bench --quick         # a smoke run
    foamlab bench --json out.json

Prints, for foamlab's solver and for a plain baseline measured in the same run
(Newton with a fresh COO -> CSC assembly and ``scipy.sparse.linalg.spsolve`` every
iteration, no reuse of anything), the median time of

- a solve from rest to random activations in [0, 1] (contractions up to 50 %), and
- a warm-started slider step (one tendon's activation changes by 0.1),

with Newton iterations and the speed-up, plus where one Newton iteration's time goes,
the rate of dataset generation in this process (one worker; its warm starts get
better as the poses it has solved get denser, so small runs understate it), and the
design studio's edit path (:func:`studio_edit_figures`: a via point dragged over the
skin, the new hand and the simulator ready to solve).
"""
from __future__ import annotations

import json
import platform
import time
import tempfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from foamlab._util import CommandParser
from foamlab.browser import JupyterLab, LabPage, chromium_path
from foamlab.hands import catalogue as hands
from foamlab.ik import datasets
from foamlab.model.routing import DEFAULT_PATCH_RADIUS, Routing
from foamlab.sim import fem
from foamlab.sim.simulator import Simulator, max_nodal
from foamlab.view.scene import HandScene

__all__ = ["plain_newton", "run_benchmark", "studio_edit_figures", "main"]


def plain_newton(sim: Simulator, activations, x0=None, max_iter: int = 100):
    """Reference solver: same energy and line search as ``sim``, but each Newton
    iteration assembles the Hessian from element blocks as a new COO matrix,
    converts it to CSC and calls ``spsolve`` (no pattern, factor or step reuse).
    Returns (x, iterations, converged)."""
    a = sim._check_activations(activations)
    loads = sim._loads(None)
    x = sim.rest.copy() if x0 is None else np.array(x0, dtype=float)
    n_tets = sim._tets.shape[0]
    identity = np.arange(n_tets * 144, dtype=np.int64)
    blocks = sim._pattern
    n_elem = n_tets * 144
    rows_e, cols_e = blocks.coo_rows[:n_elem], blocks.coo_cols[:n_elem]
    n_ten = sim._tendon_hess.size
    rows_t, cols_t = blocks.coo_rows[n_elem:n_elem + n_ten], blocks.coo_cols[n_elem:n_elem + n_ten]
    pin_dof = (3 * sim._pins[:, None] + np.arange(3)).ravel()

    for it in range(1, max_iter + 1):
        grad = np.zeros_like(x)
        elem = np.zeros(n_elem)
        E = fem.elastic_gradient_hessian(x, sim._tets, sim._Dm_inv, sim._vol, sim._mu, sim._lam,
                                         grad, elem, identity, True, False)
        Et, _ = sim._tendon_terms(x, sim.contraction_levels(a), grad, True, sim.tendon_stiffness)
        d = x[sim._pins] - sim.rest[sim._pins]
        E += Et + 0.5 * sim.pin_stiffness * np.sum(d * d) - np.sum(loads * x)
        grad[sim._pins] += sim.pin_stiffness * d
        grad -= loads
        res = max_nodal(grad)
        if res <= sim.force_tol:
            return x, it - 1, True
        rows = np.concatenate([rows_e, rows_t, pin_dof])
        cols = np.concatenate([cols_e, cols_t, pin_dof])
        vals = np.concatenate([elem, sim._tendon_hess, np.full(pin_dof.size, sim.pin_stiffness)])
        # the kernel fills the element blocks of one triangle; mirror them
        U = sp.coo_matrix((vals, (rows, cols)), shape=(x.size, x.size)).tocsc()
        U = sp.triu(U, format="csc")
        H = (U + sp.triu(U, 1).T).tocsc()
        p = -spl.spsolve(H, grad.ravel())
        tau = 1e-4
        while not grad.ravel() @ p < 0:          # indefinite: shift the diagonal
            p = -spl.spsolve((H + tau * sp.diags(np.abs(H.diagonal()))).tocsc(), grad.ravel())
            tau *= 10
        x_new, _, _, _ = sim._line_search(x, E, grad, p.reshape(-1, 3), a, loads, res, sim.tendon_stiffness)
        if x_new is None:
            return x, it, False
        x = x_new
    return x, max_iter, False


def _slider_sequence(n_tendons, steps, rng, start, high=1.0):
    """Activations a slider user would produce: each step moves one tendon (in turn)
    by +0.1 or -0.1 at random, staying within [0, high]."""
    a = start.copy()
    seq = []
    for k in range(steps):
        t = k % n_tendons
        delta = 0.1 if rng.random() < 0.5 else -0.1
        if not 0.0 <= a[t] + delta <= high:
            delta = -delta
        a = a.copy()
        a[t] += delta
        seq.append(a)
    return seq


def _time_breakdown(sim, a, repeats=20):
    res = sim.solve(a)
    x, loads = res.x, sim._loads(None)

    def per_call(fn):
        fn()
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t) / repeats * 1e3

    g = np.ones(x.size)
    k = sim.tendon_stiffness
    factor = sim._factors.current
    return {
        "energy_ms": per_call(lambda: sim._energy(x, a, loads, k)),
        "gradient_ms": per_call(lambda: sim._evaluate(x, a, loads, k)),
        "gradient_hessian_assembly_ms": per_call(lambda: sim._evaluate_hessian(x, a, loads, k)),
        "numeric_factorization_ms": per_call(lambda: factor.factorize(sim._data)),
        "back_substitution_ms": per_call(lambda: factor.solve(g)),
    }


def run_benchmark(n_solves=20, n_steps=100, n_baseline=5, seed=0, linear_solver="cholmod",
                  n_dataset=2000, hand="four_finger"):
    """Run the benchmark on a hand (a name, file or Hand) and return its figures as a
    dict (times in ms)."""
    hand = hands.get(hand)
    hand_name = hand.metadata.get("name", "hand")
    sim = Simulator(hand, linear_solver=linear_solver)
    rng = np.random.default_rng(seed)
    sim.solve(rng.uniform(0, 1, hand.n_tendons))              # compile the kernels
    targets = [rng.uniform(0, 1, hand.n_tendons) for _ in range(n_solves)]
    t_rest, it_rest, fac_rest = [], [], []
    for a in targets:
        t0 = time.perf_counter()
        res = sim.solve(a)
        t_rest.append(time.perf_counter() - t0)
        it_rest.append(res.iterations)
        fac_rest.append(res.factorizations)
        if not res.converged:
            raise RuntimeError(f"benchmark solve did not converge: {res.message}")
    seq = _slider_sequence(hand.n_tendons, n_steps, rng, targets[-1])
    res = sim.solve(targets[-1])
    t_step, it_step, fac_step = [], [], []
    for a in seq:
        t0 = time.perf_counter()
        res = sim.solve(a, x0=res)
        t_step.append(time.perf_counter() - t0)
        it_step.append(res.iterations)
        fac_step.append(res.factorizations)
        if not res.converged:
            raise RuntimeError(f"benchmark slider step did not converge: {res.message}")
    # the plain baseline, same run, same targets (fewer of them: it is slow)
    b_rest, bi_rest = [], []
    for a in targets[:n_baseline]:
        t0 = time.perf_counter()
        _, its, ok = plain_newton(sim, a)
        b_rest.append(time.perf_counter() - t0)
        bi_rest.append(its)
    b_step, bi_step = [], []
    prev = sim.solve(targets[-1]).x
    for a in seq[:n_baseline]:
        t0 = time.perf_counter()
        prev, its, ok = plain_newton(sim, a, x0=prev)
        b_step.append(time.perf_counter() - t0)
        bi_step.append(its)
    ms = lambda v: float(np.median(v) * 1e3)
    out = {
        "hand": f"{hand_name}: {hand.n_nodes} nodes, {hand.n_tets} tets, {3 * hand.n_nodes} unknowns",
        "n_nodes": hand.n_nodes, "n_tendons": hand.n_tendons,
        "machine": f"{platform.processor() or platform.machine()}, python {platform.python_version()}",
        "linear_solver": linear_solver,
        "solve_from_rest_ms": ms(t_rest), "solve_from_rest_iterations": float(np.median(it_rest)),
        "solve_from_rest_factorizations": float(np.median(fac_rest)),
        "slider_step_ms": ms(t_step), "slider_step_iterations": float(np.median(it_step)),
        "slider_step_factorizations": float(np.median(fac_step)),
        "baseline_solve_from_rest_ms": ms(b_rest), "baseline_solve_from_rest_iterations": float(np.median(bi_rest)),
        "baseline_slider_step_ms": ms(b_step), "baseline_slider_step_iterations": float(np.median(bi_step)),
    }
    out["speedup_solve_from_rest"] = out["baseline_solve_from_rest_ms"] / out["solve_from_rest_ms"]
    out["speedup_slider_step"] = out["baseline_slider_step_ms"] / out["slider_step_ms"]
    out["slider_step_us_per_node"] = out["slider_step_ms"] * 1e3 / hand.n_nodes
    out["one_iteration"] = _time_breakdown(sim, targets[0])
    if n_dataset:
        out.update(_dataset_rate(n_dataset, seed, linear_solver, hand))
    return out


def _dataset_rate(n, seed, linear_solver, hand="four_finger"):
    datasets._RESERVOIRS.clear()            # start empty, as a fresh worker does
    t0 = time.perf_counter()
    ds = datasets.generate(hand, n, seed=seed, progress=False,
                           simulator_options={"linear_solver": linear_solver})
    seconds = time.perf_counter() - t0
    return {"dataset_poses": n, "dataset_poses_per_second": n / seconds,
            "dataset_iterations_per_pose": float(ds.iterations.mean()),
            "dataset_unconverged": ds.n_unconverged}


def view_figures():
    """What one pose update costs on the wire: messages and bytes (per surface vertex)."""
    hand = hands.four_finger()
    scene = HandScene(hand)
    sent = []
    scene.view.send = lambda content, buffers=None: sent.append(sum(len(b) for b in buffers or []))
    scene.update(Simulator(hand).solve(np.full(hand.n_tendons, 0.3)))
    n_surface = np.unique(hand.faces).size
    return {"view_messages_per_update": len(sent), "view_bytes_per_update": sent[0],
            "view_bytes_per_surface_vertex": sent[0] / n_surface, "view_surface_vertices": n_surface}


def studio_edit_figures(n_moves=25, hand="four_finger", **simulator_options):
    """The design studio's via-point drag, one move at a time: what
    :class:`foamlab.design.studio.RoutingStudio` does between a pointer move and the
    first solve (:meth:`~foamlab.design.studio.RoutingStudio.move_point`, then its
    rebuild): the routing's via point moves over the skin, the hand is made with the new
    routing (``Hand.with_routing``), the simulator re-made for it
    (``Simulator.with_hand``) and copied for the live solver (``LiveSolver``). The hand's
    routing has the studio's patches (``DEFAULT_PATCH_RADIUS``) on every tendon; the
    third via point of the first tendon slides along the finger over 6 mm, back and
    forth. Also times the copy's first solve (from rest at zero activations, as the live
    solver's is), which makes the factorisations' symbolic analyses. Returns medians in
    ms over ``n_moves`` moves (after 3 unmeasured ones).

    Example
    -------
    >>> figures = studio_edit_figures(n_moves=2)
    >>> sorted(figures)
    ['studio_edit_first_solve_ms', 'studio_edit_moves', 'studio_edit_ms']
    """
    base = hands.get(hand)
    routing = Routing.from_hand(base)
    for name in routing.names:
        routing.set_tendon(name, patch_radius=DEFAULT_PATCH_RADIUS)
    sim = Simulator(base.with_routing(routing), **simulator_options)
    name, i = routing.names[0], 2
    start = routing.positions(name)[i]
    along = np.array([0.0, 0.0, 1.0])
    edit_s, solve_s = [], []
    for k in range(n_moves + 3):
        target = start + 0.0015 * ((k % 5) - 2) * along
        t0 = time.perf_counter()
        routing.move_via(name, i, target)
        edited = base.with_routing(routing)
        sim = sim.with_hand(edited, **simulator_options)
        live = sim.copy()
        t1 = time.perf_counter()
        live.solve(np.zeros(edited.n_tendons))
        t2 = time.perf_counter()
        if k >= 3:
            edit_s.append(t1 - t0)
            solve_s.append(t2 - t1)
    return {"studio_edit_ms": float(np.median(edit_s) * 1e3), "studio_edit_moves": n_moves,
            "studio_edit_first_solve_ms": float(np.median(solve_s) * 1e3)}


_BENCH_NOTEBOOK = {
    "cells": [{"cell_type": "code", "metadata": {}, "execution_count": None, "outputs": [], "source":
               "import foamlab\nfrom IPython.display import display\n"
               "hand = foamlab.hands.four_finger()\nscene = foamlab.view.scene.HandScene(hand, max_tension=50.0)\n"
               "panel = foamlab.view.live.TendonPanel(foamlab.Simulator(hand), scene)\n"
               "display(scene.view, panel.widget)"}],
    "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}},
    "nbformat": 4, "nbformat_minor": 5}


def browser_figures(presses=20, drag_seconds=2.0):
    """Slider to pixels in JupyterLab in headless Chromium: key press -> the new pose
    drawn (median), and a drag across a slider's range: poses drawn per second and the
    delay from releasing the mouse to the last pose drawn."""

    if chromium_path() is None:
        raise RuntimeError("the browser figures need Chromium (apt-get install chromium)")
    with tempfile.TemporaryDirectory() as root:
        (Path(root) / "bench.ipynb").write_text(json.dumps(_BENCH_NOTEBOOK))
        with JupyterLab(root, env={"FOAMLAB_QUICK": None}) as lab:
            page = LabPage(lab, "bench.ipynb")
            try:
                page.run_all(120)
                page.page.wait_for_function("() => (globalThis.__foamlabViews || []).length > 0")
                handle = page.slider("finger2_flexor")
                handle.click()
                time.sleep(1.0)
                latencies, parts = [], []
                for k in range(presses):
                    n0 = len(page.frames())
                    t_key = page.now_ms()
                    page.page.keyboard.press("ArrowRight" if (k // 10) % 2 == 0 else "ArrowLeft")
                    deadline = time.monotonic() + 10
                    while len(page.frames()) == n0 and time.monotonic() < deadline:
                        time.sleep(0.002)
                    f = page.frames()[-1]
                    latencies.append(f["t_drawn"] - t_key)
                    parts.append((f["t_send"] - t_key, f["t_recv"] - f["t_send"], f["t_drawn"] - f["t_recv"]))
                    time.sleep(0.2)
                n0 = len(page.frames())
                drag = page.drag_slider("finger2_flexor", drag_seconds)
                time.sleep(2.0)
                page_drag = _drag_figures(page.frames()[n0:], drag)
                time.sleep(1.0)
                n0 = len(page.frames())
                drag = _playwright_drag(page, "finger2_flexor", drag_seconds)
                time.sleep(2.0)
                playwright_drag = _drag_figures(page.frames()[n0:], drag)
            finally:
                page.close()
    return {"browser_key_to_frame_ms": float(np.median(latencies)),
            "browser_key_to_frame_p90_ms": float(np.percentile(latencies, 90)),
            # where a key press's time goes: to the pose sent by the kernel (the slider's
            # message, the solve), on the wire, and from arrival to drawn
            **dict(zip(["browser_key_to_send_ms", "browser_send_to_receive_ms", "browser_receive_to_drawn_ms"],
                       np.median(parts, axis=0).tolist())),
            **{f"browser_drag_{k}": v for k, v in page_drag.items()},
            **{f"browser_playwright_drag_{k}": v for k, v in playwright_drag.items()}}


def _playwright_drag(page, description, seconds):
    """The same drag back to 0 with Playwright's mouse (30 moves a second, each waited for)."""
    box = page.slider(description).bounding_box()
    track = page.slider_box(description).locator(".noUi-target").bounding_box()
    y = box["y"] + box["height"] / 2
    page.page.mouse.move(box["x"] + box["width"] / 2, y)
    page.page.mouse.down()
    t_start = page.now_ms()
    steps = int(seconds * 30)
    for k in range(1, steps + 1):
        page.page.mouse.move(track["x"] + track["width"] * (1 - k / steps), y)
        time.sleep(seconds / steps)
    t_release = page.now_ms()
    page.page.mouse.up()
    return {"t_start": t_start, "t_release": t_release, "moves": steps}


def _drag_figures(frames, drag):
    during = [f for f in frames if f["t_drawn"] <= drag["t_release"]]
    seconds = (drag["t_release"] - drag["t_start"]) / 1e3
    return {"poses_per_second": len(during) / seconds, "moves_per_second": drag["moves"] / seconds,
            **({"main_thread_busy": drag["main_thread_busy"]} if "main_thread_busy" in drag else {}),
            "release_to_last_frame_ms": max(0.0, frames[-1]["t_drawn"] - drag["t_release"]) if frames else None}


def main(argv=None):
    parser = CommandParser(prog="foamlab bench", description=__doc__)
    parser.add_argument("--solves", type=int, default=20, help="solves from rest")
    parser.add_argument("--steps", type=int, default=100, help="slider steps")
    parser.add_argument("--baseline", type=int, default=5, help="solves and steps for the baseline")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hand", default="four_finger",
                        help="a shipped hand (foamlab.hands.available()) or a hand file")
    parser.add_argument("--linear-solver", default="cholmod", choices=["cholmod", "qdldl"])
    parser.add_argument("--dataset", type=int, default=2000,
                        help="poses of dataset generation to time (0: skip)")
    parser.add_argument("--edits", type=int, default=25,
                        help="via-point moves of the design studio's edit path to time (0: skip)")
    parser.add_argument("--quick", action="store_true", help="a few of each, for a smoke test")
    parser.add_argument("--browser", action="store_true",
                        help="also time slider -> pixels in JupyterLab in headless Chromium (about a minute)")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    for name, least in (("solves", 1), ("steps", 1), ("baseline", 1), ("dataset", 0), ("edits", 0)):
        if getattr(args, name) < least:
            parser.error(f"--{name} must be a whole number >= {least}, got {getattr(args, name)}")
    if args.quick:
        args.solves, args.steps, args.baseline, args.dataset = 3, 5, 1, min(args.dataset, 60)
        args.edits = min(args.edits, 20)
    r = run_benchmark(args.solves, args.steps, args.baseline, args.seed, args.linear_solver,
                      args.dataset, args.hand)
    r.update(view_figures())
    if args.edits:
        r.update(studio_edit_figures(args.edits, args.hand, linear_solver=args.linear_solver))
    if args.browser:
        r.update(browser_figures())
    print(f"foamlab.bench  {r['hand']}  ({r['machine']}, linear solver {r['linear_solver']})")
    print(f"{'':30s}{'foamlab':>12s}{'baseline':>12s}{'speed-up':>10s}")
    print(f"{'solve from rest, median':30s}{r['solve_from_rest_ms']:10.1f}ms{r['baseline_solve_from_rest_ms']:10.1f}ms"
          f"{r['speedup_solve_from_rest']:9.1f}x")
    print(f"{'  iterations (factorisations)':30s}{r['solve_from_rest_iterations']:6.0f} ({r['solve_from_rest_factorizations']:3.0f})"
          f"{r['baseline_solve_from_rest_iterations']:7.0f} ({r['baseline_solve_from_rest_iterations']:3.0f})")
    print(f"{'slider step, median':30s}{r['slider_step_ms']:10.1f}ms{r['baseline_slider_step_ms']:10.1f}ms"
          f"{r['speedup_slider_step']:9.1f}x   ({r['slider_step_us_per_node']:.1f} us per node)")
    print(f"{'  iterations (factorisations)':30s}{r['slider_step_iterations']:6.0f} ({r['slider_step_factorizations']:3.0f})"
          f"{r['baseline_slider_step_iterations']:7.0f} ({r['baseline_slider_step_iterations']:3.0f})")
    print("  (foamlab's iterations include quasi-Newton steps on a reused factorisation;")
    print("   the baseline factors the Hessian at every Newton iteration)")
    print("one Newton iteration, where the time goes:")
    for k, v in r["one_iteration"].items():
        print(f"  {k:32s}{v:8.2f} ms")
    if args.dataset:
        print(f"dataset generation, {r['dataset_poses']} poses in [0, 1], this process: "
              f"{r['dataset_poses_per_second']:.1f} poses/s, {r['dataset_iterations_per_pose']:.1f} "
              f"iterations per pose, {r['dataset_unconverged']} unconverged")
    print(f"view: {r['view_messages_per_update']} message per pose update, {r['view_bytes_per_update']} bytes "
          f"= {r['view_bytes_per_surface_vertex']:.1f} bytes per surface vertex ({r['view_surface_vertices']})")
    if args.edits:
        print(f"studio edit (via point moved -> hand -> simulator ready), median of {r['studio_edit_moves']} "
              f"moves: {r['studio_edit_ms']:.1f} ms (then the live solver's first solve "
              f"{r['studio_edit_first_solve_ms']:.1f} ms)")
    if args.browser:
        print(f"browser (JupyterLab, headless Chromium): key press -> pose drawn {r['browser_key_to_frame_ms']:.0f} ms "
              f"median ({r['browser_key_to_frame_p90_ms']:.0f} ms p90; key -> pose sent "
              f"{r['browser_key_to_send_ms']:.0f} ms, sent -> received {r['browser_send_to_receive_ms']:.0f} ms, "
              f"received -> drawn {r['browser_receive_to_drawn_ms']:.0f} ms); 2 s drag: "
              f"{r['browser_drag_poses_per_second']:.1f} poses drawn per second "
              f"({r['browser_drag_moves_per_second']:.0f} pointer moves a second, one per frame; the page's "
              f"main thread busy {100 * r['browser_drag_main_thread_busy']:.0f} % of the time), last pose "
              f"{r['browser_drag_release_to_last_frame_ms']:.0f} ms after release; with Playwright's "
              f"mouse ({r['browser_playwright_drag_moves_per_second']:.0f} moves a second, each waited for): "
              f"{r['browser_playwright_drag_poses_per_second']:.1f} poses per second, last "
              f"{r['browser_playwright_drag_release_to_last_frame_ms']:.0f} ms after release")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=1)
    return r


if __name__ == "__main__":
    main()
