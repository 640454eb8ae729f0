"""foamlab.fabrication: moulds, foam, servo sizing, sewing templates, bill of materials,
mesh quality and refinement, and their command line."""
import json
import math
import subprocess
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import manifold3d as mf
import numpy as np
import pytest
import trimesh

import foamlab
from foamlab.fabrication import (FLEXFOAM_IT_X, SERVOS, FoamProduct, MouldError, bill_of_materials,
                                 force_limit_effect, foam_to_mix, limited_simulator, mould, quality_report,
                                 refinement_study, sewing_guide, size_servo, sizing_table, tendon_demands,
                                 tendon_fingers)
from foamlab.fabrication.__main__ import main as cli

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------------- moulds
def _check_mould(m, hand_volume, folder):
    """The checks every mould must pass, partly independent of mould()'s own."""
    assert abs(m.hand_volume - hand_volume) <= 1e-6 * hand_volume      # (an STL file holds float32)
    assert abs(m.cavity_error) < 0.01 and m.shape_mismatch < 0.01 * hand_volume
    assert [p.name for p in m.parts] == ["lower", "upper"]
    paths = m.export(folder)
    for part, path in zip(m.parts, paths):
        assert part.watertight and part.manifold
        back = trimesh.load(path)                              # what a slicer reads: mm, vertices by value
        assert back.is_watertight and back.is_winding_consistent and back.is_volume
        assert np.allclose(back.extents, part.print_extents * 1e3, atol=1e-3)
        assert back.bounds[0][2] >= -1e-6                       # on the bed
        assert abs(back.volume * 1e-9 - part.volume) < 1e-6 * part.volume + 1e-12
    # independently: block - parts - channels - key gaps is the cavity
    R = m.pull_direction
    corners = np.vstack([p.mesh.vertices for p in m.parts])
    basis = np.linalg.svd(np.eye(3) - np.outer(R, R))[0][:, :2]
    frame = np.column_stack([basis, R])
    ext = np.ptp(corners @ frame, axis=0)
    block = float(np.prod(ext))
    gaps = len(m.keys) * 2 / 3 * math.pi * ((m.key_radius + m.clearance) ** 3 - m.key_radius ** 3)
    cavity = block - sum(p.volume for p in m.parts) - m.channel_volume - gaps
    assert abs(cavity - hand_volume) < 0.01 * hand_volume, (cavity, hand_volume)
    report = json.loads((Path(folder) / "mould.json").read_text())
    assert report["format"] == "foamlab-mould-report" and abs(report["cavity_error"]) < 0.01
    return report


#: the shipped hands a two-part mould casts without undercut; the procedural hands with
#: narrower joints have undercuts above every joint neck (a two-part mould of them is made
#: and says so, see the test below; a multi-part mould is an issue of its own)
TWO_PART = ["four_finger"]


@pytest.mark.parametrize("name", ["gripper", "three_finger"])
def test_a_mould_with_undercuts_says_so(name):
    m = mould(foamlab.hands.get(name))
    assert m.undercut_area > 1e-3 * m.surface_area
    assert any("undercut" in note for note in m.notes)


@pytest.mark.parametrize("name", TWO_PART)
def test_mould_of_every_shipped_hand_is_printable_and_holds_the_hand(name, tmp_path):
    hand = foamlab.hands.get(name)
    m = mould(hand)
    report = _check_mould(m, hand.volume, tmp_path)
    assert m.undercut_area < 1e-3 * m.surface_area
    assert m.pour is not None and len(m.keys) == 4 and m.wrist is not None and m.fits_bed
    if name == "four_finger":
        assert np.allclose(m.pull_direction, [0, 0, 1])        # fingers up: no undercut
        assert 0 < m.parting_point[2] < 0.020                   # through the palm, its widest section
        tips = hand.rest_fingertips()
        vents = np.array([v["point"] for v in m.vents])
        for tip in tips:                                        # a vent over every fingertip
            assert np.linalg.norm(vents[:, :2] - tip[:2], axis=1).min() < 0.006
        assert m.pour["point"][2] == pytest.approx(0.020, abs=1e-6)      # into the palm, from above
        assert np.linalg.norm(m.pour["point"][:2]) < 0.012
        assert report["hand_volume_cm3"] == pytest.approx(167.12, abs=0.01)
        scene = m.preview(hand)                                 # the hand and both parts in the 3D view
        assert [layer["id"] for layer in scene.view.layers] == ["foamlab", "mould_lower", "mould_upper"]
        assert {mk["name"] for mk in scene.view.markers} == {"pour", "vents"}


