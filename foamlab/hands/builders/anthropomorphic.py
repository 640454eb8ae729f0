"""The anthropomorphic foam hand: five fingers with an opposable thumb, built procedurally.

The paper's IK comparison (Fig. 9) ran on an anthropomorphic hand scanned from its
prototype (Fig. 8); the scan is not published, so this hand is built from rounded
primitives instead, to the proportions of a small adult hand (middle finger 92 mm, palm
88 x 74 x 21 mm):

- the palm is a rounded box with a thenar pad at the thumb's root, cut flat at the wrist
  (z = 0, pinned: the hand is glued to its base there);
- each finger is a tapered rod of three phalanges that narrows at the knuckle and at
  both finger joints, so the foam bends there; its cross-section is an ellipse a little
  deeper than wide;
- the thumb has a metacarpal, set in the palm's radial side (+x) and pointing up, out
  and toward the palm side (+y), and two phalanges; it can swing in front of the palm to
  meet each fingertip (:func:`foamlab.design.workspace.opposition` checks it: the Kapandji
  test).

The surface is the smooth union of their signed distance functions
(:mod:`foamlab.hands.surfaces`), relaxed, meshed with TetGen. Seventeen tendons, routed on the
skin with :meth:`foamlab.model.routing.Routing.add_skin_tendon` and spreading their pull over
3 mm patches:

- a flexor (palm side) and an extensor (back) per finger; the ring and little fingers'
  flexors run a little toward the thumb's side and leave the palm toward it, so that
  they curl toward the thumb as human fingers do;
- lateral tendons: abductors on the outer sides of the index and little fingers, an
  adductor on the ring finger's thumb side, and the little finger's opponens, across the
  palm from its proximal phalanx to the thenar pad;
- five for the thumb: a flexor on its pad side, a palmar abductor, an extensor, an
  opponens from its MCP joint across the palm to the palm's ulnar edge, and an adductor
  to the middle of the palm.

A finger's tendons leave the skin 12 mm below its knuckle, where a PTFE tube through the
palm takes them to the servos: pulled to the wrist over the skin instead, they bend the
whole palm (measured: an index flexor then moved every fingertip 12-33 mm). The thumb's
own tendons leave at its root; the opponens and the adductors end on the palm, as the
muscles they stand for do. The ring adductor and the little opponens are there for
opposition: without them the thumb came no closer than 7.3 mm and 27-31 mm to those
fingertips (:func:`foamlab.design.workspace.opposition`).

Frame: z from the wrist toward the fingertips, +y the palm side, +x the thumb's side.

    foamlab hands build --hand anthropomorphic
"""
from __future__ import annotations

import numpy as np

from foamlab.hands import surfaces
from foamlab.hands.assembly import assemble
from foamlab.hands.catalogue import reproducible_surface

__all__ = ["FINGERS", "surface", "sdf", "build", "TENDON_CONTRACTIONS"]

