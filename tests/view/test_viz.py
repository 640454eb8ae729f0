"""The 3D view: what travels per pose, picks and drags back to Python, failures shown,
coalesced slider solves, and a real render of a static page in headless Chromium."""
import subprocess

import numpy as np
import pytest

import foamlab
from foamlab.view.handview import HandView
from foamlab.view.live import LiveSolver, TendonPanel
from foamlab.browser import chromium_path
from foamlab.view.scene import HandScene, tension_colors

from conftest import foam_fraction

CHROMIUM = chromium_path()


@pytest.fixture(scope="module")
def flexed(four_finger_sim):
    a = np.zeros(10)
    a[0] = 0.4
    return four_finger_sim.solve(a)


class Recorder:
    """Stands in for the widget's comm: what would go to the browser."""

    def __init__(self, view, monkeypatch):
        self.sent = []
        monkeypatch.setattr(view, "send", lambda content, buffers=None: self.sent.append((content, buffers)))


def test_faces_go_once_and_a_pose_is_one_float32_message(four_finger, flexed, monkeypatch):
    scene = HandScene(four_finger)
    layer = scene.view.layers[0]
    assert len(layer["faces"]) == 4 * four_finger.faces.size                  # uint32 faces, once
    rec = Recorder(scene.view, monkeypatch)
    layers_before = scene.view.layers
    scene.update(flexed)
    assert scene.view.layers is layers_before                              # no topology re-sent
    assert len(rec.sent) == 1
    content, (positions, colours) = rec.sent[0]
    assert content["type"] == "pose" and content["layer"] == "foamlab"
    n_surface = np.unique(four_finger.faces).size
    assert len(positions) == 12 * n_surface and len(colours) == 12 * four_finger.n_tendons
    assert (len(positions) + len(colours)) / n_surface <= 16              # the wire budget
    drawn = np.frombuffer(layer["nodes"], np.uint32)
    np.testing.assert_allclose(np.frombuffer(positions, np.float32).reshape(-1, 3), flexed.x[drawn], atol=1e-7)
    assert np.frombuffer(layer["positions"], np.float32).size == 3 * drawn.size   # kept for new views


def test_tension_colours():
    c = tension_colors([0.0, 1.0, 2.0])
    assert np.allclose(c[0], 0.55)                 # slack: grey
    assert c[2, 0] > c[1, 0] and c[2, 2] < c[1, 2]  # more tension: redder


def test_bad_input_is_reported(four_finger):
    scene = HandScene(four_finger)
    with pytest.raises(ValueError, match=r"node positions \(1001, 3\) in m, got ndarray of shape \(3, 3\)"):
        scene.update(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="a pose is a SolveResult or node positions .* got NoneType$"):
        scene.update(None)
    with pytest.raises(ValueError, match="tensions"):
        scene.update(four_finger.nodes, tensions=[1.0])
    with pytest.raises(TypeError, match="meshcat server"):
        HandScene(four_finger, view=object())
    with pytest.raises(ValueError, match="another prefix"):
        HandScene(four_finger, view=scene.view)
    with pytest.raises(ValueError, match="offset"):
        HandScene(four_finger, offset=(0, 0))
    with pytest.raises(ValueError, match="tip_radius must be a positive number"):
        HandScene(four_finger, tip_radius=-1)
    with pytest.raises(ValueError, match="height must be a whole number >= 50"):
        HandScene(four_finger, height=0)


