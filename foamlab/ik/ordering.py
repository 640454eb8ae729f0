"""Why our Fig. 9 ranks the learners differently from the paper's: a controlled
experiment (issue 13, point 5) instead of a guess.

The paper (Sec. VI-B, Fig. 9) found nearest neighbour best and ridge worst, and DDPG + HER
better than the MLP at 100,000 samples. Our reproduction ranks ridge above nearest
neighbour and DDPG + HER far below the MLP. The paper leaves three things open, and this
module varies each while holding the rest fixed:

1. **the activation range** the poses are sampled from: ``full`` ([0, 1], up to each
   tendon's maximum contraction) or ``narrow`` ([0, 0.5]);
2. **the test targets** (:data:`TARGET_KINDS`): ``held_out`` (fresh poses drawn uniformly
   in activations, as in our Fig. 9), ``near_data`` (fresh poses whose activations lie
   within ``sigma`` = 0.05 of a training pose's, re-simulated: targets like the poses the
   hand was shown) and ``from_training`` (the paper's "we use the same datasets for both
   training and testing": targets drawn from the whole training set, of which the
   learners of size n see the first n rows, as the paper's were "extracted in sequence");
3. **DDPG + HER's setup** within a fixed budget of environment steps
   (:data:`DDPG_SETUPS`: goal normalisation, absolute vs delta actions, episode length,
   HER's ``n_sampled_goal``, network size).

Every score is a re-simulation of the learner's activations
(:func:`foamlab.ik.evaluate`). Results are rows of a JSON file written after each row;
rerunning a command skips the rows it finds, so an interrupted run goes on.

Command line (the recorded runs are in foamlab/ik/README.md, Measurements)::

    foamlab ik ordering supervised --train TRAIN.npz --test TEST.npz \\
        --sizes 1000,10000 --targets 200 --out results/ordering/four_finger_full
    foamlab ik ordering ddpg --train TRAIN.npz --test TEST.npz --budget 10000 \\
        --targets 100 --setups all --out results/ordering/four_finger_ddpg
    foamlab ik ordering table results/ordering/*
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from foamlab._util import CommandParser
from foamlab.ik import learners as L
from foamlab.ik.datasets import Dataset
from foamlab.ik.evaluation import METHODS, dataset_hand, evaluate
from foamlab.sim.simulator import Simulator
from foamlab.sim.warmstart import chain_order as _chain_order

__all__ = ["TARGET_KINDS", "DDPG_SETUPS", "target_sets", "near_data_activations", "run_supervised",
           "run_ddpg", "load_rows", "findings", "markdown_table", "main"]

#: kinds of test targets, see the module docstring
TARGET_KINDS = ("held_out", "near_data", "from_training")

#: DDPG + HER setups: each changes one thing from ``baseline`` (our Fig. 9's setting)
DDPG_SETUPS = {
    "baseline": {},
    "goals_cm_from_rest": {"goal_units": "cm_from_rest"},
    "absolute_actions": {"action": "absolute", "max_steps": 1},
    "episodes_of_10": {"max_steps": 10},
    "n_sampled_goal_8": {"n_sampled_goal": 8},
    "net_64x64": {"net_arch": (64, 64)},
    "net_256x256x256": {"net_arch": (256, 256, 256)},
}


def near_data_activations(train: Dataset, n, sigma=0.05, seed=0):
    """Activations of ``n`` new poses near the training set: a training pose's
    activations plus N(0, sigma^2) noise per tendon, clipped to the dataset's range.

    Example
    -------
    >>> import numpy as np
    >>> from foamlab.ik.datasets import Dataset
    >>> A = np.random.default_rng(0).random((20, 3))
    >>> ds = Dataset(A, np.zeros((20, 3)), np.ones(20, bool), np.zeros(20), np.zeros(20),
    ...              metadata={"low": 0.0, "high": 1.0})
    >>> near = near_data_activations(ds, 5, sigma=0.05, seed=1)
    >>> near.shape, bool(np.abs(near[:, None] - A[None]).max(axis=2).min(axis=1).max() < 0.3)
    ((5, 3), True)
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be a positive activation distance, got {sigma!r}")
    rng = np.random.default_rng(seed)
    ok = np.nonzero(train.converged)[0]
    if len(ok) == 0:
        raise ValueError("the training set has no converged pose to draw near-data targets from")
    idx = rng.choice(ok, size=int(n), replace=len(ok) < n)
    low, high = train.metadata.get("low", 0.0), train.metadata.get("high", 1.0)
    return np.clip(train.activations[idx] + rng.normal(0.0, sigma, (int(n), train.activations.shape[1])),
                   low, high)


