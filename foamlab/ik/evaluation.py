"""Evaluating inverse-kinematics learners the honest way: by re-simulating.

A learner's predicted activations are solved with the simulator and scored by the
distance between the fingertips they really give and the targets (mean over fingers),
not by activation error. :func:`learning_curve` repeats that over training sizes taken
in sequence from one large dataset (as in the paper's Fig. 9) and over seeds.

Command line::

    foamlab ik compare --train TRAIN.npz --test TEST.npz --sizes 100,300,1000 \\
        --methods nn,ridge,mlp,local_linear,refined --seeds 3 --out results/ik

writes ``results.json``, ``results.csv`` and ``fig9.png`` into ``--out``.
"""
from __future__ import annotations

import importlib
import csv
import json
import time
from pathlib import Path
import pickle
import hashlib

import numpy as np

from foamlab._util import CommandParser, whole
from foamlab.hands import catalogue as hands
from foamlab.ik import learners as L
from foamlab.ik.datasets import Dataset
from foamlab.sim.processes import spawned_map, worker_count
from foamlab.sim.simulator import Simulator
from foamlab.sim.warmstart import chain_order as _chain_order

__all__ = ["resimulated_errors", "evaluate", "query_latency", "smoothness", "open_model_store", "learning_curve",
           "policy_path", "fit_models", "plot_learning_curves", "plot_hands_side_by_side", "write_results",
           "compare", "dataset_hand", "merge", "summary_table", "format_summary", "METHODS", "PAPER_METHODS",
           "main"]

#: name -> (factory(simulator, seed, size), stochastic?). DDPG + HER's training size
#: is its budget of environment steps; its rows also record the simulator calls it
#: used (``samples``), the axis it is drawn on beside the others.
METHODS = {
    "nn": (lambda sim, seed, size: L.NearestNeighbor(), False),
    "ridge": (lambda sim, seed, size: L.Ridge(), False),
    "mlp": (lambda sim, seed, size: L.MLP(seed=seed), True),
    # trains on its own copy of the simulator, so scoring it on ``sim`` mid-run
    # (at checkpoints) leaves its training exactly as a run without scoring
    "ddpg_her": (lambda sim, seed, size: L.DDPGHER(sim.copy(), total_timesteps=size, seed=seed), True),
    "local_linear": (lambda sim, seed, size: L.LocalLinear(), False),
    "refined": (lambda sim, seed, size: L.SimulationRefined(sim, base=L.LocalLinear()), False),
    # the same, with 400 training poses solved into its warm-start reservoir at fit
    # (about 3 minutes on the anthropomorphic hand): faster queries from the first one
    "refined_seeded": (lambda sim, seed, size: L.SimulationRefined(sim, base=L.LocalLinear(), seed_poses=400),
                       False),
}
#: the four methods of the paper's Fig. 9; the others go beyond it
PAPER_METHODS = ("nn", "ridge", "mlp", "ddpg_her")


def resimulated_errors(simulator, activations, targets, n_jobs=None):
    """Mean fingertip distance (m) per target after solving each activation vector.
    Solves run in nearest-neighbour order with warm starts; an unconverged solve
    counts as NaN (and is reported, never hidden).

    ``n_jobs`` (scikit-learn's convention) shares the solves out to spawned processes:
    the chain is cut into four pieces per process, each solved along its own chain from
    a cold first pose, so the errors agree with one process's to the solver's
    tolerance rather than to the bit (and are the same for the same ``n_jobs``).

    >>> import foamlab
    >>> hand = foamlab.hands.four_finger()
    >>> sim = foamlab.Simulator(hand)
    >>> a = np.array([[0.2] * hand.n_tendons])
    >>> float(resimulated_errors(sim, a, sim.solve(a[0]).fingertips.reshape(1, -1))[0]) < 1e-9
    True
    """
    activations = np.asarray(activations, float)
    targets = np.asarray(targets, float)
    order = np.asarray(_chain_order(activations), dtype=int)
    jobs = worker_count(n_jobs, len(order))
    errors = np.full(len(targets), np.nan)
    if jobs == 1:
        errors[order] = _resimulate_chain(simulator, activations[order], targets[order])
        return errors
    pieces = np.array_split(order, min(len(order), 4 * jobs))
    solved = spawned_map(_resimulate_in_worker, [(activations[p], targets[p]) for p in pieces], jobs,
                         shared=simulator)
    for piece, piece_errors in zip(pieces, solved):
        errors[piece] = piece_errors
    return errors


def _resimulate_chain(simulator, activations, targets):
    """Errors (m, NaN where unconverged) solving the rows in the order given, each
    warm-started from the one before where that converged."""
    errors = np.full(len(targets), np.nan)
    prev = None
    for i, (a, target) in enumerate(zip(activations, targets)):
        res = simulator.solve(a, x0=prev if prev is not None and prev.converged else None)
        if res.converged:
            errors[i] = np.linalg.norm((res.fingertips.ravel() - target).reshape(-1, 3), axis=1).mean()
        prev = res
    return errors


def _resimulate_in_worker(simulator, task):
    return _resimulate_chain(simulator, *task)


