"""The validation protocol, the virtual lab and parameter identification (issue 15): a
small foam finger in the virtual lab keeps these fast; the implicit-function Jacobian is
also checked on the four-finger hand."""
import json

import numpy as np
import pytest

import foamlab
from conftest import make_finger
from foamlab.validation import identify, mocap, virtual_lab
from foamlab.validation.markers import MarkerModel
from foamlab import validation
from foamlab.validation.identify import HandModel, Parameters
from foamlab.validation import Protocol, Schedule, Station

pytestmark = [pytest.mark.filterwarnings("ignore::foamlab.validation.mocap.MocapWarning"),
              pytest.mark.filterwarnings("ignore:No analog data found:UserWarning")]


@pytest.fixture(scope="module")
def finger():
    return make_finger()


@pytest.fixture(scope="module")
def session(finger, tmp_path_factory):
    """Five SYNTHETIC trials of the finger in the virtual lab, written as C3D."""
    lab = virtual_lab.VirtualLab(finger, seed=1)
    folder = tmp_path_factory.mktemp("lab")
    paths = lab.write_session(folder, 5)
    return lab, folder, paths


@pytest.fixture(scope="module")
def measured(finger, session):
    lab, folder, paths = session
    markers = MarkerModel.for_hand(finger)
    rest = validation.rest_pose(finger)
    ms = [validation.measure(p, markers, lab.protocol, rest=rest) for p in paths]
    cal = markers.calibrated(np.nanmean([m.rest_points for m in ms[:3]], axis=0), rest=rest)
    return ms, cal, rest


# ---------------------------------------------------------------------- protocol
def test_the_virtual_lab_refuses_a_session_of_no_trials(session, tmp_path):
    lab = session[0]
    with pytest.raises(ValueError, match="n_trials must be a whole number >= 1"):
        lab.write_session(tmp_path / "none", 0)
    assert not (tmp_path / "none").exists()


def test_the_papers_protocol():
    hand = foamlab.hands.four_finger()
    p = Protocol.paper(hand)
    st = p.stations()
    assert p.levels == (0.0, 0.1, 0.2, 0.3, 0.4, 0.5) and len(st) == 10 * 11
    assert [s.label for s in st[:11]] == [f"finger1_flexor {v}% up" for v in (0, 10, 20, 30, 40, 50)] + \
        [f"finger1_flexor {v}% down" for v in (40, 30, 20, 10, 0)]
    assert Station.parse("finger1_left 30% down") == Station("finger1_left", 0.3, "down")
    c = p.commanded(hand)
    assert c.shape == (110, 10) and c[3, 0] == 0.3 and c[3, 1:].sum() == 0
    sched = p.schedule(100.0)
    assert sched.rest_frames == slice(0, 20) and sched.n_frames == 20 + 109 * 6
    with pytest.raises(ValueError, match="rise from 0"):
        Protocol(("a",), levels=(0.1, 0.2))
    with pytest.raises(ValueError, match="does not have"):
        Protocol(("thumb",)).commanded(hand)


# ------------------------------------------------------------------ virtual lab
def test_the_virtual_lab_writes_synthetic_c3d_with_occlusions(finger, session):
    lab, folder, paths = session
    assert [p.name for p in paths] == [f"trial_{k}.c3d" for k in range(1, 6)]
    doc = json.loads((folder / "session.json").read_text())
    assert doc["source"].startswith("SYNTHETIC") and "foamlab virtual-lab" in doc["command"]
    assert doc["truth"]["parameters"]["youngs_modulus"] == pytest.approx(0.8 * 3e6)
    trial = mocap.load(paths[0])
    params = trial.metadata["parameters"]
    assert trial.synthetic and params["FOAMLAB"]["SOURCE"][0].startswith("SYNTHETIC")
    assert "SYNTHETIC" in params["MANUFACTURER"]["SOFTWARE"][0]
    assert trial.labels[0] == "test_finger:tip_tip1" and trial.rate == 100.0
    assert 0.8 < trial.visible_fraction() < 1.0, "some markers are occluded, most are seen"
    assert np.nanmax(np.abs(trial.points)) > 0.3, "recorded in the lab's frame, not the hand's"
    c3d = pytest.importorskip("c3d")
    with open(paths[0], "rb") as fh:                          # a second reader agrees
        reader = c3d.Reader(fh)
        frames = np.array([p for _, p, _ in reader.read_frames()])
    seen = np.isfinite(trial.points).all(axis=2)
    np.testing.assert_allclose(frames[..., :3][seen] * 1e-3, trial.points[seen], atol=1e-6)
    truth, _ = virtual_lab.load_truth(folder, finger)
    assert truth.youngs_modulus == lab.truth.youngs_modulus and np.allclose(truth.slack, lab.truth.slack)


