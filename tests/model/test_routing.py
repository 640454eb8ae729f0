"""Tendon routings as designs: via points, embeddings, editing, storage (foamlab.model.routing)."""
import json

import numpy as np
import pytest

import foamlab
from foamlab.sim import fem
from foamlab.hands.meshing import box_mesh
from foamlab.model.embedding import Embedding
from foamlab.model.routing import PATCH_MODELS, Routing, ViaPoint

SIZE = (0.016, 0.016, 0.08)


def box_finger(divisions):
    """A 16 x 16 x 80 mm foam finger, base pinned, no tendons yet (the routing adds them)."""
    nodes, tets = box_mesh(SIZE, divisions)
    z = nodes[:, 2]
    tip = np.nonzero(np.isclose(z, SIZE[2]))[0]
    front = np.nonzero(np.isclose(nodes[:, 0], 0))[0]
    dy = np.abs(nodes[front, 1] - SIZE[1] / 2)
    mid = front[np.isclose(dy, dy.min())]          # a placeholder path; routings replace it
    return foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(z < 1e-9)[0],
                                    tendons={"flexor": mid[np.argsort(-z[mid])]}, fingertips={"tip": tip},
                                    metadata={"name": "box_finger"})


FLEXOR_POINTS = [(0.0, 0.008, 0.075), (0.0, 0.0065, 0.052), (0.0, 0.0095, 0.029), (0.0, 0.008, 0.004)]


def flexor_routing(hand, patch_radius=0.0):
    r = Routing(hand.nodes, hand.faces, hand.tets)
    r.add_tendon("flexor", FLEXOR_POINTS, max_contraction=0.5, patch_radius=patch_radius)
    return r


def test_the_shipped_hand_as_a_routing_behaves_exactly_as_before(four_finger):
    routed = four_finger.with_routing(Routing.from_hand(four_finger))
    assert routed.tendon_names == four_finger.tendon_names
    np.testing.assert_allclose(routed.tendon_rest_lengths, four_finger.tendon_rest_lengths, rtol=1e-12)
    a = np.random.default_rng(5).uniform(0, 1, 10)
    before = foamlab.Simulator(four_finger).solve(a)
    after = foamlab.Simulator(routed).solve(a)
    assert before.converged and after.converged
    np.testing.assert_allclose(after.fingertips, before.fingertips, atol=1e-9)


def test_the_embedded_kernel_is_the_node_kernel_for_node_paths(four_finger_sim):
    sim = four_finger_sim
    x = sim.solve(np.full(10, 0.4)).x
    a = sim.contraction_levels(np.full(10, 0.45))
    limit = np.full(10, 30.0)
    e = Embedding.from_node_paths(sim.hand.tendons)
    g_old, h_old = np.zeros_like(x), np.zeros_like(sim._tendon_hess)
    E_old, L_old = fem.tendon_terms(x, e.nodes, e.point_ptr, sim.rest_lengths, a, 1e5, g_old, h_old, True, limit)
    uptr, unodes, local = e.local_index()
    g_new, h_new = np.zeros_like(x), np.zeros_like(sim._tendon_hess)
    E_new, L_new = fem.embedded_tendon_terms(x, e.point_ptr, e.w_ptr, e.nodes, e.weights, local, e.offsets,
                                             uptr, unodes, sim.rest_lengths, a, 1e5, g_new, h_new, True, limit)
    assert E_new == E_old
    np.testing.assert_array_equal(L_new, L_old)
    np.testing.assert_array_equal(g_new, g_old)
    np.testing.assert_array_equal(h_new, h_old)


