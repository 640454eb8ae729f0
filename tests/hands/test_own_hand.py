"""A user's own hand, end to end: content-keyed outputs, hand files everywhere, units,
damaged files and the messages a new user meets first."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import foamlab
from foamlab import Hand, ik
from foamlab.ik import datasets
from foamlab.ik.datasets import Dataset, generate

from conftest import make_finger


def rerouted(hand: Hand) -> Hand:
    """The same hand, same name, with its flexor moved to the other side's nodes."""
    tendons = dict(hand.tendons)
    tendons["flexor"] = tendons["flexor"][1:]          # tied one node lower
    return Hand.from_arrays(hand.nodes, hand.tets, pins=hand.pins, tendons=tendons,
                            fingertips=hand.fingertips, metadata=dict(hand.metadata))


# ------------------------------------------------------------------ stale results
def test_a_rerouted_hand_never_gets_the_old_dataset(tmp_path, finger):
    out = tmp_path / "finger.npz"
    first = generate(finger, 3, seed=0, high=0.6, out=out, progress=False)
    again = generate(finger, 3, seed=0, high=0.6, out=out, progress=False)
    assert again.reused and np.array_equal(again.fingertips, first.fingertips)
    other = rerouted(finger)
    assert other.metadata["name"] == finger.metadata["name"]
    with pytest.raises(ValueError, match="hand's content"):
        generate(other, 3, seed=0, high=0.6, out=out, progress=False)
    fresh = generate(other, 3, seed=0, high=0.6, out=out, progress=False, overwrite=True)
    assert not fresh.reused
    assert np.abs(fresh.fingertips - first.fingertips).max() > 1e-4
    sim = foamlab.Simulator(other)
    np.testing.assert_allclose(sim.solve(fresh.activations[0]).fingertips.ravel(), fresh.fingertips[0],
                               atol=1e-7)


def test_interrupted_parts_of_another_hand_are_refused(tmp_path, finger):
    out = tmp_path / "finger.npz"
    with pytest.raises(KeyboardInterrupt):
        def stop(*_):
            raise KeyboardInterrupt
        generate(finger, 4, seed=0, high=0.3, chunk_size=2, out=out, progress=False, on_chunk=stop)
    with pytest.raises(ValueError, match="hand_digest"):
        generate(rerouted(finger), 4, seed=0, high=0.3, chunk_size=2, out=out, progress=False)


def test_simulator_cache_is_keyed_by_content(finger):
    a = datasets._simulator(finger, {})
    b = datasets._simulator(rerouted(finger), {})
    assert a is not b and a.hand.digest() != b.hand.digest()
    assert datasets._simulator(make_finger(), {}) is a          # same content, another object


# ------------------------------------------------------------ hands everywhere
def test_a_dataset_stores_its_hand_and_compare_uses_it(tmp_path, finger):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate(finger, 12, seed=0, high=0.5, out=train, progress=False)
    generate(finger, 3, seed=1, high=0.5, out=test, progress=False)
    loaded = Dataset.load(train)
    assert loaded.hand.digest() == finger.digest() == loaded.metadata["hand_digest"]
    rows = ik.compare(train, test, tmp_path / "ik", ["nn"], [12], progress=None)
    assert rows and rows[0]["mean_mm"] < 50
    with pytest.raises(ValueError, match="another hand"):        # passing another hand is refused
        ik.compare(train, test, tmp_path / "ik2", ["nn"], [12], hand=rerouted(finger), progress=None)
    with pytest.raises(ValueError, match="another hand"):        # the shipped hand too
        ik.compare(train, test, tmp_path / "ik3", ["nn"], [12], hand="four_finger", progress=None)


def test_datasets_of_different_hands_are_not_compared(tmp_path, finger):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate(finger, 12, seed=0, high=0.5, out=train, progress=False)
    generate(rerouted(finger), 3, seed=1, high=0.5, out=test, progress=False)
    with pytest.raises(ValueError, match="different hands"):
        ik.compare(train, test, tmp_path / "ik", ["nn"], [12], progress=None)


