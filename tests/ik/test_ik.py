"""Evaluation by re-simulation, smoothness, learning curves and the compare command."""
import json
import subprocess
import sys

import numpy as np
import pytest

import foamlab
from foamlab.ik import evaluation as ik
from foamlab.ik import learners
from foamlab.ik.datasets import generate


@pytest.fixture(scope="module")
def sets(finger):
    return finger, generate(finger, 200, seed=0, high=0.5, progress=False), \
        generate(finger, 15, seed=1, high=0.5, progress=False)


def test_resimulated_error_is_zero_for_the_true_activations(sets):
    hand, _, test = sets
    e = ik.resimulated_errors(foamlab.Simulator(hand), test.activations, test.fingertips)
    assert e.max() < 1e-6


def test_evaluate_reports_the_figures(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    row = ik.evaluate(learners.NearestNeighbor().fit(train.fingertips, train.activations), sim,
                      test.fingertips, "nn")
    assert row["method"] == "nn" and row["n_targets"] == 15 and row["unconverged"] == 0
    assert 0 < row["median_mm"] <= row["p95_mm"] and row["mean_cm"] == pytest.approx(row["mean_mm"] / 10)


def test_nearest_neighbour_is_less_smooth_than_ridge(sets):
    _, train, test = sets
    nn = learners.NearestNeighbor().fit(train.fingertips, train.activations)
    ridge = learners.Ridge().fit(train.fingertips, train.activations)
    assert ik.smoothness(nn, test.fingertips) > ik.smoothness(ridge, test.fingertips)


def test_learning_curve_rows_and_bad_sizes(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    rows = ik.learning_curve(train, test.fingertips, sim, ["nn", "mlp"], sizes=(50, 100),
                             seeds=(0, 1), progress=None)
    assert len(rows) == 2 * 1 + 2 * 2                  # nn: one seed; mlp: two
    with pytest.raises(ValueError, match="exceeds"):
        ik.learning_curve(train, test.fingertips, sim, ["nn"], sizes=(10_000,), progress=None)
    for bad in (0, -5):          # before: latency's 0 meant every pose, -5 all but the last five
        with pytest.raises(ValueError, match="a training size must be a whole number >= 1"):
            ik.learning_curve(train, test.fingertips, sim, ["nn"], sizes=(bad,), progress=None)
        with pytest.raises(ValueError, match="a training size must be a whole number >= 1"):
            ik.query_latency(train, test.fingertips[:1], sim, size=bad)
    with pytest.raises(ValueError, match="unknown method"):
        ik.learning_curve(train, test.fingertips, sim, ["magic"], progress=None)


def test_seeded_refinement_is_a_method_of_its_own(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    rows = ik.learning_curve(train, test.fingertips[:3], sim, ["refined_seeded"], sizes=(40,),
                             seeds=(0,), progress=None)
    assert [r["method"] for r in rows] == ["refined_seeded"] and rows[0]["mean_mm"] < 0.1
    model, _ = ik._fit("refined_seeded", 40, 0, train, sim)
    assert model.n_seeded_ == 40                   # all 40 training poses: fewer than it asks for


def test_jobs_reach_the_refinement_and_its_row_says_how_many(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    kw = dict(sizes=(40,), seeds=(0,), progress=None)
    alone = ik.learning_curve(train, test.fingertips[:3], sim, ["refined", "nn"], **kw)
    shared = ik.learning_curve(train, test.fingertips[:3], sim, ["refined", "nn"], jobs=2, **kw)
    assert [r.get("jobs") for r in alone] == [1, None] and [r.get("jobs") for r in shared] == [2, None]
    # the same refined answers, re-simulated along other chains: equal to the solver's tolerance
    assert shared[0]["mean_mm"] == pytest.approx(alone[0]["mean_mm"], rel=1e-6, abs=1e-6)


def test_resimulation_in_processes_agrees_with_one_process(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    guesses = learners.NearestNeighbor().fit(train.fingertips, train.activations).predict(test.fingertips)
    alone = ik.resimulated_errors(sim, guesses, test.fingertips)
    shared = ik.resimulated_errors(sim, guesses, test.fingertips, n_jobs=2)
    assert alone.min() > 1e-4                      # real errors (> 0.1 mm) to agree on
    np.testing.assert_allclose(shared, alone, rtol=0, atol=1e-8)
    with pytest.raises(ValueError, match="n_jobs"):
        ik.resimulated_errors(sim, guesses, test.fingertips, n_jobs=0)


def test_ddpg_curve_is_one_run_per_seed(sets, monkeypatch):
    """DDPG + HER's budgets are checkpoints of one run per seed, scored as they come;
    a rerun keeps the rows it has and trains only for the missing ones."""
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    fits = []
    real_fit = learners.DDPGHER.fit
    monkeypatch.setattr(learners.DDPGHER, "fit",
                        lambda self, *a, **k: fits.append(self.total_timesteps) or real_fit(self, *a, **k))
    rows = ik.learning_curve(train, test.fingertips[:2], sim, ["ddpg_her"], sizes=(),
                             seeds=(0, 1), progress=None, sizes_for={"ddpg_her": [12, 24]})
    assert fits == [24, 24]
    assert [(r["size"], r["seed"]) for r in rows] == [(12, 0), (24, 0), (12, 1), (24, 1)]
    assert rows[0]["samples"] < rows[1]["samples"] and rows[1]["fit_s"] > rows[0]["fit_s"] > 0
    again = ik.learning_curve(train, test.fingertips[:2], sim, ["ddpg_her"], sizes=(), seeds=(0, 1),
                              progress=None, done=rows[:3], sizes_for={"ddpg_her": [12, 24]})
    assert fits == [24, 24, 24] and again[:3] == rows[:3] and len(again) == 4


def test_ddpg_curve_scores_stored_policies_without_training(sets, tmp_path, monkeypatch):
    """The model store keeps the policy of each budget; a folder of them is scored
    untrained with the rows and training times of the run that made them, and only
    budgets without a policy are trained. Policies of other goals are refused."""
    import shutil

    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    store = ik.open_model_store(tmp_path / "models", train)
    kw = dict(sizes=(), seeds=(0,), progress=None)
    args = (train, test.fingertips[:2], sim, ["ddpg_her"])
    rows = ik.learning_curve(*args, models=store, sizes_for={"ddpg_her": [12, 24]}, **kw)
    shipped = tmp_path / "policies"
    shipped.mkdir()
    for steps in (12, 24):
        shutil.copy(ik.policy_path(store, steps, 0), shipped)
    fits = []
    real_fit = learners.DDPGHER.fit
    monkeypatch.setattr(learners.DDPGHER, "fit",
                        lambda self, *a, **k: fits.append(self.total_timesteps) or real_fit(self, *a, **k))
    scored = ik.learning_curve(*args, policies=shipped, sizes_for={"ddpg_her": [12, 24]}, **kw)
    assert fits == []
    for new, old in zip(scored, rows):
        for k in ("size", "seed", "samples", "fit_s"):
            assert new[k] == old[k], k
        assert abs(new["mean_mm"] - old["mean_mm"]) < 1e-6
    ik.policy_path(shipped, 12, 0).unlink()
    mixed = ik.learning_curve(*args, policies=shipped, sizes_for={"ddpg_her": [12, 24]}, **kw)
    assert fits == [12] and [r["size"] for r in mixed] == [24, 12]
    with pytest.raises(ValueError, match="other goals"):
        ik.learning_curve(train.head(20), *args[1:], policies=shipped,
                          sizes_for={"ddpg_her": [24]}, **kw)
    with pytest.raises(FileNotFoundError, match="no folder"):
        ik.learning_curve(*args, policies=tmp_path / "typo", sizes_for={"ddpg_her": [24]}, **kw)


def test_ddpg_budgets_are_steps_not_poses(sets):
    """A step budget larger than the training set is a longer run over the same goals,
    not a training size that does not exist."""
    hand, train, test = sets
    rows = ik.learning_curve(train, test.fingertips[:2], foamlab.Simulator(hand), ["ddpg_her"], sizes=(),
                             seeds=(0,), progress=None, sizes_for={"ddpg_her": [len(train.converged) + 10]})
    assert rows[0]["size"] == 210 and rows[0]["samples"] >= 210


def test_ddpg_curve_goes_on_from_the_saved_run_after_an_interruption(sets, tmp_path, monkeypatch):
    """With a model store, an interrupted DDPG + HER curve continues from the state
    saved at the last budget scored, and scores the next budget exactly as the
    uninterrupted run did; a lost row below the saved state is trained again by a run
    of its own length, which scores as the first did."""
    hand, train, test = sets
    fitted = []
    real_fit = learners.DDPGHER.fit
    monkeypatch.setattr(learners.DDPGHER, "fit",
                        lambda self, *a, **k: fitted.append(self) or real_fit(self, *a, **k))
    sim = foamlab.Simulator(hand)
    store = ik.open_model_store(tmp_path / "models", train)
    seen = []

    def interrupt_at_second_row(rows):
        seen[:] = [dict(r) for r in rows]
        if len(rows) == 2:
            raise KeyboardInterrupt       # as if stopped before the row and state were saved

    args = (train, test.fingertips[:2], sim, ["ddpg_her"])
    kw = dict(sizes=(), seeds=(0,), progress=None, models=store, sizes_for={"ddpg_her": [12, 24]})
    with pytest.raises(KeyboardInterrupt):
        ik.learning_curve(*args, on_row=interrupt_at_second_row, **kw)
    assert [p.name for p in (store / "ddpg_her-seed0").iterdir()] == ["step-000000012"]
    assert ik.policy_path(store, 24, 0).exists()      # saved before the row: it would be scored
    for policy in store.glob("ddpg_her_n*_seed0.npz"):
        policy.unlink()                               # here the training state alone goes on
    again = ik.learning_curve(*args, done=seen[:1], **kw)
    assert [r["size"] for r in again] == [12, 24] and fitted[-1].resumed_from_ == 12
    for k in ("mean_mm", "median_mm", "p95_mm", "samples"):
        assert again[1][k] == seen[1][k], k
    assert again[1]["fit_s"] > again[0]["fit_s"]         # counts the training before the stop
    for policy in store.glob("ddpg_her_n*_seed0.npz"):
        policy.unlink()
    with pytest.raises(RuntimeError, match="delete that folder"):   # both rows lost, run resumed past 12
        ik.learning_curve(*args, **kw)
    redone = ik.learning_curve(*args, done=again[1:], **kw)         # a run of 12 steps alone
    assert fitted[-1].resumed_from_ == 0 and redone[-1]["size"] == 12
    for k in ("mean_mm", "median_mm", "p95_mm", "samples"):
        assert redone[-1][k] == seen[0][k], k


def test_compare_refuses_a_dataset_whose_activations_mean_other_contractions(tmp_path, monkeypatch):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 10, seed=0, high=0.3, out=train, progress=False)
    generate("four_finger", 2, seed=1, high=0.3, out=test, progress=False)
    stretched = foamlab.hands.four_finger().with_max_contraction(0.7)
    with pytest.raises(ValueError, match="max_contraction"):
        ik.compare(train, test, tmp_path / "ik", ["nn"], [10], hand=stretched, progress=None)


def test_compare_command_writes_json_csv_png(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 40, seed=0, high=0.4, out=train, progress=False)
    generate("four_finger", 5, seed=1, high=0.4, out=test, progress=False)
    out = tmp_path / "ik"
    subprocess.run([sys.executable, "-m", "foamlab", "ik", "compare", "--train", str(train), "--test", str(test),
                    "--sizes", "20,40", "--methods", "nn,ridge", "--seeds", "1", "--out", str(out)],
                   check=True, capture_output=True, timeout=600)
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert {(r["method"], r["size"]) for r in rows} == {("nn", 20), ("nn", 40), ("ridge", 20), ("ridge", 40)}
    assert (out / "results.csv").read_text().startswith("fit_s,") and (out / "fig9.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="different seed"):
        ik.compare(train, train, tmp_path / "x", ["nn"], [20])


def test_compare_resumes_and_reuses_stored_models(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 30, seed=0, high=0.3, out=train, progress=False)
    generate("four_finger", 3, seed=1, high=0.3, out=test, progress=False)
    out = tmp_path / "ik"
    first = ik.compare(train, test, out, ["nn", "mlp"], [15], n_seeds=1, progress=None)
    stored = sorted(p.name for p in (out / "models").glob("*.pkl"))
    assert stored == ["mlp_n15_seed0.pkl", "nn_n15_seed0.pkl"]
    calls = []
    again = ik.compare(train, test, out, ["nn", "mlp"], [15, 30], n_seeds=1,
                       progress=calls.append)
    assert again[:2] == first                     # kept, not recomputed
    assert len(again) == 4 and len(calls) == 2    # only the new size ran
    # a model store belongs to one training set
    other = tmp_path / "other.npz"
    generate("four_finger", 30, seed=2, high=0.3, out=other, progress=False)
    with pytest.raises(ValueError, match="another training set"):
        ik.open_model_store(out / "models", foamlab.ik.datasets.Dataset.load(other))
    with pytest.raises(ValueError, match="another comparison"):
        ik.compare(other, test, out, ["nn"], [15], progress=None)


def test_fit_command_stores_models_that_compare_reuses(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 20, seed=0, high=0.3, out=train, progress=False)
    generate("four_finger", 2, seed=1, high=0.3, out=test, progress=False)
    models = tmp_path / "models"
    subprocess.run([sys.executable, "-m", "foamlab", "ik", "fit", "--train", str(train), "--methods", "mlp",
                    "--sizes", "10,20", "--seeds", "2", "--jobs", "2", "--models", str(models)],
                   check=True, capture_output=True, timeout=600)
    assert len(list(models.glob("mlp_*.pkl"))) == 4
    rows = ik.compare(train, test, tmp_path / "ik", ["mlp"], [10, 20], n_seeds=2, models=models,
                      progress=None)
    assert all(r["fit_s"] > 0 for r in rows) and len(rows) == 4


def test_seeds_run_apart_then_merge(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 15, seed=0, high=0.3, out=train, progress=False)
    generate("four_finger", 2, seed=1, high=0.3, out=test, progress=False)
    for seed in (0, 1):
        ik.compare(train, test, tmp_path / f"s{seed}", ["nn", "mlp"], [15], n_seeds=1, first_seed=seed,
                   progress=None)
    subprocess.run([sys.executable, "-m", "foamlab", "ik", "merge", "--out", str(tmp_path / "all"),
                    str(tmp_path / "s0"), str(tmp_path / "s1")], check=True, capture_output=True, timeout=300)
    rows = json.loads((tmp_path / "all" / "results.json").read_text())["rows"]
    assert [(r["method"], r["seed"]) for r in rows] == [("nn", 0), ("mlp", 0), ("mlp", 1)]
    other = tmp_path / "other.npz"
    generate("four_finger", 15, seed=2, high=0.3, out=other, progress=False)
    ik.compare(other, test, tmp_path / "o", ["nn"], [15], n_seeds=1, progress=None)
    with pytest.raises(ValueError, match="other data"):
        ik.merge(tmp_path / "all", [tmp_path / "o"])


def test_format_summary_averages_seeds_and_skips_methods_with_their_sizes():
    row = lambda m, n, mean, p95: {"method": m, "size": n, "mean_mm": mean, "median_mm": mean,
                                   "p95_mm": p95, "query_ms": 1.0}
    rows = [row("mlp", 1000, 3.0, 5.0), row("mlp", 1000, 4.0, 7.0), row("ridge", 10000, 4.2, 6.0),
            row("ddpg_her", 100000, 14.0, 22.0)]
    lines = ik.format_summary(ik.summary_table(rows), skip=("ddpg_her",)).splitlines()
    assert lines[0].split() == ["method", "1,000", "10,000"]          # no 100,000 column
    assert lines[1].split() == ["mlp", "3.500", "/", "6.000", "-"]    # mean of two seeds
    assert lines[2].split() == ["ridge", "-", "4.200", "/", "6.000"]
    assert len(lines) == 3


def test_latency_times_single_queries_and_writes_them(sets, tmp_path):
    hand, train, test = sets
    out = ik.query_latency(train, test.fingertips[:3], foamlab.Simulator(hand), size=100)
    assert out["n_targets"] == 3 == len(out["seconds"]) == len(out["errors_mm"]) and out["size"] == 100
    assert out["max_s"] >= out["median_s"] > 0 and out["mean_mm"] < 0.1
    other = generate(foamlab.hands.four_finger(), 2, seed=0, progress=False)
    with pytest.raises(ValueError, match="another hand"):
        ik.query_latency(other, test.fingertips[:1], foamlab.Simulator(hand))
    train_path, test_path = tmp_path / "train.npz", tmp_path / "test.npz"
    train.save(train_path)
    test.save(test_path)
    done = subprocess.run([sys.executable, "-m", "foamlab", "ik", "latency", "--train", str(train_path),
                           "--test", str(test_path), "--targets", "2", "--out", str(tmp_path / "lat.json")],
                          capture_output=True, text=True, check=True)
    assert "2 queries, one at a time" in done.stdout
    record = json.loads((tmp_path / "lat.json").read_text())
    assert len(record["seconds"]) == 2 and record["metadata"]["test_digest"]
    bad = subprocess.run([sys.executable, "-m", "foamlab", "ik", "latency", "--train", str(train_path),
                          "--test", str(test_path), "--targets", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--targets must be at least 1" in bad.stderr
