"""Simulated datasets: random tendon activations and the fingertip positions they give.

Learning inverse kinematics (paper Sec. V-C) needs many (activations, fingertips)
pairs. :func:`generate` samples activations uniformly at random (seeded), solves each
pose with :class:`foamlab.Simulator`, and stores activations, fingertips, the
converged flag, iterations and residual of every pose, with metadata. It

- runs in-process, on a local Dask cluster (``n_workers`` > 1), or on any Dask
  scheduler address: the samples depend only on the seed, and the solved fingertips
  agree to the solver's tolerance (~0.1 um) however the work is split, wherever a
  pose has one equilibrium (checked on 100,000 poses of the four-finger hand over
  [0, 1], contractions up to 50 %; with larger maximum contractions some poses have
  several, and which one is reached depends on the start);
- warm-starts every pose from a patchwork guess: each finger (each group of tendons
  that moves one part of the hand, :func:`foamlab.sim.warmstart.tendon_groups`) from a local linear fit
  through the solved poses nearest in that finger's own activations; Newton then
  solves the pose to the full tolerance, so the guess changes the time, not the
  answer;
- writes finished chunks to ``OUT.parts/`` as it goes, so an interrupted run resumes
  where it stopped and loses nothing;
- never skips a pose silently: unconverged poses are kept, flagged and counted.

Command line::

    foamlab datasets --hand four_finger --n 100000 --seed 0 --out data/ff.npz

Every pose in such a file is simulated, not measured: ``metadata["source"]`` says so.
"""
from __future__ import annotations

import importlib
import json
import logging
import os
import platform
import shutil
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab import __version__
from foamlab._util import CommandParser
from foamlab.hands import catalogue as hands
from foamlab.hands.catalogue import BUILT_IN
from foamlab.model.hand import Hand
from foamlab.model.material import Material
from foamlab.sim.simulator import Simulator
from foamlab.sim.warmstart import Reservoir, solve_chain, tendon_groups

logger = logging.getLogger(__name__)

__all__ = ["Dataset", "sample_activations", "locality_chunks", "tendon_groups", "generate", "solve_poses",
           "main"]

FORMAT = "foamlab-dataset"
#: 2: activations are normalised (contraction level = activation x max_contraction,
#: recorded in the metadata); version 1 stored contraction levels themselves
FORMAT_VERSION = 2
ARRAYS = ("activations", "fingertips", "converged", "iterations", "residual")
_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
#: recorded in every dataset: where a pose can have more than one equilibrium (large
#: contractions), which one a solve reaches depends on where it starts
WARM_STARTS = ("patchwork of per-finger local linear fits over the worker's latest equilibria, "
               "then the previous pose, then rest (foamlab.sim.warmstart.solve_warm)")