def _solve_all(simulator, activations):
    """Fingertips (n, 3F) of the given activations, solved in a warm-started chain;
    unconverged ones are dropped (and counted)."""
    tips = np.full((len(activations), 3 * simulator.hand.n_fingers), np.nan)
    prev = None
    for i in _chain_order(activations):
        res = simulator.solve(activations[i], x0=prev if prev is not None and prev.converged else None,
                              strict=False)
        if res.converged:
            tips[i] = res.fingertips.ravel()
        prev = res
    ok = np.isfinite(tips).all(axis=1)
    return tips[ok], int((~ok).sum())


def target_sets(simulator, train: Dataset, test: Dataset, n, kinds=TARGET_KINDS, sigma=0.05, seed=0):
    """The test targets of each kind, {kind: (n, 3F) fingertips in m}.

    ``held_out``: the first ``n`` converged poses of ``test`` (another seed of the same
    range); ``near_data``: ``n`` new poses near training poses
    (:func:`near_data_activations`), solved on ``simulator``; ``from_training``: ``n``
    poses drawn from all of ``train``.
    """
    unknown = set(kinds) - set(TARGET_KINDS)
    if unknown:
        raise ValueError(f"unknown target kinds {sorted(unknown)}; choose from {', '.join(TARGET_KINDS)}")
    rng = np.random.default_rng(seed)
    out = {}
    if "held_out" in kinds:
        tips = test.fingertips[test.converged][:n]
        if len(tips) < n:
            raise ValueError(f"the test set has {len(tips)} converged poses, {n} targets were asked for")
        out["held_out"] = tips
    if "near_data" in kinds:
        out["near_data"], _ = _solve_all(simulator, near_data_activations(train, n, sigma, seed))
    if "from_training" in kinds:
        ok = np.nonzero(train.converged)[0]
        out["from_training"] = train.fingertips[rng.choice(ok, size=int(n), replace=False)]
    return out


def _range_of(ds: Dataset):
    return float(ds.metadata.get("low", 0.0)), float(ds.metadata.get("high", 1.0))


def _condition(train: Dataset):
    low, high = _range_of(train)
    return {"hand": train.metadata.get("hand", "?"), "low": low, "high": high}


def load_rows(path) -> list:
    """The rows of an ordering results file (empty if there is none yet)."""
    path = Path(path)
    if not path.exists():
        return []
    return json.loads(path.read_text())["rows"]


def _save_rows(path, rows, meta):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"format": "foamlab-ordering", "metadata": meta, "rows": rows}, indent=1))
    tmp.replace(path)


def _record(row, rows, have, out, kind, progress, label):
    """Keep a finished row: in the list, in the file (at once) and on the console."""
    rows.append(row)
    have.add(_key(row))
    if out is not None:
        _save_rows(out, rows, {"kind": kind})
    if progress:
        progress(f"{row['hand']} {label}: {row['mean_mm']:.2f} mm")


def _key(row):
    return (row["hand"], row["high"], row["targets"], row["method"], row.get("setup", ""),
            int(row["size"]), int(row["seed"]))


