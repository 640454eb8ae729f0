"""Sharing independent pieces of work out to local processes.

The simulator's solves are single-threaded (CHOLMOD on a serial BLAS, serial numba
kernels), so the way to use several cores for many independent solves (refining a
batch of IK queries, re-simulating a batch of predictions) is several processes, each
with its own copy of the simulator. Datasets scale out with dask.distributed instead
(:mod:`foamlab.ik.datasets`): a long job on a cluster, resumable chunk by chunk. This is
for the short batches inside one call, where starting a cluster would cost more than
it saves.
"""
from __future__ import annotations

import os
import pickle
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

__all__ = ["worker_count", "spawned_map"]


def worker_count(n_jobs, n_tasks) -> int:
    """The processes to use for ``n_tasks`` tasks under scikit-learn's ``n_jobs``
    convention: None or 1 this process only, -1 one per CPU this process may use,
    k >= 1 at most k; never more than there are tasks.

    >>> worker_count(None, 10), worker_count(4, 3), worker_count(2, 10)
    (1, 3, 2)
    """
    if n_jobs is None:
        return 1
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or n_jobs == 0 or n_jobs < -1:
        raise ValueError(f"n_jobs must be None, -1 (one process per CPU) or a whole number >= 1, "
                         f"got {n_jobs!r}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(int(n_jobs) if n_jobs > 0 else cpus, n_tasks))


_NOTHING = object()
_shared = _NOTHING            # in a worker: the unpickled ``shared`` object of spawned_map


def _start_worker(initializer, initargs, shared_bytes):
    from threadpoolctl import threadpool_limits

    global _shared
    threadpool_limits(1)          # one core per process: the processes are the parallelism
    if shared_bytes is not None:
        _shared = pickle.loads(shared_bytes)
    if initializer is not None:
        initializer(*initargs)


def _call_with_shared(function_and_task):
    function, task = function_and_task
    return function(_shared, task)


def spawned_map(function, tasks, jobs, initializer=None, initargs=(), shared=_NOTHING):
    """Yield ``function(task)`` for each task, computed in ``jobs`` spawned processes
    (each limited to one BLAS thread, ``initializer(*initargs)`` run once in each),
    in the tasks' order. With ``shared`` (a picklable object, e.g. a simulator), each
    process unpickles it once and every call is ``function(shared, task)``: a large
    object travels once per process, not once per task. An exception (a failed task,
    or an interrupt of the caller) cancels the queued tasks and is raised at once.
    ``function`` and ``initializer`` must be importable module-level functions (they
    travel by name).

    >>> list(spawned_map(abs, [-1, 2, -3], jobs=2))
    [1, 2, 3]
    >>> list(spawned_map(pow, [1, 2, 3], jobs=2, shared=10))
    [10, 100, 1000]
    """

    shared_bytes = None if shared is _NOTHING else pickle.dumps(shared)
    # spawned, not forked: a fork of a kernel that has run torch can hang
    pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(initializer, initargs, shared_bytes))
    calls = tasks if shared_bytes is None else ((function, task) for task in tasks)
    try:
        yield from pool.map(function if shared_bytes is None else _call_with_shared, calls)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
