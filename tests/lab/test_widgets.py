"""The lab-bench widgets say on their own status line when something fails, keep what
was marked or added, and leave the tendons slack."""
import numpy as np
import pytest

from foamlab.lab.hardware import MaestroEmulator, MaestroServos
from foamlab.lab.widgets import KeyframeEditor, TendonCalibrationPanel

NAMES = ("a", "b")


@pytest.fixture()
def servos():
    with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[0, 1], max_rate=50.0) as s:
        yield s


def _mark_all(panel):
    for i in range(len(NAMES)):
        panel.tendon.value = i
        panel.position.value = 6000
        panel.mark_slack.click()
        panel.position.value = 7000
        panel.mark_full.click()


def test_a_jog_that_fails_is_said_on_the_panel(servos):
    panel = TendonCalibrationPanel(servos, NAMES, start=6000)

    def broken(tendon, position):
        raise OSError("the servo controller stopped answering")
    servos.jog = broken
    panel.position.value = 6100            # the slider's callback must not raise into a log
    assert "could not do that: OSError: the servo controller stopped answering" in panel.message
    assert "color:#a00" in panel.status.value and "<table>" in panel.status.value


def test_a_save_that_fails_keeps_the_calibration_and_releases_the_tendons(servos, tmp_path):
    unwritable = tmp_path / "no_such_folder" / "cal.json"
    panel = TendonCalibrationPanel(servos, NAMES, path=unwritable, start=6000)
    _mark_all(panel)
    released = []
    servos.release = lambda: released.append(True)
    panel.save.click()
    assert released == [True]
    assert panel.calibration is not None and panel.calibration.slack.tolist() == [6000, 6000]
    assert f"could not save to {unwritable}" in panel.message and "panel.calibration.save(path)" in panel.message
    saved = tmp_path / "cal.json"
    panel.calibration.save(saved)
    assert saved.exists()


def test_a_save_that_works_says_where_and_releases(servos, tmp_path):
    panel = TendonCalibrationPanel(servos, NAMES, path=tmp_path / "cal.json", start=6000)
    _mark_all(panel)
    panel.save.click()
    assert panel.message.startswith(f"saved to {tmp_path / 'cal.json'}") and "tendons released" in panel.message
    assert servos.sent[-1][1].tolist() == [6000, 6000]          # slack


def test_keyframe_editor_errors_are_shown_and_keep_the_keyframes():
    def broken_preview(keyframes):
        raise RuntimeError("the scene's server is gone")
    editor = KeyframeEditor(NAMES, preview=broken_preview)
    editor.show.click()
    assert "no keyframes yet" in editor.table.value
    editor.sliders[0].value = 0.4
    editor.add.click()
    editor.time.value = 0.0                 # before the first: refused, the first stays listed
    editor.add.click()
    assert "t = 0.00 s: 0.40, 0.00" in editor.table.value and "color:#a00" in editor.table.value
    editor.show.click()
    assert "could not do that: RuntimeError: the scene&#x27;s server is gone" in editor.table.value
    assert "t = 0.00 s: 0.40, 0.00" in editor.table.value
    assert np.allclose(editor.keyframes.activations, [[0.4, 0.0]])
