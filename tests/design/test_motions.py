"""Motions (foamlab.design.motions): record poses, keyframes for the bench, playback, animated page."""
import json

import numpy as np
import pytest

from foamlab.model.keyframes import Keyframes
from foamlab.view.live import TendonPanel
from foamlab.design.motions import Recorder, frames, play, save_html, thin
from foamlab.design.posing import poke
from foamlab.view.scene import HandScene


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class FakeServos:
    """Stands in for foamlab's servo drivers: what Keyframes.play sends."""

    def __init__(self):
        self.sent, self.released = [], False

    def set_activations(self, a):
        self.sent.append(np.array(a, float))

    def release(self):
        self.released = True


@pytest.fixture()
def panel(four_finger_sim):
    p = TendonPanel(four_finger_sim)
    yield p
    p.live.close()


def test_recorder_round_trip_to_the_keyframe_json_the_bench_plays(four_finger, four_finger_sim, tmp_path):
    rec = Recorder(four_finger)
    rec.record(np.zeros(10), t=0.0)
    rec.record({"finger1_flexor": 0.8, "finger2_flexor": 0.4}, t=0.4)
    rec.record(four_finger_sim.solve(np.full(10, 0.2)), t=1.0)       # anything with .activations
    path = rec.save(tmp_path / "wave.json")
    doc = json.loads(path.read_text())
    assert doc["format"] == "foamlab-keyframes" and doc["tendons"] == four_finger.tendon_names
    assert [k["t"] for k in doc["keyframes"]] == [0.0, 0.4, 1.0]
    kf = Keyframes.load(path)
    np.testing.assert_array_equal(kf.activations, rec.keyframes().activations)
    assert kf.activations[1, 0] == 0.8 and kf.activations[1, 2] == 0.4 and kf.activations[1, 1] == 0.0
    servos = FakeServos()
    stats = kf.play(servos, rate_hz=200, speed=5.0)
    assert servos.released and stats["commands"] >= 2
    np.testing.assert_allclose(servos.sent[0], kf.activations[0], atol=1e-6)
    np.testing.assert_allclose(servos.sent[-1], kf.activations[-1], atol=1e-6)


def test_snapshots_and_following_a_panel(panel):
    clock = Clock()
    rec = Recorder(panel, clock=clock)
    rec.snapshot(panel)                                   # t = 0, all slack
    rec.follow(panel, min_interval=0.1)
    assert rec.following
    clock.now += 0.05
    panel.sliders[3].value = 0.2                         # a new pose: the snapshot is kept
    panel.sliders[3].value = 0.0
    clock.now += 0.5
    panel.sliders[0].value = 0.3
    clock.now += 0.02
    panel.sliders[0].value = 0.35                        # within 0.1 s: replaces the pose before
    clock.now += 0.5
    panel.sliders[1].value = 0.6
    rec.stop()
    panel.sliders[1].value = 0.9                         # not followed any more
    assert rec.times == pytest.approx([0.0, 0.05, 0.55, 1.07])
    kf = rec.keyframes()
    assert not kf.activations[:2].any()
    assert kf.activations[2, 0] == 0.35 and kf.activations[3, 1] == 0.6 and kf.activations[3, 0] == 0.35
    box = rec.widget(panel)
    box.record.click()                                   # the same instant: replaces the last pose
    assert len(rec) == 4 and rec.poses[-1][1] == 0.9
    clock.now += 1.0
    box.record.click()
    assert len(rec) == 5 and rec.times[-1] == pytest.approx(2.07) and "5 poses" in box.count.value
    box.follow.value = True
    assert rec.following
    box.follow.value = False
    assert not rec.following
    box.clear.click()
    assert len(rec) == 0


