"""Simulated datasets: sampling, storage, resuming, Dask, the command line."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

import foamlab
from foamlab.ik import datasets
from foamlab.ik.datasets import Dataset, generate, sample_activations


def test_sampling_is_seeded_and_in_range():
    a = sample_activations(500, 10, low=0.1, high=0.6, seed=3)
    assert a.shape == (500, 10) and a.min() >= 0.1 and a.max() <= 0.6
    np.testing.assert_array_equal(a, sample_activations(500, 10, low=0.1, high=0.6, seed=3))
    assert not np.array_equal(a, sample_activations(500, 10, low=0.1, high=0.6, seed=4))
    per_tendon = sample_activations(50, 3, low=[0, 0, 0.5], high=[0.2, 1, 0.5], seed=0)
    assert per_tendon[:, 0].max() <= 0.2 and np.all(per_tendon[:, 2] == 0.5)


def test_samples_of_one_seed_nest_so_a_big_dataset_holds_the_small_ones():
    # the learning curves score size N on the first N poses of one big dataset: that is
    # the N-pose dataset of the same seed only if the samples nest
    big = sample_activations(1000, 17, low=0.1, high=0.9, seed=0)
    for n in (1, 10, 100):
        np.testing.assert_array_equal(big[:n], sample_activations(n, 17, low=0.1, high=0.9, seed=0))


@pytest.mark.parametrize("kwargs, word", [
    (dict(n=0), "positive integer"), (dict(low=-0.1), "0 <= low"), (dict(high=1.5), "high <= 1"),
    (dict(low=0.6, high=0.5), "low <= high"), (dict(high=float("nan")), "finite"),
])
def test_bad_sampling_ranges(kwargs, word):
    args = dict(n=5, n_tendons=4, low=0.0, high=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=word):
        sample_activations(**args)


def test_generate_small_dataset_and_roundtrip(tmp_path, four_finger_sim):
    out = tmp_path / "ds.npz"
    ds = generate("four_finger", 6, seed=1, high=0.4, out=out, chunk_size=4, progress=False)
    assert len(ds) == 6 and ds.fingertips.shape == (6, 12) and ds.converged.all()
    assert not (tmp_path / "ds.npz.parts").exists()          # parts removed once merged
    back = Dataset.load(out)
    np.testing.assert_array_equal(back.fingertips, ds.fingertips)
    assert back.metadata["seed"] == 1 and "simulation" in back.metadata["source"]
    # each row is the simulator's fingertips for that row's activations
    res = four_finger_sim.solve(ds.activations[4])
    np.testing.assert_allclose(ds.fingertips[4], res.fingertips.ravel(), atol=1e-6)


def test_interrupted_run_resumes_without_losing_chunks(tmp_path):
    out = tmp_path / "ds.npz"
    done = []

    def stop_after_first(k, n_done, n_chunks):
        done.append(k)
        if n_done == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate("four_finger", 6, seed=2, high=0.3, out=out, chunk_size=3, progress=False,
                 on_chunk=stop_after_first)
    parts = sorted((tmp_path / "ds.npz.parts").glob("chunk_*.npz"))
    assert len(parts) == 1 and not out.exists()
    resumed = generate("four_finger", 6, seed=2, high=0.3, out=out, chunk_size=3, progress=False)
    assert resumed.metadata["poses_solved_this_run"] == 3     # only the missing chunk
    fresh = generate("four_finger", 6, seed=2, high=0.3, chunk_size=3, progress=False)
    np.testing.assert_allclose(resumed.fingertips, fresh.fingertips, atol=1e-7)  # solver tolerance


def test_parts_of_another_run_are_not_mixed_in(tmp_path):
    out = tmp_path / "ds.npz"
    parts = tmp_path / "ds.npz.parts"
    parts.mkdir()
    (parts / "manifest.json").write_text(json.dumps({"format": "foamlab-dataset-parts", "seed": 99}))
    with pytest.raises(ValueError, match="different run"):
        generate("four_finger", 4, seed=0, out=out, chunk_size=2, progress=False)


def test_unconverged_poses_are_kept_and_counted():
    ds = generate("four_finger", 3, seed=0, high=0.5, progress=False,
                  simulator_options={"max_iter": 1})
    assert len(ds) == 3 and ds.n_unconverged == 3 == ds.metadata["n_unconverged"]
    assert np.all(ds.residual > 1e-5)


def test_bad_generate_arguments():
    with pytest.raises(ValueError, match="unknown hand"):
        generate("five_finger", 2, progress=False)
    with pytest.raises(ValueError, match=".npz"):
        generate("four_finger", 2, out="x.csv", progress=False)
    with pytest.raises(ValueError, match="tendon_stiffness"):
        generate("four_finger", 2, progress=False, simulator_options={"tendon_stiffness": -1})


def test_dask_workers_give_the_same_poses(tmp_path, monkeypatch):
    monkeypatch.setattr(datasets, "SMALL_JOB", 0)          # a cluster even for 4 poses
    serial = generate("four_finger", 4, seed=5, high=0.3, chunk_size=2, progress=False)
    parallel = generate("four_finger", 4, seed=5, high=0.3, chunk_size=2, n_workers=2, progress=False)
    np.testing.assert_allclose(parallel.fingertips, serial.fingertips, atol=1e-7)  # solver tolerance
    assert parallel.metadata["workers"] == 2


def test_a_saved_chunk_is_forgotten_by_the_cluster(monkeypatch):
    """Held on the cluster, the results of chunks already saved were computed again
    when a worker was restarted (seen on the 100,000-pose run: 32 chunks redone)."""
    from distributed import Client, LocalCluster

    monkeypatch.setattr(datasets, "SMALL_JOB", 0)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        def chunk_tasks():
            return sorted(key for key in client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.tasks))
                          if str(key).startswith("foamlab-chunk-"))

        still_held = []

        def on_chunk(k, done, total):
            if done == total:
                deadline = time.monotonic() + 5
                while len(chunk_tasks()) > 1 and time.monotonic() < deadline:
                    time.sleep(0.05)
                still_held.extend(chunk_tasks())

        generate("four_finger", 6, seed=5, high=0.3, chunk_size=2, scheduler=client, progress=False,
                 on_chunk=on_chunk)
    assert len(still_held) <= 1, f"the cluster still holds saved chunks: {still_held}"


def test_command_line(tmp_path):
    out = tmp_path / "cli.npz"
    subprocess.run([sys.executable, "-m", "foamlab", "datasets", "--n", "3", "--seed", "0", "--high", "0.2",
                    "--out", str(out), "--no-progress"], check=True, capture_output=True, timeout=300)
    ds = Dataset.load(out)
    assert ds.activations.shape == (3, 10) and ds.converged.all()


def test_a_finished_dataset_is_never_overwritten_by_accident(tmp_path):
    out = tmp_path / "ds.npz"
    first = generate("four_finger", 2, seed=0, high=0.2, out=out, progress=False)
    again = generate("four_finger", 2, seed=0, high=0.2, out=out, progress=False)
    assert "poses_per_second" not in again.metadata or again.metadata == first.metadata
    with pytest.raises(ValueError, match="other settings"):
        generate("four_finger", 2, seed=1, high=0.2, out=out, progress=False)
    replaced = generate("four_finger", 2, seed=1, high=0.2, out=out, progress=False, overwrite=True)
    assert Dataset.load(out).metadata["seed"] == 1 == replaced.metadata["seed"]


def test_command_line_errors_are_short_and_clear(tmp_path):
    run = subprocess.run([sys.executable, "-m", "foamlab", "datasets", "--n", "3", "--out", str(tmp_path / "x.csv")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "must be an .npz path" in run.stderr and "Traceback" not in run.stderr


def test_locality_chunks_partition_the_samples_into_nearby_cells():
    from foamlab.ik.datasets import locality_chunks
    from foamlab.sim.warmstart import chain_order as _chain_order

    A = sample_activations(4000, 10, high=0.5, seed=3)
    chunks = locality_chunks(A, 250)
    assert all(len(c) <= 250 for c in chunks)
    assert np.array_equal(np.sort(np.concatenate(chunks)), np.arange(len(A)))

    def chain_step(idx):
        sub = A[idx][_chain_order(A[idx])]
        return np.median(np.linalg.norm(np.diff(sub, axis=0), axis=1))

    random_chunks = np.array_split(np.arange(len(A)), len(chunks))
    assert np.median([chain_step(c) for c in chunks[:4]]) < \
        0.9 * np.median([chain_step(c) for c in random_chunks[:4]])


def test_patchwork_warm_starts_reach_the_cold_start_equilibria(four_finger_sim):
    ds = generate("four_finger", 40, seed=9, high=0.5, chunk_size=40, progress=False)
    assert ds.converged.all()
    for i in (5, 17, 33):
        cold = four_finger_sim.solve(ds.activations[i])
        np.testing.assert_allclose(ds.fingertips[i], cold.fingertips.ravel(), atol=1e-6)


def test_each_dask_worker_gets_one_region_of_activation_space():
    class FakeClient:
        def scheduler_info(self):
            return {"workers": {"tcp://b": {"nthreads": 1}, "tcp://a": {"nthreads": 2}}}

    order = datasets._assign_blocks(list(range(9)), FakeClient())
    assert sorted(k for k, _ in order) == list(range(9))
    assert [w for _, w in order[:3]] == ["tcp://a", "tcp://a", "tcp://b"]     # heads first
    by_slot = {}
    for k, w in order:
        by_slot.setdefault(w, []).append(k)
    assert by_slot["tcp://b"] == [6, 7, 8]           # a contiguous block of the chunk order
    assert sorted(by_slot["tcp://a"]) == list(range(6))


def test_benchmark_times_dataset_generation():
    from foamlab import bench

    r = bench._dataset_rate(6, seed=0, linear_solver="cholmod")
    assert r["dataset_poses"] == 6 and r["dataset_poses_per_second"] > 0
    assert r["dataset_unconverged"] == 0 and r["dataset_iterations_per_pose"] > 0


def test_a_dataset_knows_what_its_activations_meant(tmp_path, finger):
    ds = generate(finger, 3, seed=0, high=0.3, progress=False)
    assert ds.metadata["max_contraction"] == finger.max_contraction.tolist()
    ds.check_hand(finger)
    with pytest.raises(ValueError, match="max_contraction"):
        ds.check_hand(finger.with_max_contraction(0.8))
    # version 1 files stored contraction levels: they read as max_contraction 1
    old = Dataset(ds.activations, ds.fingertips, ds.converged, ds.iterations, ds.residual,
                  {k: v for k, v in ds.metadata.items() if k not in ("max_contraction", "version", "hand_digest")})
    back = Dataset.load(old.save(tmp_path / "v1.npz"))
    assert back.metadata["max_contraction"] == [1.0, 1.0]
    back.check_hand(finger.with_max_contraction(1.0))


def test_a_force_limit_is_stored_with_the_datasets_hand(tmp_path):
    ds = generate("four_finger", 6, seed=2, progress=False, out=tmp_path / "limited.npz",
                  simulator_options={"max_tension": 12.0})
    assert ds.converged.all()
    np.testing.assert_array_equal(ds.hand.max_tension, np.full(10, 12.0))
    again = Dataset.load(tmp_path / "limited.npz")
    assert again.metadata["hand_digest"] == ds.hand.digest() != foamlab.hands.four_finger().digest()
    sim = foamlab.Simulator(again.hand)
    res = sim.solve(again.activations[0])
    np.testing.assert_allclose(res.fingertips.ravel(), again.fingertips[0], atol=1e-6)
    assert res.tendon_tensions.max() <= 12.0 + 1e-9


@pytest.mark.parametrize("args, says", [(["--steps", "0"], "--steps must be a whole number >= 1, got 0"),
                                        (["--dataset", "-1"], "--dataset must be a whole number >= 0, got -1")])
def test_benchmark_refuses_counts_it_cannot_time(args, says, capsys):
    from foamlab import bench

    with pytest.raises(SystemExit):
        bench.main(args)
    assert says in capsys.readouterr().err