@pytest.mark.parametrize("patch_radius, limit", [(0.0, np.inf), (0.004, np.inf), (0.004, 5.0)])
def test_embedded_tendon_derivatives_match_finite_differences(patch_radius, limit):
    hand = box_finger((3, 3, 12))
    routed = hand.with_routing(flexor_routing(hand, patch_radius))
    sim = foamlab.Simulator(routed, max_tension=limit)
    x = sim.solve(np.array([0.3])).x
    e = sim._embedding
    a = sim.contraction_levels(np.array([0.45]))

    def terms(y, hess=False):
        g, h = np.zeros_like(y), np.zeros_like(sim._tendon_hess)
        E, _ = fem.embedded_tendon_terms(y, e.point_ptr, e.w_ptr, e.nodes, e.weights, sim._w_local, e.offsets,
                                         sim._union_ptr, sim._union_nodes, sim.rest_lengths, a, 1e5, g, h,
                                         hess, sim.max_tension)
        return E, g, h

    E, g, h = terms(x, True)
    nodes = sim._union_nodes
    block = h.reshape(3 * nodes.size, 3 * nodes.size)
    rng = np.random.default_rng(1)
    step = 1e-8
    for _ in range(6):
        k, c = int(rng.integers(nodes.size)), int(rng.integers(3))
        xp, xm = x.copy(), x.copy()
        xp[nodes[k], c] += step
        xm[nodes[k], c] -= step
        assert (terms(xp)[0] - terms(xm)[0]) / (2 * step) == pytest.approx(g[nodes[k], c], rel=1e-5, abs=1e-7)
        column = ((terms(xp)[1] - terms(xm)[1]) / (2 * step))[nodes].ravel()
        np.testing.assert_allclose(block[3 * k + c], column, rtol=1e-4, atol=1e-4 * np.abs(block).max())


def test_a_routing_survives_remeshing_rest_length_within_a_tenth_of_a_percent():
    lengths = [flexor_routing(box_finger(d)).rest_lengths()["flexor"] for d in ((2, 2, 8), (4, 4, 16))]
    assert abs(lengths[0] - lengths[1]) / lengths[1] < 1e-3
    straight = sum(np.linalg.norm(np.diff(np.array(FLEXOR_POINTS), axis=0), axis=1))
    assert lengths[1] == pytest.approx(straight, rel=1e-9)        # via points exactly where asked


def test_via_points_given_as_points_land_on_the_surface_and_as_nodes_on_the_node(four_finger):
    r = Routing.from_hand(four_finger)
    v = r.via_point((0.0, -0.0095, 0.03))
    point = r._rest_point(v)
    surface = r._trimesh()
    assert abs(surface.nearest.signed_distance(point[None])[0]) < 1e-9
    node = int(four_finger.tendons["finger2_flexor"][3])
    np.testing.assert_allclose(r._rest_point(r.via_point(node)), four_finger.nodes[node], atol=1e-15)
    with pytest.raises(ValueError, match="inside the foam"):
        interior = np.setdiff1d(np.arange(four_finger.n_nodes), four_finger.faces)[0]
        r.via_point(int(interior))


def test_a_patch_spreads_the_pull_over_nodes_within_its_radius():
    hand = box_finger((4, 4, 16))
    e = flexor_routing(hand, patch_radius=0.006).embedding()       # nodes 4-5 mm apart
    rest = e.points(hand.nodes)
    np.testing.assert_allclose(rest, np.array(FLEXOR_POINTS), atol=1e-12)   # rest positions kept
    for p in range(e.point_ptr[-1]):
        nodes = e.nodes[e.w_ptr[p]:e.w_ptr[p + 1]]
        w = e.weights[e.w_ptr[p]:e.w_ptr[p + 1]]
        assert w.sum() == pytest.approx(1.0) and (w > 0).all() and nodes.size >= 3
        assert np.linalg.norm(hand.nodes[nodes] - rest[p], axis=1).max() < 0.006


def test_a_via_point_under_the_skin_is_held_by_its_tetrahedron():
    hand = box_finger((3, 3, 12))
    r = Routing(hand.nodes, hand.faces, hand.tets)
    deep = r.via_point((0.0, 0.008, 0.05), depth=0.002)
    r.add_tendon("deep", [(0.0, 0.008, 0.075), deep, (0.0, 0.008, 0.004)])
    e = r.embedding()
    np.testing.assert_allclose(e.points(hand.nodes)[1], (0.002, 0.008, 0.05), atol=1e-12)
    assert e.w_ptr[2] - e.w_ptr[1] == 4
    with pytest.raises(ValueError, match="outside the foam"):
        r.add_tendon("too_deep", [(0.0, 0.008, 0.075), r.via_point((0.0, 0.008, 0.05), depth=0.03),
                                  (0.0, 0.008, 0.004)])
        r.embedding()