def _check_same_hand(learner, simulator, targets):
    """A learner scored on a simulator must have been fitted for that hand: the
    same fingertips in, the same tendons out, and (where recorded) the same hand."""
    hand = simulator.hand
    want = 3 * hand.n_fingers
    width = np.asarray(targets).shape[-1]
    if width != want:
        raise ValueError(f"targets have {width} coordinates per row; the simulator's hand {hand!r} "
                         f"has {hand.n_fingers} fingertips ({want} coordinates)")
    fitted_for = getattr(learner, "n_features_in_", None)
    if fitted_for is not None and fitted_for != want:
        raise ValueError(f"the learner was fitted on {fitted_for // 3} fingertips, the simulator's hand "
                         f"{hand!r} has {hand.n_fingers}: learner and simulator are of different hands")
    own = getattr(learner, "simulator", None)
    digest = own.hand.digest() if own is not None else getattr(learner, "hand_digest_", None)
    if digest is not None and digest != hand.digest():
        raise ValueError(f"the learner was fitted on data of another hand than the simulator's "
                         f"{hand!r} (content digest {digest[:12]} vs {hand.digest()[:12]}); score it "
                         f"on a simulator of the hand its training data was made with")


def evaluate(learner, simulator, targets, name=None, n_jobs=None):
    """Score a fitted learner on targets: dict with mean/median/p95 error (mm),
    mean error (cm), query time (ms) and the count of unconverged re-simulations.
    Refuses a learner fitted for another hand than the simulator's. ``n_jobs``
    processes re-simulate the predictions (:func:`resimulated_errors`); the query
    time is the learner's own ``predict``, whatever its processes."""
    _check_same_hand(learner, simulator, targets)
    t0 = time.perf_counter()
    pred = learner.predict(targets)
    if pred.shape[-1] != simulator.hand.n_tendons:
        raise ValueError(f"the learner predicts {pred.shape[-1]} activations, the simulator's hand "
                         f"has {simulator.hand.n_tendons} tendons: learner and simulator are of "
                         f"different hands")
    query_ms = (time.perf_counter() - t0) / len(targets) * 1e3
    e = resimulated_errors(simulator, pred, targets, n_jobs=n_jobs)
    ok = e[np.isfinite(e)]
    return {"method": name or type(learner).__name__, "n_targets": int(len(targets)),
            "mean_mm": float(ok.mean() * 1e3), "median_mm": float(np.median(ok) * 1e3),
            "p95_mm": float(np.percentile(ok, 95) * 1e3), "mean_cm": float(ok.mean() * 1e2),
            "query_ms": float(query_ms), "unconverged": int((~np.isfinite(e)).sum())}


def query_latency(train: Dataset, targets, simulator, size=None, progress=None, **params):
    """Time simulation-refined IK one query at a time, as someone posing the hand asks
    for it: :class:`foamlab.ik.learners.SimulationRefined` (local-linear's guess, the
    other parameters ``params``) fitted on the first ``size`` training poses (all by
    default), then one ``predict`` per target, in this process.

    Returns a dict: ``seconds`` and ``errors_mm`` per query (the refinement's own
    final mean fingertip error, from its last converged solve), and ``mean_s``,
    ``median_s``, ``p90_s``, ``max_s``, ``under_1s`` (the share of queries under a
    second), ``mean_mm``, ``median_mm``, ``max_mm``, ``n_targets``, ``size``.
    ``progress``: a callable given each query's (index, seconds, error in mm).

    Example
    -------
    >>> import foamlab
    >>> from foamlab.ik.datasets import generate
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> train = generate(sim.hand, 40, seed=0, progress=False)
    >>> test = generate(sim.hand, 2, seed=1, progress=False)
    >>> out = query_latency(train, test.fingertips, sim)
    >>> out["n_targets"], bool(out["mean_mm"] < 0.1)
    (2, True)
    """
    X = np.atleast_2d(np.asarray(targets, dtype=float))
    train.check_hand(simulator.hand)
    rows = _training_rows(train, int(train.converged.sum()) if size is None else size)
    model = L.SimulationRefined(simulator, base=L.LocalLinear(), **params)
    model.fit(train.fingertips[rows], train.activations[rows])
    _check_same_hand(model, simulator, X)
    seconds, errors = [], []
    for i, target in enumerate(X):
        t0 = time.perf_counter()
        model.predict(target[None])
        seconds.append(time.perf_counter() - t0)
        errors.append(1e3 * float(model.last_errors_[0]))
        if progress:
            progress(i, seconds[-1], errors[-1])
    t, e = np.array(seconds), np.array(errors)
    return {"n_targets": len(X), "size": len(rows), "seconds": seconds, "errors_mm": errors,
            "mean_s": float(t.mean()), "median_s": float(np.median(t)),
            "p90_s": float(np.percentile(t, 90)), "max_s": float(t.max()),
            "under_1s": float(np.mean(t < 1.0)), "mean_mm": float(e.mean()),
            "median_mm": float(np.median(e)), "max_mm": float(e.max())}