def run_supervised(train: Dataset, targets: dict, simulator, sizes, methods=("nn", "ridge", "mlp"),
                   seeds=(0,), out=None, progress=print):
    """Fit each method on the first ``size`` rows of ``train`` and score it on every
    target set by re-simulation. Returns the rows; with ``out`` (a JSON path) each row is
    saved as it comes and rows already there are not run again. MLP seeds train
    jointly (:func:`foamlab.ik.learners.fit_mlps`).

    Example
    -------
    >>> import foamlab
    >>> from foamlab.ik.datasets import generate
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> train = generate(sim.hand, 40, seed=0, progress=False)
    >>> test = generate(sim.hand, 5, seed=1, progress=False)
    >>> targets = target_sets(sim, train, test, 5, kinds=("held_out", "from_training"))
    >>> rows = run_supervised(train, targets, sim, [40], methods=("nn",), progress=None)
    >>> [(r["targets"], r["mean_mm"] < 1e-3) for r in rows]
    [('held_out', False), ('from_training', True)]
    """
    out = None if out is None else Path(out)
    rows = load_rows(out) if out is not None else []
    have = {_key(r) for r in rows}
    cond = _condition(train)
    low, high = cond["low"], cond["high"]
    for size in sizes:
        if size > len(train):
            raise ValueError(f"size {size} is larger than the training set ({len(train)} poses)")
        X, Y = train.fingertips[:size][train.converged[:size]], train.activations[:size][train.converged[:size]]
        for method in methods:
            run_seeds = list(seeds) if method == "mlp" else [0]
            todo = [s for s in run_seeds
                    if any(_key({**cond, "targets": k, "method": method, "size": size, "seed": s}) not in have
                           for k in targets)]
            if not todo:
                continue
            t0 = time.perf_counter()
            models = _fit_supervised(method, X, Y, todo, low, high)
            fit_s = (time.perf_counter() - t0) / len(todo)
            for seed, model in zip(todo, models):
                for kind, T in targets.items():
                    row = {**cond, "targets": kind, "method": method, "size": int(size), "seed": int(seed)}
                    if _key(row) in have:
                        continue
                    row.update(evaluate(model, simulator, T, name=method), fit_s=fit_s)
                    _record(row, rows, have, out, "supervised", progress,
                            f"[{low:g}, {high:g}] {kind:13s} {method:6s} n={size:<6d} seed {seed}")
    return rows


def _fit_supervised(method, X, Y, seeds, low, high):
    if method == "mlp":
        # the seeds train as one batched network; the tanh output spans the dataset's range
        return L.fit_mlps(X, Y, seeds=seeds, low=low, high=high)
    if method not in ("nn", "ridge", "local_linear"):
        raise ValueError(f"unknown supervised method {method!r}: choose from nn, ridge, mlp, local_linear")
    make, _ = METHODS[method]
    return [make(None, 0, len(X)).set_params(low=low, high=high).fit(X, Y)]


def run_ddpg(train: Dataset, targets: dict, simulator, budget, setups=tuple(DDPG_SETUPS), seeds=(0,),
             checkpoints=(), out=None, progress=print):
    """Train DDPG + HER in each setup for ``budget`` environment steps (goals drawn
    from ``train``) and score it on every target set, at each of ``checkpoints`` and
    at the end. Rows and resuming as :func:`run_supervised` (a setup whose final row is
    there is skipped whole)."""
    unknown = set(setups) - set(DDPG_SETUPS)
    if unknown:
        raise ValueError(f"unknown DDPG + HER setups {sorted(unknown)}; choose from {', '.join(DDPG_SETUPS)}")
    out = None if out is None else Path(out)
    rows = load_rows(out) if out is not None else []
    have = {_key(r) for r in rows}
    cond = _condition(train)
    low, high = cond["low"], cond["high"]
    X, Y = train.fingertips[train.converged], train.activations[train.converged]
    for setup in setups:
        for seed in seeds:
            final = {**cond, "targets": next(iter(targets)), "method": "ddpg_her", "setup": setup,
                     "size": int(budget), "seed": int(seed)}
            if _key(final) in have:
                continue
            params = {"total_timesteps": int(budget), "seed": int(seed), "low": low, "high": high,
                      "checkpoints": tuple(c for c in checkpoints if c < budget), **DDPG_SETUPS[setup]}
            t0 = time.perf_counter()

            def score(steps, model, setup=setup, seed=seed, params=params):
                train_s = time.perf_counter() - t0
                for kind, T in targets.items():
                    row = {**cond, "targets": kind, "method": "ddpg_her", "setup": setup,
                           "size": int(steps), "seed": int(seed), "train_s": train_s,
                           "simulations": int(model.n_simulations_),
                           "params": {k: (list(v) if isinstance(v, tuple) else v)
                                      for k, v in params.items() if k != "checkpoints"}}
                    if _key(row) in have:
                        continue
                    row.update(evaluate(model, simulator, T, name="ddpg_her"))
                    _record(row, rows, have, out, "ddpg", progress,
                            f"DDPG+HER {setup:18s} seed {seed} {steps:6d} steps {kind:13s}")

            L.DDPGHER(simulator.copy(), **params).fit(X, Y, on_checkpoint=score)
    return rows


