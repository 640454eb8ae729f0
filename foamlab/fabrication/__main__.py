"""Command line of :mod:`foamlab.fabrication`.

    foamlab fabricate mould  --hand four_finger --out DIR   # STL parts + mould.json
    foamlab fabricate sizing --hand four_finger --out DIR   # sizing.json
    foamlab fabricate bom    --hand four_finger --out DIR   # bom.json, bom.csv, bom.md
    foamlab fabricate sewing --hand four_finger --out DIR   # sewing_FINGER.svg/.pdf
    foamlab fabricate refinement --out data/four_finger_refinement.json

``--hand`` takes a built-in name or a hand file (see ``foamlab.hands.get``). Every JSON file
is written atomically (a temporary file, then renamed).
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path
import json

from foamlab._util import CommandParser, write_json
from foamlab.fabrication.bom import bill_of_materials
from foamlab.fabrication.mould import mould
from foamlab.fabrication.quality import EXTENDED_LEVELS, REFINEMENT_LEVELS, refinement_study
from foamlab.fabrication.sewing import sewing_guide
from foamlab.fabrication.sizing import (SERVOS, force_limit_effect, limited_simulator, size_servo,
                                        sizing_table, tendon_demands)
from foamlab.hands.catalogue import get
from foamlab.sim.simulator import Simulator


def _floats(text, n, what):
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n:
        raise SystemExit(f"--{what} needs {n} numbers separated by commas (metres), got {text!r}")
    return values


def _mould(args):
    bed = None if args.bed == "none" else _floats(args.bed, 3, "bed")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = mould(args.hand, wall=args.wall, keys=args.keys, key_radius=args.key_radius,
                  clearance=args.clearance, pour=args.pour or None, vents=args.vents or None,
                  wrist=args.wrist or None, bed=bed)
    paths = m.export(args.out)
    r = m.report()
    print(f"hand {r['hand_volume_cm3']:.2f} cm^3, cavity {r['cavity_volume_cm3']:.2f} cm^3 "
          f"({100 * r['cavity_error']:+.4f} %), {len(r['vents'])} vents, print {r['print_volume_cm3']:.0f} cm^3")
    for p in r["parts"]:
        print(f"  {p['name']}: {p['volume_cm3']:.1f} cm^3, watertight {p['watertight']}, {p['bed_message']}")
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    for p in paths:
        print(f"wrote {p}")


def _sizing(args):

    sim = Simulator(get(args.hand))
    t0 = time.perf_counter()
    demands = tendon_demands(sim, samples=args.samples, seed=args.seed, slack=args.slack)
    servos = list(SERVOS) if args.servos == "all" else args.servos.split(",")
    for s in servos:
        if s not in SERVOS:
            raise SystemExit(f"unknown servo {s!r}: choose from {', '.join(SERVOS)} (or all)")
    options = dict(safety=args.safety, usable=args.usable)
    table = sizing_table(demands, servos, **options)
    chosen = size_servo(demands, args.servo or servos[-1], **options)
    effect = force_limit_effect(sim, limited_simulator(sim, chosen))
    body = {"hand": str(args.hand), "what": "SIMULATED tendon demands (foamlab.Simulator, Table I material)",
            "samples": args.samples, "seed": args.seed, "slack_mm": args.slack * 1e3,
            "n_poses": demands.n_poses, "n_converged": demands.n_converged,
            "tendons": demands.rows(), "servos": table,
            "chosen": {**chosen.summary(), "tendons": chosen.rows()},
            "max_tension_N": dict(zip(chosen.names, [round(float(x), 2) for x in chosen.max_tension])),
            "force_limit_effect": effect, "seconds": round(time.perf_counter() - t0, 1)}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    path = write_json(Path(args.out) / "sizing.json", "foamlab-sizing-report", body)
    for row in table:
        print(f"{row['servo']}: pulley {row['pulley_radius_mm'][0]}-{row['pulley_radius_mm'][1]} mm, "
              f"torque up to {row['torque_Nm_max']} N m, margin {row['margin_min']} "
              f"({'ok' if row['ok'] else 'NOT ok'} at x{row['safety']:g}), max tension "
              f"{row['max_tension_N'][0]}-{row['max_tension_N'][1]} N")
    print(f"wrote {path}")


def _bom(args):

    hand = get(args.hand)
    sizing = None
    if args.servo != "none":
        demands = tendon_demands(Simulator(hand), samples=args.samples, seed=args.seed)
        sizing = size_servo(demands, args.servo)
    bom = bill_of_materials(hand, sizing=sizing, seam_allowance=args.seam_allowance, routing=args.routing)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = write_json(out / "bom.json", "foamlab-bill-of-materials",
                      {"hand": str(args.hand), "rows": bom.rows, "figures": bom.figures})
    for name, text in (("bom.csv", bom.to_csv()), ("bom.md", bom.to_markdown() + "\n")):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    print(bom.to_markdown())
    print(f"wrote {path}, {out / 'bom.csv'}, {out / 'bom.md'}")


def _sewing(args):
    guide = sewing_guide(args.hand, args.out, stitch=args.stitch, formats=tuple(args.formats.split(",")))
    for p in guide.files:
        print(f"wrote {p}")


def _refinement(args):
    levels = EXTENDED_LEVELS if args.extended else REFINEMENT_LEVELS
    study = refinement_study(levels, activation=args.activation,
                             patch_radius=None if args.patch_mm is None else args.patch_mm * 1e-3,
                             max_tension=args.max_tension, patch_model=args.patch_model)
    path = write_json(Path(args.out), "foamlab-refinement-study",
                      {**study, "made_by": "foamlab fabricate " + " ".join(args.argv)})
    print(json.dumps({k: {"n_nodes": v["n_nodes"], "displacement_mm": v["displacement_mm"],
                          "max_difference_percent": v["max_difference_percent"]}
                      for k, v in study["levels"].items()}, indent=1))
    print(f"wrote {path}")


def main(argv=None):
    parser = CommandParser(prog="foamlab fabricate",
                           description="Moulds, servo sizing, bill of materials and sewing templates "
                           "for a foam hand.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p, out_help="output folder"):
        p.add_argument("--hand", default="four_finger", help="built-in hand name or hand file (default four_finger)")
        p.add_argument("--out", required=True, help=out_help)

    p = sub.add_parser("mould", help="two-part mould: STL parts (mm) and mould.json")
    common(p)
    p.add_argument("--wall", type=float, default=0.010, help="wall thickness, m (default 0.010)")
    p.add_argument("--keys", type=int, default=4, help="registration keys (default 4)")
    p.add_argument("--key-radius", type=float, default=0.0025, help="key radius, m")
    p.add_argument("--clearance", type=float, default=0.0002, help="key print clearance, m")
    p.add_argument("--pour", type=float, default=0.008, help="pour hole diameter, m (0: none)")
    p.add_argument("--vents", type=float, default=0.002, help="vent diameter, m (0: none)")
    p.add_argument("--wrist", type=float, default=0.008, help="wrist channel diameter, m (0: none)")
    p.add_argument("--bed", default="0.22,0.22,0.25", help="printer bed x,y,z in m, or none")
    p.set_defaults(run=_mould)

    p = sub.add_parser("sizing", help="servo and pulley sizing from the simulator: sizing.json")
    common(p)
    p.add_argument("--samples", type=int, default=32, help="random workspace poses (default 32)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--slack", type=float, default=0.005, help="slack take-up, m")
    p.add_argument("--safety", type=float, default=2.0, help="torque safety factor")
    p.add_argument("--usable", type=float, default=0.9, help="share of the servo's range to use")
    p.add_argument("--servos", default="all", help="comma-separated servo keys, or all")
    p.add_argument("--servo", default=None, help="the servo whose limit is fed back (default the last)")
    p.set_defaults(run=_sizing)

    p = sub.add_parser("bom", help="bill of materials: bom.json, bom.csv, bom.md")
    common(p)
    p.add_argument("--servo", default="XM430-W350", help="servo for the servo/pulley rows, or none")
    p.add_argument("--samples", type=int, default=8, help="random poses for the sizing (default 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seam-allowance", type=float, default=0.01, help="seam allowance, m")
    p.add_argument("--routing", type=float, default=0.30, help="tendon routing to the servos, m")
    p.set_defaults(run=_bom)

    p = sub.add_parser("sewing", help="1:1 sewing templates per finger (SVG and PDF)")
    common(p)
    p.add_argument("--stitch", type=float, default=0.005, help="stitch mark spacing, m")
    p.add_argument("--formats", default="svg,pdf")
    p.set_defaults(run=_sewing)

    p = sub.add_parser("refinement", help="mesh refinement study of the four-finger hand (JSON file)")
    p.add_argument("--out", required=True, help="output JSON file")
    p.add_argument("--extended", action="store_true",
                   help="also x9 and x27 finer meshes (about a minute and a half more)")
    p.add_argument("--activation", type=float, default=1.0, help="the flexors' activation (default 1)")
    p.add_argument("--patch-mm", type=float, default=None,
                   help="carry the shipped routing to every mesh with patches of this radius (mm)")
    p.add_argument("--max-tension", type=float, default=None, help="tendon force limit (N)")
    p.add_argument("--patch-model", default="affine", choices=["affine", "offset"],
                   help="how patches bind their via points (offset: studies recorded before 2026-12-22)")
    p.set_defaults(run=_refinement)

    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args.run(args)
    except (ValueError, FileNotFoundError) as err:
        parser.exit(2, f"error: {err}\n")


if __name__ == "__main__":
    main()