def smoothness(learner, targets, n_paths=10, n_points=25, seed=0):
    """How much a learner's activations jump along straight lines between targets:
    per path the largest |delta a| / |delta x| between neighbouring points (1/m);
    returns the median over ``n_paths`` random pairs of targets."""
    rng = np.random.default_rng(seed)
    worst = []
    for _ in range(n_paths):
        i, j = rng.choice(len(targets), 2, replace=False)
        s = np.linspace(0, 1, n_points)[:, None]
        path = (1 - s) * targets[i] + s * targets[j]
        a = learner.predict(path)
        dx = np.linalg.norm(np.diff(path, axis=0), axis=1)
        da = np.linalg.norm(np.diff(a, axis=0), axis=1)
        worst.append(float((da / np.maximum(dx, 1e-12)).max()))
    return float(np.median(worst))


def _row_key(row):
    return (row["method"], int(row["size"]), int(row["seed"]))


def _training_rows(train: Dataset, size: int) -> np.ndarray:
    ok = np.nonzero(train.converged)[0]
    size = whole(size, "a training size", what=" (poses)")
    if size > len(ok):
        raise ValueError(f"training size {size} exceeds the {len(ok)} converged poses of the training "
                         f"set; choose sizes up to {len(ok)} (--sizes, e.g. --sizes "
                         f"{','.join(str(n) for n in _fitting_sizes(len(ok)))})")
    return ok[:size]


#: training sizes (and DDPG + HER step budgets) of the command line's learning curves
DEFAULT_SIZES = (100, 300, 1000, 3000, 10000, 30000, 100000)


def _fitting_sizes(n):
    """The default sizes that fit in n poses (n itself if none)."""
    return [m for m in DEFAULT_SIZES if m <= n] or [n]


def _runs(methods, sizes, seeds, sizes_for=None):
    """(method, size, seed) in the order they run; stochastic methods get every seed,
    the others one row (seed 0, whatever the seeds, so rows of runs that were split by
    seed merge without duplicates)."""
    for name in methods:
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
        _, stochastic = METHODS[name]
        for size in (sizes_for or {}).get(name, sizes):
            for seed in (seeds if stochastic else (0,)):      # deterministic: one row, seed 0
                yield name, int(size), int(seed)


def _model_path(models, name, size, seed):
    return None if models is None else Path(models) / f"{name}_n{size}_seed{seed}.pkl"


def _store(path, model, fit_s):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump((model, fit_s), f)
    tmp.replace(path)


def _prefit_mlps(size, seeds, train, models):
    """Fit the MLP seeds missing from the store in one joint run (learners.fit_mlps)
    and store them; the joint time is split evenly over the seeds."""
    missing = [s for s in seeds if not _model_path(models, "mlp", size, s).exists()]
    if not missing:
        return
    idx = _training_rows(train, size)
    t0 = time.perf_counter()
    fitted = L.fit_mlps(train.fingertips[idx], train.activations[idx], missing)
    fit_s = (time.perf_counter() - t0) / len(missing)
    for s, model in zip(missing, fitted):
        model.hand_digest_ = train.metadata.get("hand_digest")
        _store(_model_path(models, "mlp", size, s), model, fit_s)


def _fit(name, size, seed, train, simulator, models=None):
    """Fit one learner, or load it from the model store (fitted models are saved
    there, so an interrupted comparison never fits the same model twice)."""
    path = _model_path(models, name, size, seed)
    if path is not None and path.exists():
        with open(path, "rb") as f:
            model, fit_s = pickle.load(f)
        if hasattr(model, "simulator"):
            model.simulator = simulator
        return model, fit_s
    make, _ = METHODS[name]
    idx = _training_rows(train, size)
    model = make(simulator, seed, size)
    t0 = time.perf_counter()
    model.fit(train.fingertips[idx], train.activations[idx])
    fit_s = time.perf_counter() - t0
    model.hand_digest_ = train.metadata.get("hand_digest")
    if path is not None and name in PICKLABLE:
        _store(path, model, fit_s)
    return model, fit_s


def _digest(ds: Dataset) -> str:
    h = hashlib.sha1(np.ascontiguousarray(ds.activations).tobytes())
    h.update(np.ascontiguousarray(ds.fingertips).tobytes())
    return h.hexdigest()


def open_model_store(models, train: Dataset) -> Path:
    """Create or check a model store: it belongs to one training set (by content),
    so models fitted on other data are never mixed in."""
    path = Path(models)
    path.mkdir(parents=True, exist_ok=True)
    stamp, digest = path / "store.json", _digest(train)
    if stamp.exists():
        if json.loads(stamp.read_text()).get("train_digest") != digest:
            raise ValueError(f"the model store {path} holds models fitted on another training set; "
                             f"choose another --models folder")
    else:
        stamp.write_text(json.dumps({"train_digest": digest}))
    return path


#: learners that hold no simulator and can be stored in the model store
PICKLABLE = ("nn", "ridge", "mlp", "local_linear")