def test_command_lines_take_a_hand_file(tmp_path, finger):
    hand_file = finger.save(tmp_path / "my_hand.json")
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    for out, n, seed in ((train, 12, 0), (test, 3, 1)):
        done = subprocess.run([sys.executable, "-m", "foamlab", "datasets", "--hand", str(hand_file), "--n", str(n),
                               "--seed", str(seed), "--high", "0.5", "--out", str(out), "--no-progress"],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    assert Dataset.load(train).metadata["hand_digest"] == finger.digest()
    done = subprocess.run([sys.executable, "-m", "foamlab", "ik", "compare", "--train", str(train), "--test",
                           str(test), "--sizes", "12", "--methods", "nn", "--seeds", "1", "--out",
                           str(tmp_path / "ik"), "--hand", str(hand_file)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_hands_by_name_file_or_object(tmp_path, finger):
    assert foamlab.hands.available() == ["four_finger", "anthropomorphic", "gripper", "three_finger"]
    path = finger.save(tmp_path / "f.json")
    for spec in ("four_finger", path, str(path), path.with_suffix(".npz"), finger):
        assert isinstance(foamlab.hands.get(spec), Hand)
    with pytest.raises(ValueError, match="four_finger.*hand file"):
        foamlab.hands.get("twofinger")
    with pytest.raises(FileNotFoundError, match="check the path"):
        foamlab.hands.get(tmp_path / "nothing.json")


def test_datasets_without_a_stored_hand_need_it_named(tmp_path, finger):
    ds = generate(finger, 3, seed=0, high=0.3, progress=False)
    ds.hand = None
    with pytest.raises(ValueError, match="not a built-in hand.*--hand"):
        ik.dataset_hand(ds)
    assert ik.dataset_hand(ds, finger) is finger


# ------------------------------------------------------------------------ units
def test_a_hand_in_millimetres_is_refused_with_the_scale_to_pass(finger):
    with pytest.raises(ValueError, match=r"millimetres; pass scale=0\.001"):
        Hand.from_arrays(finger.nodes * 1000, finger.tets, pins=finger.pins)
    with pytest.raises(ValueError, match="foamlab expects metres"):
        Hand.from_arrays(finger.nodes * 1e-6, finger.tets, pins=finger.pins)
    back = Hand.from_arrays(finger.nodes * 1000, finger.tets, pins=finger.pins, scale=1e-3)
    np.testing.assert_allclose(back.nodes, finger.nodes)


# ------------------------------------------------------------- damaged files
def test_damaged_hand_files_name_the_file(tmp_path, finger):
    path = finger.save(tmp_path / "hand.json")
    npz = path.with_suffix(".npz")
    text, blob = path.read_text(), npz.read_bytes()
    path.write_text(text[:len(text) // 2])
    with pytest.raises(ValueError, match=r"hand\.json is truncated or not valid JSON"):
        Hand.load(path)
    path.write_text(text)
    npz.write_bytes(blob[:len(blob) // 2])
    with pytest.raises(ValueError, match=r"hand\.npz .*truncated or damaged"):
        Hand.load(path)
    npz.unlink()
    with pytest.raises(FileNotFoundError, match=r"hand\.npz, which is missing"):
        Hand.load(path)
    assert path.read_text() == text                          # nothing of the user's is touched


def test_damaged_datasets_name_the_file(tmp_path, finger):
    path = generate(finger, 3, seed=0, high=0.3, progress=False).save(tmp_path / "ds.npz")
    blob = path.read_bytes()
    path.write_bytes(blob[:len(blob) // 2])
    with pytest.raises(ValueError, match=r"ds\.npz is truncated or damaged"):
        Dataset.load(path)
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match=r"ds\.npz"):
        Dataset.load(path)
    with pytest.raises(FileNotFoundError, match=r"nothing\.npz: check the path"):
        Dataset.load(tmp_path / "nothing.npz")
    with pytest.raises(ValueError, match="truncated or damaged"):   # generate never overwrites it
        generate(finger, 3, seed=0, high=0.3, out=path, progress=False)
    assert path.read_bytes() == b"not a zip file at all"


# ----------------------------------------------------------------- messages
def test_fingertip_names_are_listed(four_finger_sim):
    res = four_finger_sim.solve(np.zeros(10))
    with pytest.raises(ValueError, match="'finger1', 'finger2', 'finger3', 'finger4'"):
        res.fingertip("thumb")


def test_activations_and_forces_by_name(four_finger_sim):
    sim = four_finger_sim
    by_name = sim.solve({"finger2_flexor": 0.4})
    a = np.zeros(10)
    a[2] = 0.4
    np.testing.assert_allclose(by_name.fingertips, sim.solve(a).fingertips, atol=1e-7)
    with pytest.raises(ValueError, match="unknown tendon.*finger1_flexor"):
        sim.solve({"thumb_flexor": 0.4})
    with pytest.raises(ValueError, match="activation of tendon 'finger1_flexor' must be a number"):
        sim.solve({"finger1_flexor": "a lot"})
    pushed = sim.solve(np.zeros(10), forces={"finger1": (0.0, 0.0, -1.0)})
    forces = sim.hand.nodal_forces({"finger1": (0.0, 0.0, -1.0)})
    assert forces.sum(axis=0) == pytest.approx([0, 0, -1.0])
    assert pushed.fingertip("finger1")[2] < sim.solve(np.zeros(10)).fingertip("finger1")[2] - 1e-4
    with pytest.raises(ValueError, match="no fingertip 'thumb'"):
        sim.solve(np.zeros(10), forces={"thumb": (0, 0, 1)})
    with pytest.raises(ValueError, match="forces must be"):
        sim.solve(np.zeros(10), forces="down")


def test_too_large_sizes_say_which_option(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 30, seed=0, high=0.3, out=train, progress=False)
    generate("four_finger", 2, seed=1, high=0.3, out=test, progress=False)
    done = subprocess.run([sys.executable, "-m", "foamlab", "ik", "compare", "--train", str(train), "--test",
                           str(test), "--methods", "nn", "--out", str(tmp_path / "ik")],
                          capture_output=True, text=True)
    assert done.returncode == 2
    assert "--sizes" in done.stderr and "30 converged poses" in done.stderr
    helped = subprocess.run([sys.executable, "-m", "foamlab", "ik", "compare", "--help"], capture_output=True,
                            text=True)
    assert "default: 100,300,1000" in " ".join(helped.stdout.split())


def test_evaluate_refuses_a_learner_of_another_hand(finger, four_finger_sim):
    ds = generate(finger, 10, seed=0, high=0.3, progress=False)
    learner = foamlab.ik.learners.NearestNeighbor().fit(ds.fingertips, ds.activations)
    with pytest.raises(ValueError, match="different hands|1 fingertips"):
        ik.evaluate(learner, four_finger_sim, np.zeros((2, 12)))
    learner.hand_digest_ = ds.metadata["hand_digest"]
    with pytest.raises(ValueError, match="another hand"):
        ik.evaluate(learner, foamlab.Simulator(rerouted(finger)), ds.fingertips[:2])
    assert ik.evaluate(learner, foamlab.Simulator(finger), ds.fingertips[:2])["n_targets"] == 2


# ---------------------------------------------------------------- small things
def test_a_dataset_prints_its_summary(finger):
    ds = generate(finger, 300, seed=0, high=0.3, progress=False)
    text = repr(ds)
    assert len(text) < 300 and "300 poses of test_finger" in text


def test_a_hand_name_with_a_dot_keeps_it(tmp_path, finger):
    path = finger.save(tmp_path / "hand_v1.5")
    assert path.name == "hand_v1.5.json" and (tmp_path / "hand_v1.5.npz").exists()
    assert Hand.load(tmp_path / "hand_v1.5").digest() == finger.digest()
    assert Hand.load(path).digest() == finger.digest()


def test_rerunning_the_command_says_it_solved_nothing(tmp_path):
    out = tmp_path / "ds.npz"
    cmd = [sys.executable, "-m", "foamlab", "datasets", "--n", "3", "--high", "0.2", "--out", str(out),
           "--no-progress"]
    assert "wrote" in subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    again = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert "nothing to solve" in again and "wrote" not in again


def test_small_jobs_run_in_process_and_big_ones_feed_every_worker():
    assert datasets._plan_workers(100, 2, 250, None) == (1, 250)
    assert datasets._plan_workers(600, 2, 250, None) == (2, 150)      # 4 chunks: 2 per worker
    assert datasets._plan_workers(100_000, 2, 250, None) == (2, 250)
    ds = generate("four_finger", 3, seed=0, high=0.2, n_workers=2, progress=False)
    assert ds.metadata["workers"] == 1 and ds.metadata["workers_asked"] == 2


def test_resuming_with_other_workers_keeps_the_parts(tmp_path, finger, monkeypatch, caplog, capsys):
    out = tmp_path / "ds.npz"
    monkeypatch.setattr(datasets, "SMALL_JOB", 0)
    calls = []

    def stop_after_first(k, done, total):
        calls.append(k)
        if done == 1:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):          # one worker: chunks of 250 would be 1; ask 4
        generate(finger, 8, seed=0, high=0.3, chunk_size=4, out=out, progress=False,
                 on_chunk=stop_after_first)
    # the library says so through logging (a warning), not print
    said = [r for r in caplog.records if r.name == "foamlab.ik.datasets"]
    assert len(said) == 1 and said[0].levelname == "WARNING"
    assert "interrupted: 1 of 2 chunks are saved in" in said[0].getMessage()
    assert "interrupted" not in capsys.readouterr().out
    manifest = json.loads((tmp_path / "ds.npz.parts" / "manifest.json").read_text())
    assert manifest["chunk_size"] == 4
    ds = generate(finger, 8, seed=0, high=0.3, chunk_size=250, n_workers=1, out=out, progress=False)
    assert ds.metadata["poses_solved_this_run"] == 4 and ds.converged.all()


def test_tab_completion_finds_the_lazy_chapters():
    names = dir(foamlab)
    for chapter in ("model", "sim", "view", "design", "lab", "validation", "ik", "fabrication", "bench"):
        assert chapter in names


def test_the_hands_readme_own_hand_example_runs(tmp_path, monkeypatch):
    readme = (Path(__file__).resolve().parents[2] / "foamlab" / "hands" / "README.md").read_text()
    section = readme.split("## Your own hand", 1)[1]
    scan_code, code = [block.split("```", 1)[0] for block in section.split("```python\n")[1:3]]
    monkeypatch.chdir(tmp_path)
    scan = {}
    exec(compile(scan_code, "foamlab/hands/README.md", "exec"), scan)           # from_surface's worked example
    assert scan["hand"].tendon_names == ["index_flexor", "index_extensor", "middle_flexor", "middle_extensor"]
    assert Hand.load(tmp_path / "my_scan.json").digest() == scan["hand"].digest()
    scope = {}
    exec(compile(code, "foamlab/hands/README.md", "exec"), scope)
    assert scope["res"].converged and scope["hand"].n_tendons == 1
    tip_rest = scope["hand"].rest_fingertips()[0]
    assert scope["res"].fingertip("tip")[0] < tip_rest[0] - 0.005        # the flexor curls it toward -x
    assert Hand.load(tmp_path / "my_finger.json").digest() == scope["hand"].digest()


def test_a_wheel_installed_foamlab_finds_the_shipped_hands_through_foamlab_data(tmp_path):
    # away from its clone the data folder is named by FOAMLAB_DATA; a wrong one says what to do
    code = "import foamlab; print(foamlab.hands.four_finger().n_tendons)"
    env = {**os.environ, "FOAMLAB_DATA": str(foamlab.hands.DATA_DIR)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert done.returncode == 0 and done.stdout.strip() == "10", done.stderr
    env["FOAMLAB_DATA"] = str(tmp_path / "nowhere")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert done.returncode == 1 and "set FOAMLAB_DATA to the data/ folder" in done.stderr