PALM_CENTER = (0.0, 0.0, 0.040)
PALM_HALF = (0.037, 0.0105, 0.044)      # the box's half sizes; cut at the wrist (z = 0)
PALM_ROUNDING = 0.009
THENAR = ((0.020, 0.005, 0.024), (0.014, 0.0100, 0.019))   # centre, radii of the pad
#: name: (base, axis, phalanx lengths base to tip, (radius at base, at tip)), metres
FINGERS = {
    "thumb": ((0.020, 0.007, 0.024), (0.46, 0.28, 0.84), (0.052, 0.034, 0.030), (0.0108, 0.0086)),
    "index": ((0.0285, 0.0, 0.074), (0.10, 0.0, 1.0), (0.040, 0.024, 0.020), (0.0082, 0.0070)),
    "middle": ((0.0095, 0.0, 0.078), (0.02, 0.0, 1.0), (0.044, 0.027, 0.021), (0.0086, 0.0072)),
    "ring": ((-0.0095, 0.0, 0.076), (-0.07, 0.0, 1.0), (0.042, 0.026, 0.020), (0.0082, 0.0068)),
    "little": ((-0.0280, 0.0, 0.070), (-0.18, 0.0, 1.0), (0.034, 0.020, 0.018), (0.0072, 0.0060)),
}
THUMB_CMC = {"base_neck": 0.026, "base_neck_depth": 0.28}
#: the thumb's pad faces the index and the palm side
THUMB_PAD = (-1.0, 0.25, 0.0)
#: how far toward the thumb (m) a finger's flexor leaves the palm
RADIAL_EXIT = {"ring": 0.005, "little": 0.009}
#: and run a little toward the thumb's side of the palm face (a fraction of the radial direction)
FLEXOR_TILT = {"ring": 0.8, "little": 0.8}
#: the surface's edge length (m) of the shipped hand
EDGE_LENGTH = 0.0065
#: data/ holds the exact surface the shipped hand was meshed from (NAME_surface.npz)
SHIPS_SURFACE = True
#: how its patches bind their via points (foamlab.model.routing): "offset", the model it was built
#: with and every result recorded from it was made with (the 100k and 1k datasets,
#: its Fig. 9, IK tables, latency table, policies, the ordering experiment). The offset model is
#: wrong (its rest offsets do not turn with the fingers: fingertips 10-32 mm off); it stays until
#: those results are re-recorded with "affine". ``hand.routing.with_patch_model("affine")`` now.
PATCH_MODEL = "offset"
BOUNDS = ((-0.060, -0.030, -0.001), (0.085, 0.045, 0.175))

#: maximum contraction (activation 1) of each kind of tendon: a flexor at 1 curls its
#: finger to about 90 degrees at the knuckle; extensors and abductors need less travel
TENDON_CONTRACTIONS = {"thumb_flexor": 0.5, "flexor": 0.35, "extensor": 0.15, "abductor": 0.2, "opponens": 0.4,
                       "adductor": 0.45}


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _perpendicular(v, axis):
    v = np.asarray(v, float)
    return _unit(v - (v @ axis) * axis)


def sdf():
    """The hand's signed distance function (m; negative inside), cut flat at the wrist."""
    parts = [surfaces.rounded_box(PALM_CENTER, PALM_HALF, PALM_ROUNDING), surfaces.ellipsoid(*THENAR)]
    blends = [0.008]
    for name, (base, axis, lengths, radii) in FINGERS.items():
        # the thumb pivots at a neck where it leaves the thenar pad (its CMC joint)
        parts.append(surfaces.finger(base, axis, lengths, radii,
                                     **(THUMB_CMC if name == "thumb" else {})))
        blends.append(0.005)
    palm = surfaces.smooth_union(parts[:2], blends[0])
    hand = surfaces.smooth_union([palm] + parts[2:], blends[1])
    return surfaces.cut_below(hand, 0.0)


def surface(edge_length: float = EDGE_LENGTH):
    """Watertight surface of the hand (trimesh, metres), edges of about ``edge_length``.

    Example
    -------
    >>> s = surface()
    >>> s.is_watertight, round(s.volume * 1e6)     # cm^3
    (True, 181)
    """
    return surfaces.surface_from_sdf(sdf(), BOUNDS, edge_length)


def _frames():
    """{finger: (base, axis, palm-side direction, total length)}."""
    out = {}
    for name, (base, axis, lengths, _radii) in FINGERS.items():
        u = _unit(axis)
        palm = _perpendicular(THUMB_PAD if name == "thumb" else (0.0, 1.0, 0.0), u)
        out[name] = (np.asarray(base, float), u, palm, float(sum(lengths)))
    return out