def learning_curve(train: Dataset, test_targets, simulator, methods=("nn", "ridge"),
                   sizes=(100, 300, 1000), seeds=(0, 1, 2), progress=print, done=(),
                   on_row=None, models=None, sizes_for=None, jobs=None, policies=None):
    """Rows of :func:`evaluate` results for each method, training size and (for the
    stochastic methods) seed. Training sets are the first ``size`` converged poses
    of ``train``, so each is contained in the next (as in the paper).

    ``done`` holds rows already computed (they are kept, not recomputed);
    ``on_row(rows)`` is called after each new row (to save it at once); ``models``
    is a folder where fitted models are stored and reused; ``sizes_for`` maps a
    method to its own sizes (e.g. fewer for DDPG + HER, whose samples are solves);
    ``jobs`` processes re-simulate every learner's predictions, and refine the
    targets at once for the learners that can (the simulation-refined ones,
    :class:`foamlab.ik.learners.SimulationRefined`'s ``n_jobs``; their rows say how many
    in ``jobs``); ``policies``: a folder of trained DDPG + HER policies to score
    instead of training them (:func:`policy_path`; the model store's are used too).

    Example
    -------
    >>> import foamlab
    >>> from foamlab.ik.datasets import generate
    >>> hand = foamlab.hands.four_finger()
    >>> train = generate(hand, 30, seed=0, high=0.3, progress=False)
    >>> test = generate(hand, 3, seed=1, high=0.3, progress=False)
    >>> rows = learning_curve(train, test.fingertips, foamlab.Simulator(hand), ["nn"],
    ...                       sizes=(10, 30), progress=None)
    >>> [r["size"] for r in rows]
    [10, 30]
    """
    if policies is not None and not Path(policies).is_dir():
        raise FileNotFoundError(f"no folder of DDPG + HER policies at {policies}")
    rows = list(done)
    have = {_row_key(r) for r in rows}
    runs = list(_runs(methods, sizes, seeds, sizes_for))
    for name, size, _ in runs:
        if name != "ddpg_her":                           # its sizes are steps, not poses
            _training_rows(train, size)                  # check every size up front
    for name, size, seed in runs:
        if (name, size, seed) in have:
            continue
        if name == "ddpg_her":
            _ddpg_curve(train, test_targets, simulator, seed,
                        [r[1] for r in runs if r[0] == name and r[2] == seed],
                        rows, have, on_row, progress, models, policies)
            continue
        if name == "mlp" and models is not None:
            _prefit_mlps(size, [r[2] for r in runs if r[:2] == (name, size)], train, models)
        model, fit_s = _fit(name, size, seed, train, simulator, models)
        parallel = "n_jobs" in model.get_params()
        if parallel and jobs is not None:
            model.set_params(n_jobs=jobs)
        row = evaluate(model, simulator, test_targets, name, n_jobs=jobs)
        row.update(size=size, seed=seed, fit_s=fit_s)
        if parallel:
            row["jobs"] = worker_count(model.n_jobs, len(test_targets))
        if hasattr(model, "n_simulations_"):
            row["samples"] = int(model.n_simulations_)
        _add_row(row, rows, have, on_row, progress)
    return rows


def _add_row(row, rows, have, on_row, progress):
    rows.append(row)
    have.add(_row_key(row))
    if on_row is not None:
        on_row(rows)
    if progress:
        progress(f"{row['method']:13s} n={row['size']:6d} seed={row['seed']}: mean {row['mean_mm']:.2f} mm, "
                 f"p95 {row['p95_mm']:.2f} mm, {row['query_ms']:.2f} ms/query")


def policy_path(folder, steps, seed):
    """Where a DDPG + HER policy trained for ``steps`` environment steps with ``seed``
    is kept in a model store or a policy folder (:meth:`DDPGHER.save_policy` files)."""
    return Path(folder) / f"ddpg_her_n{int(steps)}_seed{int(seed)}.npz"


