"""Every loader names the file, says what is wrong with it and what to do, and leaves a
damaged file exactly as it was: truncated, garbage, empty, missing, the wrong kind."""
import json
import os
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from foamlab._util import write_json
from foamlab.lab.hardware import GloveCalibration, TendonCalibration
from foamlab.lab.poses import PoseSet
from foamlab.lab.session import Session
from foamlab.model.keyframes import Keyframes


# ----------------------------------------------------------------- JSON files
def _save_glove(path):
    GloveCalibration.identity(18).save(path)


def _save_tendons(path):
    TendonCalibration([6000, 6100], [7000, 5100], names=("a", "b")).save(path)


def _save_keyframes(path):
    Keyframes([0.0, 1.0], [[0.0, 0.0], [0.5, 0.2]], ("a", "b")).save(path)


# what each file is, how to make a good one, its loader, what the message must tell to do,
# and how to spoil one entry of it (a value its class refuses)
JSON_FILES = {
    "glove calibration": (_save_glove, GloveCalibration.load, "re-run the glove calibration",
                          "sensors", lambda d: d["sensors"][0].update(gain="steep")),
    "tendon calibration": (_save_tendons, TendonCalibration.load, "re-run the tendon calibration",
                           "tendons", lambda d: d["tendons"][0].update(full=float("inf"))),
    "keyframes": (_save_keyframes, Keyframes.load, "save them with Keyframes.save",
                  "keyframes", lambda d: d["keyframes"][1].update(activations=[2.0, 0.0])),
}


def _damage(path, kind):
    """Spoil a good file the way ``kind`` says; its bytes afterwards (None: removed)."""
    data = path.read_bytes()
    if kind == "truncated":                              # half its bytes, as a cut-off copy
        path.write_bytes(data[:len(data) // 2])
    elif kind == "garbage":                              # random bytes, same length
        path.write_bytes(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8).tobytes())
    elif kind == "text":                                 # readable, but not JSON
        path.write_bytes(b"gain 0.0123\noffset -0.5\n")
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "missing":
        path.unlink()
        return None
    return path.read_bytes()


@pytest.mark.parametrize("kind", ["truncated", "garbage", "text", "empty", "missing"])
@pytest.mark.parametrize("what", list(JSON_FILES))
def test_a_damaged_json_file_is_named_explained_and_left_alone(tmp_path, what, kind):
    save, load, todo = JSON_FILES[what][:3]
    path = tmp_path / "saved.json"
    save(path)
    load(path)                                           # the good file loads
    before = _damage(path, kind)
    with pytest.raises(FileNotFoundError if kind == "missing" else ValueError) as info:
        load(path)
    msg = str(info.value)
    assert str(path) in msg and todo in msg
    if kind == "missing":
        assert "does not exist" in msg and "check the path" in msg
        assert not path.exists()                         # nothing was created in its place
    else:
        assert "is truncated or not valid JSON" in msg
        assert path.read_bytes() == before               # still there, byte for byte


@pytest.mark.parametrize("what", list(JSON_FILES))
def test_a_json_file_with_a_missing_or_invalid_entry_is_called_damaged(tmp_path, what):
    save, load, todo, key, spoil = JSON_FILES[what]
    path = tmp_path / "saved.json"
    save(path)
    doc = json.loads(path.read_text())
    del doc[key]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"is a damaged foamlab {what} file \\(the entry '{key}' is missing"):
        load(path)
    save(path)
    doc = json.loads(path.read_text())
    spoil(doc)
    path.write_text(json.dumps(doc))
    before = path.read_bytes()
    with pytest.raises(ValueError) as info:              # the class's own check, with the file named
        load(path)
    assert str(path) in str(info.value) and "damaged" in str(info.value) and todo in str(info.value)
    assert path.read_bytes() == before


def test_a_json_file_of_another_kind_says_so(tmp_path):
    _save_keyframes(tmp_path / "motion.json")
    with pytest.raises(ValueError, match="not a foamlab glove calibration file .*'foamlab-keyframes'.*"
                                         "check the path"):
        GloveCalibration.load(tmp_path / "motion.json")
    with pytest.raises(ValueError, match="is a folder"):
        TendonCalibration.load(tmp_path)


def test_saving_into_a_missing_folder_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="the folder .*nowhere does not exist"):
        _save_glove(tmp_path / "nowhere" / "glove.json")


