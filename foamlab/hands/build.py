"""Command line: rebuild the shipped hand meshes (each a hand file in data/, and for the
procedural hands also their surface, as STL and as the exact float64 ``NAME_surface.npz``).
A hand file that already holds the same hand to float rounding is kept as it is, so
the datasets keyed by its digest stay valid on a machine that rounds differently.

    foamlab hands build                          # the four-finger hand
    foamlab hands build --hand anthropomorphic   # gripper, three_finger, or all
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np

from foamlab._util import CommandParser
from foamlab.hands.builders import BUILDERS
from foamlab.hands.catalogue import DATA_DIR, reproducible_surface
from foamlab.model.hand import Hand

logger = logging.getLogger(__name__)

HANDS = tuple(BUILDERS)


def build(name, out=None, max_volume=None, edge_length=None, open_slivers=False):
    """Build one shipped hand and save it (and its surface); returns the saved path.
    What it wrote (or kept) is logged at INFO on ``foamlab.hands.build``; the command line
    shows it."""
    out = Path(out) if out else DATA_DIR / f"{name}.json"
    options = {k: v for k, v in (("max_volume", max_volume), ("edge_length", edge_length)) if v is not None}
    if name not in BUILDERS:
        raise ValueError(f"unknown hand {name!r}: the shipped hands are {', '.join(HANDS)}")
    builder = BUILDERS[name]
    if not builder.SHIPS_SURFACE:
        hand = builder.build(**options, open_slivers=open_slivers)
    else:
        if open_slivers:
            raise ValueError("--open-slivers applies to the four-finger hand only")
        surface = reproducible_surface(name, builder.surface(options.get("edge_length", builder.EDGE_LENGTH)))
        hand = builder.build(**options, shape=surface)
    kept = _kept_hand(hand, out)
    if kept is not None:
        logger.info("%s: the same as %s to float rounding; kept that file (its digest %s keys the "
                    "datasets and results made with it)", hand, out, kept.digest()[:12])
        return out
    if builder.SHIPS_SURFACE:
        stl, exact = out.with_suffix(".stl"), out.with_name(out.stem + "_surface.npz")
        surface.export(stl)
        np.savez_compressed(exact, vertices=surface.vertices, faces=surface.faces.astype(np.int32))
        logger.info("surface -> %s (float32), %s (the exact one it was meshed from)", stl, exact)
    path = hand.save(out)
    logger.info("%s -> %s", hand, path)
    logger.info("%s", hand.metadata["mesh_quality"])
    for tendon, nodes in hand.tendons.items():
        logger.info("  %s: %d nodes", tendon, len(nodes))
    return path


def _kept_hand(hand, path):
    """The hand in the file at ``path`` where it is ``hand`` up to float rounding (1e-12),
    else None (also where the file is missing or unreadable: it is written anew)."""
    try:
        shipped = Hand.load(path)
    except (OSError, ValueError):
        return None
    return shipped if not hand.differences(shipped, atol=1e-12) else None


def main(argv=None):
    parser = CommandParser(prog="foamlab hands build",
                           description="Build a shipped hand's mesh and routing and save it.")
    parser.add_argument("--hand", choices=HANDS + ("all",), default="four_finger")
    parser.add_argument("--out", default=None, help="hand file (default: data/<hand>.json)")
    parser.add_argument("--max-volume", type=float, default=None, help="largest tet volume, m^3")
    parser.add_argument("--edge-length", type=float, default=None, help="surface edge length, m")
    parser.add_argument("--open-slivers", action="store_true",
                        help="four_finger: move nodes to open TetGen's slivers (not how the shipped hand "
                             "was made)")
    args = parser.parse_args(argv)
    names = HANDS if args.hand == "all" else (args.hand,)
    if args.out and len(names) > 1:
        parser.error("--out names one file: build one hand at a time with it")
    shown = logging.StreamHandler(sys.stdout)          # the command line shows what build logs
    shown.setFormatter(logging.Formatter("%(message)s"))
    level = logger.level
    logger.addHandler(shown)
    logger.setLevel(logging.INFO)
    try:
        for name in names:
            build(name, args.out, args.max_volume, args.edge_length, args.open_slivers)
    except ValueError as err:
        parser.error(str(err))
    finally:
        logger.removeHandler(shown)
        logger.setLevel(level)


if __name__ == "__main__":
    main()
