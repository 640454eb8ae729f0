"""Motion capture in: readers checked on files written by a second writer (the pure-Python
`c3d` package, hand-made Vicon CSVs), the fingertip estimate and the registration against
their targets (issue 15)."""
import hashlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import foamlab
from foamlab.validation import mocap
from foamlab.validation.markers import DEFAULT_MARKER_HEIGHT, MarkerModel, fingertip
from foamlab.validation.mocap import MocapTrial, MocapWarning
from foamlab.validation.registration import kabsch, register

c3d = pytest.importorskip("c3d")
pytestmark = pytest.mark.filterwarnings("ignore:No analog data found:UserWarning")   # the c3d package's


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------------ C3D
def _c3d_package_file(path, points_mm, labels, rate=120.0, units="mm"):
    """A C3D written by the pure-Python c3d package: NaN samples are occluded (residual -1)."""
    w = c3d.Writer(point_rate=rate, point_units=f"{units:4s}")
    for frame in points_mm:
        p = np.zeros((len(labels), 5))
        seen = np.isfinite(frame).all(axis=1)
        p[seen, :3] = frame[seen]
        p[:, 3] = np.where(seen, 0.5, -1.0)
        w.add_frames([(p, np.zeros((0, 0)))])
    w.set_point_labels(labels)
    with open(path, "wb") as fh:
        w.write(fh)


def test_c3d_from_the_c3d_package_reads_in_metres_with_occlusions_as_nan(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-500, 500, (7, 3, 3))
    pts[2, 1] = np.nan
    pts[5, 0] = np.nan
    path = tmp_path / "other.c3d"
    _c3d_package_file(path, pts, ["Hand:A", "Hand:B", "C"])
    before = _digest(path)
    trial = mocap.load(path)
    assert _digest(path) == before, "a loader never changes its file"
    assert trial.labels == ["Hand:A", "Hand:B", "C"]
    assert trial.rate == 120.0 and trial.points.shape == (7, 3, 3)
    assert np.isnan(trial.points[2, 1]).all() and np.isnan(trial.points[5, 0]).all()
    seen = np.isfinite(pts)
    np.testing.assert_allclose(trial.points[seen], pts[seen] * 1e-3, atol=1e-6)   # float32 in the file
    assert trial.index("A") == 0 and trial.index("Hand:B") == 1
    assert not trial.synthetic


def test_c3d_in_metres_is_not_scaled(tmp_path):
    pts = np.array([[[0.1, 0.2, 0.3]], [[0.4, 0.5, 0.6]]])
    path = tmp_path / "m.c3d"
    _c3d_package_file(path, pts, ["M"], units="m")
    np.testing.assert_allclose(mocap.load(path).points, pts, atol=1e-7)


def test_write_c3d_is_read_by_the_c3d_package(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.5, 0.5, (5, 4, 3))
    pts[3, 2] = np.nan
    meta = {"parameters": {"FOAMLAB": {"SOURCE": "SYNTHETIC test", "STATION_FIRST": list(range(300))}},
            "events": [("finger1_flexor 10% up", 0.02), ("finger1_flexor 20% up", 0.04)]}
    path = mocap.write_c3d(tmp_path / "ours.c3d", MocapTrial(list("abcd"), pts, 50.0, meta))
    with open(path, "rb") as fh:
        reader = c3d.Reader(fh)
        labels = [s.strip() for s in reader.point_labels]
        frames = [p for _, p, _ in reader.read_frames()]
        units = reader.get("POINT:UNITS").string_value.strip()
    assert labels == list("abcd") and units == "mm" and len(frames) == 5
    frames = np.array(frames)
    assert frames[3, 2, 3] == -1, "an occluded sample is written with residual -1"
    seen = np.isfinite(pts).all(axis=2)
    np.testing.assert_allclose(frames[..., :3][seen], pts[seen] * 1e3, atol=1e-3)
    back = mocap.read_c3d(path)                 # and our reader gets everything back
    assert back.synthetic and back.metadata["parameters"]["FOAMLAB"]["STATION_FIRST"] == list(range(300))
    assert [lab for lab, _ in back.metadata["events"]] == ["finger1_flexor 10% up", "finger1_flexor 20% up"]
    np.testing.assert_allclose([t for _, t in back.metadata["events"]], [0.02, 0.04], atol=1e-6)
    again = mocap.read_c3d(mocap.write_c3d(tmp_path / "again.c3d", back))   # a trial read can be written back
    np.testing.assert_array_equal(again.points, back.points)
    assert again.metadata["parameters"]["FOAMLAB"] == back.metadata["parameters"]["FOAMLAB"]


