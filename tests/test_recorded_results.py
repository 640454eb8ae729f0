"""The recorded IK comparisons in data/ belong to the datasets they name: each was
scored on a shipped test set, and the anthropomorphic hand's rows were trained on the
shipped 100,000-pose set (the rows up to 10,000 poses on a 10,000-pose run of the same
seed: the same activations as its first 10,000), checked by content, so a table cannot
drift silently from the data it claims."""
import json
from pathlib import Path

import numpy as np
import pytest

import foamlab
from foamlab.ik import evaluation as ik
from foamlab.ik.datasets import Dataset, sample_activations

DATA = Path(foamlab.hands.DATA_DIR)
RECORDED = sorted(DATA.glob("ik_fig9_*.json")) + sorted(DATA.glob("ik_table_*.json"))
ANTHRO = ("ik_fig9_anthropomorphic.json", "ik_table_anthropomorphic.json")


@pytest.mark.parametrize("path", RECORDED, ids=lambda p: p.name)
def test_a_recorded_comparison_was_scored_on_a_shipped_test_set(path):
    meta = json.loads(path.read_text())["metadata"]
    test_file = DATA.parent / meta["test"].split()[0]
    assert test_file.parent == DATA and test_file.exists(), f"{path.name}: test set {test_file} is not shipped"
    assert ik._digest(Dataset.load(test_file)) == meta["test_digest"]


@pytest.fixture(scope="module")
def anthropomorphic_train():
    return Dataset.load(DATA / "anthropomorphic_train_100k.npz")


def test_the_anthropomorphic_training_set_is_whole_and_of_the_shipped_hand(anthropomorphic_train):
    train = anthropomorphic_train
    train.check_hand(foamlab.hands.anthropomorphic())
    assert len(train) == 100_000 and train.converged.all()
    assert train.metadata["seed"] == 0 and (train.metadata["low"], train.metadata["high"]) == (0.0, 1.0)


@pytest.mark.parametrize("name", ANTHRO)
def test_the_anthropomorphic_rows_were_trained_on_the_shipped_set(name, anthropomorphic_train):
    recorded = json.loads((DATA / name).read_text())
    meta = recorded["metadata"]
    assert Path(meta["train"].split()[0]) == Path("data/anthropomorphic_train_100k.npz")
    assert ik._digest(anthropomorphic_train) == meta["train_digest"]
    # the rows up to 10,000 poses were scored before the 100,000 were done, on a
    # 10,000-pose run of the same seed: the same activations as this set's first 10,000
    assert meta["train_10k_digest"] != meta["train_digest"]
    np.testing.assert_array_equal(anthropomorphic_train.activations[:10_000],
                                  sample_activations(10_000, anthropomorphic_train.activations.shape[1], seed=meta["train_seed"]))
    sizes = {r["size"] for r in recorded["rows"] if r["method"] != "ddpg_her"}
    assert max(sizes) == 100_000


def test_the_shipped_training_poses_are_equilibria_of_the_shipped_hand(anthropomorphic_train):
    # solved again from rest (the dataset's workers started from warm guesses): the
    # same fingertips to well within the solver's tolerance
    train, sim = anthropomorphic_train, foamlab.Simulator(foamlab.hands.anthropomorphic())
    for i in np.random.default_rng(0).choice(len(train), 3, replace=False):
        res = sim.solve(train.activations[i])
        assert res.converged
        np.testing.assert_allclose(res.fingertips.ravel(), train.fingertips[i], atol=1e-6)


POLICIES = sorted((DATA / "policies" / "anthropomorphic").glob("ddpg_her_n*_seed*.npz"))


def test_the_shipped_ddpg_policies_are_the_recorded_runs(anthropomorphic_train):
    """Each shipped DDPG + HER policy is of the shipped hand and physics (it loads),
    was trained on the goals the recorded curve's run used (the first 10,000 poses of
    the shipped set) and is the policy behind a recorded row of the curve (100
    targets) and of the table (1,000 targets): the same seed, budget and count of
    simulator calls."""
    assert len(POLICIES) == 3, "the three seeds' 10,000-step policies"
    tables = [json.loads((DATA / name).read_text())["rows"] for name in ANTHRO]
    sim = foamlab.Simulator(foamlab.hands.anthropomorphic())
    make, _ = ik.METHODS["ddpg_her"]
    for path in POLICIES:
        policy = foamlab.ik.learners.DDPGHER.load_policy(path, sim)
        assert path == ik.policy_path(path.parent, policy.steps_, policy.seed)
        goals = anthropomorphic_train.fingertips[:policy.steps_]
        assert policy.run_key_ == make(sim, policy.seed, policy.steps_)._run_key(goals), path.name
        for rows, name in zip(tables, ANTHRO):
            row = next((r for r in rows if (r["method"], r["size"], r["seed"]) == ("ddpg_her", policy.steps_, policy.seed)),
                       None)
            assert row is not None, f"{name} has no row of {path.name}"
            assert policy.n_simulations_ == row["samples"], f"{name}, {path.name}"
