"""Independent work shared out to spawned processes (foamlab.sim.processes)."""
import math
import time

import pytest

from foamlab.sim.processes import spawned_map, worker_count


def test_results_come_in_the_tasks_order():
    assert list(spawned_map(math.sqrt, [16.0, 1.0, 9.0, 4.0], jobs=2)) == [4.0, 1.0, 3.0, 2.0]


def test_a_failed_task_raises_its_error_at_once():
    # time.sleep(-1) fails at once, before the 10 s sleeps queued behind it
    tasks = [0.0, -1.0] + [10.0] * 6
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="non-negative"):
        list(spawned_map(time.sleep, tasks, jobs=2))
    assert time.perf_counter() - t0 < 25.0             # not the 60 s of the queued tasks


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_a_bad_n_jobs_is_refused(bad):
    with pytest.raises(ValueError, match="n_jobs must be"):
        worker_count(bad, 10)


def test_never_more_processes_than_tasks():
    assert worker_count(-1, 1) == 1 and worker_count(8, 3) == 3 and worker_count(None, 100) == 1


class CountsPickling:
    pickled = 0

    def __reduce__(self):
        CountsPickling.pickled += 1
        return (CountsPickling, ())


def test_a_shared_object_goes_to_every_call_and_is_pickled_once():
    CountsPickling.pickled = 0
    kinds = [CountsPickling, int] * 3
    assert list(spawned_map(isinstance, kinds, jobs=2, shared=CountsPickling())) == [True, False] * 3
    assert CountsPickling.pickled == 1
    assert list(spawned_map(pow, [1, 2], jobs=2, shared=3)) == [3, 9]
