import json

import numpy as np
import pytest

import foamlab
from foamlab import Hand, Material
from foamlab.hands.meshing import box_mesh


def test_table_i_defaults_and_lame():
    m = Material.table_i()
    assert (m.density, m.youngs_modulus, m.poisson_ratio) == (160.0, 3e6, 0.25)
    assert m == Material()
    E, nu = m.youngs_modulus, m.poisson_ratio
    assert m.mu == pytest.approx(E / (2 * (1 + nu)))
    assert m.lam == pytest.approx(E * nu / ((1 + nu) * (1 - 2 * nu)))


@pytest.mark.parametrize("kwargs, word", [
    (dict(youngs_modulus=-1.0), "youngs_modulus"),
    (dict(poisson_ratio=0.5), "poisson_ratio"),
    (dict(density=float("nan")), "density"),
])
def test_bad_material(kwargs, word):
    with pytest.raises(ValueError, match=word):
        Material(**kwargs)


def test_four_finger_hand_matches_the_paper(four_finger):
    hand = four_finger
    assert 900 <= hand.n_nodes <= 1100               # "about 980 nodes"
    assert hand.n_tendons == 10
    assert hand.n_fingers == 4
    for i in range(1, 5):
        assert f"finger{i}_flexor" in hand.tendons and f"finger{i}_extensor" in hand.tendons
    assert "finger1_left" in hand.tendons and "finger1_right" in hand.tendons
    assert np.all(hand.nodes[hand.pins, 2] < 1e-6)    # the base is pinned
    assert hand.volume > 0
    # every tendon runs over the surface and is longer than a few centimetres
    surface = set(hand.faces.ravel().tolist())
    for name, path in hand.tendons.items():
        assert set(path.tolist()) <= surface, name
        assert hand.nodes[path[0], 2] > 0.09           # it starts near the fingertip
    assert np.all(hand.tendon_rest_lengths > 0.05)
    # fingertips sit at the top of the fingers
    assert np.all(hand.rest_fingertips()[:, 2] > 0.09)


def test_save_load_roundtrip(tmp_path, finger):
    path = finger.save(tmp_path / "finger.json")
    assert path.exists() and (tmp_path / "finger.npz").exists()
    header = json.loads(path.read_text())
    assert header["format"] == "foamlab-hand" and header["units"].startswith("SI")
    back = Hand.load(tmp_path / "finger.npz")
    np.testing.assert_array_equal(back.nodes, finger.nodes)
    np.testing.assert_array_equal(back.tets, finger.tets)
    np.testing.assert_array_equal(back.faces, finger.faces)
    np.testing.assert_array_equal(back.pins, finger.pins)
    assert back.tendon_names == finger.tendon_names
    for k in finger.tendons:
        np.testing.assert_array_equal(back.tendons[k], finger.tendons[k])
    assert back.metadata == finger.metadata
    np.testing.assert_array_equal(back.max_contraction, finger.max_contraction)
    other = finger.with_max_contraction({"flexor": 0.3, "extensor": 0.6})
    np.testing.assert_array_equal(Hand.load(other.save(tmp_path / "other.json")).max_contraction, [0.3, 0.6])
    np.testing.assert_array_equal(finger.max_contraction, [0.5, 0.5])      # the copy, not the hand


def test_version_1_files_keep_their_activations_meaning(tmp_path, finger):
    """Version 1 had no max_contraction: an activation was the contraction level itself."""
    path = finger.save(tmp_path / "old.json")
    header = json.loads(path.read_text())
    header["version"] = 1
    del header["max_contraction"]
    path.write_text(json.dumps(header))
    np.testing.assert_array_equal(Hand.load(path).max_contraction, [1.0, 1.0])


@pytest.mark.parametrize("value, word", [
    (0.0, r"\(0, 1\]"), (1.5, r"\(0, 1\]"), (float("nan"), r"\(0, 1\]"), ([0.5, 0.5, 0.5], "one per tendon"),
    ({"flexor": 0.5}, "missing"), ({"flexor": 0.5, "extensor": 0.5, "thumb": 0.5}, "unknown"),
])
def test_bad_max_contraction(finger, value, word):
    with pytest.raises(ValueError, match=word):
        finger.with_max_contraction(value)


def test_load_rejects_other_files(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a foamlab hand"):
        Hand.load(tmp_path / "x.json")
    with pytest.raises(FileNotFoundError):
        Hand.load(tmp_path / "missing.json")


def test_boundary_faces_point_outward():
    nodes, tets = box_mesh((0.02, 0.01, 0.01), (2, 1, 1))
    hand = Hand.from_arrays(nodes, tets, pins=[0, 1, 2, 3])
    centroid = nodes.mean(axis=0)
    tri = nodes[hand.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centroid) > 0)


def _box():
    return box_mesh((0.02, 0.01, 0.01), (2, 1, 1))


@pytest.mark.parametrize("mutate, word", [
    (lambda n, t, kw: (np.where(np.arange(n.size).reshape(n.shape) == 4, np.nan, n), t, kw), "NaN"),
    (lambda n, t, kw: (n, np.vstack([t, [0, 1, 2, 999]]), kw), "do not exist"),
    (lambda n, t, kw: (n, t[:, [0, 2, 1, 3]], kw), "inverted"),
    (lambda n, t, kw: (n, np.vstack([t, [0, 0, 1, 2]]), kw), "degenerate"),
    (lambda n, t, kw: (np.vstack([n, [[0.5, 0.5, 0.5]]]), t, kw), "belong to no tet"),
    (lambda n, t, kw: (n, t, {**kw, "pins": [0]}), "at least 3"),
    (lambda n, t, kw: (n, t, {**kw, "tendons": {"t": [0, 500]}}), "do not exist"),
    (lambda n, t, kw: (n, t, {**kw, "tendons": {"t": [3]}}), "at least 2"),
    (lambda n, t, kw: (n, t, {**kw, "tendons": {"t": [0, 0, 1]}}), "twice in a row"),
    (lambda n, t, kw: (n, t, {**kw, "fingertips": {"tip": [-1]}}), "do not exist"),
    (lambda n, t, kw: (n[:, :2], t, kw), r"\(n >= 4, 3\)"),
])
def test_from_arrays_rejects_bad_input(mutate, word):
    nodes, tets = _box()
    kw = dict(pins=[0, 1, 2, 3], tendons={"t": [0, 5]}, fingertips={"tip": [5]})
    nodes, tets, kw = mutate(nodes, tets, kw)
    with pytest.raises(ValueError, match=word):
        Hand.from_arrays(nodes, tets, **kw)


def test_zero_volume_tet_is_degenerate():
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]) * 0.01
    with pytest.raises(ValueError, match="degenerate"):
        Hand.from_arrays(nodes, [[0, 1, 2, 3]], pins=[0, 1, 2])


def test_fix_orientation_repairs_inverted_tets():
    nodes, tets = _box()
    hand = Hand.from_arrays(nodes, tets[:, [0, 2, 1, 3]], pins=[0, 1, 2, 3], fix_orientation=True)
    assert hand.volume == pytest.approx(0.02 * 0.01 * 0.01)