def _route(routing):
    """The fifteen tendons (module text), anchor at the distal end, exit last."""
    frames = _frames()
    y_palm = np.array([0.0, 1.0, 0.0])
    mc = TENDON_CONTRACTIONS
    for name in ("index", "middle", "ring", "little"):
        b, u, n, L = frames[name]
        tip, knuckle, exit_ = b + (L - 0.006) * u, b + 0.004 * u, b - 0.012 * u
        # the ring and little fingers' flexors leave toward the thumb: they curl toward it
        exit_ = exit_ + [RADIAL_EXIT.get(name, 0.0), 0.0, 0.0]
        flexor_side = _unit(n + FLEXOR_TILT.get(name, 0.0) * _perpendicular((1.0, 0.0, 0.0), u))
        for kind, side in (("flexor", flexor_side), ("extensor", -n)):
            routing.add_skin_tendon(f"{name}_{kind}", [tip, knuckle, exit_], side=side,
                                    max_contraction=mc[kind])
    # lateral tendons: the index and little fingers spread (abductors), the ring finger
    # leans toward the thumb (its adductor, on its radial side: without it the thumb
    # came no closer than 7.3 mm to the ring fingertip)
    for name, kind, sign in (("index", "abductor", 1.0), ("little", "abductor", -1.0), ("ring", "adductor", 1.0)):
        b, u, n, L = frames[name]
        side = _perpendicular((sign, 0.0, 0.0), u)
        routing.add_skin_tendon(f"{name}_{kind}", [b + (L - 0.006) * u, b + 0.004 * u, b - 0.012 * u],
                                side=side, max_contraction=mc["abductor"])
    b, u, pad, L = frames["thumb"]
    tip, ip, mcp, root = (b + s * u for s in (L - 0.006, 0.078, 0.050, 0.012))
    palmar = _perpendicular((0.0, 1.0, 0.0), u)
    dorsal = _perpendicular((1.0, -0.5, 0.0), u)
    for kind, side in (("flexor", pad), ("abductor", palmar), ("extensor", dorsal)):
        routing.add_skin_tendon(f"thumb_{kind}", [tip, root], side=side,
                                max_contraction=mc.get(f"thumb_{kind}", mc[kind]))
    # anchored at the thumb's MCP joint: anchored at its IP joint (and contracting 0.55) it
    # pulled harder (155 N) but bent the thumb into the palm, and random poses then took
    # 3.7 s (median) to solve instead of 1.25 s
    routing.add_skin_tendon("thumb_opponens", [mcp, mcp + 0.3 * (ip - mcp), (0.008, 0.0, 0.052),
                                               (-0.028, 0.0, 0.060)],
                            side=[palmar, palmar, y_palm, y_palm], max_contraction=mc["opponens"])
    # the little finger's opponens: from its proximal phalanx across the palm to the thenar pad
    b, u, n, L = frames["little"]
    routing.add_skin_tendon("little_opponens", [b + 0.024 * u, b + 0.004 * u, (-0.004, 0.0, 0.050),
                                                (0.016, 0.0, 0.034)],
                            side=[_unit(n + _perpendicular((1.0, 0.0, 0.0), u)), n, y_palm, y_palm],
                            max_contraction=mc["opponens"])
    routing.add_skin_tendon("thumb_adductor", [ip, mcp, root, (0.010, 0.0, 0.058)],
                            side=[pad, pad, y_palm, y_palm], max_contraction=mc["adductor"])
    return routing


def build(edge_length: float = EDGE_LENGTH, max_volume: float = 4e-7, min_ratio: float = 1.5, shape=None):
    """Surface, TetGen mesh, pins, fingertips and routing of the anthropomorphic hand
    (a :class:`foamlab.Hand`); with the defaults this rebuilds the shipped
    ``data/anthropomorphic.json``. The wrist face (z = 0) is pinned; each fingertip is
    the set of surface nodes within 4 mm of its finger's distal end
    (:func:`foamlab.hands.assembly.assemble`). ``shape``: the surface to mesh, if already made (by
    ``surface(edge_length)``, through :func:`foamlab.hands.reproducible_surface`)."""
    if shape is None:
        shape = reproducible_surface("anthropomorphic", surface(edge_length))   # the shipped bits, if the same
    return assemble("anthropomorphic", shape, _frames(), _route, patch_model=PATCH_MODEL,
                    max_volume=max_volume, min_ratio=min_ratio, built_by="foamlab.hands.builders.anthropomorphic.build",
                    description="Five-finger anthropomorphic foam hand with an opposable thumb "
                                "(procedural stand-in for the scanned hand of Schlagenhauf et al. "
                                "2018, Fig. 8)",
                    edge_length=edge_length)