def test_thinning_keeps_the_motion_within_the_tolerance():
    t = np.linspace(0, 2, 41)
    a = np.column_stack([np.clip(t, 0, 1), 0.5 + 0.4 * np.sin(3 * t)])
    kf = Keyframes(t, a, ("p", "q"))
    few = thin(kf, 0.02)
    assert 2 < len(few.times) < len(t)
    assert np.abs(few.at(t, "linear") - a).max() <= 0.02 + 1e-12
    assert thin(kf, 0.0).times.size == t.size
    with pytest.raises(TypeError, match="thin needs a foamlab.model.keyframes.Keyframes"):
        thin(list(a), 0.02)


def test_playback_in_the_scene_and_an_animated_page(four_finger, four_finger_sim, tmp_path):
    kf = Keyframes([0.0, 0.5, 1.0], [np.zeros(10), np.r_[0.6, 0, 0.6, 0, 0.6, 0, 0.6, 0, 0, 0], np.zeros(10)],
                   four_finger.tendon_names)
    scene = HandScene(four_finger)
    stats = play(kf, four_finger_sim, scene, rate_hz=8, realtime=False)
    assert stats["frames"] == 9 and stats["unconverged"] == 0
    assert len(scene.update_seconds) == 9
    results = frames(kf, four_finger_sim, rate_hz=8)
    np.testing.assert_allclose(results[4].activations, kf.at(0.5))
    assert results[4].fingertip("finger1")[2] < results[0].fingertip("finger1")[2] - 0.005   # it curls
    page = save_html(kf, four_finger_sim, scene, tmp_path / "motion.html", fps=8)
    html = page.read_text()
    still = scene.static_html()
    assert html.startswith("<!DOCTYPE html>") and len(html) > len(still) + 8 * 9000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motion.html"]        # no temporary left


def test_bad_input(four_finger, four_finger_sim, tmp_path, panel):
    rec = Recorder(four_finger)
    with pytest.raises(ValueError, match="nothing recorded"):
        rec.keyframes()
    rec.record(np.zeros(10), t=1.0)
    with pytest.raises(ValueError, match="time order"):
        rec.record(np.zeros(10), t=0.5)
    with pytest.raises(ValueError, match=r"activations must be 10 numbers in \[0, 1\].*: got 3 numbers$"):
        rec.record(np.zeros(3), t=2.0)
    with pytest.raises(ValueError, match=r"activations must be 10 numbers in \[0, 1\].*: tendon 'finger1_flexor' has 1.5$"):
        rec.record(np.full(10, 1.5), t=2.0)
    with pytest.raises(TypeError, match=r"activations must be 10 numbers in \[0, 1\].*: got str"):
        rec.record("half", t=2.0)
    with pytest.raises(ValueError, match="unknown tendon"):
        rec.record({"thumb": 0.2}, t=2.0)
    rest = four_finger_sim.solve(np.zeros(10))
    p = poke(four_finger_sim, "finger1", rest.fingertip("finger1") + [0, 0.002, 0], x0=rest)
    with pytest.raises(ValueError, match="a poke holds the tendons"):
        rec.record(p, t=2.0)
    with pytest.raises(TypeError, match="a Hand, a Simulator"):
        Recorder(42)
    names = Recorder(["a", "b"])
    with pytest.raises(ValueError, match="not this recorder's"):
        names.snapshot(panel)
    kf = Keyframes([0.0, 1.0], [[0.0, 0.0], [0.5, 0.5]], ("a", "b"))
    with pytest.raises(ValueError, match="not the hand's"):
        frames(kf, four_finger_sim)
    with pytest.raises(ValueError, match=r"\.html"):
        save_html(rec.keyframes(), four_finger_sim, HandScene(four_finger), tmp_path / "m.json")
    with pytest.raises(ValueError, match="tolerance"):
        thin(kf, -1)


@pytest.mark.parametrize("step", [0, -0.1, 1.5, "0.1", True])
def test_tendon_panel_refuses_a_slider_step_that_is_no_activation_step(four_finger_sim, step):
    with pytest.raises(ValueError, match=r"step must be an activation step in \(0, 1\]"):
        TendonPanel(four_finger_sim, step=step)