def test_schedules_from_parameters_events_or_timing(session):
    lab, folder, paths = session
    trial = mocap.load(paths[0])
    ref = Schedule.from_trial(trial)
    trial.metadata["parameters"].pop("FOAMLAB")
    by_events = Schedule.from_trial(trial, lab.protocol)
    assert [s.label for s in by_events.stations] == [s.label for s in ref.stations]
    np.testing.assert_array_equal(by_events.first, ref.first)
    np.testing.assert_array_equal(by_events.last, ref.last)
    trial.metadata["events"] = []
    by_timing = Schedule.from_trial(trial, lab.protocol)
    np.testing.assert_array_equal(by_timing.first, ref.first)
    with pytest.raises(ValueError, match="carries no schedule"):
        Schedule.from_trial(trial)


def test_measure_registers_the_lab_into_the_hand_frame(finger, session, measured):
    lab, _, _ = session
    ms, cal, rest = measured
    for m in ms:
        reg = m.registration
        # the lab put the hand at x_lab = R x_hand + t: registration must undo it
        back = (finger.nodes @ lab.lab_R.T + lab.lab_t) @ reg.R.T + reg.t
        assert np.abs(back - finger.nodes).max() < 3e-4
        assert 0.5e-3 < reg.rms < 3e-3          # markers stuck on ~1 mm off their intended spots
        assert 3e-3 < reg.surface_rms_ignoring_height < 5e-3
    assert np.isnan(ms[0].station_tips).any() or (ms[0].pattern > 0).any(), "occlusions reach the fingertips"
    tips0 = np.stack([m.station_tips[0] for m in ms])
    assert np.nanmax(np.abs(tips0 - finger.rest_fingertips())) < 3e-3