def test_an_interrupted_save_leaves_the_previous_file_whole(tmp_path):
    """A save that fails half-way (here: a file-size limit, as a full disk) keeps the old file."""
    path = tmp_path / "tendons.json"
    script = textwrap.dedent(f"""
        import resource, signal
        from foamlab.lab.hardware import TendonCalibration
        TendonCalibration([6000], [7000]).save({str(path)!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200, resource.RLIM_INFINITY))
        try:
            TendonCalibration([6000] * 20, [7000] * 20).save({str(path)!r})
        except OSError as err:
            print("failed:", err)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert "failed:" in out.stdout, out.stdout + out.stderr
    assert TendonCalibration.load(path).n_tendons == 1   # the earlier calibration, whole
    assert str(path) in out.stdout                        # and the error names the file
    assert sorted(os.listdir(tmp_path)) == ["tendons.json"]   # no temporary file left behind


def test_write_json_replaces_a_good_file(tmp_path):
    path = write_json(tmp_path / "x.json", "foamlab-test", {"a": 1})
    write_json(path, "foamlab-test", {"a": 2})
    assert json.loads(path.read_text())["a"] == 2 and sorted(os.listdir(tmp_path)) == ["x.json"]


# ------------------------------------------------------------------- sessions
def _make_session(path, recorded=20):
    poses = PoseSet.random(["a", "b"], 12, seed=0)
    s = Session.create(path, poses, sensor_names=[f"s{i}" for i in range(22)], repetitions=3)
    for p, r in s.todo()[:recorded]:
        s.record(p, r, np.arange(1, 23), np.linspace(0, 1, 22))
    s.close()


def _other_sqlite(path):
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE experiments (name TEXT, value REAL)")
    con.execute("INSERT INTO experiments VALUES ('x', 1.0)")
    con.commit()
    con.close()


SESSION_DAMAGE = {
    # kind: (what the message must say is wrong, what it must say to do)
    "truncated": ("is truncated", "copy it again"),
    "garbage": ("is not a foamlab session database", "check the path"),
    "empty": ("is not a foamlab session database", "check the path"),
    "other database": ("is not a foamlab session database", "check the path"),
    "corrupt pages": ("is a damaged or truncated foamlab session database", "restore a backup"),
}


@pytest.mark.parametrize("readonly", [False, True])
@pytest.mark.parametrize("kind", list(SESSION_DAMAGE))
def test_a_damaged_session_is_named_explained_and_left_alone(tmp_path, kind, readonly):
    path = tmp_path / "session.sqlite"
    if kind == "other database":
        _other_sqlite(path)
    else:
        _make_session(path)
        with Session(path) as good:                                   # the good file opens
            assert good.n_recorded() == 20
        if kind == "corrupt pages":                  # the file's size intact, its middle garbled
            data = bytearray(path.read_bytes())
            data[4096:len(data) - 4096] = np.random.default_rng(1).integers(
                0, 256, len(data) - 8192, dtype=np.uint8).tobytes()
            path.write_bytes(bytes(data))
        elif kind != "other database":
            _damage(path, kind)
    before = path.read_bytes()
    with pytest.raises(ValueError) as info:
        Session(path, readonly=readonly)
    msg = str(info.value)
    wrong, todo = SESSION_DAMAGE[kind]
    assert str(path) in msg and wrong in msg and todo in msg, msg
    assert path.read_bytes() == before                          # not converted, not repaired
    side = sorted(set(os.listdir(tmp_path)) - {"session.sqlite"})
    if readonly:      # a read-only SQLite connection may leave an index (-shm), never data
        assert all(os.path.getsize(tmp_path / f) == 0 for f in side if f.endswith("-wal"))
    else:
        assert not side                                         # no side files left beside it


@pytest.mark.parametrize("readonly", [False, True])
def test_a_missing_session_says_so_and_recording_a_new_one_still_creates_it(tmp_path, readonly):
    path = tmp_path / "new" / "session.sqlite"
    with pytest.raises(FileNotFoundError) as info:
        Session(path, readonly=readonly)
    msg = str(info.value)
    assert str(path) in msg and "does not exist" in msg and "check the path" in msg
    assert "Session.create" in msg and not path.exists()
    _make_session(path, recorded=1)                  # creating one at a new path still works
    with Session(path, readonly=readonly) as again:
        assert again.n_recorded() == 1


def test_a_session_with_a_damaged_meta_table_is_called_damaged(tmp_path):
    path = tmp_path / "session.sqlite"
    _make_session(path)
    con = sqlite3.connect(path)
    con.execute("DELETE FROM meta WHERE key = 'repetitions'")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="is a damaged foamlab session database .*repetitions"):
        Session(path)
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = 'something-else' WHERE key = 'format'")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="is not a foamlab session database .*meta table does not say"):
        Session(path)
