"""Mesh quality and mesh convergence: is the hand's mesh good enough to size parts with?

:func:`quality_report` summarises a hand's tets with :mod:`foamlab.hands.meshing`'s measures
(dihedral angles, radius-edge ratio) and their spread. :func:`refinement_study` meshes
the same surface three times (TetGen's ``max_volume``: coarser, as shipped, finer; tendons
routed along the same waypoints), pulls each finger's flexor to activation 1 (50 %
contraction) and compares the fingertip displacements: how far the answer moves when
the mesh is refined.

    foamlab fabricate refinement --out data/four_finger_refinement.json

records the study of the shipped four-finger hand (5 s on 2 cores; ``--extended`` adds
two finer meshes, a minute and a half more); notebook 01 reads that file.
"""
from __future__ import annotations

import time

import numpy as np

from foamlab.hands.builders.four_finger import build as build_four_finger
from foamlab.hands.catalogue import four_finger, get
from foamlab.hands.meshing import dihedral_angles, mesh_quality, radius_edge_ratio
from foamlab.model.hand import Hand
from foamlab.model.routing import Routing
from foamlab.sim.simulator import Simulator

__all__ = ["quality_report", "refinement_study", "SHIPPED_MAX_VOLUME", "REFINEMENT_LEVELS", "EXTENDED_LEVELS"]

#: TetGen's max_volume (m^3) the shipped four-finger hand was meshed with
SHIPPED_MAX_VOLUME = 2e-7
#: the study's meshes: three times coarser, as shipped, three times finer
REFINEMENT_LEVELS = {"coarser": 6e-7, "shipped": SHIPPED_MAX_VOLUME, "finer": 2e-7 / 3}
#: ... and two more, nine and 27 times finer (about 4,000 and 10,000 nodes; a minute and a half)
EXTENDED_LEVELS = {**REFINEMENT_LEVELS, "x9 finer": 2e-7 / 9, "x27 finer": 2e-7 / 27}


def quality_report(hand) -> dict:
    """Shape statistics of a hand's tet mesh: smallest and largest dihedral angle, worst
    and median radius-edge ratio (circumradius / shortest edge; 0.61 for a regular tet),
    and how many tets have a dihedral angle under 5, 10 and 20 degrees (slivers stiffen
    a mesh locally and slow Newton; see README "Your own hand").

    Example
    -------
    >>> import foamlab
    >>> r = quality_report(foamlab.hands.four_finger())
    >>> r["n_tets"], round(r["min_dihedral_deg"], 1), r["tets_below_10_deg"] < 0.05 * r["n_tets"]
    (3311, 2.2, True)
    """
    hand = get(hand)
    X = hand.nodes[hand.tets]
    q = mesh_quality(hand.nodes, hand.tets)
    worst = dihedral_angles(X).min(axis=1)
    ratio = radius_edge_ratio(X)
    return {"n_nodes": q.n_nodes, "n_tets": q.n_tets, "min_dihedral_deg": q.min_dihedral_deg,
            "max_dihedral_deg": q.max_dihedral_deg, "max_radius_edge": q.max_radius_edge,
            "median_radius_edge": float(np.median(ratio)), "median_min_dihedral_deg": float(np.median(worst)),
            "tets_below_5_deg": int((worst < 5).sum()), "tets_below_10_deg": int((worst < 10).sum()),
            "tets_below_20_deg": int((worst < 20).sum()), "min_volume_mm3": q.min_volume * 1e9,
            "summary": str(q)}


def _flexor_displacements(hand: Hand, activation: float, **simulator_options):
    sim = Simulator(hand, **simulator_options)
    rest = hand.rest_fingertips()
    out, converged = {}, True
    for finger in hand.fingertip_names:
        name = f"{finger}_flexor"
        if name not in hand.tendons:
            continue
        res = sim.solve({name: activation})
        converged &= bool(res.converged)
        k = hand.fingertip_names.index(finger)
        out[finger] = float(np.linalg.norm(res.fingertips[k] - rest[k]))
    return out, converged


