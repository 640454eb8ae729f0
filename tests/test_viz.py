"""The meshcat view: scene content, fast updates, and a real render in headless Chromium."""
import shutil
import subprocess

import numpy as np
import pytest

import foamlab
from foamlab.viz import HandScene, close_visualizer, start_visualizer, tension_colors

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                 if shutil.which(n)), None)


@pytest.fixture(scope="module")
def flexed(four_finger_sim):
    a = np.zeros(10)
    a[0] = 0.4
    return four_finger_sim.solve(a)


def test_scene_has_hand_tendons_and_tips(four_finger, flexed):
    scene = HandScene(four_finger)
    scene.update(flexed)
    paths = set(scene._scene)
    assert "/foamlab/foam" in paths
    assert {f"/foamlab/tendons/{n}" for n in four_finger.tendon_names} <= paths
    assert {f"/foamlab/fingertips/{n}" for n in four_finger.fingertip_names} <= paths


def test_update_packs_faces_once(four_finger, flexed):
    scene = HandScene(four_finger)
    packed = scene._packed_index
    geom = __import__("foamlab.viz", fromlist=["_MeshGeometry"])._MeshGeometry(packed, flexed.x[:3])
    assert geom.lower(None)["data"]["index"] is packed     # same buffer object every update


def test_tension_colours():
    c = tension_colors([0.0, 1.0, 2.0])
    assert np.allclose(c[0], 0.55)                 # slack: grey
    assert c[2, 0] > c[1, 0] and c[2, 2] < c[1, 2]  # more tension: redder


def test_bad_update_is_reported(four_finger):
    scene = HandScene(four_finger)
    with pytest.raises(ValueError, match="positions"):
        scene.update(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="tensions"):
        scene.update(four_finger.nodes, tensions=[1.0])


def _orange_fraction(png):
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return float(((r > 150) & (r - b > 80) & (g > 80)).mean())


def _screenshot(html_path, png_path):
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-sync",
           "--disable-component-update", "--no-first-run", f"--user-data-dir={html_path.parent / 'chrome'}",
           "--window-size=800,600", "--virtual-time-budget=5000", f"--screenshot={png_path}",
           html_path.as_uri()]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    return png_path


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium installed (apt-get install chromium); CI installs it")
def test_hand_is_drawn_in_headless_chromium(tmp_path, four_finger, flexed):
    scene = HandScene(four_finger)
    scene.update(flexed)
    shot = _screenshot(scene.save_html(tmp_path / "hand.html"), tmp_path / "hand.png")
    # control: the same page without the hand draws no foam-coloured pixels
    scene._scene = {k: v for k, v in scene._scene.items() if not k.startswith("/foamlab")}
    empty = _screenshot(scene.save_html(tmp_path / "empty.html"), tmp_path / "empty.png")
    assert _orange_fraction(empty) < 1e-4
    assert _orange_fraction(shot) > 0.01


def test_live_visualizer_starts_and_stops(four_finger, flexed):
    vis = start_visualizer()
    try:
        scene = HandScene(four_finger, vis=vis)
        scene.update(flexed)
        assert vis.url().startswith("http://127.0.0.1:")
        assert "iframe" in scene.jupyter_cell().data
    finally:
        close_visualizer(vis)
    assert vis.window.server_proc.poll() is not None


def test_side_by_side_scenes_share_one_snapshot(four_finger, flexed):
    record = {}
    left = HandScene(four_finger, prefix="a", offset=(-0.1, 0, 0), record=record)
    right = HandScene(four_finger, prefix="b", offset=(0.1, 0, 0), record=record)
    left.update(flexed)
    right.update(flexed)
    right.show_points("target", four_finger.rest_fingertips())
    assert {"/a/foam", "/b/foam", "/b/target/0"} <= set(record)
    assert left.static_html() == right.static_html()          # one page with both hands
    with pytest.raises(ValueError, match="offset"):
        HandScene(four_finger, offset=(0, 0))
