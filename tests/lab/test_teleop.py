"""Sessions that lose nothing, the glove mapping, pose sets, teleoperation and keyframes."""
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import foamlab
from foamlab.lab import teleop
from foamlab.lab.mapping import GloveMapping, evaluate_mapping
from foamlab.lab.operator import compare_pose_sets, synthetic_session
from foamlab.lab.poses import PoseSet
from foamlab.lab.session import Session, collect
from foamlab.lab.hardware import (CyberGlove, CyberGloveEmulator, GloveCalibration, MaestroEmulator,
                              MaestroServos, TendonCalibration)
from foamlab.model.keyframes import Keyframes

NAMES = (
    "finger1_flexor", "finger1_extensor", "finger2_flexor", "finger2_extensor", "finger3_flexor",
    "finger3_extensor", "finger4_flexor", "finger4_extensor", "finger1_left", "finger1_right")


def test_pose_sets_have_the_papers_kinds_and_a_coverage_measure():
    ps = PoseSet.paper_default(NAMES, n=120)
    assert len(ps) == 120 and {"opposition", "grasp", "random"} <= set(ps.kinds)
    one = PoseSet.one_finger_at_a_time(NAMES)
    assert all(np.count_nonzero(a) == 1 for a in one.activations)
    assert ps.coverage(high=0.6) < one.coverage(high=0.6)
    ps.add(np.full(10, 0.2), "my task pose")
    assert ps.kinds[-1] == "task" and len(ps) == 121
    with pytest.raises(ValueError, match=r"pose activations must be 10 numbers in \[0, 1\] \(per row\), one per "
                                         r"tendon \(finger1_flexor, .*: row 0, tendon 'finger1_flexor' has 2$"):
        ps.add(np.full(10, 2.0), "bad")
    with pytest.raises(TypeError, match="pose activations must be 2 numbers"):
        PoseSet([["open", "shut"]], ["words"], ["task"], NAMES[:2])
    with pytest.raises(ValueError, match="activations"):
        ps.add(np.zeros(3), "short")
    with pytest.raises(ValueError, match="n must be a whole number >= 1"):
        PoseSet.random(NAMES, 0)
    with pytest.raises(ValueError, match="n must be a whole number >= 7"):   # its 7 fixed poses
        PoseSet.paper_default(NAMES, n=3)
    assert len(PoseSet.paper_default(NAMES, n=7)) == 7
    cli = subprocess.run([sys.executable, "-m", "foamlab", "lab", "synthetic", "--out", "x.sqlite", "--poses", "3"],
                         capture_output=True, text=True)
    assert cli.returncode == 2 and "--poses: n must be a whole number >= 7" in cli.stderr


def test_session_commits_each_recording_and_resumes(tmp_path):
    poses = PoseSet.random(NAMES, 3, seed=0)
    path = tmp_path / "s.sqlite"
    s = Session.create(path, poses, sensor_names=[f"s{i}" for i in range(4)], repetitions=2)
    s.record(0, 0, [1, 2, 3, 4], [0.1, 0.2, 0.3, 0.4])
    again = Session(path)                      # another connection sees it at once
    assert again.n_recorded() == 1 and len(again.todo()) == 5
    with pytest.raises(ValueError, match="already exists"):
        Session.create(path, poses, sensor_names=["a"])
    with pytest.raises(ValueError, match="finite"):
        s.record(1, 0, [1, 2, np.nan, 4])
    d = again.arrays()
    assert d["angles"].shape == (1, 4) and np.allclose(d["activations"][0], poses.activations[0])
    assert list(again.dataframe().columns[:3]) == ["pose_id", "repetition", "angle_s0"]
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(ValueError, match="not a foamlab session"):
        Session(tmp_path / "junk.sqlite")