def test_write_c3d_replaces_atomically_and_refuses_bad_input(tmp_path):
    path = tmp_path / "t.c3d"
    mocap.write_c3d(path, MocapTrial(["a"], np.zeros((2, 1, 3)), 100.0))
    mocap.write_c3d(path, MocapTrial(["a"], np.ones((3, 1, 3)), 100.0))
    assert mocap.load(path).n_frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.c3d"], "no temporary file is left"
    with pytest.raises(ValueError, match=".c3d"):
        mocap.write_c3d(tmp_path / "t.txt", MocapTrial(["a"], np.zeros((1, 1, 3)), 100.0))
    with pytest.raises(ValueError, match="unique"):
        MocapTrial(["a", "a"], np.zeros((1, 2, 3)), 100.0)


def test_damaged_or_unknown_files_are_refused_and_left_alone(tmp_path):
    bad = tmp_path / "broken.c3d"
    bad.write_bytes(b"\x02P" + b"\x00" * 100)
    before = _digest(bad)
    with pytest.raises(ValueError, match="not a readable C3D"):
        mocap.load(bad)
    assert _digest(bad) == before
    with pytest.raises(FileNotFoundError):
        mocap.load(tmp_path / "missing.c3d")
    (tmp_path / "x.trc").write_text("")
    with pytest.raises(ValueError, match=r"\.c3d or as a Vicon"):
        mocap.load(tmp_path / "x.trc")


# ------------------------------------------------------------------ Vicon CSV
CSV_SEMICOLON = """Devices
1000
;;Force Plate 1 - Force;;
Frame;Sub Frame;Fx;Fy;Fz
;;N;N;N
1;0;0,1;0,2;0,3

Trajectories
100
;;hand:F1;;;hand:F2;;;hand:F3;;
Frame;Sub Frame;X;Y;Z;X;Y;Z;X;Y;Z
;;mm;mm;mm;mm;mm;mm;mm;mm;mm
1;0;10,5;20;30;-1,25;2;3;100;200;300
2;0;11,5;21;31;;;;101;201;301
4;0;13,5;23;33;-1,5;2;3;;;

Model Outputs
100
;;hand:Angle;;
Frame;Sub Frame;X;Y;Z
;;deg;deg;deg
1;0;1;2;3
"""


def test_vicon_csv_with_semicolons_decimal_commas_gaps_and_other_blocks(tmp_path):
    path = tmp_path / "session.csv"
    path.write_text(CSV_SEMICOLON)
    before = _digest(path)
    trial = mocap.load(path)
    assert _digest(path) == before
    assert trial.labels == ["hand:F1", "hand:F2", "hand:F3"] and trial.rate == 100.0
    assert trial.n_frames == 4, "frame 3 is missing from the export: it becomes a frame of NaN"
    np.testing.assert_allclose(trial.points[0, 0], [0.0105, 0.020, 0.030])
    np.testing.assert_allclose(trial.points[0, 1], [-0.00125, 0.002, 0.003])
    assert np.isnan(trial.points[1, 1]).all(), "empty cells are occluded, never 0"
    assert np.isnan(trial.points[2]).all() and np.isnan(trial.points[3, 2]).all()
    assert trial.metadata["first_frame"] == 1 and trial.metadata["delimiter"] == ";"


def test_vicon_csv_with_commas_and_centimetres(tmp_path):
    text = ("Trajectories\n200\n,,M1,,,M2,,\nFrame,Sub Frame,X,Y,Z,X,Y,Z\n,,cm,cm,cm,mm,mm,mm\n"
            "1,0,1.5,2,3,4,5,6\n2,0,,,,7,8,9\n")
    path = tmp_path / "commas.csv"
    path.write_text(text)
    trial = mocap.load(path)
    np.testing.assert_allclose(trial.points[0], [[0.015, 0.02, 0.03], [0.004, 0.005, 0.006]])
    assert np.isnan(trial.points[1, 0]).all() and trial.rate == 200.0


@pytest.mark.parametrize("text, message", [
    ("Devices\n100\n,,Plate\nFrame,Sub Frame,Fx\n,,N\n1,0,1\n", "no 'Trajectories' block"),
    ("Trajectories\n100\n,,M1,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,a,b,c\n", "not numbers"),
    ("Trajectories\n100\n,,M1,,\nFrame,Sub Frame,X,Y\n,,mm,mm\n1,0,1,2\n", "X, Y and Z"),
    ("Trajectories\n100\n,,M1,,\nFrame,Sub Frame,X,Y,Z\n,,in,in,in\n1,0,1,2,3\n", "unit 'in'"),
])
def test_bad_csv_exports_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    before = _digest(path)
    with pytest.raises(ValueError, match=message):
        mocap.load(path)
    assert _digest(path) == before