def _ddpg_curve(train, test_targets, simulator, seed, budgets, rows, have, on_row, progress,
                models=None, policies=None):
    """DDPG + HER's learning curve from one run per seed: training pauses at each
    budget of environment steps, is scored there, and goes on (one run per budget
    would cost 144,400 steps for the curve to 100,000, not 100,000). Goals come from
    the first poses of the training set (as many as the largest budget, or all).
    Rows are saved as they come, and with a model store the run's state too
    (``models/ddpg_her-seed<K>``), so a rerun goes on from the last budget scored
    instead of from step 0, and the policy at each budget (:func:`policy_path`).
    Budgets with a row are not scored again; a budget whose policy is in ``policies``
    or the model store is scored with it, untrained (a policy of other goals,
    parameters, hand or physics is refused), and training runs only as far as the
    budgets left need."""
    budgets = sorted(set(budgets))
    make, _ = METHODS["ddpg_her"]
    model = make(simulator, seed, budgets[-1])
    if models is not None:
        model.save_dir = Path(models) / f"ddpg_her-seed{seed}"
    idx = np.nonzero(train.converged)[0][:budgets[-1]]
    clock = {"t0": time.perf_counter(), "paused": 0.0}
    fit_s = {r["size"]: r["fit_s"] for r in rows if r["method"] == "ddpg_her" and r["seed"] == seed}

    def add_row(steps, learner, trained_s):
        t = time.perf_counter()
        row = evaluate(learner, simulator, test_targets, "ddpg_her")
        row.update(size=steps, seed=seed, samples=int(learner.n_simulations_), fit_s=trained_s)
        _add_row(row, rows, have, on_row, progress)
        return time.perf_counter() - t

    goals = train.fingertips[idx]
    for steps in budgets:
        stored = _stored_policy(steps, seed, (policies, models))
        if ("ddpg_her", steps, seed) not in have and stored is not None:
            learner = L.DDPGHER.load_policy(stored, simulator)
            if learner.run_key_ != model._run_key(goals):
                raise ValueError(f"the policy {stored} was trained with other goals or parameters than "
                                 f"this comparison's DDPG + HER (seed {seed}); move it out of the way")
            progress and progress(f"ddpg_her {steps} steps, seed {seed}: scoring the policy in {stored}")
            add_row(steps, learner, learner.notes_.get("fit_s", float("nan")))
    left = [b for b in budgets if ("ddpg_her", b, seed) not in have]
    if not left:
        return
    if policies is not None and progress:
        progress(f"ddpg_her seed {seed}: no policy in {policies} for {left} steps: training")
    model.total_timesteps, model.checkpoints = left[-1], tuple(b for b in budgets if b <= left[-1])

    def score(steps, learner):
        # training time to this budget: a resumed run adds the time to the budget it resumed at
        trained_s = fit_s.get(learner.resumed_from_, 0.0) + time.perf_counter() - clock["t0"] - clock["paused"]
        t = time.perf_counter()
        if models is not None:
            learner.save_policy(policy_path(models, steps, seed), fit_s=trained_s)
        if ("ddpg_her", steps, seed) not in have:
            add_row(steps, learner, trained_s)
        clock["paused"] += time.perf_counter() - t

    model.fit(goals, train.activations[idx], on_checkpoint=score)
    left = [b for b in budgets if ("ddpg_her", b, seed) not in have]
    if left:
        raise RuntimeError(f"DDPG + HER seed {seed}: budgets {left} have no row, but the run saved in "
                           f"{model.save_dir} is already past them; delete that folder to train them again")


def _stored_policy(steps, seed, folders):
    paths = (policy_path(folder, steps, seed) for folder in folders if folder is not None)
    return next((path for path in paths if path.is_file()), None)


def fit_models(train: Dataset, methods, sizes, seeds, models, jobs=1, progress=print):
    """Fit and store the storable learners (no evaluation) for every size and seed,
    ``jobs`` at a time in separate processes: the slow part of a large comparison
    (the MLP's 300 epochs) spread over the cores. :func:`compare` then reuses them."""
    models = open_model_store(models, train)
    runs = [r for r in _runs(methods, sizes, seeds) if r[0] in PICKLABLE]
    for name, size, _ in runs:
        _training_rows(train, size)
    todo = [r for r in runs if not _model_path(models, *r).exists()]
    # one task per MLP size (its seeds train jointly), one per other model
    tasks = {}
    for name, size, seed in todo:
        tasks.setdefault((name, size) if name == "mlp" else (name, size, seed), []).append(seed)
    order = sorted(tasks, key=lambda t: -t[1])           # largest first: best packing
    if jobs <= 1:
        _one_thread()                   # nets this small only lose from more threads
        for t in order:
            progress and progress(f"fitted {_fit_stored(train, t, tasks[t], models)}")
        return len(todo)
    for done in spawned_map(_fit_stored_task, [(train, t, tasks[t], models) for t in order], jobs,
                            initializer=_one_thread):
        progress and progress(f"fitted {done}")
    return len(todo)


def _one_thread():
    import torch

    torch.set_num_threads(1)


def _fit_stored_task(args):
    return _fit_stored(*args)


def _fit_stored(train, task, seeds, models):
    if task[0] == "mlp":
        _prefit_mlps(task[1], seeds, train, models)
    else:
        _fit(*task, train, None, models)
    return task, seeds


