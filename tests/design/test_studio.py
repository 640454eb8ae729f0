"""The design studio scripted as a designer uses it: helpers, posing by the tendons, motions.
(Clicks and drags in a real browser: tests/test_browser.py.)"""
import numpy as np
import pytest

import foamlab
from foamlab.model.anatomy import finger_frames, frame_map
from foamlab.model.keyframes import Keyframes
from foamlab.design.studio import RoutingStudio


@pytest.fixture
def studio(four_finger):
    s = RoutingStudio(four_finger)
    s.wait()
    yield s
    s.close()


def test_finger_frames_of_the_shipped_hand_and_estimated_ones_agree(four_finger):
    given = finger_frames(four_finger)
    assert given["finger2"].source == "hand file"
    np.testing.assert_allclose(given["finger2"].palm, [0, -1, 0], atol=1e-12)
    bare = foamlab.Hand(four_finger.nodes, four_finger.tets, four_finger.faces, four_finger.pins,
                        four_finger.tendons, four_finger.fingertips, {}, four_finger.max_contraction)
    estimated = finger_frames(bare)
    for name, f in estimated.items():
        assert f.source == "estimated"
        # the fingers taper on their inner face, so principal axes lean by a few degrees
        assert f.axis @ given[name].axis > np.cos(np.radians(10)), name
        assert f.palm @ given[name].palm > np.cos(np.radians(12)), name
    R, t = frame_map(given["finger1"], given["finger3"])
    np.testing.assert_allclose(R @ given["finger1"].palm, given["finger3"].palm, atol=1e-12)
    np.testing.assert_allclose(R @ given["finger1"].tip + t, given["finger3"].tip, atol=1e-12)


@pytest.mark.parametrize("kwargs, words", [
    (dict(patch_radius=-0.003), "patch_radius must be a positive number"),
    (dict(patch_radius=3.0), "patch_radius must be 0..0.05 m"),       # millimetres given as metres
    (dict(max_contraction=1.5), "max_contraction must lie in"),
    (dict(height=0), "height must be a whole number >= 50"),
])
def test_a_studio_refuses_settings_it_cannot_use(four_finger, kwargs, words):
    with pytest.raises(ValueError, match=words):
        RoutingStudio(four_finger, **kwargs)


def test_mirror_makes_the_lateral_twin(studio):
    studio.tendon_list.value = "finger1_left"
    new = studio.mirror()
    assert new == "finger1_right_2" and studio.selected == new       # finger1_right exists already
    f1 = studio.frames["finger1"]
    left, twin = studio.routing.positions("finger1_left"), studio.routing.positions(new)
    np.testing.assert_allclose((twin - f1.tip) @ f1.lateral, -((left - f1.tip) @ f1.lateral), atol=1.5e-3)
    right = studio.routing.rest_lengths()["finger1_right"]
    assert studio.routing.rest_lengths()[new] == pytest.approx(right, rel=0.05)


def test_copy_to_another_finger_keeps_the_flexor_on_the_palm_side(studio):
    studio.tendon_list.value = "finger1_flexor"
    new = studio.copy_to("finger3")
    assert new == "finger3_flexor_2"
    f3 = studio.frames["finger3"]
    via = studio.routing.positions(new)
    finger_centre = f3.tip - 0.5 * f3.length * f3.axis
    assert np.all((via[:2] - finger_centre) @ f3.palm > 0.003), "on the inner (palm) face"
    lengths = studio.routing.rest_lengths()
    assert lengths[new] == pytest.approx(lengths["finger1_flexor"], rel=0.05)
    assert lengths[new] == pytest.approx(lengths["finger3_flexor"], rel=0.1)
    with pytest.raises(ValueError, match="already on finger1"):
        studio.tendon_list.value = "finger1_flexor"
        studio.copy_to("finger1")
    with pytest.raises(ValueError, match="no finger 'finger9'"):
        studio.copy_to("finger9")


@pytest.mark.parametrize("side, sign", [("palm", 1.0), ("back", -1.0)])
def test_a_preset_bends_its_finger_to_its_side(studio, side, sign):
    new = studio.add_preset("finger2", side)
    assert new.startswith("finger2_flexor" if side == "palm" else "finger2_extensor")
    assert len(studio.routing.route(new).via) == 6
    rest = studio.wait().fingertip("finger2")
    studio.set_activations({new: 0.6})
    moved = studio.wait()
    assert moved.converged
    assert (moved.fingertip("finger2") - rest) @ studio.frames["finger2"].palm * sign > 0.005
    with pytest.raises(ValueError, match="side must be"):
        studio.add_preset("finger2", "top")


def test_reach_poses_the_hand_by_its_tendons(studio):
    known = dict(zip(studio.hand.tendon_names, [0.3, 0.0, 0.1, 0, 0, 0, 0, 0, 0.2, 0.0]))
    target = studio.simulator.solve(np.array(list(known.values()))).fingertip("finger1")
    res = studio.reach({"finger1": target})
    assert res.reachable and res.max_distance < 1e-4
    assert studio.sliders["finger1_flexor"].value == pytest.approx(res.activations[0])
    assert np.linalg.norm(studio.wait().fingertip("finger1") - target) < 1e-4
    assert studio.edit_line.value.startswith("reach: this routing can reach")


def test_a_widget_failure_is_said_in_the_status_line(studio):
    studio.tendon_list.value = "finger2_flexor"
    studio.finger_choice.value = "finger2"
    studio.helper_buttons["copy to finger"].click()
    assert studio.message.startswith("could not do that: ValueError: finger2_flexor is already on finger2")
    assert "color:#a00" in studio.status.value


def test_motions_record_play_save_and_survive_a_change_of_tendons(studio, tmp_path):
    studio.record_pose()
    studio.set_activations({"finger1_flexor": 0.5})
    studio.hold.value = 0.5
    studio.motion_buttons["record pose"].click()
    kf = studio.motion()
    np.testing.assert_allclose(kf.times, [0.0, 0.5])
    assert kf.activations[1, 0] == 0.5
    stats = studio.play_motion(rate_hz=10)
    assert stats["frames"] == 6 and stats["unconverged"] == 0
    path = studio.save_motion(tmp_path / "grip.json")
    np.testing.assert_allclose(Keyframes.load(path).activations, kf.activations)
    with pytest.raises(ValueError, match=".json"):
        studio.save_motion(tmp_path / "grip.txt")
    with pytest.raises(ValueError, match="does not exist"):
        studio.save_motion(tmp_path / "nowhere" / "grip.json")

    studio.add_preset("finger3", "back")                  # an eleventh tendon
    assert studio.recordings and studio.recordings[-1].tendon_names == kf.tendon_names
    carried = studio.motion()
    assert carried.tendon_names[-1] == "finger3_extensor_2" and carried.activations[1, 0] == 0.5
    assert np.all(carried.activations[:, -1] == 0)
    studio.clear_poses()
    assert len(studio.recorder) == 0 and len(studio.recordings) == 2


def test_the_studio_designs_with_affine_patches_and_says_when_it_converted_a_hand():
    shipped = foamlab.hands.anthropomorphic()
    assert shipped.routing.patch_model == "offset"
    studio = RoutingStudio(shipped)
    try:
        assert studio.routing.patch_model == "affine" and studio.hand.routing.patch_model == "affine"
        assert "offset model" in studio.edit_line.value and shipped.routing.patch_model == "offset"
    finally:
        studio.close()
    plain = RoutingStudio(foamlab.hands.four_finger())
    try:
        assert plain.routing.patch_model == "affine" and "offset" not in plain.edit_line.value
    finally:
        plain.close()