def test_a_geodesic_segment_follows_the_surface():
    hand = box_finger((3, 3, 12))
    r = Routing(hand.nodes, hand.faces, hand.tets)
    # from the front face around the corner to the side face: a straight stitch cuts the
    # corner through the foam, the geodesic goes round it on the skin
    ends = [(0.0, 0.004, 0.06), (0.004, 0.0, 0.02)]
    r.add_tendon("straight", ends)
    r.add_tendon("around", ends, segments="geodesic")
    lengths = r.rest_lengths()
    assert lengths["around"] > lengths["straight"] * 1.001
    y = r.embedding().points(hand.nodes, 1)
    surface = r._trimesh()
    assert np.abs(surface.nearest.signed_distance(y)).max() < 1e-9


def test_editing_with_undo_and_redo(four_finger):
    r = Routing.from_hand(four_finger)
    before = r.to_dict()
    r.move_via("finger3_flexor", 2, (0.022, -0.0095, 0.06))
    r.insert_via("finger3_flexor", 1, (0.022, -0.0095, 0.075))
    r.set_segment("finger3_flexor", 0, "geodesic")
    r.rename_tendon("finger3_flexor", "f3")
    r.delete_via("f3", 1)
    assert r.names.index("f3") == four_finger.tendon_names.index("finger3_flexor")   # order kept
    for _ in range(5):
        r.undo()
    assert r.to_dict() == before
    r.redo()
    assert r.route("finger3_flexor").via[2] != Routing.from_hand(four_finger).route("finger3_flexor").via[2]
    with pytest.raises(ValueError, match="nothing to redo"):
        r.redo(), r.redo(), r.redo(), r.redo(), r.redo()


@pytest.mark.parametrize("change, word", [
    (lambda r: r.add_tendon("x", [(0.0, 0.008, 0.07)]), "at least two"),
    (lambda r: r.add_tendon("x", [(0.0, 0.008, 0.07), (0.0, 0.0085, 0.0702)]), "closer than the spacing"),
    (lambda r: r.add_tendon("x", [(0.0, 0.008, 0.07), (0.0, 0.008, 0.03)], segments="wiggly"), "unknown segment"),
    (lambda r: r.add_tendon("x", [(0.0, 0.008, 0.07), (0.0, 0.008, 0.03)], patch_radius=3.0), "metres"),
    (lambda r: r.add_tendon("flexor", [(0.0, 0.008, 0.07), (0.0, 0.008, 0.03)]), "already a tendon"),
    (lambda r: r.add_tendon("x", [ViaPoint(0, (0.5, 0.6, 0.1)), (0.0, 0.008, 0.03)]), "off its triangle"),
    (lambda r: r.add_tendon("x", [ViaPoint(10 ** 6, (1, 0, 0)), (0.0, 0.008, 0.03)]), "not on this surface"),
    (lambda r: r.remove_tendon("nope"), "no tendon 'nope'"),
    (lambda r: r.delete_via("flexor", 0) or r.delete_via("flexor", 0) or r.delete_via("flexor", 0), "at least two"),
])
def test_bad_routings_are_refused_with_the_reason(change, word):
    hand = box_finger((2, 2, 8))
    r = flexor_routing(hand)
    with pytest.raises(ValueError, match=word):
        change(r)


def test_a_routing_that_leaves_the_body_or_pulls_on_the_pins_is_refused(four_finger):
    r = Routing.from_hand(four_finger)
    tip1 = four_finger.nodes[four_finger.fingertips["finger1"]].mean(axis=0)
    tip4 = four_finger.nodes[four_finger.fingertips["finger4"]].mean(axis=0)
    r.add_tendon("across", [tip1, tip4])
    with pytest.raises(ValueError, match="leaves the body"):
        four_finger.with_routing(r)
    r.undo()
    exit_node = int(four_finger.tendons["finger2_flexor"][-1])
    on_surface = np.intersect1d(four_finger.pins, four_finger.faces)
    base = on_surface[np.argmin(np.linalg.norm(four_finger.nodes[on_surface] - four_finger.nodes[exit_node], axis=1))]
    r.add_tendon("on_pins", [int(base), four_finger.tendons["finger2_flexor"][-3]])
    with pytest.raises(ValueError, match="pinned base"):
        four_finger.with_routing(r)


