"""The bill of materials of a foam hand: foam, mould print, skin fabric, tendons, tubes,
servos and pulleys.

:func:`bill_of_materials` gathers what the other fabrication modules compute: the foam
to mix for the mould's cavity (:mod:`.foam`), the mould's print volume (:mod:`.mould`),
the skin fabric (the hand's surface, less the pinned face glued to the base, plus a seam
allowance along the seam: a two-panel skin is cut along the mould's parting line, so
that is the seam), each tendon's length (its path on the hand plus the routing to its
servo and a margin to tie it off), the PTFE tube along each routing, and one servo and
pulley per tendon (:mod:`.sizing`).

Example
-------
>>> import foamlab
>>> bom = bill_of_materials(foamlab.hands.four_finger())
>>> [row["item"] for row in bom.rows][:3]
['foam: Smooth-On FlexFoam-iT! X', 'foam part A', 'foam part B']
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field

import numpy as np

from foamlab.fabrication.foam import FLEXFOAM_IT_X, FoamProduct, foam_to_mix
from foamlab.fabrication.mould import mould as make_mould
from foamlab.hands.catalogue import get

__all__ = ["bill_of_materials", "BillOfMaterials", "PLA_DENSITY"]

#: PLA filament, kg/m^3 (solid; a print with infill weighs less)
PLA_DENSITY = 1240.0


@dataclass
class BillOfMaterials:
    """Rows of {item, quantity, unit, note} and the figures behind them (SI)."""

    rows: list
    figures: dict = field(default_factory=dict)

    def to_csv(self) -> str:
        """The rows as CSV text."""
        out = io.StringIO()
        w = csv.DictWriter(out, fieldnames=["item", "quantity", "unit", "note"])
        w.writeheader()
        w.writerows(self.rows)
        return out.getvalue()

    def to_markdown(self) -> str:
        """The rows as a Markdown table."""
        lines = ["| item | quantity | unit | note |", "| --- | --- | --- | --- |"]
        lines += [f"| {r['item']} | {r['quantity']} | {r['unit']} | {r['note']} |" for r in self.rows]
        return "\n".join(lines)


def _length(value, name):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a length in m, >= 0, got {value!r}")
    return float(value)


def bill_of_materials(hand, *, mould=None, sizing=None, foam: FoamProduct = FLEXFOAM_IT_X,
                      density: float | None = None, seam_allowance: float = 0.01,
                      routing: float = 0.30, tie_off: float = 0.05, waste: float = 0.10) -> "BillOfMaterials":
    """The bill of materials of a hand.

    Parameters
    ----------
    hand : a :class:`~foamlab.Hand` (or a name or file, see :func:`foamlab.hands.get`).
    mould : its :class:`~foamlab.fabrication.Mould` (made with defaults when None).
    sizing : a :class:`~foamlab.fabrication.sizing.ServoSizing` for the servo and pulley
        rows (None: left out, with a note saying how to add them).
    foam, density, waste : the foam product, cured density (default the product's) and
        the share left in the cup (see :func:`~foamlab.fabrication.foam.foam_to_mix`).
    seam_allowance : fabric added on each side of the seam, m (10 mm).
    routing : tendon (and PTFE tube) length from the hand's base to its servo, m.
    tie_off : extra tendon length to tie each end, m.

    Example
    -------
    >>> import foamlab
    >>> bom = bill_of_materials(foamlab.hands.four_finger())
    >>> round(bom.figures["skin_area_m2"] * 1e4), bom.figures["n_tendons"]
    (341, 10)
    """

    hand = get(hand)
    seam_allowance = _length(seam_allowance, "seam_allowance")
    routing, tie_off = _length(routing, "routing"), _length(tie_off, "tie_off")
    m = make_mould(hand) if mould is None else mould
    mix = foam_to_mix(m.cavity_volume, foam, density=density, waste=waste)
    X = hand.nodes[hand.faces]
    face_area = np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1) / 2
    pinned = np.zeros(hand.n_nodes, bool)
    pinned[hand.pins] = True
    glued = pinned[hand.faces].all(axis=1)
    covered = float(face_area[~glued].sum())
    seam = m.parting_line_length
    skin = covered + 2 * seam_allowance * seam
    l0 = hand.tendon_rest_lengths
    tendon_total = float((l0 + routing + 2 * tie_off).sum())
    rows = [
        {"item": f"foam: {mix.product}", "quantity": round(mix.mix_mass * 1e3, 1), "unit": "g",
         "note": f"{mix.volume * 1e6:.1f} cm^3 cavity, {mix.cured_mass * 1e3:.1f} g cured at "
                 f"{mix.cured_mass / mix.volume:.0f} kg/m^3, +{100 * mix.waste:.0f} % for the cup"},
        {"item": "foam part A", "quantity": round(mix.mass_a * 1e3, 1), "unit": "g",
         "note": f"mix ratio A:B = {foam.mix_ratio[0]:g}:{foam.mix_ratio[1]:g} by weight"},
        {"item": "foam part B", "quantity": round(mix.mass_b * 1e3, 1), "unit": "g", "note": ""},
        {"item": "mould print (PLA)", "quantity": round(m.print_volume * 1e6, 1), "unit": "cm^3",
         "note": f"{len(m.parts)} parts, solid volume = {m.print_volume * PLA_DENSITY * 1e3:.0f} g of PLA at most "
                 f"(a slicer's infill uses less)"},
        {"item": "skin fabric", "quantity": round(skin * 1e4, 1), "unit": "cm^2",
         "note": f"surface {covered * 1e4:.1f} cm^2 (pinned face glued to the base left out) + "
                 f"{seam_allowance * 1e3:.0f} mm allowance on both sides of the {seam * 1e3:.0f} mm seam"},
    ]
    for name, l in zip(hand.tendon_names, l0):
        rows.append({"item": f"tendon {name}", "quantity": round((l + routing + 2 * tie_off) * 1e3), "unit": "mm",
                     "note": f"{l * 1e3:.0f} mm on the hand + {routing * 1e3:.0f} mm to the servo + "
                             f"2 x {tie_off * 1e3:.0f} mm to tie off"})
    rows.append({"item": "PTFE tube (tendon routing)", "quantity": round(hand.n_tendons * routing * 1e3),
                 "unit": "mm", "note": f"{hand.n_tendons} x {routing * 1e3:.0f} mm, hand base to servos"})
    if sizing is not None:
        rows.append({"item": f"servo {sizing.servo.name}", "quantity": len(sizing.names), "unit": "pcs",
                     "note": f"via {sizing.servo.controller}; stall {sizing.servo.stall_torque:.2f} N m at "
                             f"{sizing.servo.voltage:g} V; smallest torque margin {sizing.margin.min():.2f} "
                             f"(wanted {sizing.safety:g})"})
        radii, counts = np.unique(np.round(sizing.radius * 1e3, 1), return_counts=True)
        for r, c in zip(radii, counts):
            rows.append({"item": f"pulley, radius {r:g} mm", "quantity": int(c), "unit": "pcs",
                         "note": "tendon wound on the horn; radius to the tendon's centre line"})
    else:
        rows.append({"item": "servos and pulleys", "quantity": hand.n_tendons, "unit": "pcs",
                     "note": "size them with foamlab.fabrication.sizing and pass sizing= to list them"})
    figures = {"cavity_volume_m3": m.cavity_volume, "hand_volume_m3": m.hand_volume,
               "foam_mix_kg": mix.mix_mass, "foam_a_kg": mix.mass_a, "foam_b_kg": mix.mass_b,
               "cured_mass_kg": mix.cured_mass, "print_volume_m3": m.print_volume,
               "skin_area_m2": skin, "covered_area_m2": covered, "seam_length_m": seam,
               "tendon_total_m": tendon_total, "n_tendons": hand.n_tendons,
               "ptfe_total_m": hand.n_tendons * routing}
    return BillOfMaterials(rows, figures)
