"""Evaluation by re-simulation, smoothness, learning curves and the compare command."""
import json
import subprocess
import sys

import numpy as np
import pytest

import foamlab
from foamlab import ik, learners
from foamlab.datasets import generate


@pytest.fixture(scope="module")
def sets(finger):
    return finger, generate(finger, 200, seed=0, high=0.5, progress=False), \
        generate(finger, 15, seed=1, high=0.5, progress=False)


def test_resimulated_error_is_zero_for_the_true_activations(sets):
    hand, _, test = sets
    e = ik.resimulated_errors(foamlab.Simulator(hand), test.activations, test.fingertips)
    assert e.max() < 1e-6


def test_evaluate_reports_the_figures(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    row = ik.evaluate(learners.NearestNeighbor().fit(train.fingertips, train.activations), sim,
                      test.fingertips, "nn")
    assert row["method"] == "nn" and row["n_targets"] == 15 and row["unconverged"] == 0
    assert 0 < row["median_mm"] <= row["p95_mm"] and row["mean_cm"] == pytest.approx(row["mean_mm"] / 10)


def test_nearest_neighbour_is_less_smooth_than_ridge(sets):
    _, train, test = sets
    nn = learners.NearestNeighbor().fit(train.fingertips, train.activations)
    ridge = learners.Ridge().fit(train.fingertips, train.activations)
    assert ik.smoothness(nn, test.fingertips) > ik.smoothness(ridge, test.fingertips)


def test_learning_curve_rows_and_bad_sizes(sets):
    hand, train, test = sets
    sim = foamlab.Simulator(hand)
    rows = ik.learning_curve(train, test.fingertips, sim, ["nn", "mlp"], sizes=(50, 100),
                             seeds=(0, 1), progress=None)
    assert len(rows) == 2 * 1 + 2 * 2                  # nn: one seed; mlp: two
    with pytest.raises(ValueError, match="exceeds"):
        ik.learning_curve(train, test.fingertips, sim, ["nn"], sizes=(10_000,), progress=None)
    with pytest.raises(ValueError, match="unknown method"):
        ik.learning_curve(train, test.fingertips, sim, ["magic"], progress=None)


def test_compare_command_writes_json_csv_png(tmp_path):
    train, test = tmp_path / "train.npz", tmp_path / "test.npz"
    generate("four_finger", 40, seed=0, high=0.4, out=train, progress=False)
    generate("four_finger", 5, seed=1, high=0.4, out=test, progress=False)
    out = tmp_path / "ik"
    subprocess.run([sys.executable, "-m", "foamlab.ik", "compare", "--train", str(train), "--test", str(test),
                    "--sizes", "20,40", "--methods", "nn,ridge", "--seeds", "1", "--out", str(out)],
                   check=True, capture_output=True, timeout=600)
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert {(r["method"], r["size"]) for r in rows} == {("nn", 20), ("nn", 40), ("ridge", 20), ("ridge", 40)}
    assert (out / "results.csv").read_text().startswith("fit_s,") and (out / "fig9.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="different seed"):
        ik.compare(train, train, tmp_path / "x", ["nn"], [20])
