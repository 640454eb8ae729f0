"""Simulated datasets: random tendon activations and the fingertip positions they give.

Learning inverse kinematics (paper Sec. V-C) needs many (activations, fingertips)
pairs. :func:`generate` samples activations uniformly at random (seeded), solves each
pose with :class:`foamlab.Simulator`, and stores activations, fingertips, the
converged flag, iterations and residual of every pose, with metadata. It

- runs in-process, on a local Dask cluster (``n_workers`` > 1), or on any Dask
  scheduler address: the samples depend only on the seed, and the solved fingertips
  agree to the solver's tolerance (~0.1 um) however the work is split, since warm
  starts come from whichever equilibria a worker has already solved;
- writes finished chunks to ``OUT.parts/`` as it goes, so an interrupted run resumes
  where it stopped and loses nothing;
- never skips a pose silently: unconverged poses are kept, flagged and counted.

Command line::

    python -m foamlab.datasets --hand four_finger --n 100000 --seed 0 --out data/ff.npz

Every pose in such a file is simulated, not measured: ``metadata["source"]`` says so.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .hand import Hand
from .material import Material

__all__ = ["Dataset", "sample_activations", "locality_chunks", "generate", "solve_poses", "main"]

FORMAT = "foamlab-dataset"
FORMAT_VERSION = 1
ARRAYS = ("activations", "fingertips", "converged", "iterations", "residual")
_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def sample_activations(n: int, n_tendons: int, low=0.0, high=1.0, seed=0) -> np.ndarray:
    """Activations drawn uniformly from [low, high] per tendon: (n, n_tendons).

    ``low`` and ``high`` are scalars or one value per tendon, within [0, 1].

    Example
    -------
    >>> sample_activations(3, 2, seed=0).shape
    (3, 2)
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    low = np.broadcast_to(np.asarray(low, float), (n_tendons,))
    high = np.broadcast_to(np.asarray(high, float), (n_tendons,))
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError("the activation range must be finite numbers")
    if np.any(low < 0) or np.any(high > 1) or np.any(low > high):
        raise ValueError(f"the activation range must satisfy 0 <= low <= high <= 1, "
                         f"got low={low.tolist()}, high={high.tolist()}")
    rng = np.random.default_rng(seed)
    return low + (high - low) * rng.random((int(n), n_tendons))