def refinement_study(levels=None, *, activation: float = 1.0, build=None, patch_radius=None,
                     max_tension=None, patch_model: str = "affine") -> dict:
    """Fingertip displacement of each finger, its flexor at ``activation`` (1: the
    hand's maximum contraction, 50 %), on meshes of one surface at several TetGen
    ``max_volume`` levels.

    Parameters
    ----------
    levels : {label: max_volume m^3}; default :data:`REFINEMENT_LEVELS` (x3 coarser, as
        shipped, x3 finer).
    activation : the flexors' activation.
    build : ``build(max_volume) -> Hand`` (default
        :func:`foamlab.hands.builders.four_finger.build`; at the shipped level the shipped hand
        itself is used, which that builder reproduces exactly).
    patch_radius : None (default): each mesh's own node-bound tendons, routed along the
        same waypoints; a radius in m: the shipped hand's tendons as a design (via points
        where its nodes are) carried to every mesh (:meth:`foamlab.model.routing.Routing.transfer`),
        each via point pulling on a patch of that radius, so the tendons are the same on
        every mesh and only the foam's resolution changes.
    max_tension : a tendon force limit (N) for every level, or None.
    patch_model : how the patches bind their via points (:data:`foamlab.model.routing.PATCH_MODELS`;
        "offset" repeats the studies recorded with the offset model).

    Returns
    -------
    dict
        per level: nodes, tets, quality, displacement per finger (mm), seconds; and the
        differences of each level from the finest (mm and per cent), all SIMULATED.

    Example
    -------
    >>> import foamlab
    >>> from foamlab.hands.meshing import box_mesh
    >>> def finger(v):
    ...     import trimesh
    ...     nodes, tets, _ = foamlab.hands.meshing.tetrahedralize(trimesh.creation.box((0.016, 0.016, 0.08)),
    ...                                                     max_volume=v, open_slivers=False)
    ...     nodes = nodes + (0, 0, 0.04)
    ...     side = np.nonzero(np.isclose(nodes[:, 0], -0.008))[0]
    ...     flexor = side[np.argsort(-nodes[side, 2])][::3]
    ...     return foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(nodes[:, 2] < 1e-9)[0],
    ...         tendons={"tip_flexor": flexor}, fingertips={"tip": np.nonzero(nodes[:, 2] > 0.0799)[0]})
    >>> study = refinement_study({"coarse": 4e-7, "fine": 1e-7}, build=finger)
    >>> sorted(study["levels"]), study["converged"]
    (['coarse', 'fine'], True)
    """
    if levels is not None and not isinstance(levels, dict):
        raise TypeError(f"levels must be a dict {{label: max_volume in m^3}} (or None for the default "
                         f"levels), got {type(levels).__name__}")
    levels = dict(REFINEMENT_LEVELS if levels is None else levels)
    if not levels or not all(isinstance(v, (int, float)) and v > 0 for v in levels.values()):
        raise ValueError(f"levels must map labels to positive max_volume values in m^3, got {levels!r}")
    if not 0 < activation <= 1:
        raise ValueError(f"activation must lie in (0, 1], got {activation!r}")
    design = None
    if patch_radius is not None:
        if not (np.isfinite(patch_radius) and 0 < patch_radius <= 0.05):
            raise ValueError(f"patch_radius must be 0..0.05 m (3 mm is 0.003), got {patch_radius!r}")
        design = Routing.from_hand(four_finger() if build is None else build(SHIPPED_MAX_VOLUME))
        design = design.with_patch_model(patch_model)
        for name in design.names:
            design.set_tendon(name, patch_radius=float(patch_radius))
    options = {} if max_tension is None else {"max_tension": max_tension}
    tendons = ("each mesh's node-bound tendons" if design is None else
               f"the shipped routing on every mesh with {patch_radius * 1e3:g} mm patches ({patch_model})")
    limit = "" if max_tension is None else f", tendon force limit {max_tension:g} N"
    out = {"what": "SIMULATED fingertip displacement (mm) with each finger's flexor at activation "
                   f"{activation:g}, alone, on meshes of one surface (TetGen max_volume per level), "
                   f"{tendons}{limit}",
           "activation": activation, "patch_radius": patch_radius, "max_tension": max_tension,
           **({} if design is None else {"patch_model": patch_model}),
           "levels": {}, "converged": True}
    for label, v in levels.items():
        t0 = time.perf_counter()
        if build is None:
            hand = four_finger() if np.isclose(v, SHIPPED_MAX_VOLUME) else build_four_finger(max_volume=v)
        else:
            hand = build(v)
        if design is not None:
            hand = hand.with_routing(design.transfer(hand))
        disp, ok = _flexor_displacements(hand, activation, **options)
        q = quality_report(hand)
        out["converged"] &= ok
        out["levels"][label] = {"max_volume": v, "n_nodes": hand.n_nodes, "n_tets": hand.n_tets,
                                "min_dihedral_deg": round(q["min_dihedral_deg"], 2),
                                "max_radius_edge": round(q["max_radius_edge"], 3),
                                "displacement_mm": {k: round(d * 1e3, 3) for k, d in disp.items()},
                                "seconds": round(time.perf_counter() - t0, 2)}
    finest = min(out["levels"], key=lambda k: out["levels"][k]["max_volume"])
    ref = out["levels"][finest]["displacement_mm"]
    out["reference"] = finest
    for label, row in out["levels"].items():
        diff = {k: round(row["displacement_mm"][k] - ref[k], 3) for k in ref if k in row["displacement_mm"]}
        row["difference_from_finest_mm"] = diff
        row["max_difference_percent"] = round(max((abs(d) / ref[k] * 100 for k, d in diff.items()),
                                                  default=0.0), 2)
    return out