def _two_finger_surface():
    palm = mf.Manifold.cube((0.05, 0.03, 0.015)).translate((-0.025, -0.015, 0))
    f1 = (mf.Manifold.cylinder(0.05, 0.007, 0.006, 24).translate((-0.012, 0, 0.01))
          + mf.Manifold.sphere(0.006, 24).translate((-0.012, 0, 0.06)))
    f2 = (mf.Manifold.cylinder(0.045, 0.007, 0.006, 24) + mf.Manifold.sphere(0.006, 24).translate((0, 0, 0.045))
          ).rotate((0, -20, 0)).translate((0.012, 0, 0.01))
    mesh = (palm + f1 + f2).to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts))


def test_mould_of_a_hand_the_test_builds_from_its_own_surface(tmp_path):
    surface = _two_finger_surface()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                         # slivers on the curved fingers
        nodes, tets, _ = foamlab.hands.meshing.tetrahedralize(surface, max_volume=surface.volume / 1500)
    hand = foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(nodes[:, 2] < 1e-7)[0],
                                    metadata={"name": "two_round_fingers"})
    m = mould(hand)
    _check_mould(m, hand.volume, tmp_path / "hand")
    assert m.undercut_area < 1e-3 * m.surface_area and m.wrist is not None
    # the same surface as a file in millimetres, moulded directly
    mm = surface.copy()
    mm.apply_scale(1000)
    mm.export(tmp_path / "two_fingers_mm.stl")
    m2 = mould(tmp_path / "two_fingers_mm.stl", scale=1e-3, keys=3)
    _check_mould(m2, surface.volume, tmp_path / "surface")
    assert m2.wrist is None and len(m2.keys) == 3


def test_a_given_parting_plane_and_an_undercut_are_reported():
    box = trimesh.creation.box((0.03, 0.02, 0.02))
    m = mould(box, parting=((0, 0, 1), (0, 0, 0.005)))
    assert m.parting_point[2] == pytest.approx(0.005, abs=1e-6) and m.undercut_area == 0
    # an L-shaped part pulled the wrong way has undercuts, and the notes say so
    ell = trimesh.boolean.union([trimesh.creation.box((0.04, 0.01, 0.01)),
                                 trimesh.creation.box((0.01, 0.01, 0.03)).apply_translation((0.015, 0, 0.01))],
                                engine="manifold")
    bad = mould(ell, parting=((1, 0, 0), (0.0, 0, 0)))
    good = mould(ell)
    assert bad.undercut_area > 0 and any("undercut" in n for n in bad.notes)
    assert good.undercut_area == 0


def test_mould_refuses_bad_input_with_clear_messages(tmp_path):
    box = trimesh.creation.box((0.03, 0.03, 0.03))
    with pytest.raises(ValueError, match="wall must be a positive number"):
        mould(box, wall=-0.01)
    with pytest.raises(ValueError, match="keys must be a whole number"):
        mould(box, keys="four")
    with pytest.raises(ValueError, match="clearance"):
        mould(box, clearance=0.01)
    with pytest.raises(MouldError, match="thicker wall"):
        mould(box, wall=0.004, parting=(0, 0, 1))
    with pytest.raises(MouldError, match="must cut the hand"):
        mould(box, parting=((0, 0, 1), (0, 0, 0.5)))
    with pytest.raises(ValueError, match="parting must be"):
        mould(box, parting=(0, 0, 0))
    with pytest.raises(ValueError, match="parting must be"):
        mould(box, parting="x")
    open_box = trimesh.creation.box((0.03, 0.03, 0.03))
    open_box.update_faces(np.arange(len(open_box.faces)) > 0)
    with pytest.raises(ValueError, match="not watertight"):
        mould(open_box)
    with pytest.raises(ValueError, match="scale=0.001"):
        mould(trimesh.creation.box((30.0, 30.0, 30.0)))
    with pytest.raises(ValueError, match="unknown hand"):
        mould("no_such_hand")
    with pytest.warns(UserWarning, match="does NOT fit"):
        m = mould(box, bed=(0.04, 0.04, 0.04))
    assert m.fits_bed is False and all("does NOT fit" in p.bed_message for p in m.parts)


