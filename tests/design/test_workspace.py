"""Workspaces (foamlab.design.workspace): fingertip clouds, volumes, closest approach, comparison."""
import numpy as np
import pytest

import foamlab
from foamlab.model.routing import Routing
from foamlab.view.scene import HandScene
from foamlab.design.workspace import Workspace, compare, draw_activations, sample

N = 24


@pytest.fixture(scope="module")
def no_laterals(four_finger):
    r = Routing.from_hand(four_finger)
    r.remove_tendon("finger1_left")
    r.remove_tendon("finger1_right")
    return four_finger.with_routing(r)


@pytest.fixture(scope="module")
def full(four_finger):
    return sample(foamlab.Simulator(four_finger), n=N, seed=0)


@pytest.fixture(scope="module")
def reduced(no_laterals):
    return sample(foamlab.Simulator(no_laterals), n=N, seed=0)


def test_every_sample_is_a_solved_pose(full, four_finger_sim):
    assert full.n == N and full.fingertips.shape == (N, 4, 3)
    k = 7
    again = four_finger_sim.solve(full.activations[k])
    np.testing.assert_allclose(again.fingertips, full.fingertips[k], atol=1e-6)


def test_volumes_are_positive_and_grow_with_more_tendons_and_range(full, reduced, four_finger):
    v_full, v_reduced = full.volumes(), reduced.volumes()
    assert all(v > 0 for v in v_full.values()) and all(v > 0 for v in v_reduced.values())
    assert v_full["finger1"] > 2 * v_reduced["finger1"]          # the laterals swing finger 1 sideways
    for name in ("finger2", "finger3", "finger4"):              # the same draws for the shared tendons
        assert v_reduced[name] == pytest.approx(v_full[name], rel=0.15)
    half = sample(foamlab.Simulator(four_finger), n=N, seed=0, high=0.5)
    np.testing.assert_allclose(half.activations, 0.5 * full.activations)
    for name, v in half.volumes().items():
        assert v < v_full[name]
    # an alpha shape keeps part of the hull
    alpha = full.volumes(alpha=0.02)
    assert all(0 <= alpha[n] <= v_full[n] * (1 + 1e-9) for n in v_full)
    print("volumes (mm^3), all tendons:", {n: round(1e9 * v) for n, v in v_full.items()},
          "no finger1 laterals:", {n: round(1e9 * v) for n, v in v_reduced.items()})


def test_the_same_tendon_name_gets_the_same_draws():
    a = draw_activations(["x", "y", "z"], 5, seed=2)
    b = draw_activations(["z", "x"], 5, seed=2)
    np.testing.assert_array_equal(a[:, [2, 0]], b)
    assert not np.array_equal(a[:, 0], a[:, 1])
    assert not np.array_equal(a, draw_activations(["x", "y", "z"], 5, seed=3))


def test_compare_table(full, reduced):
    t = compare(full, reduced, labels=("all tendons", "no laterals"))
    assert list(t.columns) == ["all tendons", "no laterals", "ratio"]
    row = "finger1 volume (mm^3)"
    assert t.loc[row, "all tendons"] == pytest.approx(1e9 * full.volumes()["finger1"])
    assert t.loc[row, "ratio"] == pytest.approx(t.loc[row, "no laterals"] / t.loc[row, "all tendons"])
    assert t.loc[row, "ratio"] < 0.5
    assert "finger1-finger4 closest (mm)" in t.index and len(t) == 4 + 6
    print(t.round(2).to_string())


def test_closest_approach_over_the_samples_and_refined(full, four_finger_sim):
    ap = full.closest_approach()[("finger1", "finger4")]
    d = np.linalg.norm(full.fingertips[:, 0] - full.fingertips[:, 3], axis=1)
    assert ap.distance == pytest.approx(d.min()) and ap.index == int(np.argmin(d))
    np.testing.assert_array_equal(ap.activations, full.activations[ap.index])
    assert ap.contact == pytest.approx(2 * 0.0064, abs=5e-4)      # two 8 x 10 mm tip faces
    refined = full.closest_approach(pairs=[("finger1", "finger4")], refine=True)[("finger1", "finger4")]
    assert refined.refined and refined.distance < ap.distance
    again = four_finger_sim.solve(refined.activations)
    assert np.linalg.norm(again.fingertip("finger1") - again.fingertip("finger4")) == pytest.approx(
        refined.distance, abs=1e-6)
    assert ("can touch" if refined.touch else "cannot touch") in refined.message
    print(ap.message, "|", refined.message)


def test_show_puts_one_cloud_per_finger_in_the_scene(full, four_finger):
    scene = HandScene(four_finger)
    full.show(scene)
    names = {m["name"]: m for m in scene.view.markers}
    for finger in four_finger.fingertip_names:
        m = names[f"foamlab/workspace_{finger}"]
        assert len(m["points"]) == 12 * N                         # float32 x, y, z per sample


def test_save_and_load(full, tmp_path):
    path = full.save(tmp_path / "ws.npz")
    back = Workspace.load(path)
    np.testing.assert_array_equal(back.fingertips, full.fingertips)
    assert back.tendon_names == full.tendon_names and back.volumes() == full.volumes()
    damaged = tmp_path / "bad.npz"
    damaged.write_bytes(b"not a workspace")
    with pytest.raises(ValueError, match="not a foamlab workspace file"):
        Workspace.load(damaged)
    assert damaged.read_bytes() == b"not a workspace"
    with pytest.raises(ValueError, match=r"\.npz"):
        full.save(tmp_path / "ws.json")


def test_bad_input(full, four_finger_sim):
    with pytest.raises(ValueError, match="positive integer"):
        sample(four_finger_sim, n=0)
    with pytest.raises(ValueError, match="0 <= low <= high <= 1"):
        sample(four_finger_sim, n=3, low=0.8, high=0.2)
    with pytest.raises(TypeError, match="foamlab.Simulator"):
        sample(four_finger_sim.hand, n=3)
    with pytest.raises(ValueError, match="alpha must be"):
        full.volumes(alpha=-1.0)
    with pytest.raises(ValueError, match="no fingertip 'thumb'"):
        full.points("thumb")
    with pytest.raises(ValueError, match="two different fingertip names"):
        full.closest_approach(pairs=[("finger1", "finger1")])
    other = Workspace(np.zeros((4, 1)), np.zeros((4, 1, 3)), np.ones(4, bool), ["t"], ["tip"])
    with pytest.raises(ValueError, match="different fingertips"):
        compare(full, other)
    with pytest.raises(ValueError, match="needs the simulator"):
        other.closest_approach(pairs=[], refine=True)
    assert other.volumes() == {"tip": 0.0}                         # a cloud that is a point has no volume