def test_validation_run_writes_the_table_and_figures(finger, session, tmp_path, capsys):
    lab, folder, paths = session
    hand_file = finger.save(tmp_path / "finger.json")
    out = tmp_path / "validation"
    assert validation.main(["--hand", str(hand_file), "--trials", *map(str, paths[:2]), "--out", str(out),
                            "--fig7-tendon", "extensor"]) == 0
    assert "SYNTHETIC" in capsys.readouterr().out
    for name in ("errors.csv", "errors.json", "fig6.png", "fig7.png"):
        assert (out / name).stat().st_size > 500
    summary = json.loads((out / "errors.json").read_text())
    assert summary["synthetic"] and 1e-3 < summary["mean_error_m"] < 2e-2
    assert {r["level"] for r in summary["fig6"]} == {0.0, 0.1, 0.2, 0.3, 0.4, 0.5}
    rows = (out / "errors.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 22 * 1 and rows[0].startswith("trial,tendon,level")
    assert validation.main(["--hand", str(hand_file), "--trials", str(tmp_path / "none.c3d"),
                            "--out", str(out)]) == 2


# ----------------------------------------------------------------- identification
def _fd_check(model, params, groups, coords, steps, rtol):
    J = model.jacobian(params, groups)                       # (s, f, V, 3, p)
    names = identify.names_of(groups, model.hand.tendon_names)
    x = params.vector(groups)
    for name in coords:
        j = names.index(name)
        h = steps[identify._group_of(name)]
        up, dn = x.copy(), x.copy()
        up[j] += h
        dn[j] -= h
        fd = (model.fingertips(params.with_vector(groups, up))
              - model.fingertips(params.with_vector(groups, dn))) / (2 * h)      # (s, f, 3)
        J0 = J[:, :, 0]                                          # all markers seen
        scale = np.abs(fd).max()
        assert scale > 0, name
        assert np.abs(J0[..., j] - fd).max() < rtol * scale, (name, np.abs(J0[..., j] - fd).max(), scale)


STEPS = {"youngs_modulus": 1e-3, "poisson_ratio": 1e-3, "density": 1e-2, "slack": 1e-4, "hysteresis": 1e-4,
         "via": 2e-5}


def test_ift_jacobian_matches_finite_differences_on_the_finger(finger):
    model = HandModel(finger, Protocol(("flexor", "extensor"), levels=(0.0, 0.2, 0.4)),
                      simulator_options={"force_tol": 1e-9})
    p = Parameters(2.5e6, 0.27, 180.0, [0.012, 0.02], 0.002, [0.0008, -0.001])
    groups = identify.GROUPS
    _fd_check(model, p, groups, identify.names_of(groups, finger.tendon_names), STEPS, rtol=0.02)


def test_ift_jacobian_matches_finite_differences_on_the_four_finger_hand():
    hand = foamlab.hands.four_finger()
    model = HandModel(hand, Protocol(("finger2_flexor",), levels=(0.0, 0.3)),
                      simulator_options={"force_tol": 1e-8})
    p = Parameters.nominal(hand)
    p.slack[:] = 0.015
    p.hysteresis = 0.002
    p.via[2] = 0.001
    groups = ("youngs_modulus", "slack", "hysteresis", "via")
    _fd_check(model, p, groups, ["log E", "slack finger2_flexor", "slack finger2_extensor", "hysteresis",
                                 "via finger2_flexor", "via finger2_extensor"], STEPS, rtol=0.03)


def test_a_model_of_some_tendons_fits_only_theirs(finger, session, measured):
    lab, _, _ = session
    ms, cal, _ = measured
    model = HandModel(finger, lab.protocol, cal, only=("extensor",))
    assert [s.tendon for s in model.stations] == ["extensor"] * 11
    res = identify.fit(ms[:3], model, max_nfev=8)
    assert res.names == ["log E", "slack extensor", "hysteresis", "via extensor"]
    assert res.parameters.slack[0] == 0.0 and res.parameters.via[0] == 0.0     # the flexor's: not fitted
    assert res.mean_error_after < 0.5 * res.mean_error_before


def test_identification_recovers_the_virtual_labs_perturbations(finger, session, measured):
    lab, _, _ = session
    ms, cal, _ = measured
    model = HandModel(finger, lab.protocol, cal)
    res = identify.fit(ms[:3], model)                          # fit on three trials ...
    truth, p = lab.truth, res.parameters
    assert abs(p.youngs_modulus / truth.youngs_modulus - 1) < 0.05
    assert np.all(np.abs(p.slack / truth.slack - 1) < 0.10)
    assert abs(p.hysteresis - truth.hysteresis) < 0.2 * truth.hysteresis
    assert np.abs(p.via - truth.via).max() < 2e-4
    held = res.held_out(ms[3:])                                # ... test on the other two
    assert held["after"] <= 0.5 * held["before"] and held["after"] < 1e-3
    assert res.mean_error_after < 0.5 * res.mean_error_before
    # confidence and what the fingertips cannot tell apart: density (gravity) least of all
    assert np.all(np.isfinite(res.std)) and res.std[res.names.index("log E")] < 0.05
    weakest = res.weakest(1)[0]
    assert weakest[1][0][1] == "log density" and weakest[0] < 1e-5
    assert "E (Pa)" in res.summary()


def test_fit_refuses_unknown_groups_priors_and_tendons(finger, measured):
    ms, cal, _ = measured
    model = HandModel(finger, Protocol(("flexor", "extensor")), cal)
    with pytest.raises(ValueError, match="unknown parameter group"):
        identify.fit(ms, model, groups=("stiffness",))
    with pytest.raises(ValueError, match="not fitted"):
        identify.fit(ms, model, groups=("slack",), prior={"density": 0.1})
    with pytest.raises(ValueError, match="does not move"):
        HandModel(finger, Protocol(("flexor", "extensor")), cal, only=("thumb",))
    with pytest.raises(ValueError, match="at least one measured trial"):
        identify.fit([], model)


def test_play_operator_and_parameters():
    e, d = identify.play([[0.0, 0.0], [0.2, 0.0], [0.2, 0.1], [0.0, 0.0]], slack=[0.01, 0.0], hysteresis=0.005)
    np.testing.assert_allclose(e[:, 0], [-0.015, 0.185, 0.185, -0.005])
    np.testing.assert_allclose(e[:, 1], [-0.005, -0.005, 0.095, 0.005])
    np.testing.assert_allclose(d[:, 0], [-1, -1, -1, 1])
    hand = make_finger()
    p = Parameters.nominal(hand)
    back = p.with_vector(identify.GROUPS, p.vector(identify.GROUPS))
    assert back.youngs_modulus == pytest.approx(p.youngs_modulus) and np.allclose(back.slack, p.slack)
    with pytest.raises(ValueError, match="via offsets"):
        Parameters(3e6, 0.25, 160, [0, 0], 0.0, [0.01, 0])