def _draw_curves(ax, rows, names, colors, title):
    """Mean error per size of each named method (band: min to max over seeds), log-log."""
    for name in names:
        sizes = sorted({r["size"] for r in rows if r["method"] == name})
        if not sizes:
            continue
        at = [[r for r in rows if r["method"] == name and r["size"] == s] for s in sizes]
        vals = [[r["mean_cm"] for r in rs] for rs in at]
        # DDPG + HER's size is its budget of environment steps; it is drawn at the
        # simulator calls it used (steps, episode starts and goals drawn)
        xs = [np.mean([r.get("samples", r["size"]) for r in rs]) for rs in at]
        ax.plot(xs, [np.mean(v) for v in vals], "o-", color=colors[name], label=name)
        if any(len(v) > 1 for v in vals):
            ax.fill_between(xs, [min(v) for v in vals], [max(v) for v in vals],
                            color=colors[name], alpha=0.2)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel("training samples (simulator calls for DDPG + HER)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:      # none when only undrawn methods were run
        ax.legend(fontsize=8)


def plot_learning_curves(rows, path, title=None):
    """The Fig. 9 style plot: mean re-simulated error (cm) vs training size, left
    the paper's four methods, right all of them; bands span the seeds (min to max)."""
    names = list(dict.fromkeys(r["method"] for r in rows))
    return _plot_panels([("the paper's methods", rows, [n for n in names if n in PAPER_METHODS]),
                         ("and beyond it", rows, names)], names, path, title)


def _plot_panels(panels, names, path, title):
    """One row of learning-curve panels [(title, rows, methods shown)], shared error axis."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    colors = {n: f"C{i}" for i, n in enumerate(names)}
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), sharey=True, squeeze=False)
    for ax, (label, rows, shown) in zip(axes[0], panels):
        _draw_curves(ax, rows, shown, colors, label)
    axes[0][0].set_ylabel("mean fingertip error after re-simulation (cm)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_hands_side_by_side(curves: dict, path, title=None):
    """Fig. 9 of several hands side by side: ``curves`` is {panel title: rows} (the rows
    of :func:`compare`), one panel each, every method drawn as in
    :func:`plot_learning_curves`; the error axes are shared so that hands compare.

    Example
    -------
    >>> import json, tempfile, os
    >>> from foamlab.hands import DATA_DIR
    >>> rows = json.load(open(os.path.join(DATA_DIR, "ik_fig9_100k.json")))["rows"]
    >>> out = os.path.join(tempfile.mkdtemp(), "both.png")
    >>> plot_hands_side_by_side({"four-finger": rows, "again": rows}, out) == out
    True
    """
    if not curves:
        raise ValueError("curves must name at least one hand's rows")
    names = list(dict.fromkeys(r["method"] for rows in curves.values() for r in rows))
    return _plot_panels([(label, rows, names) for label, rows in curves.items()], names, path, title)


def write_results(rows, out_dir, metadata):
    """results.json (rows and metadata), results.csv and fig9.png in ``out_dir``;
    each file is written to a temporary name first, so a crash never leaves a
    half-written table."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps({"metadata": metadata, "rows": rows}, indent=1))
    tmp.replace(out / "results.json")
    tmp = out / "results.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=sorted({k for r in rows for k in r}))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(out / "results.csv")
    plot_learning_curves(rows, out / "fig9.png",
                         f"{metadata['n_targets']} held-out targets (simulated poses)")


def _targets(test: Dataset, n_targets=None):
    targets = test.fingertips[test.converged]
    return targets[:n_targets] if n_targets else targets


def compare(train_path, test_path, out_dir, methods, sizes, n_seeds=3, n_targets=None,
            hand=None, models=None, sizes_for=None, progress=print, first_seed=0, jobs=None,
            policies=None):
    """Learning curves by re-simulation, written to ``out_dir`` after every row.

    The predictions are re-simulated on the hand the datasets were made with: the
    one stored in the training set. ``hand`` (a built-in name, a hand file path or a
    Hand) is needed only for datasets that do not store their hand (made before
    foamlab did); a hand other than the datasets' is refused.

    Rerun with the same arguments to resume: rows in ``out_dir/results.json`` are
    kept and fitted models in ``models`` (default ``out_dir/models``) reused. Seeds
    are ``first_seed`` ... ``first_seed + n_seeds - 1``: separate processes can run
    different seeds into different folders, and :func:`merge` joins them. ``jobs``
    and ``policies``: see :func:`learning_curve`.
    """
    train, test = Dataset.load(train_path), Dataset.load(test_path)
    sim_hand = dataset_hand(train, hand, what=f"training set {train_path}")
    try:
        test.check_hand(sim_hand)
    except ValueError as err:
        raise ValueError(f"train and test sets come from different hands: {err}") from None
    if test.metadata.get("hand_digest") is None and train.metadata.get("hand") != test.metadata.get("hand"):
        raise ValueError(f"train and test sets come from different hands "
                         f"({train.metadata.get('hand')} vs {test.metadata.get('hand')})")
    if train.metadata.get("seed") == test.metadata.get("seed"):
        raise ValueError("the test set must come from a different seed than the training set")
    targets = _targets(test, n_targets)
    out = Path(out_dir)
    meta = {"train": str(train_path), "test": str(test_path), "n_targets": int(len(targets)),
            "train_digest": _digest(train), "test_digest": _digest(test),
            "train_seed": train.metadata.get("seed"), "test_seed": test.metadata.get("seed"),
            "activation_range": [train.metadata.get("low"), train.metadata.get("high")],
            "source": "simulated poses (foamlab.ik.datasets); errors from re-simulating predictions"}
    done = []
    if (out / "results.json").exists():
        old = json.loads((out / "results.json").read_text())
        if old["metadata"] != meta:
            raise ValueError(f"{out} holds the results of another comparison; choose another "
                             f"--out (or delete it) to start afresh")
        done = old["rows"]
    sim = Simulator(sim_hand)
    models = open_model_store(out / "models" if models is None else models, train)
    rows = learning_curve(train, targets, sim, methods, sizes, tuple(range(first_seed, first_seed + n_seeds)),
                          progress=progress, done=done,
                          on_row=lambda rows: write_results(rows, out, meta),
                          models=models, sizes_for=sizes_for, jobs=jobs, policies=policies)
    write_results(rows, out, meta)
    return rows


def dataset_hand(ds: Dataset, hand=None, what="the dataset"):
    """The hand a dataset was made with: the one it stores, else ``hand`` (a name, a
    hand file or a Hand), else the built-in hand of the name it records; checked
    against the dataset's content digest, so another hand is refused, never used.

    Example
    -------
    >>> from foamlab.hands import DATA_DIR
    >>> dataset_hand(Dataset.load(DATA_DIR / "four_finger_test_1k.npz")).n_tendons
    10
    """
    if hand is not None:
        chosen = hands.get(hand)
    elif ds.hand is not None:
        chosen = ds.hand
    else:
        name = ds.metadata.get("hand")
        if name not in hands.BUILT_IN:
            raise ValueError(f"{what} does not store its hand and {name!r} is not a built-in hand "
                             f"({', '.join(hands.available())}); pass the hand it was made with "
                             f"(hand=..., --hand path/to/hand.json)")
        chosen = hands.get(name)
    ds.check_hand(chosen)
    return chosen


def merge(out_dir, sources):
    """Join the results of comparisons of the same data (same training and test sets
    and targets, by content) run in separate folders, e.g. one seed per process.
    A row present in several keeps its first; returns the merged rows.

    Example
    -------
    >>> merge("results/ik_curves", ["results/ddpg_seed0", "results/ddpg_seed1"])  # doctest: +SKIP
    """
    results = []
    for src in [out_dir, *sources]:
        path = Path(src) / "results.json"
        if path.exists():
            results.append((src, json.loads(path.read_text())))
        elif src != out_dir:
            raise FileNotFoundError(f"no comparison results in {src} (no results.json)")
    if not results:
        raise ValueError("nothing to merge")
    meta = results[0][1]["metadata"]
    keys = ("train_digest", "test_digest", "n_targets")
    rows, have = [], set()
    for src, res in results:
        if any(res["metadata"].get(k) != meta.get(k) for k in keys):
            raise ValueError(f"{src} compares other data (training set, test set or targets) "
                             f"than {results[0][0]}; only the same comparison can be merged")
        for row in res["rows"]:
            if _row_key(row) not in have:
                have.add(_row_key(row))
                rows.append(row)
    order = {m: i for i, m in enumerate(METHODS)}
    rows.sort(key=lambda r: (order.get(r["method"], len(order)), r["size"], r["seed"]))
    write_results(rows, Path(out_dir), meta)
    return rows


def summary_table(rows, sizes=None):
    """Mean over seeds per method and size: {method: {size: {stat: value}}}."""
    table = {}
    for r in rows:
        if sizes is not None and r["size"] not in sizes:
            continue
        table.setdefault(r["method"], {}).setdefault(r["size"], []).append(r)
    return {m: {n: {k: float(np.mean([r[k] for r in rs]))
                    for k in ("mean_mm", "median_mm", "p95_mm", "query_ms")} | {"seeds": len(rs)}
                for n, rs in sorted(by.items())} for m, by in table.items()}


def format_summary(summary, skip=()):
    """The text table of a :func:`summary_table`: one line per method, one column per
    training size, each cell "mean / p95" in mm ("-" where a method has no row at
    that size). Methods named in ``skip`` are left out, and so are sizes only they have.

    Example
    -------
    >>> rows = [{"method": "nn", "size": 100, "mean_mm": 9.5, "median_mm": 9.0, "p95_mm": 13.0,
    ...          "query_ms": 0.1},
    ...         {"method": "ridge", "size": 1000, "mean_mm": 4.25, "median_mm": 4.0,
    ...          "p95_mm": 6.0, "query_ms": 0.1}]
    >>> print(format_summary(summary_table(rows)))
    method                         100               1,000
    nn                  9.500 / 13.000                   -
    ridge                            -      4.250 /  6.000
    """
    kept = {m: by for m, by in summary.items() if m not in skip}
    sizes = sorted({n for by in kept.values() for n in by})
    lines = [f"{'method':14s}" + "".join(f"{n:>20,d}" for n in sizes)]
    for m, by in kept.items():
        lines.append(f"{m:14s}" + "".join(f"{by[n]['mean_mm']:11.3f} /{by[n]['p95_mm']:7.3f}" if n in by
                                          else f"{'-':>20s}" for n in sizes))
    return "\n".join(lines)


def _ints(text):
    return [int(s) for s in text.split(",") if s]


def _latency(args):
    train, test = Dataset.load(args.train), Dataset.load(args.test)
    if args.targets < 1:
        raise ValueError(f"--targets must be at least 1, got {args.targets}")
    hand = dataset_hand(train, what="the training set")
    test.check_hand(hand)
    params = {} if args.tol is None else {"tol": args.tol}
    out = query_latency(train, _targets(test, args.targets), Simulator(hand), args.size,
                        progress=lambda i, s, e: print(f"query {i}: {s:.3f} s, {e:.4f} mm", flush=True),
                        **params)
    print(f"{out['n_targets']} queries, one at a time, fitted on {out['size']:,} poses: mean "
          f"{out['mean_s']:.3f} s, median {out['median_s']:.3f}, p90 {out['p90_s']:.2f}, max "
          f"{out['max_s']:.2f}; {out['under_1s']:.0%} under 1 s; error mean {out['mean_mm']:.4f} mm, "
          f"median {out['median_mm']:.4f}, max {out['max_mm']:.4f}")
    if args.out:
        out["metadata"] = {"train": str(args.train), "test": str(args.test),
                           "hand": train.metadata.get("hand"), "hand_digest": hand.digest(),
                           "train_digest": _digest(train), "test_digest": _digest(test),
                           "recorded": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), **params}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.out}")


