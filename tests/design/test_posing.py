"""Drag to pose (foamlab.design.posing): a spring pulls a node; activations that reach targets."""
import time

import numpy as np
import pytest

from foamlab.design.posing import DEFAULT_POKE_STIFFNESS, compliance, poke, reach


@pytest.fixture(scope="module")
def rest(four_finger_sim):
    return four_finger_sim.solve(np.zeros(10))


def test_a_pose_made_from_known_activations_is_reached_within_a_tenth_of_a_millimetre(four_finger_sim):
    sim = four_finger_sim
    rng = np.random.default_rng(3)
    seconds = []
    for _ in range(3):
        known = rng.uniform(0, 1, 10)
        goal = sim.solve(known)
        targets = {name: goal.fingertip(name) for name in sim.hand.fingertip_names}
        t0 = time.perf_counter()
        pose = reach(sim, targets)
        seconds.append(time.perf_counter() - t0)
        assert pose.reachable and pose.max_distance < 1e-4, pose.message
        assert pose.message.startswith("this routing can reach that pose")
        assert np.all((pose.activations >= 0) & (pose.activations <= 1))
        # what it reports is what the simulator gives for those activations, solved afresh
        again = sim.solve(pose.activations)
        for name, target in targets.items():
            assert np.linalg.norm(again.fingertip(name) - target) < 1e-4
            assert abs(np.linalg.norm(again.fingertip(name) - target) - pose.distances[name]) < 2e-6
    print(f"reach, four fingertips: {', '.join(f'{s:.2f}' for s in seconds)} s")   # reported, not asserted


def test_nodes_and_weights(four_finger_sim, four_finger):
    sim = four_finger_sim
    known = np.zeros(10)
    known[[2, 3]] = [0.5, 0.1]                      # finger 2 flexed
    goal = sim.solve(known)
    side_node = int(four_finger.tendons["finger2_flexor"][2])
    pose = reach(sim, {side_node: goal.x[side_node], "finger2": goal.fingertip("finger2")},
                 weights={"finger2": 4.0})
    assert pose.reachable, pose.message
    assert set(pose.distances) == {side_node, "finger2"}
    np.testing.assert_allclose(pose.positions[side_node], pose.result.x[side_node], atol=1e-12)


def test_an_unreachable_pose_is_said_to_be_so_with_the_closest_distance(four_finger_sim, rest):
    target = rest.fingertip("finger2") + [0.0, 0.0, 0.05]         # 5 cm above the tip: stretching
    pose = reach(four_finger_sim, {"finger2": target}, max_iter=3)
    assert not pose.reachable
    assert pose.max_distance > 0.04
    assert "cannot reach" in pose.message and f"{1e3 * pose.max_distance:.3f} mm" in pose.message


def test_poke_pulls_the_point_toward_the_target_with_the_force_of_the_spring(four_finger_sim, rest):
    sim = four_finger_sim
    start = rest.fingertip("finger1")
    target = start + [0.0, 0.010, 0.0]
    p = poke(sim, "finger1", target, x0=rest)
    assert p.converged
    assert 0 < p.distance < np.linalg.norm(target - start)            # it moved toward the target ...
    assert np.dot(p.position - start, target - start) > 0
    np.testing.assert_allclose(p.force, DEFAULT_POKE_STIFFNESS * (target - p.position), atol=1e-9)
    assert abs(p.force_norm - DEFAULT_POKE_STIFFNESS * p.distance) < DEFAULT_POKE_STIFFNESS * 1e-6
    # ... and the pose is the equilibrium of the foam under that force (nothing left over)
    load = p.result.forces
    np.testing.assert_allclose(load[sim.hand.fingertips["finger1"]].sum(axis=0), p.force, atol=DEFAULT_POKE_STIFFNESS * 2e-6)
    assert np.abs(sim.gradient(p.result.x, p.result.activations, forces=load)).max() < 10 * sim.force_tol
    # a stiffer spring drags it closer, and pulls harder
    stiff = poke(sim, "finger1", target, stiffness=3000.0, x0=rest)
    assert stiff.distance < p.distance and stiff.force_norm > p.force_norm
    print(f"poke 10 mm sideways: {1e3 * p.distance:.2f} mm short, {p.force_norm:.2f} N, {p.solves} solves, "
          f"{1e3 * p.seconds:.0f} ms")


