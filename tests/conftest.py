import numpy as np
import pytest
from PIL import Image

import foamlab
from foamlab.hands.meshing import box_mesh


@pytest.fixture(scope="session")
def four_finger():
    return foamlab.hands.four_finger()


@pytest.fixture(scope="session")
def four_finger_sim(four_finger):
    return foamlab.Simulator(four_finger)


def make_finger(divisions=(2, 2, 8), size=(0.016, 0.016, 0.08)):
    """A single upright foam finger: a box, base pinned, flexor on the -x face,
    extensor on the +x face, fingertip = top face nodes."""
    nodes, tets = box_mesh(size, divisions)
    z = nodes[:, 2]
    pins = np.nonzero(z < 1e-9)[0]
    mid_y = np.isclose(nodes[:, 1], size[1] / 2)
    flexor = np.nonzero(np.isclose(nodes[:, 0], 0) & mid_y)[0]
    extensor = np.nonzero(np.isclose(nodes[:, 0], size[0]) & mid_y)[0]
    flexor = flexor[np.argsort(-z[flexor])]
    extensor = extensor[np.argsort(-z[extensor])]
    tip = np.nonzero(np.isclose(z, size[2]))[0]
    return foamlab.Hand.from_arrays(nodes, tets, pins=pins,
                                    tendons={"flexor": flexor, "extensor": extensor},
                                    fingertips={"tip": tip}, metadata={"name": "test_finger"})


@pytest.fixture(scope="session")
def finger():
    return make_finger()


def foam_fraction(png) -> float:
    """Share of a screenshot's pixels in the foam's orange (the view draws the hand so)."""
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return float(((r > 150) & (r - b > 80) & (g > 80)).mean())