def test_picks_and_drags_reach_the_scene_in_its_own_frame(four_finger):
    view = HandView()
    left = HandScene(four_finger, view=view, prefix="left", offset=(-0.1, 0, 0))
    right = HandScene(four_finger, view=view, prefix="right", offset=(0.1, 0, 0))
    got_left, got_right, drags = [], [], []
    left.on_pick(got_left.append)
    right.on_pick(got_right.append)
    right.on_drag(drags.append)
    node = int(four_finger.fingertips["finger1"][0])
    face = int(np.nonzero((four_finger.faces == node).any(axis=1))[0][0])
    point = four_finger.nodes[node] + right.offset
    view._on_msg(None, {"type": "pick", "layer": "right", "face": face, "bary": [1, 0, 0], "node": node,
                        "face_nodes": four_finger.faces[face].tolist(), "point": point.tolist()}, [])
    assert not got_left and len(got_right) == 1
    assert got_right[0].node == node and got_right[0].face == face
    np.testing.assert_allclose(got_right[0].point, four_finger.nodes[node])
    for phase, p in (("start", point), ("move", point + 0.01), ("end", None)):
        view._on_msg(None, {"type": "drag", "phase": phase, "layer": "right", "node": node,
                            "point": None if p is None else p.tolist()}, [])
    assert [d.phase for d in drags] == ["start", "move", "end"]
    np.testing.assert_allclose(drags[1].point, four_finger.nodes[node] + 0.01)


def test_a_failing_callback_says_so_on_the_view(four_finger):
    scene = HandScene(four_finger)

    def broken(pick):
        raise RuntimeError("no such design")
    scene.on_pick(broken)
    scene.view._on_msg(None, {"type": "pick", "layer": "foamlab", "face": 0, "bary": [1, 0, 0], "node": 0,
                              "face_nodes": [0, 1, 2], "point": [0, 0, 0]}, [])
    assert "broken failed: RuntimeError: no such design" in scene.view.status


def test_side_by_side_scenes_share_one_page(four_finger, flexed):
    left = HandScene(four_finger, prefix="a", offset=(-0.1, 0, 0))
    right = HandScene(four_finger, view=left.view, prefix="b", offset=(0.1, 0, 0))
    right.update(flexed)
    right.show_points("target", four_finger.rest_fingertips())
    assert [layer["id"] for layer in left.view.layers] == ["a", "b"]
    assert left.static_html() == right.static_html()                      # one page, both hands
    assert [m["name"] for m in left.view.markers] == ["b/target"]


def test_a_routing_edit_redraws_the_hand_in_one_change_so_a_drag_goes_on(four_finger):
    """The page must never see the view without the hand being redrawn: a drag that
    started on it would lose its surface (seen as a page error under load)."""
    left = HandScene(four_finger, prefix="a")
    right = HandScene(four_finger, view=left.view, prefix="b")
    changes = []
    left.view.observe(lambda change: changes.append([layer["id"] for layer in change["new"]]), names="layers")
    rev_before = [layer["rev"] for layer in left.view.layers]
    edited = foamlab.hands.four_finger()
    edited.tendons = {**edited.tendons, "finger1_flexor": edited.tendons["finger1_flexor"][::2]}
    left.set_hand(edited)
    assert changes == [["a", "b"]], "one change, the order kept, never a view without the hand"
    revs = [layer["rev"] for layer in left.view.layers]
    assert revs[0] > max(rev_before) and revs[1] == rev_before[1], "the page redraws the edited hand only"
    assert left.view.layers[0]["tendon_offsets"] != right.view.layers[1]["tendon_offsets"]
    with pytest.raises(ValueError, match="already has a hand drawn as 'a'"):
        HandScene(four_finger, view=left.view, prefix="a")


def test_a_drag_of_requests_is_coalesced(four_finger):
    seen = []
    live = LiveSolver(foamlab.Simulator(four_finger), on_status=seen.append)
    values = np.linspace(0.0, 0.6, 40)
    for v in values:                           # faster than the solver: most are stale
        live.request({"finger2_flexor": v})
    res = live.wait()
    assert res.converged and res.activations[2] == pytest.approx(0.6)
    assert live.solved < len(values) and live.dropped == len(values) - live.solved
    assert seen and seen[-1].startswith("converged")
    live.close()