def main(argv=None):
    # by module, not __main__ (as under `python -m`), so the workers' names pickle and print right
    ik = importlib.import_module("foamlab.ik.evaluation")
    parser = CommandParser(prog="foamlab ik",
                           description="Inverse kinematics: compare learners by re-simulation.")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("compare", help="learning curves of several methods (Fig. 9)")
    f = sub.add_parser("fit", help="only fit and store models (in parallel) for a later compare")
    m = sub.add_parser("merge", help="join comparisons of the same data run in separate folders")
    q = sub.add_parser("latency", help="time simulation-refined IK one query at a time")
    q.add_argument("--train", required=True, help="training dataset (.npz from foamlab.ik.datasets)")
    q.add_argument("--test", required=True, help="held-out dataset: its converged poses' fingertips are the targets")
    q.add_argument("--size", type=int, default=None, help="fit on the first SIZE training poses (default: all)")
    q.add_argument("--targets", type=int, default=60, help="the first N test targets")
    q.add_argument("--tol", type=float, default=None, help="SimulationRefined's tol (m; default: its own)")
    q.add_argument("--out", default=None, help="write the times and errors to this .json file")
    m.add_argument("sources", nargs="+", help="folders written by compare")
    m.add_argument("--out", required=True, help="folder to write the merged results to")
    for p in (c, f):
        p.add_argument("--train", required=True, help="training dataset (.npz from foamlab.ik.datasets)")
        p.add_argument("--methods", default="nn,ridge,mlp,local_linear,refined",
                       help=f"comma-separated, from {','.join(METHODS)}")
        p.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)),
                       help="training sizes (poses), comma-separated; each at most the training set's "
                            "converged poses")
        p.add_argument("--seeds", type=int, default=3, help="seeds for the stochastic methods")
    c.add_argument("--test", required=True, help="held-out dataset from another seed")
    c.add_argument("--ddpg-sizes", default=",".join(map(str, DEFAULT_SIZES)),
                   help="environment-step budgets for ddpg_her: checkpoints of one run per seed")
    c.add_argument("--targets", type=int, default=None, help="use only the first N test targets")
    c.add_argument("--first-seed", type=int, default=0,
                   help="seeds are FIRST ... FIRST+SEEDS-1 (run seeds in parallel processes, then merge)")
    c.add_argument("--out", default="results/ik")
    c.add_argument("--hand", default=None,
                   help="only for datasets that do not store their hand: a built-in hand or a hand "
                        "file (.json); refused unless it is the hand the datasets were made with")
    c.add_argument("--models", default=None, help="model store (default OUT/models)")
    c.add_argument("--jobs", type=int, default=None,
                   help="processes refining the targets at once, for the simulation-refined methods "
                        "(-1: one per CPU); the others run in this process")
    c.add_argument("--ddpg-policies", default=None,
                   help="folder of trained DDPG + HER policies (ddpg_her_n<STEPS>_seed<K>.npz, e.g. "
                        "data/policies/anthropomorphic) to score instead of training them")
    f.add_argument("--models", required=True, help="folder for the fitted models")
    f.add_argument("--jobs", type=int, default=1, help="processes fitting at once")
    args = parser.parse_args(argv)

    try:
        if args.command == "latency":
            _latency(args)
            return
        if args.command == "merge":
            rows = ik.merge(args.out, args.sources)
            print(f"wrote {args.out}/results.json, results.csv, fig9.png ({len(rows)} rows)")
            return
        sizes, methods = _ints(args.sizes), args.methods.split(",")
        if args.command == "fit":
            n = ik.fit_models(Dataset.load(args.train), methods, sizes, tuple(range(args.seeds)),
                              args.models, args.jobs)
            print(f"fitted {n} models into {args.models}")
            return
        rows = ik.compare(args.train, args.test, args.out, methods, sizes, args.seeds,
                          args.targets, hand=args.hand, models=args.models,
                          sizes_for={"ddpg_her": _ints(args.ddpg_sizes)}, first_seed=args.first_seed,
                          jobs=args.jobs, policies=args.ddpg_policies)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))            # a clear message and exit status 2, no traceback
    print(f"wrote {args.out}/results.json, results.csv, fig9.png ({len(rows)} rows)")


if __name__ == "__main__":
    main()
