"""The ordering experiment: target kinds, resumable rows, findings and the table."""
import json
from pathlib import Path

import numpy as np
import pytest

import foamlab
from foamlab.ik import ordering
from foamlab.ik.datasets import generate


@pytest.fixture(scope="module")
def finger_sets(finger):
    train = generate(finger, 150, seed=0, progress=False)
    test = generate(finger, 30, seed=1, progress=False)
    return foamlab.Simulator(finger), train, test


def test_target_kinds(finger_sets):
    sim, train, test = finger_sets
    T = ordering.target_sets(sim, train, test, 10, sigma=0.05, seed=3)
    assert set(T) == set(ordering.TARGET_KINDS)
    np.testing.assert_array_equal(T["held_out"], test.fingertips[:10])
    # from_training targets are training poses; near_data ones are new but close
    in_train = lambda t: np.abs(train.fingertips - t).max(axis=1).min()
    assert max(in_train(t) for t in T["from_training"]) == 0
    gaps = [in_train(t) for t in T["near_data"]]
    assert min(gaps) > 0 and np.median(gaps) < 0.01
    with pytest.raises(ValueError, match="target kinds"):
        ordering.target_sets(sim, train, test, 5, kinds=("uniform",))
    with pytest.raises(ValueError, match="converged poses"):
        ordering.target_sets(sim, train, test, 31, kinds=("held_out",))
    with pytest.raises(ValueError, match="sigma"):
        ordering.near_data_activations(train, 5, sigma=0)


def test_supervised_rows_resume_and_findings(finger_sets, tmp_path):
    sim, train, test = finger_sets
    T = ordering.target_sets(sim, train, test, 8, seed=0)
    out = tmp_path / "results.json"
    rows = ordering.run_supervised(train, T, sim, [150], methods=("nn", "ridge"), out=out, progress=None)
    assert len(rows) == 6 and json.loads(out.read_text())["rows"] == rows
    # nearest neighbour returns a training pose's activations: exact on from_training targets
    nn = {r["targets"]: r["mean_mm"] for r in rows if r["method"] == "nn"}
    assert nn["from_training"] < 1e-3 < nn["held_out"]
    again = ordering.run_supervised(train, T, sim, [150], methods=("nn", "ridge"), out=out,
                                    progress=lambda s: pytest.fail("re-ran " + s))
    assert again == rows
    f = ordering.findings(rows)
    assert len(f["nn_vs_ridge"]) == 3
    assert "from_training" in [c[2] for c in f["nn_beats_ridge"]]
    table = ordering.markdown_table(rows)
    assert table.count("\n") == 4 and "from training" in table
    with pytest.raises(ValueError, match="larger than the training set"):
        ordering.run_supervised(train, T, sim, [151], methods=("nn",), progress=None)


def test_supervised_learners_keep_the_conditions_range(finger_sets):
    _, train, _ = finger_sets
    X, Y = train.fingertips, 0.5 * train.activations          # as if sampled in [0, 0.5]
    for method in ("nn", "ridge", "local_linear", "mlp"):
        model = ordering._fit_supervised(method, X, Y, [0], 0.0, 0.5)[0]
        assert (model.low, model.high) == (0.0, 0.5)
        assert model.predict(X[:20] + 0.01).max() <= 0.5
    with pytest.raises(ValueError, match="unknown supervised method 'ddpg_her'"):
        ordering._fit_supervised("ddpg_her", X, Y, [0], 0.0, 1.0)


def test_table_command_prints_the_table_and_findings(finger_sets, tmp_path, capsys):
    sim, train, test = finger_sets
    T = ordering.target_sets(sim, train, test, 6, seed=0)
    ordering.run_supervised(train, T, sim, [150], methods=("nn", "ridge"), out=tmp_path / "results.json",
                            progress=None)
    assert ordering.main(["table", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "from training" in out and out.count("\n|") >= 4          # the table's rows
    assert "nn_beats_ridge: " in out and " of 3" in out


def test_ddpg_setups_are_known():
    for setup in ordering.DDPG_SETUPS.values():
        foamlab.ik.learners.DDPGHER(**setup)        # every setup is a valid parameter set
    with pytest.raises(ValueError, match="setups"):
        ordering.run_ddpg(None, {}, None, 10, setups=("bigger",))


def test_the_recorded_experiment_covers_both_hands_ranges_and_setups():
    rows = ordering.load_rows(Path(foamlab.hands.DATA_DIR) / "ik_ordering.json")
    sup = [r for r in rows if r["method"] != "ddpg_her"]
    assert {r["hand"] for r in sup} == {"four_finger", "anthropomorphic"}
    assert {(r["hand"], r["high"]) for r in sup} >= {("four_finger", 1.0), ("four_finger", 0.5),
                                                     ("anthropomorphic", 1.0)}
    assert {r["targets"] for r in sup} == set(ordering.TARGET_KINDS)
    assert {r["setup"] for r in rows if r["method"] == "ddpg_her"} == set(ordering.DDPG_SETUPS)
    assert all(r["unconverged"] == 0 for r in rows)
    f = ordering.findings(rows)
    # nearest neighbour returns a training pose exactly: it must win on its own training poses
    assert all(nn < 1e-3 for hand, high, kind, size, nn, _ in f["nn_vs_ridge"]
               if kind == "from_training" and size == max(r["size"] for r in sup
                                                          if r["hand"] == hand and r["high"] == high))


def test_the_shipped_anthropomorphic_test_set_is_of_the_shipped_hand():
    from foamlab.ik.datasets import Dataset

    test = Dataset.load(Path(foamlab.hands.DATA_DIR) / "anthropomorphic_test_1k.npz")
    test.check_hand(foamlab.hands.anthropomorphic())
    assert len(test) == 1000 and test.converged.all() and test.metadata["seed"] == 11
