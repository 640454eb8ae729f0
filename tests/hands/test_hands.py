"""More hands (issue 13): smooth SDF surfaces, the anthropomorphic hand, skin routing,
opposition, and the adaptive load continuation that the hand's large poses need."""
import numpy as np
import pytest
import trimesh

import foamlab
from foamlab.hands.builders import BUILDERS, anthropomorphic
from foamlab import hands
from foamlab.hands import surfaces
from foamlab.model.routing import Routing
from foamlab.design.workspace import opposition


# ------------------------------------------------------------------ SDF surfaces
def test_relaxed_surface_has_good_triangles_and_keeps_its_flat_face():
    rod = surfaces.finger((0.0, 0.0, -0.01), (0, 0, 1), (0.03, 0.02, 0.015), (0.008, 0.006))
    shape = surfaces.cut_below(surfaces.smooth_union([rod, surfaces.sphere((0, 0, 0), 0.012)], 0.004), 0.0)
    bounds = [(-0.02, -0.02, -0.001), (0.02, 0.02, 0.06)]
    relaxed = surfaces.surface_from_sdf(shape, bounds, 0.004)
    raw = surfaces.surface_from_sdf(shape, bounds, 0.004, iterations=0)
    assert relaxed.is_watertight and relaxed.is_winding_consistent
    worst = lambda m: np.degrees(np.percentile(m.face_angles.min(axis=1), 1))
    assert worst(relaxed) > 22 and worst(relaxed) > worst(raw) + 2
    shipped = trimesh.load(hands.DATA_DIR / "anthropomorphic.stl")    # marching tets alone: 17.6, 0.2 deg
    assert worst(shipped) > 25 and np.degrees(shipped.face_angles.min()) > 5
    flat = np.abs(relaxed.vertices[:, 2]) < 1e-9
    assert flat.sum() >= 6 and relaxed.bounds[0, 2] > -1e-9      # the cut stays a flat face
    # the relaxed vertices lie on the shape (projected: the SDF is ~0 there; those kept by
    # the crease sit where marching tetrahedra put them, within a fraction of an edge)
    d = np.abs([shape(*p) for p in relaxed.vertices])
    assert np.median(d) < 2e-5 and d.max() < 0.2 * 0.004


def test_surface_from_sdf_refuses_bad_input():
    ball = surfaces.sphere((0, 0, 0), 0.01)
    with pytest.raises(ValueError, match="bounds must be two corners"):
        surfaces.surface_from_sdf(ball, [(0, 0, 0), (-1, 1, 1)], 0.004)
    with pytest.raises(ValueError, match="edge_length must be a positive"):
        surfaces.surface_from_sdf(ball, [(-0.02,) * 3, (0.02,) * 3], 0.0)
    with pytest.raises(ValueError, match="no inside"):
        surfaces.surface_from_sdf(ball, [(0.05,) * 3, (0.08,) * 3], 0.004)


# ------------------------------------------------------------------ the anthropomorphic hand
@pytest.fixture(scope="module")
def anthro():
    return hands.anthropomorphic()


@pytest.fixture(scope="module")
def anthro_sim(anthro):
    return foamlab.Simulator(anthro)


def test_anthropomorphic_hand_is_shipped_as_the_issue_asks(anthro):
    assert "anthropomorphic" in hands.available() and hands.get("anthropomorphic").digest() == anthro.digest()
    assert anthro.fingertip_names == ["thumb", "index", "middle", "ring", "little"]
    assert 1500 <= anthro.n_nodes <= 3000 and 14 <= anthro.n_tendons <= 18
    assert np.all(anthro.nodes[anthro.pins, 2] < 1e-6) and len(anthro.pins) > 20     # the wrist
    for name in ("index", "middle", "ring", "little"):
        assert f"{name}_flexor" in anthro.tendon_names and f"{name}_extensor" in anthro.tendon_names
    assert {"thumb_flexor", "thumb_opponens", "thumb_adductor"} <= set(anthro.tendon_names)
    assert anthro.routing is not None                   # tendons are a routing design, not node lists
    from foamlab.model import anatomy
    frames = anatomy.finger_frames(anthro)
    assert set(frames) == set(anthro.fingertip_names) and frames["index"].source == "hand file"
    surface = trimesh.load(hands.DATA_DIR / "anthropomorphic.stl")
    assert surface.is_watertight and abs(surface.volume - anthro.volume) < 0.03 * anthro.volume