# ------------------------------------------------------------ fingertip estimate
def _ring(centre, normal, rng, k=4):
    """k markers in the plane through ``centre`` with ``normal``, irregularly spaced."""
    n = normal / np.linalg.norm(normal)
    u = np.cross(n, [1.0, 0.3, 0.1])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    rad = rng.uniform(0.005, 0.012, k)
    pts = centre + (rad * np.cos(ang))[:, None] * u + (rad * np.sin(ang))[:, None] * v
    return pts - pts.mean(axis=0) + centre, n


def test_fingertip_recovers_the_construction_noise_free_within_0_1_mm():
    rng = np.random.default_rng(2)
    for _ in range(50):
        centre = rng.uniform(-0.2, 0.2, 3)
        pts, n = _ring(centre, rng.normal(size=3), rng)
        tip = centre + 0.005 * n
        distal = n + 0.5 * rng.normal(size=3) * 0.3                 # roughly along the finger
        assert np.linalg.norm(fingertip(pts, distal=distal) - tip) < 1e-4
        assert np.linalg.norm(fingertip(pts, distal=-n) - (centre - 0.005 * n)) < 1e-4


def test_fingertip_with_one_marker_of_four_hidden_uses_the_cluster_shape():
    rng = np.random.default_rng(3)
    ring, n = _ring(np.zeros(3), np.array([0.0, 0.0, 1.0]), rng)
    frames, truth = [], []
    for _ in range(20):                                   # the cluster moves rigidly
        R = Rotation.random(random_state=rng).as_matrix()
        t = rng.uniform(-0.3, 0.3, 3)
        frames.append(ring @ R.T + t)
        truth.append(t + 0.005 * R @ n)
    frames, truth = np.array(frames), np.array(truth)
    distal = np.array([R @ n for R in [kabsch(ring, f)[0] for f in frames]])
    hidden = frames.copy()
    for i in range(0, 20, 2):
        hidden[i, i % 4] = np.nan                        # every other frame misses one marker
    est = fingertip(hidden, distal=distal)
    assert np.abs(est - truth).max() < 1e-4
    est = fingertip(hidden[::2], distal=distal[::2], reference=ring)   # no full frame: give the shape
    assert np.abs(est - truth[::2]).max() < 1e-4


def test_fingertip_says_when_fewer_than_three_markers_are_seen():
    ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]) * 0.006
    frames = np.stack([ring, ring, ring])
    frames[1, :2] = np.nan
    with pytest.warns(MocapWarning, match="1 of 3 frames see fewer than 3"):
        est = fingertip(frames, distal=(0, 0, 1))
    assert np.isnan(est[1]).all() and np.isfinite(est[[0, 2]]).all()
    with pytest.raises(ValueError, match="distal"):
        fingertip(ring, distal=(0, 0, 0))


# ------------------------------------------------------------------ registration
@pytest.fixture(scope="module")
def hand():
    return foamlab.hands.four_finger()


@pytest.fixture(scope="module")
def markers(hand):
    return MarkerModel.for_hand(hand)


def _transform_errors(R, t, R_true, t_true, points):
    """(degrees, max mm over points) between two maps x_hand = R x_lab + t."""
    angle = np.degrees(Rotation.from_matrix(R @ R_true.T).magnitude())
    lab = (points - t_true) @ R_true                      # lab coordinates of hand points
    return angle, 1e3 * np.abs(lab @ R.T + t - points).max()


def test_registration_recovers_a_known_transform_noise_free(hand, markers):
    rng = np.random.default_rng(4)
    M = markers.positions_at(hand.nodes)
    for _ in range(5):
        R_true = Rotation.random(random_state=rng).as_matrix()
        t_true = rng.uniform(-2, 2, 3)
        lab = (M - t_true) @ R_true
        lab[rng.choice(len(M), 3, replace=False)] = np.nan          # a few occluded markers
        R, t, rms = register(lab, markers)
        deg, mm = _transform_errors(R, t, R_true, t_true, hand.nodes)
        assert deg < 0.05 and mm < 0.05 and rms < 1e-6
        assert np.isclose(np.linalg.det(R), 1.0)


def test_registration_with_1_mm_noise_is_as_good_as_a_least_squares_rigid_fit(hand, markers):
    rng = np.random.default_rng(5)
    M = markers.positions_at(hand.nodes)
    ours, plain = [], []
    for _ in range(40):
        R_true = Rotation.random(random_state=rng).as_matrix()
        t_true = rng.uniform(-2, 2, 3)
        lab = (M - t_true) @ R_true + rng.normal(0, 1e-3 / np.sqrt(3), M.shape)     # 1 mm RMS
        reg = register(lab, markers, placement=0.0)        # markers exactly where the model says
        ours.append(_transform_errors(reg.R, reg.t, R_true, t_true, hand.nodes))
        plain.append(_transform_errors(*kabsch(lab, M), R_true, t_true, hand.nodes))
    ours, plain = np.mean(ours, axis=0), np.mean(plain, axis=0)
    assert np.all(ours <= 1.05 * plain), (ours, plain)
    assert 0.8 < np.sqrt(np.mean(reg.residuals[reg.used] ** 2)) / 1e-3 < 1.2