@dataclass
class Dataset:
    """Simulated poses. ``fingertips`` is (n, 3 n_fingers) in metres, each row the
    flattened (n_fingers, 3) positions; unconverged rows are kept and flagged."""

    activations: np.ndarray
    fingertips: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    residual: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __len__(self):
        return int(self.activations.shape[0])

    @property
    def n_unconverged(self) -> int:
        return int((~self.converged).sum())

    def save(self, path) -> Path:
        """Write an NPZ with the arrays and the metadata (as JSON in ``metadata``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **{k: getattr(self, k) for k in ARRAYS},
                            metadata=np.array(json.dumps(self.metadata)))
        os.replace(tmp, path)          # never leave a half-written file behind
        return path

    @classmethod
    def load(cls, path) -> "Dataset":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no dataset file {path}")
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ARRAYS if k not in z]
            if missing:
                raise ValueError(f"{path} is not a foamlab dataset: it lacks {missing}")
            meta = json.loads(str(z["metadata"])) if "metadata" in z else {}
            return cls(*(z[k] for k in ARRAYS), metadata=meta)

    def summary(self) -> str:
        m = self.metadata
        rate = m.get("poses_per_second")
        return (f"{len(self)} poses of {m.get('hand', '?')} ({self.n_unconverged} unconverged), "
                f"activations in [{m.get('low')}, {m.get('high')}], seed {m.get('seed')}"
                + (f", {rate:.1f} poses/s" if rate else ""))


# ---------------------------------------------------------------------------- solving
_SIMULATORS: dict = {}


def _hand_from_spec(spec):
    from . import hands

    if isinstance(spec, Hand):
        return spec
    if isinstance(spec, str):
        builder = getattr(hands, spec, None)
        if builder is None or spec.startswith("_") or not callable(builder):
            raise ValueError(f"unknown hand {spec!r}; use a name from foamlab.hands "
                             f"(e.g. 'four_finger') or pass a foamlab.Hand")
        return builder()
    raise ValueError(f"hand must be a name or a foamlab.Hand, got {type(spec).__name__}")


def _hand_digest(hand: Hand) -> str:
    import hashlib

    h = hashlib.sha1(hand.nodes.tobytes())
    h.update(hand.tets.tobytes())
    h.update(json.dumps({k: v.tolist() for k, v in hand.tendons.items()}).encode())
    return h.hexdigest()


def _simulator(hand_spec, options):
    """One Simulator per worker process and configuration (set-up is not free)."""
    from .simulator import Simulator

    key = (hand_spec if isinstance(hand_spec, str) else _hand_digest(hand_spec),
           json.dumps(options, sort_keys=True))
    if key not in _SIMULATORS:
        opts = dict(options)
        if "material" in opts:
            opts["material"] = Material(**opts["material"])
        _SIMULATORS[key] = Simulator(_hand_from_spec(hand_spec), **opts)
    return _SIMULATORS[key]


def _chain_order(activations):
    """Greedy nearest-neighbour order through the samples, so that each solve can
    warm-start from a nearby equilibrium."""
    n = len(activations)
    order, left = [0], np.ones(n, bool)
    left[0] = False
    for _ in range(n - 1):
        d = np.linalg.norm(activations - activations[order[-1]], axis=1)
        d[~left] = np.inf
        nxt = int(np.argmin(d))
        order.append(nxt)
        left[nxt] = False
    return np.array(order)


def locality_chunks(activations, chunk_size):
    """Split sample indices into chunks of at most ``chunk_size`` nearby samples.

    Recursive median splits along the widest activation axis (a k-d tree), so each
    chunk covers one small cell of activation space and its poses can warm-start
    from each other: on 100,000 samples the typical step along a chunk's chain is
    0.19 instead of 0.30 for chunks of random samples (Euclidean, [0, 0.5]^10).
    The split depends only on the samples, so resuming a run finds the same chunks.

    Example
    -------
    >>> A = sample_activations(10, 2, seed=0)
    >>> sorted(np.concatenate(locality_chunks(A, 4)).tolist()) == list(range(10))
    True
    """
    activations = np.asarray(activations, float)
    chunks, stack = [], [np.arange(len(activations))]
    while stack:
        idx = stack.pop()
        if len(idx) <= chunk_size:
            chunks.append(np.sort(idx))
            continue
        cell = activations[idx]
        axis = int(np.argmax(cell.max(axis=0) - cell.min(axis=0)))
        idx = idx[np.argsort(cell[:, axis], kind="stable")]
        half = len(idx) // 2
        stack += [idx[half:], idx[:half]]
    return chunks


class _Reservoir:
    """Equilibria this worker has solved (at most ``size``, kept by random
    replacement): the warm start for a new pose is the nearest of them in activation
    space. The more a worker has solved, the closer that neighbour is."""

    def __init__(self, size, seed=0):
        self.size, self.rng = size, np.random.default_rng(seed)
        self.states, self.keys, self._tree = [], np.zeros((0, 0)), None

    def nearest(self, a):
        if not self.states:
            return None, np.inf
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.keys)
        d, k = self._tree.query(a)
        return self.states[k], d

    def add(self, res):
        if not res.converged or not self.size:
            return
        if len(self.states) < self.size:
            self.states.append(res)
            self.keys = np.vstack([self.keys.reshape(-1, res.activations.size), res.activations])
        else:
            k = int(self.rng.integers(self.size))
            self.states[k] = res
            self.keys[k] = res.activations
        self._tree = None


_RESERVOIRS: dict = {}


def solve_poses(hand_spec, options, activations, warm_radius=1.0, reservoir_size=2000):
    """Solve a batch of poses (in a worker). Returns a dict of arrays in input order.

    Poses are visited in nearest-neighbour order. Each starts from the nearest
    equilibrium this worker has already solved (the previous pose, or one from an
    earlier chunk, up to ``reservoir_size`` kept), with load continuation from that
    neighbour's activations if needed; from rest when none is within ``warm_radius``
    (Euclidean, in activation space). A failed warm start is retried from rest.
    """
    sim = _simulator(hand_spec, options)
    key = (hand_spec if isinstance(hand_spec, str) else _hand_digest(hand_spec),
           json.dumps(options, sort_keys=True))
    reservoir = _RESERVOIRS.setdefault(key, _Reservoir(reservoir_size))
    n = len(activations)
    tips = np.zeros((n, 3 * sim.hand.n_fingers))
    converged = np.zeros(n, bool)
    iterations = np.zeros(n, np.int32)
    residual = np.zeros(n)
    prev = None
    for i in _chain_order(activations):
        a = activations[i]
        start, dist = reservoir.nearest(a)
        if prev is not None and prev.converged and np.linalg.norm(a - prev.activations) <= dist:
            start, dist = prev, np.linalg.norm(a - prev.activations)
        warm = start is not None and dist <= warm_radius
        res = sim.solve(a, x0=start if warm else None)
        if not res.converged and warm:                 # a cold start may still work
            res = sim.solve(a)
        tips[i], converged[i] = res.fingertips.ravel(), res.converged
        iterations[i], residual[i] = res.iterations, res.residual
        reservoir.add(res)
        prev = res
    return {"fingertips": tips, "converged": converged, "iterations": iterations, "residual": residual}


# ----------------------------------------------------------------------- generation
def _manifest(hand_name, hand, n, seed, low, high, chunk_size, options):
    return {"format": FORMAT + "-parts", "version": FORMAT_VERSION, "hand": hand_name,
            "n_nodes": hand.n_nodes, "n_tets": hand.n_tets, "tendons": hand.tendon_names,
            "n": int(n), "seed": seed, "low": np.asarray(low, float).tolist(),
            "high": np.asarray(high, float).tolist(), "chunk_size": int(chunk_size),
            "chunking": "k-d cells", "simulator": options}


def generate(hand="four_finger", n=1000, *, seed=0, low=0.0, high=1.0, out=None,
             chunk_size=250, n_workers=1, scheduler=None, progress=True,
             simulator_options=None, warm_radius=1.0, on_chunk=None, overwrite=False) -> Dataset:
    """Simulate ``n`` random poses and return (and, with ``out``, save) a Dataset.

    Parameters
    ----------
    hand : a name from :mod:`foamlab.hands` (e.g. "four_finger") or a Hand.
    n, seed, low, high : sample size, seed and per-tendon activation range.
    out : NPZ path. Finished chunks go to ``out + ".parts/"`` as they complete; a
        rerun with the same settings resumes from them; they are removed once the
        final file is written.
    chunk_size : at most this many poses per task (and part file); each chunk is a
        cell of nearby samples (:func:`locality_chunks`), solved along a chain.
    n_workers : 1 runs in this process; more starts a local Dask cluster of that many
        single-threaded worker processes.
    scheduler : a Dask scheduler address ("tcp://host:8786") or a
        ``distributed.Client``; overrides ``n_workers``.
    progress : show a tqdm progress bar.
    simulator_options : keyword arguments for :class:`foamlab.Simulator` (JSON-able;
        ``material`` as a dict of Material fields).
    on_chunk : optional callback(chunk_index, n_done_chunks, n_chunks) after each chunk.
    overwrite : replace an existing ``out`` made with other settings (by default that
        is an error, so a finished dataset is never lost; the same settings just
        load the existing file).

    Example
    -------
    >>> ds = generate("four_finger", 4, seed=1, high=0.3, progress=False)
    >>> ds.activations.shape, ds.fingertips.shape, bool(ds.converged.all())
    ((4, 10), (4, 12), True)
    """
    hand_obj = _hand_from_spec(hand)
    hand_name = hand if isinstance(hand, str) else hand_obj.metadata.get("name", "custom")
    options = dict(simulator_options or {})
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if int(n_workers) < 1:
        raise ValueError(f"n_workers must be a positive integer, got {n_workers!r}")
    _simulator(hand, options)                       # fail fast on bad options, here
    A = sample_activations(n, hand_obj.n_tendons, low, high, seed)
    chunks = locality_chunks(A, int(chunk_size))
    manifest = _manifest(hand_name, hand_obj, n, seed, low, high, chunk_size, options)
    parts = None
    results = {}
    if out is not None:
        out = Path(out)
        if out.suffix != ".npz":
            raise ValueError(f"out must be an .npz path, got {out}")
        if out.exists() and not overwrite:
            existing = Dataset.load(out)
            same = all(existing.metadata.get(k) == manifest[k]
                       for k in ("hand", "n", "seed", "low", "high", "simulator"))
            if same and existing.metadata.get("n_nodes") == manifest["n_nodes"]:
                return existing
            raise ValueError(f"{out} already holds a dataset made with other settings; "
                             f"choose another out or pass overwrite=True (--overwrite)")
        parts = out.with_name(out.name + ".parts")
        results = _load_parts(parts, manifest, len(chunks))
    todo = [k for k in range(len(chunks)) if k not in results]
    t0 = time.perf_counter()
    bar = _progress_bar(len(chunks), len(results), progress)
    hand_spec = hand if isinstance(hand, str) else hand_obj
    try:
        for k, res in _run(todo, chunks, A, hand_spec, options, warm_radius, n_workers, scheduler):
            results[k] = res
            if parts is not None:
                tmp = parts / f"chunk_{k:06d}.tmp.npz"
                np.savez(tmp, **res)
                os.replace(tmp, parts / f"chunk_{k:06d}.npz")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(unconverged=sum(int((~r["converged"]).sum()) for r in results.values()))
            if on_chunk is not None:
                on_chunk(k, len(results), len(chunks))
    except KeyboardInterrupt:
        if parts is not None:
            print(f"\ninterrupted: {len(results)} of {len(chunks)} chunks are saved in {parts}; "
                  f"run the same command again to resume")
        raise
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    ds = _assemble(A, chunks, results, manifest, seconds, todo, n_workers, scheduler)
    if out is not None:
        ds.save(out)
        shutil.rmtree(parts, ignore_errors=True)
    return ds


def _run(todo, chunks, A, hand_spec, options, warm_radius, n_workers, scheduler):
    """Yield (chunk index, result) as chunks finish."""
    if not todo:
        return
    if scheduler is None and n_workers == 1:
        for k in todo:
            yield k, solve_poses(hand_spec, options, A[chunks[k]], warm_radius)
        return
    from distributed import Client, LocalCluster, as_completed

    own = []
    if scheduler is None:
        # one BLAS thread per worker process: the workers already use every core
        saved = {k: os.environ.get(k) for k in _BLAS_THREAD_VARS}
        os.environ.update({k: "1" for k in _BLAS_THREAD_VARS})
        try:
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        client = Client(cluster)
        own = [client, cluster]
    elif isinstance(scheduler, str):
        client = Client(scheduler)
        own = [client]
    else:
        client = scheduler
    try:
        futures = {client.submit(solve_poses, hand_spec, options, A[chunks[k]], warm_radius,
                                 key=f"foamlab-chunk-{k}-{id(A)}", pure=False): k for k in todo}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    finally:
        for obj in own:
            obj.close()


def _load_parts(parts: Path, manifest: dict, n_chunks: int) -> dict:
    parts.mkdir(parents=True, exist_ok=True)
    mpath = parts / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old != manifest:
            diff = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k))
            raise ValueError(f"{parts} holds the parts of a different run (differs in {diff}); "
                             f"delete it or choose another --out to start afresh")
    else:
        mpath.write_text(json.dumps(manifest, indent=1))
    results = {}
    for f in sorted(parts.glob("chunk_*.tmp.npz")):
        f.unlink()                      # cut off mid-write: that chunk is solved again
    for f in sorted(parts.glob("chunk_*.npz")):
        k = int(f.stem.split("_")[1])
        try:
            with np.load(f) as z:
                results[k] = {name: z[name] for name in ("fingertips", "converged", "iterations", "residual")}
        except Exception:
            f.unlink()                  # unreadable: solve that chunk again
    return {k: v for k, v in results.items() if k < n_chunks}


def _progress_bar(total, done, enabled):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, unit="chunk", desc="simulating poses")


def _assemble(A, chunks, results, manifest, seconds, solved, n_workers, scheduler):
    n = len(A)
    n_tips = results[0]["fingertips"].shape[1]
    arrays = {"fingertips": np.zeros((n, n_tips)), "converged": np.zeros(n, bool),
              "iterations": np.zeros(n, np.int32), "residual": np.zeros(n)}
    for k, idx in enumerate(chunks):
        for name in arrays:
            arrays[name][idx] = results[k][name]
    solved_poses = sum(len(chunks[k]) for k in solved)
    meta = {key: manifest[key] for key in ("hand", "n_nodes", "n_tets", "tendons", "n", "seed",
                                           "low", "high", "simulator")}
    meta.update({
        "format": FORMAT, "version": FORMAT_VERSION,
        "source": "simulation (foamlab.Simulator): no instrument measured these poses",
        "units": "activations: contraction levels in [0, 1]; fingertips: metres",
        "fingertip_layout": "row = flattened (n_fingers, 3) in the hand's fingertip order",
        "foamlab_version": __version__, "python": platform.python_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "n_unconverged": int((~arrays["converged"]).sum()),
        "workers": "scheduler" if scheduler is not None else int(n_workers),
        "seconds_this_run": round(seconds, 3),
        "poses_solved_this_run": int(solved_poses), "chunk_size": manifest["chunk_size"],
    })
    if solved_poses and seconds > 0:
        meta["poses_per_second"] = solved_poses / seconds
    return Dataset(A, arrays["fingertips"], arrays["converged"], arrays["iterations"],
                   arrays["residual"], meta)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m foamlab.datasets",
                                     description="Simulate random poses of a foam hand.")
    parser.add_argument("--hand", default="four_finger", help="a hand from foamlab.hands")
    parser.add_argument("--n", type=int, required=True, help="number of poses")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--low", type=float, default=0.0, help="smallest activation")
    parser.add_argument("--high", type=float, default=1.0, help="largest activation")
    parser.add_argument("--out", required=True, help="output .npz (parts go to OUT.parts/)")
    parser.add_argument("--chunk-size", type=int, default=250)
    parser.add_argument("--workers", type=int, default=1, help="local Dask worker processes")
    parser.add_argument("--scheduler", help="address of a running Dask scheduler")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing OUT made with other settings")
    args = parser.parse_args(argv)
    # run as `python -m`, this file is __main__; Dask must ship foamlab.datasets'
    # functions by reference, so call them through the imported module
    from foamlab import datasets

    try:
        ds = datasets.generate(args.hand, args.n, seed=args.seed, low=args.low, high=args.high,
                               out=args.out, chunk_size=args.chunk_size, n_workers=args.workers,
                               scheduler=args.scheduler, progress=not args.no_progress,
                               overwrite=args.overwrite)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))            # a clear message and exit status 2, no traceback
    print(ds.summary())
    print(f"wrote {args.out}")
    return ds


if __name__ == "__main__":
    main()
