"""Warm starts (foamlab.sim.warmstart): tendon groups, the patchwork guess, the fallbacks."""
import numpy as np

from foamlab.ik.datasets import sample_activations
from foamlab.sim.warmstart import Reservoir, local_linear_weights, solve_warm, tendon_groups


def test_tendon_groups_find_the_fingers(four_finger_sim):
    groups, weights = tendon_groups(four_finger_sim)
    names = four_finger_sim.hand.tendon_names
    assert sorted({names[t].split("_")[0] for t in g}.pop() for g in groups) == \
        ["finger1", "finger2", "finger3", "finger4"]
    assert all(len({names[t].split("_")[0] for t in g}) == 1 for g in groups)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    # a fingertip node belongs to its own finger's group
    for f, idx in enumerate(four_finger_sim.hand.fingertips.values()):
        assert weights[idx].argmax(axis=1).tolist() == [f] * len(idx)



def test_tendon_groups_fall_back_to_one_group_when_every_tendon_is_slack(four_finger_sim):
    groups, weights = tendon_groups(four_finger_sim, level=0.0)   # every tendon slack
    assert len(groups) == 1 and groups[0].tolist() == list(range(10)) and weights.shape == (1001, 1)



def test_patchwork_guess_rebuilds_a_stored_pose_and_mixes_parts(four_finger_sim):
    sim = four_finger_sim
    groups, weights = tendon_groups(sim)
    res = Reservoir(10, groups, weights)
    assert res.guess(np.zeros(10)) is None
    A = sample_activations(2, 10, high=0.4, seed=8)
    sols = [sim.solve(a) for a in A]
    for s in sols:
        res.add(s)
    guess = res.guess(A[0])
    assert res.guess(A[0] + 0.3, radius=0.2) is None            # no part close enough
    assert len(list(res.guesses(A[0]))) == 3                      # fitted, nearest, whole pose
    np.testing.assert_allclose(guess, sols[0].x, atol=1e-6)       # float32 storage
    # finger 2 from the second pose, the rest from the first
    mixed = A[0].copy()
    mixed[groups[1]] = A[1][groups[1]]
    guess = res.guess(mixed)
    tip2 = list(sim.hand.fingertips.values())[1]
    tip1 = list(sim.hand.fingertips.values())[0]
    apart = np.abs(sols[1].x - sols[0].x)
    assert np.all(np.abs(guess[tip2] - sols[1].x[tip2]) <= 0.01 * apart[tip2] + 1e-6)
    assert np.all(np.abs(guess[tip1] - sols[0].x[tip1]) <= 0.01 * apart[tip1] + 1e-6)



def test_local_linear_weights_reproduce_a_linear_field_and_fall_back_to_nearest():
    rng = np.random.default_rng(0)
    offsets = rng.normal(size=(50, 4)) * 0.05
    values = 3.0 + offsets @ np.array([1.0, -2.0, 0.5, 4.0])
    idx, hat = local_linear_weights(offsets, (offsets ** 2).sum(axis=1))
    assert len(idx) == 10 and abs(hat @ values[idx] - 3.0) < 1e-4
    few = offsets[:5]
    idx, hat = local_linear_weights(few, (few ** 2).sum(axis=1))
    assert idx.tolist() == [int(np.argmin((few ** 2).sum(axis=1)))] and hat.tolist() == [1.0]



def test_an_inverted_guess_is_skipped_for_the_next_one(four_finger_sim):
    sim = four_finger_sim
    a = np.full(10, 0.2)
    good = sim.solve(a - 0.02)

    class Guesses:
        def guesses(self, a, radius):
            yield np.zeros((sim.n_nodes, 3))          # every element collapsed
            yield good.x

    res, spent = solve_warm(sim, a, Guesses(), None, 1.0)
    assert res.converged and spent == 0
    np.testing.assert_allclose(res.fingertips, sim.solve(a).fingertips, atol=1e-6)