def test_a_routed_hand_saves_and_loads_with_its_routing(tmp_path):
    hand = box_finger((3, 3, 12))
    routed = hand.with_routing(flexor_routing(hand, patch_radius=0.003)).with_max_tension(8.0)
    routed.save(tmp_path / "routed")
    header = json.loads((tmp_path / "routed.json").read_text())
    assert header["version"] == 3 and "routing" in header
    again = foamlab.Hand.load(tmp_path / "routed")
    assert again.digest() == routed.digest() != hand.digest()
    assert again.differences(routed) == []
    res = foamlab.Simulator(again).solve(np.array([0.6]))
    np.testing.assert_allclose(res.fingertips, foamlab.Simulator(routed).solve(np.array([0.6])).fingertips, atol=1e-12)
    assert res.tendon_tensions[0] <= 8.0 + 1e-9


def test_the_view_draws_tendons_through_their_points(tmp_path):
    hand = box_finger((3, 3, 12))
    routed = hand.with_routing(flexor_routing(hand, patch_radius=0.003))
    scene = foamlab.view.scene.HandScene(routed)
    sent = []
    scene.view.send = lambda content, buffers=None: sent.append(buffers)
    res = foamlab.Simulator(routed).solve(np.array([0.5]))
    scene.update(res)
    positions = np.frombuffer(sent[-1][0], np.float32).reshape(-1, 3)
    layer = scene.view.layers[0]
    tendon_vertices = np.frombuffer(layer["tendon_nodes"], np.uint32)
    np.testing.assert_allclose(positions[tendon_vertices], routed.embedding().points(res.x), atol=1e-6)
    assert "<html" in scene.save_html(tmp_path / "routed.html", frames=[res]).read_text()[:200].lower()


def test_a_straight_preset_runs_up_the_chosen_side_and_bends_the_finger_that_way(four_finger):
    r = Routing.from_hand(four_finger)
    tip = four_finger.rest_fingertips()[1]
    r.add_straight_tendon("front", tip - [0, 0, 0.004], tip - [0, 0, 0.07], side=(0, 1, 0), patch_radius=0.003)
    rest = r.positions("front")
    assert (rest[:, 1] > tip[1]).all(), "every via point on the +y side of finger 2"
    routed = four_finger.with_routing(r)
    res = foamlab.Simulator(routed).solve({"front": 0.5})
    assert res.converged
    assert res.fingertip("finger2")[1] - tip[1] > 0.01          # bent toward +y
    with pytest.raises(ValueError, match="no surface"):
        r.add_straight_tendon("nowhere", tip + [0.2, 0, 0], tip + [0.2, 0, -0.05], side=(0, 1, 0))


def test_a_routing_transferred_to_a_finer_mesh_keeps_its_design():
    coarse, fine = box_finger((2, 2, 8)), box_finger((4, 4, 16))
    r = flexor_routing(coarse, patch_radius=0.004)
    r.set_tendon("flexor", max_contraction=0.4)
    moved = r.transfer(fine)
    assert moved.route("flexor").patch_radius == 0.004 and moved.route("flexor").max_contraction == 0.4
    assert moved.rest_lengths()["flexor"] == pytest.approx(r.rest_lengths()["flexor"], rel=1e-9)
    np.testing.assert_allclose(moved.positions("flexor"), r.positions("flexor"), atol=1e-12)
    with pytest.raises(ValueError, match="transfer to a Hand"):
        r.transfer("a mesh")