def _mean_by(rows, keys):
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k, "") for k in keys), []).append(r["mean_mm"])
    return {k: float(np.mean(v)) for k, v in groups.items()}


def findings(rows) -> dict:
    """Where nearest neighbour beats ridge and where DDPG + HER beats the MLP.

    Returns {"nn_beats_ridge": [(hand, high, targets, size, nn_mm, ridge_mm), ...],
    "nn_vs_ridge": every such comparison, "ddpg_beats_mlp": [(hand, high, targets, setup,
    steps, ddpg_mm, mlp_mm at the largest size), ...], "ddpg_vs_mlp": every one}; means
    over seeds.

    Example
    -------
    >>> row = lambda method, kind, mm: {"hand": "h", "high": 1.0, "targets": kind, "method": method,
    ...                                 "size": 1000, "seed": 0, "mean_mm": mm}
    >>> f = findings([row("nn", "held_out", 9.0), row("ridge", "held_out", 5.0),
    ...               row("nn", "from_training", 0.0), row("ridge", "from_training", 5.0)])
    >>> [c[2] for c in f["nn_beats_ridge"]], len(f["nn_vs_ridge"])
    (['from_training'], 2)
    """
    sup = _mean_by([r for r in rows if r["method"] != "ddpg_her"], ("hand", "high", "targets", "size", "method"))
    cmp_nr = []
    for (hand, high, kind, size, method), nn in sup.items():
        if method == "nn" and (hand, high, kind, size, "ridge") in sup:
            cmp_nr.append((hand, high, kind, size, nn, sup[(hand, high, kind, size, "ridge")]))
    mlp_best = {}
    for (hand, high, kind, size, method), v in sup.items():
        if method == "mlp":
            best = mlp_best.get((hand, high, kind))
            if best is None or size > best[0]:
                mlp_best[(hand, high, kind)] = (size, v)
    ddpg = _mean_by([r for r in rows if r["method"] == "ddpg_her"], ("hand", "high", "targets", "setup", "size"))
    cmp_dm = [(hand, high, kind, setup, steps, v, mlp_best[(hand, high, kind)][1])
              for (hand, high, kind, setup, steps), v in ddpg.items() if (hand, high, kind) in mlp_best]
    return {"nn_vs_ridge": sorted(cmp_nr), "nn_beats_ridge": sorted(c for c in cmp_nr if c[4] < c[5]),
            "ddpg_vs_mlp": sorted(cmp_dm), "ddpg_beats_mlp": sorted(c for c in cmp_dm if c[5] < c[6])}