def sample_activations(n: int, n_tendons: int, low=0.0, high=1.0, seed=0) -> np.ndarray:
    """Activations drawn uniformly from [low, high] per tendon: (n, n_tendons).

    ``low`` and ``high`` are scalars or one value per tendon, within [0, 1]. The
    samples of one seed nest: the first ``m`` of ``n`` are the ``m`` drawn alone, so
    a 100,000-pose dataset holds the 1,000- and 10,000-pose ones of its seed (solved
    from other warm starts, the fingertips agree within about 10 nm: 12 anthropomorphic
    poses solved from rest against the 100,000-pose run's).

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


@dataclass(repr=False)
class Dataset:
    """Simulated poses. ``fingertips`` is (n, 3 n_fingers) in metres, each row the
    flattened (n_fingers, 3) positions; unconverged rows are kept and flagged.
    ``hand`` is the hand the poses were solved on (saved inside the file, so a
    dataset of your own hand needs nothing else to be used later);
    ``metadata["hand_digest"]`` is its content digest (:meth:`Hand.digest`)."""

    activations: np.ndarray
    fingertips: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    residual: np.ndarray
    metadata: dict = field(default_factory=dict)
    hand: Hand | None = None
    #: True when :func:`generate` found this dataset already at ``out`` (same hand,
    #: settings and seed) and solved nothing
    reused: bool = field(default=False, compare=False)

    def __len__(self):
        return int(self.activations.shape[0])

    def __repr__(self):
        return f"<Dataset: {self.summary()}>"

    @property
    def n_unconverged(self) -> int:
        return int((~self.converged).sum())

    def head(self, n: int) -> "Dataset":
        """The first ``n`` poses, as a Dataset of the same hand and settings (the
        paper's smaller training sets are "extracted in sequence" so).

        Example
        -------
        >>> ds = Dataset(np.zeros((5, 2)), np.zeros((5, 3)), np.ones(5, bool), np.zeros(5), np.zeros(5))
        >>> len(ds.head(3)), len(ds.head(9))
        (3, 5)
        """
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive number of poses, got {n!r}")
        n = int(n)
        return Dataset(self.activations[:n], self.fingertips[:n], self.converged[:n], self.iterations[:n],
                       self.residual[:n], dict(self.metadata, n=min(n, len(self))), self.hand)

    def save(self, path) -> Path:
        """Write an NPZ with the arrays and the metadata (as JSON in ``metadata``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        hand = {}
        if self.hand is not None:
            hand = {"hand_header": np.array(json.dumps(self.hand.header())), "hand_nodes": self.hand.nodes,
                    "hand_tets": self.hand.tets.astype(np.int32), "hand_faces": self.hand.faces.astype(np.int32)}
        np.savez_compressed(tmp, **{k: getattr(self, k) for k in ARRAYS},
                            metadata=np.array(json.dumps(self.metadata)), **hand)
        os.replace(tmp, path)          # never leave a half-written file behind
        return path

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read a dataset written by :meth:`save`. A missing, truncated or damaged
        file raises an error that names it and says what to do.

        Example
        -------
        >>> from foamlab.hands import DATA_DIR
        >>> Dataset.load(DATA_DIR / "four_finger_test_1k.npz").hand.n_tendons
        10
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no dataset file {path}: check the path, or make it with "
                                    f"`foamlab datasets --out {path} ...`")
        try:
            with np.load(path, allow_pickle=False) as z:
                stored = {k: z[k] for k in z.files}
            meta = json.loads(str(stored["metadata"])) if "metadata" in stored else {}
        except (ValueError, zipfile.BadZipFile, EOFError, OSError) as err:
            # ValueError: not a zip archive at all (NumPy then took it for a pickle)
            raise ValueError(f"{path} is truncated or damaged ({type(err).__name__}: {err}); it is not a "
                             f"readable dataset: restore it, or delete it and generate it again "
                             f"(an interrupted run resumes from OUT.parts/)") from None
        missing = [k for k in ARRAYS if k not in stored]
        if missing:
            raise ValueError(f"{path} is not a foamlab dataset: it lacks {missing}")
        arrays = [stored[k] for k in ARRAYS]
        hand = None
        if "hand_header" in stored:
            hand = Hand.from_header(json.loads(str(stored["hand_header"])), stored["hand_nodes"],
                                    stored["hand_tets"], stored["hand_faces"], source=f"the hand stored in {path}")
        if meta.get("version", 1) < 2 and "max_contraction" not in meta:
            # version 1 stored contraction levels: activation 1 meant contraction 1
            meta["max_contraction"] = [1.0] * arrays[0].shape[1]
        return cls(*arrays, metadata=meta, hand=hand)

    def check_hand(self, hand) -> None:
        """Raise ValueError unless ``hand`` is the hand this dataset was made with (its
        content digest, where the dataset records one) and its activations mean the
        same contraction levels on it (same tendon count and max_contraction)."""
        n_t = self.activations.shape[1]
        if hand.n_tendons != n_t or 3 * hand.n_fingers != self.fingertips.shape[1]:
            raise ValueError(f"this dataset was made with another hand than {hand!r}: it has {n_t} "
                             f"tendons and {self.fingertips.shape[1] // 3} fingertips "
                             f"({self.metadata.get('hand', 'unnamed')})")
        made = self.metadata.get("max_contraction")
        if made is not None and not np.allclose(made, hand.max_contraction):
            raise ValueError(f"the dataset's activations were made with max_contraction {made}, "
                             f"the hand has {hand.max_contraction.tolist()}: the same activation "
                             f"would mean another contraction (use hand.with_max_contraction(...))")
        made_with = self.metadata.get("hand_digest")
        if made_with is not None and hand.digest() != made_with:
            parts = hand.differences(self.hand) if self.hand is not None else ["content"]
            raise ValueError(f"this dataset was made with another hand than {hand!r}: its "
                             f"{', '.join(parts)} differ (content digest {hand.digest()[:12]} vs "
                             f"{made_with[:12]}); use the dataset's own hand (dataset.hand) or "
                             f"generate a dataset for this one")

    def summary(self) -> str:
        m = self.metadata
        rate = m.get("poses_per_second")
        return (f"{len(self)} poses of {m.get('hand', '?')} ({self.n_unconverged} unconverged), "
                f"activations in [{m.get('low')}, {m.get('high')}], seed {m.get('seed')}"
                + (f", made at {rate:.1f} poses/s" if rate else ""))


# ---------------------------------------------------------------------------- solving
_SIMULATORS: dict = {}


def _hand_from_spec(spec) -> Hand:
    return hands.get(spec)


def _cache_key(hand: Hand, options):
    """By the hand's content, never its name; per thread, since a Simulator and its
    kept equilibria hold solver state."""
    return (hand.digest(), json.dumps(options, sort_keys=True), threading.get_ident())


def _simulator(hand_spec, options):
    """One Simulator per worker thread and configuration (set-up is not free; a
    Simulator holds solver state, so threads must not share one)."""
    hand = _hand_from_spec(hand_spec)
    key = _cache_key(hand, options)
    if key not in _SIMULATORS:
        opts = dict(options)
        if "material" in opts:
            opts["material"] = Material(**opts["material"])
        _SIMULATORS[key] = Simulator(hand, **opts)
    return _SIMULATORS[key]


def locality_chunks(activations, chunk_size):
    """Split sample indices into chunks of at most ``chunk_size`` nearby samples.

    Recursive median splits along the widest activation axis (a k-d tree), so each
    chunk covers one small cell of activation space and its poses can warm-start
    from each other: on 100,000 samples the typical step along a chunk's chain is
    0.38 instead of 0.60 for chunks of random samples (Euclidean, [0, 1]^10).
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


_RESERVOIRS: dict = {}


def solve_poses(hand_spec, options, activations, warm_radius=1.0, reservoir_size=20000):
    """Solve a batch of poses (in a worker). Returns a dict of arrays in input order.

    Poses are visited in nearest-neighbour order. Each starts from the first valid
    guess of :class:`foamlab.sim.warmstart.Reservoir` (every part of the hand from the equilibria
    nearest in its own tendons' activations, among the last ``reservoir_size`` this
    worker solved) when no part's neighbour is farther than ``warm_radius``
    (Euclidean, in activation space); if that fails, from the previous pose's
    equilibrium, with load continuation from its activations if needed; and if that
    fails too, from rest.
    """
    sim = _simulator(hand_spec, options)
    key = _cache_key(sim.hand, options)
    if key not in _RESERVOIRS:
        _RESERVOIRS[key] = Reservoir(reservoir_size, *tendon_groups(sim))
    reservoir = _RESERVOIRS[key]
    n = len(activations)
    tips = np.zeros((n, 3 * sim.hand.n_fingers))
    converged = np.zeros(n, bool)
    iterations = np.zeros(n, np.int32)
    residual = np.zeros(n)
    for i, res, spent in solve_chain(sim, activations, reservoir, warm_radius):
        tips[i], converged[i] = res.fingertips.ravel(), res.converged
        iterations[i], residual[i] = spent + res.iterations, res.residual
    return {"fingertips": tips, "converged": converged, "iterations": iterations, "residual": residual}


# ----------------------------------------------------------------------- generation
def _manifest(hand_name, hand, n, seed, low, high, chunk_size, options):
    return {"format": FORMAT + "-parts", "version": FORMAT_VERSION, "hand": hand_name,
            "hand_digest": hand.digest(),
            "n_nodes": hand.n_nodes, "n_tets": hand.n_tets, "tendons": hand.tendon_names,
            "max_contraction": hand.max_contraction.tolist(), "n": int(n), "seed": seed,
            "low": np.asarray(low, float).tolist(), "high": np.asarray(high, float).tolist(),
            "chunk_size": int(chunk_size), "chunking": "k-d cells", "simulator": options}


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
        ``material`` as a dict of Material fields). A ``max_tension`` is stored with
        the dataset's hand (``hand.with_max_tension``).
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
    hand_name = _hand_name(hand, hand_obj)
    options = dict(simulator_options or {})
    if options.get("max_tension") is not None:
        # the limit becomes part of the stored hand (and its digest), so whoever learns
        # from the dataset re-simulates with the same limit
        hand_obj = hand_obj.with_max_tension(options.pop("max_tension"))
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if int(n_workers) < 1:
        raise ValueError(f"n_workers must be a positive integer, got {n_workers!r}")
    _simulator(hand_obj, options)                   # fail fast on bad options, here
    A = sample_activations(n, hand_obj.n_tendons, low, high, seed)
    workers_asked = int(n_workers)
    n_workers, chunk_size = _plan_workers(len(A), workers_asked, int(chunk_size), scheduler)
    manifest = _manifest(hand_name, hand_obj, n, seed, low, high, chunk_size, options)
    parts = None
    results = {}
    if out is not None:
        out = Path(out)
        if out.suffix != ".npz":
            raise ValueError(f"out must be an .npz path, got {out}")
        parts = out.with_name(out.name + ".parts")
        manifest["chunk_size"] = chunk_size = _resumed_chunk_size(parts, manifest, chunk_size)
    chunks = locality_chunks(A, chunk_size)
    if out is not None:
        if out.exists() and not overwrite:
            return _existing(out, manifest)
        results = _load_parts(parts, manifest, len(chunks))
    todo = [k for k in range(len(chunks)) if k not in results]
    t0 = time.perf_counter()
    bar = _progress_bar(len(chunks), len(results), progress)
    try:
        for k, res in _run(todo, chunks, A, hand_obj, options, warm_radius, n_workers, scheduler):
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
            logger.warning("interrupted: %d of %d chunks are saved in %s; run the same command again "
                           "to resume", len(results), len(chunks), parts)
        raise
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    ds = _assemble(A, chunks, results, manifest, seconds, todo, n_workers, scheduler)
    ds.hand = hand_obj
    if n_workers != workers_asked:
        ds.metadata["workers_asked"] = workers_asked       # a small job, run in-process
    if isinstance(hand, (str, Path)) and str(hand) != hand_name:
        ds.metadata["hand_file"] = str(hand)
    if out is not None:
        ds.save(out)
        shutil.rmtree(parts, ignore_errors=True)
    return ds


#: below this many poses a local cluster costs more than it saves: starting it and
#: compiling the kernels in each worker costs about as much as a few hundred poses of
#: one in-process worker (foamlab/ik/README.md, Measurements)
SMALL_JOB = 500


def _plan_workers(n, n_workers, chunk_size, scheduler):
    """(workers, chunk size) for a job: small jobs run in-process, and a job on
    several local workers is cut so that each gets at least two chunks."""
    if scheduler is not None or n_workers == 1:
        return n_workers, chunk_size
    if n < SMALL_JOB:
        return 1, chunk_size
    return n_workers, min(chunk_size, -(-n // (2 * n_workers)))


def _resumed_chunk_size(parts: Path, manifest: dict, chunk_size: int) -> int:
    """The chunk size of the parts already on disk for the same run, so that a run
    resumed with another number of workers continues rather than starting afresh."""
    mpath = parts / "manifest.json"
    if not mpath.exists():
        return chunk_size
    try:
        old = json.loads(mpath.read_text())
    except (OSError, json.JSONDecodeError):
        return chunk_size
    same = all(old.get(k) == v for k, v in manifest.items() if k != "chunk_size")
    return int(old.get("chunk_size", chunk_size)) if same else chunk_size


def _hand_name(spec, hand: Hand) -> str:
    if isinstance(spec, str) and spec in BUILT_IN:
        return spec
    return str(hand.metadata.get("name", "custom"))


def _existing(out: Path, manifest: dict) -> Dataset:
    """The dataset already at ``out`` if it was made with these settings (by content:
    the hand's digest, not its name), else an error; never stale data."""
    existing = Dataset.load(out)
    if "hand_digest" not in existing.metadata:
        raise ValueError(f"{out} was made before datasets recorded their hand's content, so it "
                         f"cannot be told apart from a dataset of another hand; choose another out "
                         f"or pass overwrite=True (--overwrite) to make it again")
    keys = ("hand_digest", "max_contraction", "n", "seed", "low", "high", "simulator")
    diff = [k for k in keys if existing.metadata.get(k) != manifest[k]]
    if diff:
        what = ", ".join("the hand's content (mesh, routing, pins or fingertips)" if k == "hand_digest"
                         else k for k in diff)
        raise ValueError(f"{out} already holds a dataset made with other settings ({what}); "
                         f"choose another out or pass overwrite=True (--overwrite) to replace it")
    existing.reused = True
    return existing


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
        # Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536, which makes glibc return
        # every freed buffer over 64 KiB to the OS: the solver's per-step arrays then
        # cost page faults, ~10 % of the run (measured). Leave glibc's default.
        import dask

        spawn_env = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
                     if k != "MALLOC_TRIM_THRESHOLD_"}
        try:
            with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env}):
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
        futures = {}
        for k, worker in _assign_blocks(todo, client):
            futures[client.submit(solve_poses, hand_spec, options, A[chunks[k]], warm_radius,
                                  key=f"foamlab-chunk-{k}-{id(A)}", pure=False,
                                  workers=worker, allow_other_workers=worker is not None)] = k
        for fut in as_completed(futures):
            k, result = futures.pop(fut), fut.result()
            # forget it on the cluster: held there, a worker lost later (killed, or
            # stalled past its heartbeat) would make the scheduler compute it again
            fut.release()
            yield k, result
    finally:
        for obj in own:
            obj.close()