def test_copy_tendon_rotates_and_refuses_a_reflection(four_finger):
    r = Routing.from_hand(four_finger)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])    # finger1 -> finger2
    r.copy_tendon("finger1_flexor", "finger2_flexor_copy", np.zeros(3), quarter)
    lengths = r.rest_lengths()
    assert lengths["finger2_flexor_copy"] == pytest.approx(lengths["finger1_flexor"], rel=0.05)
    assert np.all(r.positions("finger2_flexor_copy")[:3, 1] > 0.015), "on finger 2 (at +y)"
    with pytest.raises(ValueError, match="rotation matrix"):
        r.copy_tendon("finger1_flexor", "mirror", np.zeros(3), np.diag([1.0, 1.0, -1.0]))


def test_from_hand_refuses_what_is_no_hand():
    with pytest.raises(TypeError, match="hand must be a foamlab.Hand, got NoneType"):
        Routing.from_hand(None)


def _rigidly_moved(nodes, angle=0.9):
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    t = np.array([0.01, -0.02, 0.03])
    return nodes @ R.T + t, R, t


@pytest.mark.parametrize("model", PATCH_MODELS)
def test_patched_via_points_move_with_the_skin_only_when_affine(model):
    hand = box_finger((4, 4, 16))
    e = flexor_routing(hand, patch_radius=0.006).with_patch_model(model).embedding()
    rest = e.points(hand.nodes)
    np.testing.assert_allclose(rest, np.array(FLEXOR_POINTS), atol=1e-9)       # both keep the rest points
    moved, R, t = _rigidly_moved(hand.nodes)
    drift = np.linalg.norm(e.points(moved) - (rest @ R.T + t), axis=1).max()
    if model == "affine":
        assert drift < 1e-9 and np.abs(e.offsets).max() < 1e-9 and e.weights.min() >= 0
        np.testing.assert_allclose(e.lengths(moved), e.lengths(hand.nodes), atol=1e-12)
    else:
        assert drift > 1e-4            # the rest offset stays where it was in space


def test_the_patch_model_is_saved_and_files_before_it_keep_the_offset_model(tmp_path):
    hand = box_finger((3, 3, 12))
    r = flexor_routing(hand, patch_radius=0.005)
    assert r.patch_model == "affine" and r.to_dict()["patch_model"] == "affine"
    legacy = r.with_patch_model("offset").to_dict()
    assert "patch_model" not in legacy                  # as such files were: the same digests
    assert Routing.from_dict(legacy, hand.nodes, hand.faces, hand.tets).patch_model == "offset"
    assert r.transfer(box_finger((4, 4, 16))).patch_model == "affine" and r.copy().patch_model == "affine"
    saved = hand.with_routing(r).save(tmp_path / "finger.json")
    assert foamlab.Hand.load(saved).routing.patch_model == "affine"
    with pytest.raises(ValueError, match="patch_model must be one of"):
        r.with_patch_model("rigid")
    with pytest.raises(ValueError, match="patch_model 'rigid' is not one of"):
        Routing.from_dict({**r.to_dict(), "patch_model": "rigid"}, hand.nodes, hand.faces, hand.tets)


def test_the_embedding_is_computed_once_per_design_and_copies_share_the_mesh_caches():
    hand = foamlab.hands.four_finger()
    r = Routing.from_hand(hand)
    first = r.embedding()
    assert r.embedding() is first and r.copy().embedding() is first
    assert hand.with_routing(r).embedding() is first            # the hand reads the routing's
    r.set_tendon(r.names[0], patch_radius=0.003)                # an edit embeds afresh
    changed = r.embedding()
    assert changed is not first
    twin = r.copy()
    twin.move_via(r.names[0], 1, r.positions(r.names[0])[1] + [0.0, 0.0, 0.001])
    assert twin.embedding() is not changed and r.embedding() is changed
    assert twin._mesh_caches is r._mesh_caches                  # surface, patches, gaps: shared
    fresh = Routing.from_dict(twin.to_dict(), hand.nodes, hand.faces, hand.tets)
    for field in ("point_ptr", "w_ptr", "nodes", "weights", "offsets"):
        np.testing.assert_array_equal(getattr(twin.embedding(), field), getattr(fresh.embedding(), field))