def test_icp_to_the_surface_beats_a_rigid_fit_when_markers_are_stuck_on_off_target(hand, markers):
    from foamlab.validation.markers import attach_points, place_points
    rng = np.random.default_rng(6)
    M = markers.positions_at(hand.nodes)
    on = markers.on_surface
    ours, plain = [], []
    for _ in range(15):
        placed = M.copy()                                 # 1.5 mm off along the surface
        face, bary, _ = attach_points(hand.nodes, hand.faces, M[on] + rng.normal(0, 0.0015, (on.sum(), 3)))
        placed[on] = place_points(hand.nodes, hand.faces[face], bary, np.full(on.sum(), markers.height))
        R_true = Rotation.random(random_state=rng).as_matrix()
        t_true = rng.uniform(-2, 2, 3)
        lab = (placed - t_true) @ R_true + rng.normal(0, 0.0003, M.shape)
        reg = register(lab, markers)
        ours.append(_transform_errors(reg.R, reg.t, R_true, t_true, hand.nodes))
        plain.append(_transform_errors(*kabsch(lab, M), R_true, t_true, hand.nodes))
        # as an ICP to the bare mesh sees them, markers sit their height off it (the paper's 4.05 mm)
        assert 3.5e-3 < reg.surface_rms_ignoring_height < 4.5e-3 and reg.surface_rms < 1e-3
    assert np.mean(ours, axis=0)[1] < 0.6 * np.mean(plain, axis=0)[1]


def test_registration_refuses_too_few_or_collinear_markers(hand, markers):
    M = markers.positions_at(hand.nodes)
    few = np.full_like(M, np.nan)
    few[:3] = M[:3]
    with pytest.raises(ValueError, match="at least 4 visible markers, 3 of 28"):
        register(few, markers)
    line = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 1e-6], [0.05, 1e-6, 0]])
    with pytest.raises(ValueError, match="nearly on a line"):
        register(line, line)
    with pytest.raises(ValueError, match=r"\(28, 3\)"):
        register(M[:5], markers)


def test_registration_never_reflects(hand, markers):
    M = markers.positions_at(hand.nodes)
    mirrored = M * [-1, 1, 1]
    R, t, rms = register(mirrored, M)
    assert np.isclose(np.linalg.det(R), 1.0) and rms > 0.01


# ------------------------------------------------------------------ marker model
def test_marker_model_follows_the_foam_and_saves(tmp_path, hand, markers):
    assert markers.names[:4] == ["finger1_tip1", "finger1_tip2", "finger1_tip3", "finger1_tip4"]
    x = hand.nodes + [0.01, -0.02, 0.005]                  # the whole hand moved: markers follow
    moved = markers.positions_at(x)
    on = markers.on_surface
    np.testing.assert_allclose(moved[on], markers.positions[on] + [0.01, -0.02, 0.005], atol=1e-12)
    np.testing.assert_allclose(moved[~on], markers.positions[~on])
    path = markers.save(tmp_path / "markers.json")
    back = MarkerModel.load(path, hand)
    assert back.names == markers.names and np.allclose(back.positions, markers.positions)
    (tmp_path / "node.json").write_text('{"format": "foamlab-markers", "version": 1, "markers": '
                                        '[{"name": "n0", "kind": "foam", "node": 5}]}')
    m = MarkerModel.load(tmp_path / "node.json", hand)
    assert np.isclose(np.linalg.norm(m.positions[0] - hand.nodes[5]), DEFAULT_MARKER_HEIGHT)
    with pytest.raises(ValueError, match="fingertips"):
        MarkerModel(hand, ["a"], ["tip"], ["thumb"], [[0, 0, 0.1]])


def test_fingertips_of_a_curled_finger_keep_their_sign(hand, markers):
    """The distal direction follows the cluster as a rigid body: however far a finger
    curls, the 5 mm offset points out of the tip (checked against the nodes' tip)."""
    sim = foamlab.Simulator(hand)
    prev = None
    for a in np.linspace(0.2, 1.0, 5):
        acts = np.zeros(hand.n_tendons)
        acts[hand.tendon_names.index("finger2_extensor")] = a
        prev = sim.solve(acts, x0=prev)
        tips = markers.fingertips(markers.positions_at(prev.x))
        assert np.linalg.norm(tips - prev.fingertips, axis=1).max() < 4e-3