def test_a_failed_solve_is_shown_and_the_next_one_recovers(four_finger):
    hand = four_finger
    panel = TendonPanel(foamlab.Simulator(hand), HandScene(hand))
    panel.live.request(np.full(hand.n_tendons + 1, 0.2))       # wrong length: an error to show
    panel.live.wait()
    assert panel.message.startswith("could not solve: ValueError") and "try again" in panel.message
    panel.sliders[0].value = 0.3
    assert panel.live.wait().converged and panel.message.startswith("converged")
    assert panel.live.result.activations[0] == pytest.approx(0.3)
    panel.live.close()


def test_a_click_on_a_fingertip_names_it(four_finger):
    scene = HandScene(four_finger)
    panel = TendonPanel(foamlab.Simulator(four_finger), scene)
    node = int(four_finger.fingertips["finger3"][0])
    scene.view._on_msg(None, {"type": "pick", "layer": "foamlab", "face": 0, "bary": [1, 0, 0], "node": node,
                              "face_nodes": [node, 0, 1], "point": four_finger.nodes[node].tolist()}, [])
    assert f"picked node {node} (fingertip finger3)" in panel.message
    assert scene.view.picked == [{"layer": "foamlab", "node": node}]
    panel.live.close()


def _screenshot(html_path, png_path):
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-sync", "--disable-component-update", "--no-first-run",
           f"--user-data-dir={html_path.parent / 'chrome'}", "--window-size=800,600",
           "--virtual-time-budget=8000", f"--screenshot={png_path}", html_path.as_uri()]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    return png_path


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium installed (apt-get install chromium); CI installs it")
def test_a_static_page_draws_the_hand_in_headless_chromium(tmp_path, four_finger, flexed):
    scene = HandScene(four_finger)
    scene.update(flexed)
    shot = _screenshot(scene.save_html(tmp_path / "hand.html", frames=[flexed, four_finger.nodes]),
                       tmp_path / "hand.png")
    # control: the same page with the hand's faces removed draws no foam-coloured pixels
    scene.view.layers = [{**scene.view.layers[0], "faces": b""}]
    empty = _screenshot(scene.save_html(tmp_path / "empty.html"), tmp_path / "empty.png")
    assert foam_fraction(empty) < 1e-4
    assert foam_fraction(shot) > 0.01


def test_a_view_that_missed_updates_gets_the_state_and_the_latest_pose_again(four_finger, flexed, monkeypatch):
    scene = HandScene(four_finger)
    view = scene.view
    serial_at_open = view._serial
    scene.mark_nodes([0, 1])                                 # a change of state the page may miss
    scene.update(flexed)
    rec = Recorder(view, monkeypatch)
    resent = []
    monkeypatch.setattr(view, "send_state", lambda key=None: resent.append(key))
    view._on_msg(None, {"type": "ready", "serial": view._serial, "seq": view._seq}, [])
    assert resent == [] and rec.sent == []                   # a view that has everything: nothing again
    view._on_msg(None, {"type": "ready", "serial": serial_at_open, "seq": 0}, [])
    assert resent == [None]                                  # behind: the whole state again
    (content, (positions, _)), resent_note = rec.sent        # and the latest pose
    assert resent_note == ({"type": "resent", "state": True, "poses": 1}, None)
    assert content["type"] == "pose" and content["seq"] == view._seq
    drawn = np.frombuffer(view.layers[0]["nodes"], np.uint32)
    np.testing.assert_allclose(np.frombuffer(positions, np.float32).reshape(-1, 3), flexed.x[drawn], atol=1e-7)
    assert view.ready.is_set()


def test_every_change_python_makes_to_a_view_counts(four_finger):
    scene = HandScene(four_finger)
    view = scene.view
    before = view._serial
    scene.mark_nodes([0, 1])
    view.foam_opacity = 0.5
    assert view._serial == before + 2
    assert view._meshcat_js and view._key            # in the model's first state, not in an update