def _assign_blocks(todo, client):
    """(chunk, preferred worker) pairs: each worker thread gets one contiguous block
    of the depth-first chunk order, i.e. one region of activation space, so its
    kept equilibria are as dense there as one worker's would be everywhere
    (round-robin would halve that density with two workers). The preference is
    loose: Dask still moves tasks to a worker that runs dry."""
    slots = [addr for addr, info in sorted(client.scheduler_info()["workers"].items())
             for _ in range(max(1, int(info.get("nthreads", 1))))]
    if not slots:
        return [(k, None) for k in todo]
    blocks = np.array_split(np.asarray(todo), len(slots))
    order = []        # interleaved, so every worker starts at the head of its own block
    for i in range(max(len(block) for block in blocks)):
        for block, slot in zip(blocks, slots):
            if i < len(block):
                order.append((int(block[i]), slot))
    return order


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
    meta = {key: manifest[key] for key in ("hand", "hand_digest", "n_nodes", "n_tets", "tendons",
                                           "max_contraction", "n", "seed", "low", "high", "simulator")}
    meta.update({
        "format": FORMAT, "version": FORMAT_VERSION,
        "source": "simulation (foamlab.Simulator): no instrument measured these poses",
        "units": ("activations: normalised, in [0, 1] (contraction level = activation x "
                  "max_contraction); fingertips: metres"),
        "fingertip_layout": "row = flattened (n_fingers, 3) in the hand's fingertip order",
        "foamlab_version": __version__, "python": platform.python_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "n_unconverged": int((~arrays["converged"]).sum()),
        "workers": "scheduler" if scheduler is not None else int(n_workers),
        "seconds_this_run": round(seconds, 3),
        "poses_solved_this_run": int(solved_poses), "chunk_size": manifest["chunk_size"],
        "warm_starts": WARM_STARTS,
    })
    if solved_poses and seconds > 0:
        meta["poses_per_second"] = solved_poses / seconds
    return Dataset(A, arrays["fingertips"], arrays["converged"], arrays["iterations"],
                   arrays["residual"], meta)


def main(argv=None):
    # by module, not __main__ (as under `python -m`), so the workers' names pickle and print right
    datasets = importlib.import_module("foamlab.ik.datasets")
    parser = CommandParser(prog="foamlab datasets",
                           description="Simulate random poses of a foam hand.")
    parser.add_argument("--hand", default="four_finger",
                        help="a built-in hand (foamlab.hands.available()) or a hand file (.json)")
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
    # run as `python -m`, this file is __main__; Dask must ship foamlab.ik.datasets'
    # functions by reference, so call them through the imported module

    try:
        ds = datasets.generate(args.hand, args.n, seed=args.seed, low=args.low, high=args.high,
                               out=args.out, chunk_size=args.chunk_size, n_workers=args.workers,
                               scheduler=args.scheduler, progress=not args.no_progress,
                               overwrite=args.overwrite)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))            # a clear message and exit status 2, no traceback
    if ds.reused:
        print(f"{args.out} already holds these poses (same hand, settings and seed): nothing to solve")
        print(ds.summary())
    else:
        print(ds.summary())
        print(f"wrote {args.out}")
    return ds


if __name__ == "__main__":
    main()
