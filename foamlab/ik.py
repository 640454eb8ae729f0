"""Evaluating inverse-kinematics learners the honest way: by re-simulating.

A learner's predicted activations are solved with the simulator and scored by the
distance between the fingertips they really give and the targets (mean over fingers),
not by activation error. :func:`learning_curve` repeats that over training sizes taken
in sequence from one large dataset (as in the paper's Fig. 9) and over seeds.

Command line::

    python -m foamlab.ik compare --train TRAIN.npz --test TEST.npz --sizes 100,300,1000 \\
        --methods nn,ridge,mlp,local_linear,refined --seeds 3 --out results/ik

writes ``results.json``, ``results.csv`` and ``fig9.png`` into ``--out``.
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

from . import learners as L
from .datasets import Dataset, _chain_order

__all__ = ["resimulated_errors", "evaluate", "smoothness", "learning_curve", "METHODS", "main"]

#: name -> (factory(simulator, seed), stochastic?)
METHODS = {
    "nn": (lambda sim, seed: L.NearestNeighbor(), False),
    "ridge": (lambda sim, seed: L.Ridge(), False),
    "mlp": (lambda sim, seed: L.MLP(seed=seed), True),
    "ddpg_her": (lambda sim, seed: L.DDPGHER(sim, seed=seed), True),
    "local_linear": (lambda sim, seed: L.LocalLinear(), False),
    "refined": (lambda sim, seed: L.SimulationRefined(sim, base=L.LocalLinear()), False),
}


def resimulated_errors(simulator, activations, targets):
    """Mean fingertip distance (m) per target after solving each activation vector.
    Solves run in nearest-neighbour order with warm starts; an unconverged solve
    counts as NaN (and is reported, never hidden)."""
    activations = np.asarray(activations, float)
    targets = np.asarray(targets, float)
    errors = np.full(len(targets), np.nan)
    prev = None
    for i in _chain_order(activations):
        res = simulator.solve(activations[i], x0=prev if prev is not None and prev.converged else None)
        if res.converged:
            d = (res.fingertips.ravel() - targets[i]).reshape(-1, 3)
            errors[i] = np.linalg.norm(d, axis=1).mean()
        prev = res
    return errors


def evaluate(learner, simulator, targets, name=None):
    """Score a fitted learner on targets: dict with mean/median/p95 error (mm),
    mean error (cm), query time (ms) and the count of unconverged re-simulations."""
    t0 = time.perf_counter()
    pred = learner.predict(targets)
    query_ms = (time.perf_counter() - t0) / len(targets) * 1e3
    e = resimulated_errors(simulator, pred, targets)
    ok = e[np.isfinite(e)]
    return {"method": name or type(learner).__name__, "n_targets": int(len(targets)),
            "mean_mm": float(ok.mean() * 1e3), "median_mm": float(np.median(ok) * 1e3),
            "p95_mm": float(np.percentile(ok, 95) * 1e3), "mean_cm": float(ok.mean() * 1e2),
            "query_ms": float(query_ms), "unconverged": int((~np.isfinite(e)).sum())}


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


def learning_curve(train: Dataset, test_targets, simulator, methods=("nn", "ridge"),
                   sizes=(100, 300, 1000), seeds=(0, 1, 2), progress=print):
    """Rows of :func:`evaluate` results for each method, training size and (for the
    stochastic methods) seed. Training sets are the first ``size`` converged poses
    of ``train``, so each is contained in the next (as in the paper)."""
    ok = np.nonzero(train.converged)[0]
    rows = []
    for name in methods:
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
        make, stochastic = METHODS[name]
        for size in sizes:
            if size > len(ok):
                raise ValueError(f"training size {size} exceeds the {len(ok)} converged poses available")
            idx = ok[:size]
            for seed in (seeds if stochastic else seeds[:1]):
                model = make(simulator, seed)
                t0 = time.perf_counter()
                model.fit(train.fingertips[idx], train.activations[idx])
                fit_s = time.perf_counter() - t0
                row = evaluate(model, simulator, test_targets, name)
                row.update(size=int(size), seed=int(seed), fit_s=fit_s)
                if hasattr(model, "n_simulations_"):
                    row["samples"] = int(model.n_simulations_)
                rows.append(row)
                if progress:
                    progress(f"{name:13s} n={size:6d} seed={seed}: mean {row['mean_mm']:.2f} mm, "
                             f"p95 {row['p95_mm']:.2f} mm, {row['query_ms']:.2f} ms/query")
    return rows


def plot_learning_curves(rows, path):
    """The Fig. 9 style plot: mean error (cm) vs training size, bands over seeds."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in dict.fromkeys(r["method"] for r in rows):
        sizes = sorted({r["size"] for r in rows if r["method"] == name})
        vals = [[r["mean_cm"] for r in rows if r["method"] == name and r["size"] == s] for s in sizes]
        mean = np.array([np.mean(v) for v in vals])
        ax.plot(sizes, mean, "o-", label=name)
        if any(len(v) > 1 for v in vals):
            lo = [np.min(v) for v in vals]
            hi = [np.max(v) for v in vals]
            ax.fill_between(sizes, lo, hi, alpha=0.2)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training samples (simulator calls for DDPG + HER)")
    ax.set_ylabel("mean fingertip error after re-simulation (cm)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def compare(train_path, test_path, out_dir, methods, sizes, n_seeds=3, n_targets=None, hand="four_finger"):
    from .datasets import _hand_from_spec
    from .simulator import Simulator

    train, test = Dataset.load(train_path), Dataset.load(test_path)
    if train.metadata.get("hand") != test.metadata.get("hand"):
        raise ValueError(f"train and test sets come from different hands "
                         f"({train.metadata.get('hand')} vs {test.metadata.get('hand')})")
    if train.metadata.get("seed") == test.metadata.get("seed"):
        raise ValueError("the test set must come from a different seed than the training set")
    targets = test.fingertips[test.converged]
    if n_targets:
        targets = targets[:n_targets]
    sim = Simulator(_hand_from_spec(train.metadata.get("hand", hand)))
    rows = learning_curve(train, targets, sim, methods, sizes, tuple(range(n_seeds)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"train": str(train_path), "test": str(test_path), "n_targets": int(len(targets)),
            "source": "simulated poses (foamlab.datasets); errors from re-simulating predictions"}
    (out / "results.json").write_text(json.dumps({"metadata": meta, "rows": rows}, indent=1))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=sorted({k for r in rows for k in r}))
        w.writeheader()
        w.writerows(rows)
    plot_learning_curves(rows, out / "fig9.png")
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m foamlab.ik",
                                     description="Inverse kinematics: compare learners by re-simulation.")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("compare", help="learning curves of several methods (Fig. 9)")
    c.add_argument("--train", required=True, help="training dataset (.npz from foamlab.datasets)")
    c.add_argument("--test", required=True, help="held-out dataset from another seed")
    c.add_argument("--methods", default="nn,ridge,mlp,local_linear,refined",
                   help=f"comma-separated, from {','.join(METHODS)}")
    c.add_argument("--sizes", default="100,300,1000,3000,10000,30000,100000")
    c.add_argument("--seeds", type=int, default=3, help="seeds for the stochastic methods")
    c.add_argument("--targets", type=int, default=None, help="use only the first N test targets")
    c.add_argument("--out", default="results/ik")
    args = parser.parse_args(argv)
    from foamlab import ik        # by module, not __main__, so names pickle and print right

    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        rows = ik.compare(args.train, args.test, args.out, args.methods.split(","), sizes,
                          args.seeds, args.targets)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))            # a clear message and exit status 2, no traceback
    print(f"wrote {args.out}/results.json, results.csv, fig9.png ({len(rows)} rows)")


if __name__ == "__main__":
    main()