def test_the_shipped_anthropomorphic_hand_rebuilds_to_float_rounding(anthro):
    """Same tets, pins, tendon nodes, fingertips, via faces; numbers within 1e-12 (bit for
    bit on the machine that built it; other CPUs round a few last bits differently)."""
    assert anthropomorphic.build().differences(anthro, atol=1e-12) == []


def test_each_finger_tendon_moves_its_own_finger(anthro, anthro_sim):
    rest = anthro_sim.solve(np.zeros(anthro.n_tendons)).fingertips
    for finger in ("index", "little", "thumb"):
        a = np.zeros(anthro.n_tendons)
        a[anthro.tendon_names.index(f"{finger}_flexor")] = 0.6
        res = anthro_sim.solve(a)
        moved = np.linalg.norm(res.fingertips - rest, axis=1)
        own = anthro.fingertip_names.index(finger)
        assert res.converged and moved[own] > 0.02 and moved[own] > 4 * np.delete(moved, own).max()


def test_thumb_opposes_every_finger(anthro_sim):
    """The Kapandji-style check of the issue: for each finger, activations of the thumb's
    and that finger's tendons bring the two tips within 5 mm, re-simulated from rest."""
    names = anthro_sim.hand.tendon_names
    found = opposition(anthro_sim)
    assert set(found) == {"index", "middle", "ring", "little"}
    for finger, approach in found.items():
        assert approach.refined and approach.distance <= 5e-3, approach.message
        assert approach.touch                      # the foam of the two tips overlaps
        used = {names[i] for i in np.nonzero(approach.activations)[0]}
        assert all(n.startswith(("thumb_", f"{finger}_")) for n in used)
        tips = anthro_sim.solve(approach.activations).fingertips
        thumb, other = tips[0], tips[anthro_sim.hand.fingertip_names.index(finger)]
        assert abs(np.linalg.norm(thumb - other) - approach.distance) < 1e-6


def test_opposition_refuses_what_it_cannot_do(anthro_sim):
    with pytest.raises(ValueError, match="no fingertip 'pollex'"):
        opposition(anthro_sim, thumb="pollex")
    with pytest.raises(ValueError, match="not fingertips other than the thumb"):
        opposition(anthro_sim, ["thumb"])


# ------------------------------------------------------------------ skin routing
def test_skin_tendon_follows_a_polyline_and_checks_its_sides(four_finger):
    r = Routing.from_hand(four_finger)
    tip = four_finger.rest_fingertips()[1]
    path = [tip - [0, 0, 0.004], tip - [0, 0, 0.075], (0.0, 0.005, 0.02)]
    r.add_skin_tendon("long", path, side=[(0, -1, 0), (0, -1, 0), (0, 0, 1)], spacing=0.01)
    points = r.positions("long")
    assert np.linalg.norm(points[0] - path[0]) < 0.01 and abs(points[-1][2] - 0.02) < 1e-3
    assert np.all(np.linalg.norm(np.diff(points, axis=0), axis=1) >= 2e-3)
    with pytest.raises(ValueError, match="one side for all waypoints or one per waypoint"):
        r.add_skin_tendon("bad", path, side=[(0, 1, 0)] * 2)
    with pytest.raises(ValueError, match="no surface on the"):
        r.add_skin_tendon("air", [(0.0, 0.0, 0.3), (0.0, 0.0, 0.4)], side=(0, 0, 1))
    with pytest.raises(ValueError, match="non-zero direction"):
        r.add_skin_tendon("bad", path, side=(0, 0, 0))


# ------------------------------------------------------------------ solver
def test_adaptive_continuation_keeps_its_progress(anthro, anthro_sim):
    """A pose that Newton from rest cannot reach within max_iter converges by load
    continuation, and a stage that fails is retried at half the step from where the
    walk got to rather than from the start."""
    a = np.random.default_rng(0).uniform(0, 1, (10, anthro.n_tendons))[9]   # the hardest of ten
    plain = anthro_sim.copy()
    plain.soft_start_force = None             # with the soft start this pose needs no continuation
    res = plain.solve(a)
    assert res.converged and res.continuation_stages >= 2
    assert "load continuation" in res.message
    soft = anthro_sim.solve(a)
    assert soft.converged and soft.continuation_stages == 1 and "soft start" in soft.message
    np.testing.assert_allclose(res.fingertips, soft.fingertips, atol=1e-5)