def markdown_table(rows) -> str:
    """The supervised results as a markdown table: one line per hand, range, target
    kind and size; mean re-simulated fingertip error (mm) per method (MLP: mean of its
    seeds), and which of nearest neighbour and ridge wins.

    Example
    -------
    >>> rows = [{"hand": "h", "high": 1.0, "targets": "held_out", "method": m, "size": 1000,
    ...          "seed": 0, "mean_mm": v} for m, v in (("nn", 9.0), ("ridge", 5.0))]
    >>> print(markdown_table(rows).splitlines()[-1])
    | h | [0, 1] | held out | 1,000 | 9.00 | 5.00 | ridge |
    """
    sup = _mean_by([r for r in rows if r["method"] != "ddpg_her"], ("hand", "high", "targets", "size", "method"))
    methods = [m for m in ("nn", "ridge", "mlp", "local_linear") if any(k[4] == m for k in sup)]
    lines = ["| hand | activations | targets | poses | " + " | ".join(methods) + " | NN vs ridge |",
             "| --- | --- | --- | --- | " + " | ".join("---" for _ in methods) + " | --- |"]
    conds = sorted({k[:4] for k in sup}, key=lambda c: (c[0], -c[1], TARGET_KINDS.index(c[2]), c[3]))
    for hand, high, kind, size in conds:
        vals = [sup.get((hand, high, kind, size, m)) for m in methods]
        cells = ["" if v is None else f"{v:.2f}" for v in vals]
        nn, ridge = sup.get((hand, high, kind, size, "nn")), sup.get((hand, high, kind, size, "ridge"))
        verdict = "" if nn is None or ridge is None else ("**NN**" if nn < ridge else "ridge")
        lines.append(f"| {hand} | [0, {high:g}] | {kind.replace('_', ' ')} | {size:,} | "
                     + " | ".join(cells) + f" | {verdict} |")
    return "\n".join(lines)


def main(argv=None):
    parser = CommandParser(prog="foamlab ik ordering", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("supervised", "ddpg"):
        p = sub.add_parser(name)
        p.add_argument("--train", required=True, help="training dataset (.npz from foamlab.ik.datasets)")
        p.add_argument("--test", required=True, help="held-out dataset of the same hand and range, another seed")
        p.add_argument("--targets", type=int, default=200, help="targets of each kind")
        p.add_argument("--kinds", default=",".join(TARGET_KINDS), help="target kinds, comma-separated")
        p.add_argument("--sigma", type=float, default=0.05, help="near-data jitter in activation units")
        p.add_argument("--seed", type=int, default=0, help="seed for drawing the targets")
        p.add_argument("--out", required=True, help="folder for results.json")
    sup = sub.choices["supervised"]
    sup.add_argument("--sizes", default="1000,10000", help="training sizes, comma-separated")
    sup.add_argument("--methods", default="nn,ridge,mlp")
    sup.add_argument("--seeds", type=int, default=3, help="MLP seeds")
    dd = sub.choices["ddpg"]
    dd.add_argument("--budget", type=int, default=10000, help="environment steps per run")
    dd.add_argument("--checkpoints", default="", help="also score at these step counts")
    dd.add_argument("--setups", default="all", help=f"comma-separated, or all: {', '.join(DDPG_SETUPS)}")
    dd.add_argument("--seeds", type=int, default=1)
    dd.add_argument("--first-seed", type=int, default=0)
    tab = sub.add_parser("table", help="print the markdown table and the findings of results folders")
    tab.add_argument("folders", nargs="+")
    args = parser.parse_args(argv)
    if args.command == "table":
        rows = [r for f in args.folders for r in load_rows(Path(f) / "results.json")]
        print(markdown_table(rows))
        found = findings(rows)
        for k, v in found.items():
            if k.endswith("beats_ridge") or k.endswith("beats_mlp"):
                print(f"{k}: {len(v)} of {len(found[k.replace('beats', 'vs')])}")
                for c in v:
                    print("   ", c)
        return 0

    train, test = Dataset.load(args.train), Dataset.load(args.test)
    if _range_of(train) != _range_of(test):
        parser.error(f"--train samples activations in {list(_range_of(train))}, --test in "
                     f"{list(_range_of(test))}: held-out targets must come from the same range")
    sim = Simulator(dataset_hand(train))
    dataset_hand(test, sim.hand, "the test set")
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    targets = target_sets(sim, train, test, args.targets, kinds, args.sigma, args.seed)
    out = Path(args.out) / "results.json"
    if args.command == "supervised":
        sizes = [int(s) for s in args.sizes.split(",")]
        run_supervised(train, targets, sim, sizes, args.methods.split(","), range(args.seeds), out)
    else:
        setups = list(DDPG_SETUPS) if args.setups == "all" else args.setups.split(",")
        checkpoints = [int(c) for c in args.checkpoints.split(",") if c]
        run_ddpg(train, targets, sim, args.budget, setups,
                 range(args.first_seed, args.first_seed + args.seeds), checkpoints, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
