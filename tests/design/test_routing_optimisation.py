"""Routing optimisation (foamlab.design.routing_optimisation): moving a tendon's via points
over the surface so that the hand reaches target poses."""
import numpy as np
import pytest

import foamlab
from foamlab.model.routing import Routing
from foamlab.design.routing_optimisation import _tangent_frames, optimise_tendon

TENDON = "finger2_flexor"


def perturbed(hand, indices, mm):
    """The shipped routing with via points of TENDON moved ``mm`` across the finger."""
    r = Routing.from_hand(hand)
    start = r.positions(TENDON)
    for k, i in enumerate(indices):
        t1, t2 = _tangent_frames(r, r.route(TENDON), [i])[0]
        side = np.cross(np.cross(t1, t2), [0.0, 0.0, 1.0])      # across the finger, in the surface
        r.move_via(TENDON, i, start[i] + mm * 1e-3 * side / np.linalg.norm(side))
    assert np.linalg.norm(r.positions(TENDON)[indices] - start[indices], axis=1).min() > 0.5 * mm * 1e-3
    return hand.with_routing(r)


@pytest.fixture(scope="module")
def poses(four_finger):
    """Two poses the ORIGINAL routing reaches (simulated at known activations)."""
    sim = foamlab.Simulator(four_finger)
    return [{"finger2": sim.solve({TENDON: 0.4}).fingertip("finger2")},
            {"finger2": sim.solve({TENDON: 0.25, "finger2_extensor": 0.1}).fingertip("finger2")}]


def test_optimising_a_perturbed_flexor_reduces_the_reach_error(four_finger, poses):
    # finger 2 has two tendons for a 3D target: a flexor whose distal via points are
    # moved 4 mm sideways bends the finger sideways, and no activations undo that
    hand = perturbed(four_finger, [0, 1], 4.0)
    out = optimise_tendon(hand, TENDON, poses, via=[0, 1], max_evals=12)
    assert min(out.before_mm) > 0.2                      # the perturbation does cost reach
    assert sum(out.after_mm) < sum(out.before_mm) / 2
    assert out.evaluations <= 12 and out.seconds > 0
    # the result is a real hand with that routing: simulating it confirms the error after
    sim = foamlab.Simulator(out.hand)
    for pose, a, err in zip(poses, out.activations, out.after_mm):
        tip = sim.solve(a).fingertip("finger2")
        assert abs(np.linalg.norm(tip - pose["finger2"]) * 1e3 - err) < 0.05
    # moved via points stay on the surface (ViaPoints) and inside the bounds
    assert max(out.moved_mm.values()) <= 8.0 * np.sqrt(2) + 1.0
    gaps = np.linalg.norm(np.diff(out.routing.positions(TENDON), axis=0), axis=1)
    assert gaps.min() >= 2e-3
    assert "reach error per pose" in out.message


def test_bad_inputs_raise_clear_errors(four_finger, poses):
    with pytest.raises(ValueError, match="no tendon"):
        optimise_tendon(four_finger, "thumb", poses)
    with pytest.raises(ValueError, match="targets"):
        optimise_tendon(four_finger, TENDON, [])
    with pytest.raises(ValueError, match="target pose 0"):
        optimise_tendon(four_finger, TENDON, [{}])
    with pytest.raises(ValueError, match="out of range"):
        optimise_tendon(four_finger, TENDON, poses, via=[99])
    with pytest.raises(ValueError, match="max_evals"):
        optimise_tendon(four_finger, TENDON, poses, max_evals=0)
    with pytest.raises(ValueError, match="metres"):
        optimise_tendon(four_finger, TENDON, poses, bound=8)
    with pytest.raises(ValueError, match="method"):
        optimise_tendon(four_finger, TENDON, poses, method="BFGS")
    with pytest.raises(ValueError, match="closer than spacing"):
        optimise_tendon(four_finger, TENDON, poses, spacing=0.05, max_evals=1)
    with pytest.raises(ValueError, match="fingertip"):
        optimise_tendon(four_finger, TENDON, [{"thumb": (0, 0, 0)}], max_evals=1)