def test_non_manifold_surface_gets_its_own_message():
    a = trimesh.creation.box((0.01, 0.01, 0.01))
    b = trimesh.creation.box((0.01, 0.01, 0.01))
    b.apply_translation((0.01, 0.01, 0.0))                  # the two boxes share one edge
    both = trimesh.util.concatenate([a, b])
    with pytest.raises(ValueError, match="not a manifold: .* shared by more than two faces"):
        foamlab.hands.meshing.check_surface(both)


# ------------------------------------------------------------------ every hand works everywhere
@pytest.mark.parametrize("name", ["anthropomorphic", "gripper", "three_finger"])
def test_every_hand_works_everywhere(name, tmp_path):
    """Sliders and view (03), datasets and learners (05), a glove mapping (06) and the
    studio (07) for each shipped hand: its tendon count drives every widget."""
    from foamlab.ik import datasets, learners
    from foamlab.view import live, scene as viz
    from foamlab.lab.mapping import GloveMapping
    from foamlab.lab.operator import synthetic_session
    from foamlab.design.studio import RoutingStudio

    hand = hands.get(name)
    n = hand.n_tendons
    sim = foamlab.Simulator(hand)
    scene = viz.HandScene(hand)
    panel = live.TendonPanel(sim, scene)
    assert len(panel.sliders) == n
    panel.sliders[0].value = 0.3
    res = panel.live.wait()
    assert res.converged and res.activations[0] == 0.3
    ds = datasets.generate(hand, 12, seed=0, high=0.5, progress=False)
    assert ds.n_unconverged == 0 and ds.activations.shape == (12, n)
    for learner in (learners.NearestNeighbor(), learners.Ridge()):
        assert learner.fit(ds.fingertips, ds.activations).predict(ds.fingertips[:3]).shape == (3, n)
    session = synthetic_session(tmp_path / "glove.sqlite", hand.tendon_names, repetitions=2)
    d = session.arrays()
    mapping = GloveMapping().fit(d["angles"], d["activations"], d["pose_id"])
    assert mapping.predict(d["angles"][:2]).shape == (2, n)
    assert "SYNTHETIC" in session.metadata["source"]
    studio = RoutingStudio(hand)
    assert len(studio.sliders) == n and set(studio.frames) == set(hand.fingertip_names)


def test_gripper_closes_on_a_grasp():
    sim = foamlab.Simulator(hands.gripper())
    names = sim.hand.tendon_names
    rest = sim.solve(np.zeros(4)).fingertips
    # the tips meet at 0.5 (affine patches; beyond, with no contact model, they pass each other)
    grasp = sim.solve({"left_flexor": 0.5, "right_flexor": 0.5}).fingertips
    assert np.linalg.norm(rest[0] - rest[1]) > 0.03 and np.linalg.norm(grasp[0] - grasp[1]) < 0.005
    assert names == ["left_flexor", "left_extensor", "right_flexor", "right_extensor"]


def test_tendon_groups_follow_the_fingers(anthro_sim):
    """Warm starts of a dataset patch each finger from its own nearest poses: the groups
    must be the fingers (one slack tendon or the palm's shared motion merged all 17
    tendons into one group before, and 66 of 80 poses were then solved from rest)."""
    from foamlab.sim.warmstart import tendon_groups

    groups, weights = tendon_groups(anthro_sim)
    names = anthro_sim.hand.tendon_names
    by_finger = sorted(sorted({names[t].split("_")[0] for t in g}) for g in groups)
    assert by_finger == [["index"], ["little"], ["middle"], ["ring"], ["thumb"]]
    assert weights.shape == (anthro_sim.n_nodes, 5) and np.allclose(weights.sum(axis=1), 1)


# ------------------------------------------------------------------ your own surface
def _scan_mm():
    scan = trimesh.load(hands.DATA_DIR / "anthropomorphic.stl")
    scan.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    scan.apply_scale(1000.0)
    return scan