def test_a_drag_warm_starts_from_the_last_poke(four_finger_sim, rest, four_finger):
    node = int(four_finger.fingertips["finger3"][0])
    p = poke(four_finger_sim, node, rest.x[node] + [0.004, 0.0, 0.0], x0=rest)
    assert p.converged and p.where == node
    for step in range(3):
        p = poke(four_finger_sim, node, p.target + [0.001, 0.0, 0.0], x0=p)
        assert p.converged and p.solves <= 4
    held = poke(four_finger_sim, node, p.target, activations=np.full(10, 0.3), x0=rest)
    assert held.converged and np.allclose(held.result.activations, 0.3)


def test_compliance_matches_finite_differences(four_finger_sim, four_finger):
    sim = four_finger_sim
    a = np.full(10, 0.2)                                # every tendon taut: the response is smooth
    base = sim.solve(a)
    C = compliance(sim, base, "finger4")
    nodes = four_finger.fingertips["finger4"]
    for j in range(3):
        f = np.zeros((four_finger.n_nodes, 3))
        f[nodes, j] = 0.01 / len(nodes)
        plus, minus = sim.solve(a, x0=base, forces=f), sim.solve(a, x0=base, forces=-f)
        fd = (plus.fingertip("finger4") - minus.fingertip("finger4")) / 0.02
        np.testing.assert_allclose(fd, C[:, j], rtol=1e-3, atol=1e-7)


@pytest.mark.parametrize("targets, weights, match", [
    ({}, None, "non-empty dict"),
    ([(0, 0, 0)], None, "non-empty dict"),
    ({"thumb": (0, 0, 0.1)}, None, "no fingertip 'thumb'"),
    ({10 ** 6: (0, 0, 0.1)}, None, "not in this hand"),
    ({1.5: (0, 0, 0.1)}, None, "node index"),
    ({"finger1": (0, 0.1)}, None, "three finite numbers"),
    ({"finger1": (0, np.nan, 0.1)}, None, "three finite numbers"),
    ({"finger1": (0, 0, 0.1)}, [1.0, 2.0], "one weight per target"),
    ({"finger1": (0, 0, 0.1)}, {"finger1": -1.0}, "positive finite"),
    ({"finger1": (0, 0, 0.1)}, {"finger2": 1.0}, "not targets"),
])
def test_reach_refuses_bad_input(four_finger_sim, targets, weights, match):
    with pytest.raises(ValueError, match=match):
        reach(four_finger_sim, targets, weights=weights)


def test_bad_settings_are_refused(four_finger_sim, rest):
    with pytest.raises(ValueError, match="tol must be a positive"):
        reach(four_finger_sim, {"finger1": rest.fingertip("finger1")}, tol=0)
    with pytest.raises(ValueError, match="0 <= low < high <= 1"):
        reach(four_finger_sim, {"finger1": rest.fingertip("finger1")}, low=0.5, high=0.5)
    with pytest.raises(ValueError, match="max_iter"):
        reach(four_finger_sim, {"finger1": rest.fingertip("finger1")}, max_iter=0)
    with pytest.raises(ValueError, match="stiffness must be a positive"):
        poke(four_finger_sim, "finger1", (0, 0, 0.1), stiffness=-5)
    with pytest.raises(ValueError, match="the target must be three"):
        poke(four_finger_sim, "finger1", (0, 0))
    with pytest.raises(TypeError, match="x0 must be a PokeResult"):
        poke(four_finger_sim, "finger1", (0, 0, 0.1), x0=np.zeros(3))
    with pytest.raises(ValueError, match="activations must"):
        poke(four_finger_sim, "finger1", (0, 0, 0.1), activations=np.full(10, 2.0))
    with pytest.raises(TypeError, match="foamlab.Simulator"):
        poke("not a simulator", "finger1", (0, 0, 0.1))


def test_a_fingertip_target_moves_that_fingers_tendons_only(four_finger_sim, rest):
    sim = four_finger_sim
    names = sim.hand.tendon_names
    goal = sim.solve({"finger3_flexor": 0.5}).fingertip("finger3")
    pose = reach(sim, {"finger3": goal}, x0=rest)
    assert pose.reachable
    others = [i for i, n in enumerate(names) if not n.startswith("finger3")]
    # no other finger's flexor and extensor pulling against each other to shift it by micrometres
    np.testing.assert_array_equal(pose.activations[others], 0.0)
    assert pose.activations[names.index("finger3_flexor")] == pytest.approx(0.5, abs=0.01)
