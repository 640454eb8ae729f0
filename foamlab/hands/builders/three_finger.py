"""A three-finger foam hand: a round palm with three fingers at 120 degrees that curl
toward its centre.

One of the paper's "non-humanlike shapes" (Sec. II). The palm is a rounded disc (radius
34 mm, 20 mm thick, its bottom face z = 0 pinned); each finger (78 mm, three phalanges
with narrower joints) rises from its rim. Seven tendons: a flexor (inner face, toward the
centre) and an extensor (outer face) per finger, and one on the side of finger 1 for
sideways motion. Flexors leave the skin on the palm's top face, the others down its rim.

    foamlab hands build --hand three_finger
"""
from __future__ import annotations

import math

import numpy as np

from foamlab.hands import surfaces
from foamlab.hands.assembly import assemble
from foamlab.hands.catalogue import reproducible_surface

__all__ = ["ANGLES", "surface", "sdf", "build"]

PALM_RADIUS, PALM_HEIGHT, PALM_ROUNDING = 0.034, 0.020, 0.007
ANGLES = {"finger1": 0.0, "finger2": 120.0, "finger3": 240.0}
FINGER_RING = 0.024          # the fingers' bases, from the centre (m)
LENGTHS, RADII = (0.034, 0.024, 0.020), (0.0085, 0.0068)
#: the surface's edge length (m) of the shipped hand
EDGE_LENGTH = 0.0055
#: data/ holds the exact surface the shipped hand was meshed from (NAME_surface.npz)
SHIPS_SURFACE = True
BOUNDS = ((-0.05, -0.05, -0.001), (0.05, 0.05, 0.11))
MAX_CONTRACTION = {"flexor": 0.3, "extensor": 0.15, "side": 0.15}


def _disc(radius, height, rounding):
    def f(x, y, z):
        q_r = math.hypot(x, y) - radius + rounding
        q_z = abs(z - height / 2 + 0.002) - height / 2 - 0.002 + rounding
        outside = math.hypot(max(q_r, 0.0), max(q_z, 0.0))
        return outside + min(max(q_r, q_z), 0.0) - rounding
    return f


def _frames():
    out = {}
    for name, deg in ANGLES.items():
        d = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0])
        base = FINGER_RING * d + [0.0, 0.0, PALM_HEIGHT - 0.006]
        out[name] = (base, np.array([0.0, 0.0, 1.0]), -d, float(sum(LENGTHS)))
    return out


def sdf():
    """The hand's signed distance function (m; negative inside), cut flat at z = 0."""
    parts = [_disc(PALM_RADIUS, PALM_HEIGHT, PALM_ROUNDING)]
    for name, (base, axis, palm, _length) in _frames().items():
        parts.append(surfaces.finger(base, axis, LENGTHS, RADII, palm=palm))
    return surfaces.cut_below(surfaces.smooth_union(parts, 0.005), 0.0)


def surface(edge_length: float = EDGE_LENGTH):
    """Watertight surface of the three-finger hand (trimesh, metres).

    Example
    -------
    >>> surface().is_watertight
    True
    """
    return surfaces.surface_from_sdf(sdf(), BOUNDS, edge_length)


def _route(routing):
    for name, (b, u, palm, length) in _frames().items():
        tip, root = b + (length - 0.006) * u, b + 0.012 * u
        up = np.array([0.0, 0.0, 1.0])
        # the flexor leaves on the palm's top face, the extensor down the palm's rim
        routing.add_skin_tendon(f"{name}_flexor", [tip, root, b + 0.014 * palm + 0.002 * u],
                                side=[palm, palm, up], max_contraction=MAX_CONTRACTION["flexor"])
        routing.add_skin_tendon(f"{name}_extensor", [tip, root, b - 0.008 * u - 0.004 * palm],
                                side=-palm, max_contraction=MAX_CONTRACTION["extensor"])
    b, u, palm, length = _frames()["finger1"]
    side = np.cross(u, palm)
    routing.add_skin_tendon("finger1_side", [b + (length - 0.006) * u, b + 0.012 * u, b - 0.008 * u],
                            side=side, max_contraction=MAX_CONTRACTION["side"])
    return routing


def build(edge_length: float = EDGE_LENGTH, max_volume: float = 3e-7, shape=None):
    """Mesh and route the three-finger hand (see the module's text); with the defaults
    this rebuilds the shipped ``data/three_finger.json``. ``shape``: the surface to mesh,
    if already made (by ``surface(edge_length)``, through
    :func:`foamlab.hands.reproducible_surface`)."""
    if shape is None:
        shape = reproducible_surface("three_finger", surface(edge_length))   # the shipped bits, if the same
    return assemble("three_finger", shape, _frames(), _route, max_volume=max_volume,
                    built_by="foamlab.hands.builders.three_finger.build", edge_length=edge_length,
                    description="Three-finger foam hand (procedural; Schlagenhauf et al. 2018, Sec. II)")