def test_from_surface_repairs_orients_and_routes(tmp_path):
    scan = _scan_mm()
    holed = trimesh.Trimesh(scan.vertices, scan.faces[1:])
    path = tmp_path / "scan.stl"
    holed.export(path)
    hand = hands.from_surface(path, wrist=((0, 0, 0), (0, -1, 0)), palm_normal=(0, 0, 1), scale=1e-3,
                              fingertips={"index": (34, -156, -1), "little": (-40, -139, -2)})
    assert "filled 1 hole(s) (3 boundary edges)" in hand.metadata["repairs"]     # (and the STL's
    assert hand.metadata["repairs"][0].startswith("merged")                      # per-face vertices)
    assert hand.nodes[:, 2].min() > -1e-9 and np.all(hand.nodes[hand.pins, 2] < 1e-6)
    assert hand.tendon_names == ["index_flexor", "index_extensor", "little_flexor", "little_extensor"]
    # oriented: the index tip is where the anthropomorphic hand has it, in metres
    np.testing.assert_allclose(hand.rest_fingertips()[0], hands.anthropomorphic().rest_fingertips()[1], atol=4e-3)
    flexed = foamlab.Simulator(hand).solve({"index_flexor": 0.5})
    assert flexed.converged and np.linalg.norm(flexed.fingertip("index") - hand.rest_fingertips()[0]) > 0.008
    # a forearm below the wrist plane is cut off and capped
    low = hands.from_surface(scan, wrist=((0, -40, 0), (0, -1, 0)), palm_normal=(0, 0, 1), scale=1e-3,
                             fingertips={"middle": (12, -168, 0)})
    assert any(r.startswith("cut off everything below the wrist plane") for r in low.metadata["repairs"])
    assert low.nodes[:, 2].max() < 0.135


def test_from_surface_refuses_what_it_cannot_repair(tmp_path):
    scan = _scan_mm()
    ok = dict(wrist=((0, 0, 0), (0, -1, 0)), palm_normal=(0, 0, 1), scale=1e-3, fingertips={"index": (34, -156, -1)})
    with pytest.raises(ValueError, match="larger than max_hole_edges"):
        hands.from_surface(trimesh.Trimesh(scan.vertices, scan.faces[200:]), **ok)
    two = trimesh.util.concatenate([scan, trimesh.creation.icosphere(radius=5.0).apply_translation((200, 0, 0))])
    with pytest.raises(ValueError, match="2 separate pieces"):
        hands.from_surface(two, **ok)
    (tmp_path / "hand.step").write_text("not a mesh")
    with pytest.raises(ValueError, match="STL, OBJ, PLY or OFF"):
        hands.from_surface(tmp_path / "hand.step", **ok)
    with pytest.raises(ValueError, match="not on the surface"):
        hands.from_surface(scan, **{**ok, "fingertips": {"index": (34, -156, 60)}})
    with pytest.raises(ValueError, match="parallel to the wrist normal"):
        hands.from_surface(scan, **{**ok, "palm_normal": (0, 1, 0)})
    with pytest.raises(ValueError, match="nothing of the surface lies above the wrist plane"):
        hands.from_surface(scan, **{**ok, "wrist": ((0, 0, 0), (0, 1, 0))})


@pytest.mark.parametrize("name", ["gripper", "three_finger"])
def test_shipped_procedural_hands_rebuild_to_float_rounding(name):
    assert BUILDERS[name].build().differences(hands.get(name), atol=1e-12) == []


@pytest.mark.parametrize("name", ["gripper", "three_finger", "anthropomorphic"])
def test_the_sdf_surfaces_are_the_shipped_surfaces(name):
    """The SDF and its relaxation still make the surface the shipped hand was meshed from:
    the same triangles, every vertex within 1e-14 m (float rounding is about 1e-17)."""
    made = BUILDERS[name].surface(hands.get(name).metadata["edge_length"])
    shipped = hands.shipped_surface(name)
    assert np.array_equal(made.faces, shipped.faces)
    assert np.abs(made.vertices - shipped.vertices).max() < 1e-14
    skin = np.unique(hands.get(name).faces)             # TetGen kept them: the skin's own nodes
    assert len(skin) >= len(shipped.vertices)