def test_a_killed_collection_loses_no_finished_recording_and_resumes(tmp_path):
    path = tmp_path / "killed.sqlite"
    script = textwrap.dedent(f"""
        import sys, time
        from foamlab.lab.poses import PoseSet
        from foamlab.lab.session import Session, collect
        from foamlab.lab.hardware import CyberGlove, CyberGloveEmulator, GloveCalibration
        poses = PoseSet.random({list(NAMES)!r}, 40, seed=1)
        s = Session.create({str(path)!r}, poses, sensor_names=[str(i) for i in range(22)], repetitions=2)
        with CyberGloveEmulator() as emu, CyberGlove(emu.port, calibration=GloveCalibration.identity()) as g:
            def ready(p, r, label):
                time.sleep(0.02)
            collect(s, g, ready, samples=2,
                    on_record=lambda n, p, r: print(n, flush=True))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    printed = 0
    for line in proc.stdout:
        printed = int(line)
        if printed >= 10:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    s = Session(path)
    before = s.n_recorded()
    assert before >= printed >= 10                       # everything reported done is there
    assert before < 80
    with CyberGloveEmulator() as emu, CyberGlove(emu.port, calibration=GloveCalibration.identity()) as g:
        made = collect(s, g, lambda *a: None, samples=2)
    assert made == 80 - before and s.n_recorded() == 80 and not s.todo()


def test_collection_shows_poses_on_the_servos_and_releases_them(tmp_path):
    poses = PoseSet.random(NAMES[:2], 2, high=0.5, seed=3)
    s = Session.create(tmp_path / "s.sqlite", poses, sensor_names=[str(i) for i in range(22)],
                       repetitions=1)
    cal = TendonCalibration([6000, 6000], [7000, 7000])
    shown = []
    with CyberGloveEmulator() as emu, CyberGlove(emu.port, calibration=GloveCalibration.identity()) as g, \
            MaestroEmulator() as memu, MaestroServos(memu.port, channels=[0, 1], calibration=cal,
                                                     max_rate=50.0) as servos:
        def ready(p, r, label):
            shown.append(servos.sent[-1][1].tolist())
        collect(s, g, ready, servos=servos, show=lambda a: None, samples=1)
        assert shown[0] == cal.to_device(poses.activations[0]).tolist()
        assert servos.sent[-1][1].tolist() == [6000, 6000]   # released at the end


def test_linear_kernel_ridge_mapping_and_the_pose_set_effect(tmp_path):
    session = synthetic_session(tmp_path / "syn.sqlite", NAMES, repetitions=3, seed=0)
    assert session.metadata["synthetic"] is True and "SYNTHETIC" in session.metadata["source"]
    d = session.arrays()
    figures = evaluate_mapping(d["angles"], d["activations"], d["pose_id"])
    assert figures["train_rms"] < 0.1 and figures["heldout_rms"] >= figures["train_rms"]
    m = GloveMapping().fit(d["angles"], d["activations"], d["pose_id"])
    assert 0 <= m.predict(d["angles"]).min() and m.predict(d["angles"]).max() <= 1
    with pytest.raises(ValueError, match="expected 22"):
        m.predict(np.zeros((1, 5)))
    test = PoseSet.random(NAMES, 60, high=0.6, seed=9)
    cmp = compare_pose_sets(NAMES, {"one": PoseSet.one_finger_at_a_time(NAMES),
                                    "paper": PoseSet.paper_default(NAMES)}, test)
    # one finger at a time fits its own poses well and generalises badly
    assert cmp["one"]["train_rms"] < cmp["paper"]["train_rms"]
    assert cmp["one"]["test_rms"] > 2 * cmp["paper"]["test_rms"]


def test_the_glove_mapping_is_a_scikit_learn_estimator():
    from sklearn.base import clone
    from sklearn.exceptions import NotFittedError
    from sklearn.model_selection import GroupKFold, cross_val_score

    rng = np.random.default_rng(0)
    X = rng.random((60, 6))
    Y = np.clip(X[:, :2] @ [[0.5, 0.1], [0.2, 0.6]], 0, 1)
    groups = np.repeat(np.arange(20), 3)
    m = GloveMapping(cv=4, high=0.9)
    assert m.get_params() == {"alphas": m.alphas, "cv": 4, "low": 0.0, "high": 0.9}
    assert m.set_params(cv=3) is m and m.cv == 3
    m.fit(X, Y, groups)
    twin = clone(m)                                     # same parameters, nothing learned
    assert twin.get_params() == m.get_params() and twin is not m
    with pytest.raises(NotFittedError, match="not fitted"):
        twin.predict(X)
    np.testing.assert_allclose(twin.fit(X, Y, groups).predict(X), m.predict(X))
    scores = cross_val_score(GloveMapping(), X, Y, groups=groups, cv=GroupKFold(4))   # clones and scores
    assert scores.shape == (4,) and scores.min() > 0.9
    with pytest.raises(TypeError, match="glove angles must be numbers"):
        m.predict([["bent", "straight"]])


def test_teleoperation_loop_rate_and_own_time():
    rng = np.random.default_rng(0)
    X, Y = rng.random((50, 22)), rng.random((50, 2))
    mapping = GloveMapping().fit(X, Y)
    cal = TendonCalibration([6000, 6000], [7000, 7000])
    with CyberGloveEmulator() as emu, CyberGlove(emu.port, calibration=GloveCalibration.identity()) as g, \
            MaestroEmulator() as memu, MaestroServos(memu.port, channels=[0, 1], calibration=cal) as servos:
        stats = teleop.teleoperate(g, mapping, servos, duration=1.0, rate_hz=100)
        s = stats.summary()
        assert s["rate_hz"] > 95 and s["own_ms_median"] < 5.0
        assert servos.sent[-1][1].tolist() == [6000, 6000]
        g.calibration = None
        with pytest.raises(ValueError, match="not calibrated"):
            teleop.teleoperate(g, mapping, servos, cycles=1)
        with pytest.raises(ValueError, match="never end"):
            teleop.teleoperate(g, mapping, servos)


def test_a_loop_that_hiccups_keeps_its_rate_and_one_far_behind_restarts():
    import time

    from foamlab._util import Pacer

    def run(pacer, hiccup_s, cycles=60):
        t0 = time.monotonic()
        for k in range(cycles):
            if k % 10 == 5:
                time.sleep(hiccup_s)          # a cycle that takes 3.5 or 8 periods
            pacer.wait()
        return cycles / (time.monotonic() - t0)

    short = Pacer(100.0)
    assert run(short, 0.035) > 93 and short.late >= 6      # caught up: the rate holds
    far = Pacer(100.0)
    assert run(far, 0.080) < 70 and far.late >= 6          # restarted: no burst of 8 cycles
    with pytest.raises(ValueError, match="max_lag"):
        Pacer(100.0, max_lag=0)


def test_keyframes_interpolate_save_and_play(tmp_path):
    kf = Keyframes([0.0, 0.2, 0.4], [[0, 0], [1, 0.5], [0, 0]], ("a", "b"))
    t, A = kf.sample(100, "smooth")
    assert A.min() >= 0 and A.max() <= 1 and np.allclose(A[0], 0) and np.allclose(kf.at(0.2), [1, 0.5])
    # zero speed at the keys: the smooth motion starts slower than the linear one
    assert kf.at(0.01, "smooth")[0] < kf.at(0.01, "linear")[0]
    again = Keyframes.load(kf.save(tmp_path / "k.json"))
    assert np.allclose(again.at(t), A)
    for bad in (([0, 0], [[0, 0], [1, 1]]), ([0, 1], [[0, 0], [2, 1]]), ([0, 1], [[0, 0]])):
        with pytest.raises(ValueError):
            Keyframes(*bad)
    with pytest.raises(ValueError, match=r"keyframe activations must be 2 numbers in \[0, 1\] \(per row\).*: "
                                         r"row 1, tendon 'b' has -0.5$"):
        Keyframes([0, 1], [[0, 0], [0.5, -0.5]], ("a", "b"))
    cal = TendonCalibration([6000, 6000], [7000, 7000])
    with MaestroEmulator() as memu, MaestroServos(memu.port, channels=[0, 1], calibration=cal,
                                                  max_rate=20.0) as servos:
        out = kf.play(servos, rate_hz=100)
        assert out["commands"] >= 30 and max(s[1][0] for s in servos.sent) > 6900
        assert servos.sent[-1][1].tolist() == [6000, 6000]


def test_keyframe_preview_on_the_virtual_hand(finger):
    sim = foamlab.Simulator(finger)
    kf = Keyframes([0, 1], np.array([np.zeros(finger.n_tendons), np.full(finger.n_tendons, 0.3)]),
                   finger.tendon_names)
    frames = kf.preview(sim, rate_hz=4)
    assert len(frames) == 5 and all(f.converged for f in frames)


# ------------------------------------------------------ bad input gets a clear answer
def test_a_session_refuses_recordings_it_cannot_hold(tmp_path):
    poses = PoseSet.random(NAMES, 3, seed=0)
    s = Session.create(tmp_path / "s.sqlite", poses, sensor_names=["a", "b"], repetitions=2)
    s.record(0, 0, [1, 2], [0.1, 0.2])
    with pytest.raises(ValueError, match="pose 0 repetition 0 is already recorded in .*s.sqlite; todo"):
        s.record(0, 0, [1, 2])
    with pytest.raises(ValueError, match="pose_id must be 0..2"):
        s.record(7, 0, [1, 2])
    with pytest.raises(ValueError, match="repetition must be 0..1"):
        s.record(1, 5, [1, 2])
    with pytest.raises(ValueError, match="angles must be 2 finite numbers"):
        s.record(1, 0, [1, 2], [0.1, 0.2, 0.3])
    assert s.n_recorded() == 1 and s.arrays()["angles"].shape == (1, 2)
    with pytest.raises(FileNotFoundError, match="the folder .*nowhere does not exist"):
        s.archive(tmp_path / "nowhere" / "copy.sqlite")


def test_loops_refuse_a_rate_or_sample_count_they_cannot_run(tmp_path):
    poses = PoseSet.random(NAMES[:2], 2, seed=0)
    s = Session.create(tmp_path / "s.sqlite", poses, sensor_names=[str(i) for i in range(22)],
                       repetitions=1)
    rng = np.random.default_rng(0)
    mapping = GloveMapping().fit(rng.random((30, 22)), rng.random((30, 2)))
    cal = TendonCalibration([6000, 6000], [7000, 7000])
    with CyberGloveEmulator() as emu, CyberGlove(emu.port, calibration=GloveCalibration.identity()) as g, \
            MaestroEmulator() as memu, MaestroServos(memu.port, channels=[0, 1], calibration=cal) as servos:
        with pytest.raises(ValueError, match="samples must be a whole number >= 1"):
            collect(s, g, lambda *a: None, servos=servos, samples=0)
        assert s.n_recorded() == 0 and not servos.sent          # refused before the servos moved
        for bad in (0, -5, float("nan")):
            with pytest.raises(ValueError, match="rate_hz must be a positive number"):
                teleop.teleoperate(g, mapping, servos, cycles=3, rate_hz=bad)
        assert not servos.sent
        kf = Keyframes([0.0, 0.5], [[0, 0], [0.5, 0.5]], NAMES[:2])
        with pytest.raises(ValueError, match="rate_hz must be a positive number"):
            kf.play(servos, rate_hz=0)
        with pytest.raises(ValueError, match="rate_hz must be a positive number"):
            kf.sample(0)
        assert not servos.sent


def test_a_keyframe_of_the_wrong_length_says_how_many_it_needs():
    kf = Keyframes([0.0], [[0.0, 0.0]], ("a", "b"))
    with pytest.raises(ValueError, match="a keyframe needs 2 activations \\(one per tendon: a, b\\), got 3"):
        kf.add(1.0, [0.1, 0.2, 0.3])
    assert len(kf.times) == 1