def test_mould_command_line_writes_stl_parts_and_a_report(tmp_path):
    out = tmp_path / "mould"
    done = subprocess.run([sys.executable, "-m", "foamlab", "fabricate", "mould", "--hand", "four_finger",
                           "--out", str(out)], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["mould.json", "mould_lower.stl", "mould_upper.stl"]
    report = json.loads((out / "mould.json").read_text())
    assert abs(report["cavity_error"]) < 0.01 and all(p["watertight"] and p["fits_bed"] for p in report["parts"])
    assert trimesh.load(out / "mould_upper.stl").is_watertight
    bad = subprocess.run([sys.executable, "-m", "foamlab", "fabricate", "mould", "--hand", "nope",
                          "--out", str(out)], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "unknown hand 'nope'" in bad.stderr


# ------------------------------------------------------------------------------- foam
def test_foam_to_mix_weighs_out_the_cavity_at_the_cured_density():
    volume = foamlab.hands.four_finger().volume
    mix = foam_to_mix(volume)
    assert mix.cured_mass == pytest.approx(volume * FLEXFOAM_IT_X.density)
    assert FLEXFOAM_IT_X.density == pytest.approx(foamlab.Material.table_i().density, rel=0.002)
    assert mix.mass_a + mix.mass_b == pytest.approx(mix.mix_mass)
    assert mix.mass_b / mix.mass_a == pytest.approx(FLEXFOAM_IT_X.mix_ratio[1] / FLEXFOAM_IT_X.mix_ratio[0])
    assert mix.mix_mass * (1 - mix.waste) == pytest.approx(mix.cured_mass)
    assert mix.fill_fraction == pytest.approx(1 / FLEXFOAM_IT_X.expansion)
    denser = foam_to_mix(volume, density=200.0)
    assert denser.cured_mass > mix.cured_mass
    other = FoamProduct("half-half", 100.0, (1, 1), 1100.0)
    assert foam_to_mix(1e-4, other, waste=0).mass_a == pytest.approx(0.005)
    for bad, match in ((lambda: foam_to_mix(-1.0), "positive volume"),
                       (lambda: foam_to_mix(0.5), "larger than any hand"),
                       (lambda: foam_to_mix(1e-4, waste=1.5), "waste"),
                       (lambda: foam_to_mix(1e-4, density=5000.0), "density"),
                       (lambda: FoamProduct("x", 100.0, (1,), 1000.0), "mix_ratio"),
                       (lambda: FoamProduct("x", 100.0, (1, 1), 50.0), "expands")):
        with pytest.raises(ValueError, match=match):
            bad()


# ----------------------------------------------------------------------------- sizing
def test_servo_sizing_fits_the_travel_and_feeds_the_force_limit_back(finger):
    sim = foamlab.Simulator(finger)
    demands = tendon_demands(sim, samples=3, seed=1, slack=0.004)
    assert demands.n_poses == 2 + 1 + 3 and demands.n_converged == demands.n_poses
    # travel = shortening + stretch (= the contraction asked for, when taut) + slack
    asked = finger.max_contraction * demands.rest_lengths
    assert np.allclose(demands.shortening + demands.stretch, asked, rtol=1e-3)
    assert np.allclose(demands.travel, asked + 0.004, rtol=1e-3)
    assert np.all(demands.peak_tension > 0)
    for key, servo in SERVOS.items():
        s = size_servo(demands, key, safety=2.0, usable=0.9)
        assert np.all(s.radius * 0.9 * servo.angular_range >= demands.travel - 1e-12)  # the travel fits
        assert np.allclose(s.torque, demands.peak_tension * s.radius)
        assert np.allclose(s.max_tension, servo.stall_torque / s.radius)
        assert s.ok == bool(np.all(servo.stall_torque / s.torque >= 2.0))
        assert servo.source and "V" in servo.source
    table = sizing_table(demands)
    assert [row["servo"] for row in table] == [s.name for s in SERVOS.values()]
    # a limit below the free tensions holds every tension at it, and the finger moves less
    cap = 0.5 * float(demands.peak_tension.min())
    limited = limited_simulator(sim, cap)
    assert np.all(tendon_demands(limited, samples=3, seed=1).peak_tension <= cap * (1 + 1e-9))
    effect = force_limit_effect(sim, limited)
    for row in effect:
        assert row["converged"] and row["tension_limited_N"] <= cap + 1e-6 < row["tension_free_N"]
        assert row["tip_travel_limited_mm"] < row["tip_travel_free_mm"]
    with pytest.raises(ValueError, match="unknown servo"):
        size_servo(demands, "SG90")
    with pytest.raises(ValueError, match="usable"):
        size_servo(demands, "HS-311", usable=1.5)
    with pytest.raises(ValueError, match="samples"):
        tendon_demands(sim, samples=-1)
    with pytest.raises(ValueError, match="no tendon"):
        force_limit_effect(sim, limited, tendons=["thumb"])


def test_sizing_command_line_on_the_four_finger_hand(tmp_path):
    cli(["sizing", "--hand", "four_finger", "--out", str(tmp_path), "--samples", "0"])
    report = json.loads((tmp_path / "sizing.json").read_text())
    assert report["n_converged"] == report["n_poses"] == 11
    hobby, xl430, xm430 = report["servos"]
    assert not hobby["ok"] and hobby["max_tension_N"][1] < 20         # a hobby servo pulls ~10 N here
    assert xm430["margin_min"] > xl430["margin_min"] > hobby["margin_min"]
    chosen = report["chosen"]
    assert chosen["servo"].startswith("ROBOTIS Dynamixel XM430")
    limits = report["max_tension_N"]
    for row in report["force_limit_effect"]:
        assert row["tension_limited_N"] <= limits[row["tendon"]] + 0.01          # both rounded to 0.01 N
    # with the chosen servo's limit, every tension in the sampled workspace stays below it
    hand = foamlab.hands.four_finger().with_max_tension(limits)
    assert hand.max_tension is not None
    res = foamlab.Simulator(hand).solve(np.ones(10))
    assert res.converged and np.all(res.tendon_tensions <= hand.max_tension + 1e-9)


# ------------------------------------------------------------------------------ sewing
def test_sewing_templates_are_valid_svg_at_one_to_one(tmp_path):
    hand = foamlab.hands.four_finger()
    guide = sewing_guide(hand, tmp_path, stitch=0.005)
    names = sorted(p.name for p in guide.files)
    assert names == sorted([f"sewing_finger{i}.{e}" for i in range(1, 5) for e in ("pdf", "svg")])
    for path in guide.files:
        if path.suffix == ".svg":
            root = ET.parse(path).getroot()
            assert root.tag == "{http://www.w3.org/2000/svg}svg"
            width, height = (float(root.get(k).removesuffix("pt")) for k in ("width", "height"))
            assert (width, height) == pytest.approx((210 / 25.4 * 72, 297 / 25.4 * 72), abs=0.5)   # A4
        else:
            assert path.read_bytes()[:5] == b"%PDF-"
    # every via point of every tendon is on some panel of its finger
    for finger, tendons in tendon_fingers(hand).items():
        on = {(p[0], p[1]) for panel in guide.panels[finger] for p in panel.points}
        for t in tendons:
            assert {(t, k + 1) for k in range(len(hand.tendons[t]))} <= on
    # a view along the face normal keeps lengths on a flat face (the finger's outer face)
    outer = [p for p in guide.panels["finger1"] if p.normal[0] > 0.99][0]
    for t, seg, length in outer.segments:
        assert np.linalg.norm(seg[1] - seg[0]) == pytest.approx(length, rel=0.02)
    with pytest.raises(ValueError, match="stitch"):
        sewing_guide(hand, stitch=5.0)
    with pytest.raises(ValueError, match="formats"):
        sewing_guide(hand, formats=("png",))
    cli(["sewing", "--hand", "four_finger", "--out", str(tmp_path / "cli"), "--formats", "svg"])
    assert len(list((tmp_path / "cli").glob("sewing_finger*.svg"))) == 4


# --------------------------------------------------------------------------------- BOM
def test_bill_of_materials_adds_up(tmp_path, finger):
    hand = foamlab.hands.four_finger()
    m = mould(hand)
    bom = bill_of_materials(hand, mould=m, routing=0.25, tie_off=0.04, seam_allowance=0.01)
    f = bom.figures
    assert f["tendon_total_m"] == pytest.approx(float((hand.tendon_rest_lengths + 0.25 + 0.08).sum()))
    assert f["skin_area_m2"] == pytest.approx(f["covered_area_m2"] + 2 * 0.01 * m.parting_line_length)
    assert f["covered_area_m2"] < m.surface_area                 # the glued base is left out
    assert f["print_volume_m3"] == pytest.approx(m.print_volume)
    assert f["foam_mix_kg"] == pytest.approx(foam_to_mix(m.cavity_volume).mix_mass)
    assert "servos and pulleys" in bom.to_markdown()
    demands = tendon_demands(foamlab.Simulator(finger), samples=0)
    sized = bill_of_materials(finger, sizing=size_servo(demands, "XL430-W250"))
    items = [r["item"] for r in sized.rows]
    assert any(i.startswith("servo ROBOTIS") for i in items) and any(i.startswith("pulley") for i in items)
    assert sized.to_csv().splitlines()[0] == "item,quantity,unit,note"
    with pytest.raises(ValueError, match="routing"):
        bill_of_materials(hand, mould=m, routing=-1)
    cli(["bom", "--hand", "four_finger", "--out", str(tmp_path), "--servo", "none"])
    doc = json.loads((tmp_path / "bom.json").read_text())
    assert doc["figures"]["n_tendons"] == 10 and (tmp_path / "bom.csv").exists() and (tmp_path / "bom.md").exists()


# ----------------------------------------------------------------- quality, refinement
def test_quality_report_and_the_recorded_refinement_study():
    hand = foamlab.hands.four_finger()
    q = quality_report(hand)
    assert q["n_tets"] == hand.n_tets and q["min_dihedral_deg"] == pytest.approx(2.22, abs=0.01)
    assert q["tets_below_5_deg"] <= q["tets_below_10_deg"] <= q["tets_below_20_deg"] < q["n_tets"]
    recorded = json.loads((REPO / "data" / "four_finger_refinement.json").read_text())
    assert recorded["format"] == "foamlab-refinement-study" and "SIMULATED" in recorded["what"]
    levels = recorded["levels"]
    assert {"coarser", "shipped", "finer"} <= set(levels) and recorded["converged"]
    assert levels["shipped"]["n_nodes"] == hand.n_nodes
    assert levels["coarser"]["n_nodes"] < levels["shipped"]["n_nodes"] < levels["finer"]["n_nodes"]
    # the shipped level is recomputed here, cheaply, and agrees with the record
    live = refinement_study({"shipped": 2e-7})["levels"]["shipped"]["displacement_mm"]
    assert live == pytest.approx(levels["shipped"]["displacement_mm"], abs=1e-3)


def test_refinement_study_of_a_small_finger_and_bad_levels():
    def build(v):
        nodes, tets, _ = foamlab.hands.meshing.tetrahedralize(trimesh.creation.box((0.016, 0.016, 0.08)),
                                                        max_volume=v, open_slivers=False)
        nodes = nodes + (0, 0, 0.04)
        side = np.nonzero(np.isclose(nodes[:, 0], -0.008))[0]
        flexor = side[np.argsort(-nodes[side, 2])][::3]
        return foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(nodes[:, 2] < 1e-9)[0],
                                        tendons={"tip_flexor": flexor},
                                        fingertips={"tip": np.nonzero(nodes[:, 2] > 0.0799)[0]})
    with pytest.raises(TypeError, match="levels must be a dict"):
        refinement_study(build(1e-7))              # a hand where the levels go
    study = refinement_study({"coarse": 4e-7, "fine": 1e-7}, build=build)
    assert study["reference"] == "fine" and study["converged"]
    coarse = study["levels"]["coarse"]
    assert coarse["n_nodes"] < study["levels"]["fine"]["n_nodes"]
    assert coarse["difference_from_finest_mm"]["tip"] == pytest.approx(
        coarse["displacement_mm"]["tip"] - study["levels"]["fine"]["displacement_mm"]["tip"], abs=1e-3)
    with pytest.raises(ValueError, match="levels"):
        refinement_study({"bad": -1.0})
    with pytest.raises(ValueError, match="activation"):
        refinement_study(activation=2.0)


def test_the_patch_refinement_study_carries_one_routing_to_every_mesh():
    recorded = json.loads((REPO / "data" / "four_finger_patch_refinement.json").read_text())
    assert recorded["patch_radius"] == 0.003 and "3 mm patches (affine)" in recorded["what"]
    assert recorded["patch_model"] == "affine"
    levels = recorded["levels"]
    # not converged at the shipped resolution (README: not even at 28k nodes within 2 mm)
    assert levels["shipped"]["max_difference_percent"] > 10
    study = refinement_study({"coarser": 6e-7, "shipped": 2e-7}, activation=0.5, patch_radius=0.003)
    for label in ("coarser", "shipped"):
        assert study["levels"][label]["displacement_mm"] == pytest.approx(levels[label]["displacement_mm"],
                                                                          abs=1e-3)
    with pytest.raises(ValueError, match="patch_radius"):
        refinement_study({"shipped": 2e-7}, patch_radius=3.0)
    with pytest.raises(ValueError, match="patch_model must be one of"):
        refinement_study({"shipped": 2e-7}, patch_radius=0.003, patch_model="rigid")