def test_a_surface_is_replaced_by_the_shipped_one_only_when_it_is_the_same():
    shipped = hands.shipped_surface("gripper")
    rounded = trimesh.Trimesh(shipped.vertices * (1 + 1e-15), shipped.faces, process=False)
    assert np.array_equal(hands.reproducible_surface("gripper", rounded).vertices, shipped.vertices)
    moved = shipped.vertices.copy()
    moved[7] += 1e-6
    changed = trimesh.Trimesh(moved, shipped.faces, process=False)
    assert hands.reproducible_surface("gripper", changed) is changed
    other = trimesh.creation.icosphere()
    assert hands.reproducible_surface("gripper", other) is other
    assert hands.reproducible_surface("my_hand", rounded) is rounded     # nothing shipped by that name


def test_build_hands_cli_writes_hand_and_surface(tmp_path, capsys, caplog):
    import logging

    from foamlab.hands import build as build_hands

    build_hands.main(["--hand", "gripper", "--out", str(tmp_path / "g.json")])
    assert f"-> {tmp_path / 'g.json'}" in capsys.readouterr().out       # the command line shows it
    assert foamlab.Hand.load(tmp_path / "g.json").differences(hands.gripper(), atol=1e-12) == []
    assert trimesh.load(tmp_path / "g.stl").is_watertight
    with np.load(tmp_path / "g_surface.npz") as exact:
        assert np.array_equal(exact["vertices"], hands.shipped_surface("gripper").vertices)
    written = (tmp_path / "g.json").read_bytes()
    (tmp_path / "g.json").write_bytes(written.replace(b'"name": "gripper"', b'"name": "kept"'))
    build_hands.main(["--hand", "gripper", "--out", str(tmp_path / "g.json")])
    assert "kept that file" in capsys.readouterr().out
    with caplog.at_level(logging.INFO, logger="foamlab.hands.build"):   # the library logs, prints nothing
        build_hands.build("gripper", tmp_path / "g.json")
    assert "kept that file" in caplog.text and capsys.readouterr().out == ""
    assert foamlab.Hand.load(tmp_path / "g.json").metadata["name"] == "kept"     # not rewritten
    with pytest.raises(SystemExit):
        build_hands.main(["--hand", "all", "--out", str(tmp_path / "x.json")])


def test_a_routed_hand_goes_to_dask_workers(monkeypatch):
    """Datasets of a hand with a routing run on several workers: the hand (and its
    routing, whose geodesic solver cannot be pickled) travels to them."""
    import pickle

    from foamlab.ik import datasets

    hand = hands.gripper()
    foamlab.Simulator(hand)                                  # builds the geodesic embedding
    again = pickle.loads(pickle.dumps(hand))
    assert again.digest() == hand.digest()
    monkeypatch.setattr(datasets, "SMALL_JOB", 0)            # a cluster even for 4 poses
    serial = datasets.generate(hand, 4, seed=5, high=0.3, chunk_size=2, progress=False)
    parallel = datasets.generate(hand, 4, seed=5, high=0.3, chunk_size=2, n_workers=2, progress=False)
    np.testing.assert_allclose(parallel.fingertips, serial.fingertips, atol=1e-7)
    assert parallel.metadata["workers"] == 2 and parallel.n_unconverged == 0


def test_the_shipped_patches_are_the_offset_model_and_affine_ones_match_tendons_without_patches(anthro):
    """foamlab.model.routing: the offset model's rest offsets do not turn with the fingers; with
    affine patches the fingertips lie where the same tendons without patches put them."""
    assert anthro.routing.patch_model == anthropomorphic.PATCH_MODEL == "offset"
    assert hands.gripper().routing.patch_model == hands.three_finger().routing.patch_model == "affine"
    affine = anthro.routing.with_patch_model("affine")
    bare = affine.copy()
    for name in bare.names:
        bare.set_tendon(name, patch_radius=0.0)
    a = np.full(anthro.n_tendons, 0.3)
    tips = {label: foamlab.Simulator(anthro.with_routing(r)).solve(a).fingertips
            for label, r in (("offset", anthro.routing), ("affine", affine), ("bare", bare))}
    off = np.linalg.norm(tips["offset"] - tips["bare"], axis=1).mean()
    aff = np.linalg.norm(tips["affine"] - tips["bare"], axis=1).mean()
    assert aff < 0.5e-3 and off > 5e-3
