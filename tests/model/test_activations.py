"""The one activations check: what it takes, what it refuses, and that every chapter that
takes activations refuses a wrong vector with its message."""
import numpy as np
import pytest

from foamlab.design.motions import Recorder
from foamlab.lab.poses import PoseSet
from foamlab.model.activations import check_activations
from foamlab.model.keyframes import Keyframes

RULE = r"must be 2 numbers in \[0, 1\], one per tendon \(flexor, extensor\); 0 leaves a tendon at its rest length, " \
       r"1 pulls it to its maximum contraction: "


def test_good_activations_come_back_as_floats():
    a = check_activations([0, 1], 2)
    assert a.dtype == float and a.tolist() == [0.0, 1.0]
    table = check_activations([[0, 0.5], [1, 0.25]], 2, ndim=2)
    assert table.shape == (2, 2)
    assert check_activations(np.zeros((0, 3)), 3, ndim=2).shape == (0, 3)     # no poses is fine
    assert check_activations([0.1, 0.2, 0.3]).shape == (3,)                    # any count when not told


@pytest.mark.parametrize("values, error, problem", [
    ([0.2, 1.5], ValueError, "tendon 'extensor' has 1.5$"),
    ([-0.01, 0.0], ValueError, "tendon 'flexor' has -0.01$"),
    ([0.2, np.inf], ValueError, r"got NaN or infinity \(tendon 'extensor' has inf; 1 such value in all\)$"),
    ([0.2], ValueError, "got 1 numbers$"),
    ([[0.2, 0.2]], ValueError, r"got an array of shape \(1, 2\)$"),
    ("0.5", TypeError, "got str '0.5'$"),
    ({"flexor": 0.5}, TypeError, "got dict"),
    ([0.5, "x"], TypeError, r"got list \[0.5, 'x'\]$"),
])
def test_a_wrong_vector_is_refused_with_the_rule_and_what_is_wrong(values, error, problem):
    with pytest.raises(error, match="^activations " + RULE + problem):
        check_activations(values, 2, names=("flexor", "extensor"))


def test_a_table_names_the_row():
    with pytest.raises(ValueError, match=r"\(per row\).*: row 2, tendon 1 has 2$"):
        check_activations([[0, 0], [0, 1], [0, 2]], 2, ndim=2)
    with pytest.raises(ValueError, match=r"got 2 numbers$"):            # a vector where a table is due
        check_activations([0, 0], 2, ndim=2)
    with pytest.raises(ValueError, match="ndim must be 1"):
        check_activations([0, 0], 2, ndim=3)


def test_every_chapter_gives_the_same_message(finger):
    """The simulator, the recorder, keyframes and pose sets: one rule, one wording."""
    from foamlab import Simulator

    names = finger.tendon_names
    rule = rf"must be 2 numbers in \[0, 1\]( \(per row\))?, one per tendon \({', '.join(names)}\); "
    bad = [0.5, 1.5]
    checks = {"activations": lambda: Simulator(finger).solve(np.array(bad)),
              "activations ": lambda: Recorder(finger).record(bad, t=0.0),
              "keyframe activations": lambda: Keyframes([0.0], [bad], names),
              "pose activations": lambda: PoseSet([bad], ["p"], ["task"], names)}
    for what, call in checks.items():
        with pytest.raises(ValueError, match=f"^{what.strip()} {rule}.*tendon '{names[1]}' has 1.5$"):
            call()
