"""The ``foamlab`` command: one subcommand per chapter's job.

``foamlab --help`` lists them; ``foamlab <command> --help`` shows a command's options and
their defaults. ``python -m foamlab ...`` is the same command.

    foamlab hands build --hand gripper       # rebuild a shipped hand (mesh, routing, surface)
    foamlab datasets --hand four_finger --n 2000 --out train.npz
    foamlab ik compare --train ... --test ...
    foamlab validate --trials data/synthetic_mocap/*.c3d --out results/validation
    foamlab fabricate mould --hand four_finger --out results/mould
    foamlab bench --quick

Each command is the ``main(argv)`` of the module that does the work, so the command line
and the library cannot drift apart.
"""
from __future__ import annotations

import importlib
import sys

from foamlab import __version__

__all__ = ["COMMANDS", "main"]

#: command words -> (module whose ``main(argv)`` runs it, the words it is given first, summary)
COMMANDS = {
    ("hands", "build"): ("foamlab.hands.build", (), "rebuild a shipped hand's mesh, routing and surface"),
    ("datasets",): ("foamlab.ik.datasets", (), "simulate a dataset of activations and fingertips"),
    ("ik", "compare"): ("foamlab.ik.evaluation", ("compare",), "learning curves of IK learners (Fig. 9)"),
    ("ik", "fit"): ("foamlab.ik.evaluation", ("fit",), "fit and store IK models for a later compare"),
    ("ik", "merge"): ("foamlab.ik.evaluation", ("merge",), "join comparisons run in separate folders"),
    ("ik", "latency"): ("foamlab.ik.evaluation", ("latency",), "time simulation-refined IK per query"),
    ("ik", "ordering"): ("foamlab.ik.ordering", (), "the learner-ordering experiment"),
    ("validate",): ("foamlab.validation.compare", (), "the paper's validation on motion-capture trials"),
    ("virtual-lab",): ("foamlab.validation.virtual_lab", (), "record SYNTHETIC validation trials"),
    ("fabricate", "mould"): ("foamlab.fabrication.__main__", ("mould",), "two-part mould (STL, JSON)"),
    ("fabricate", "sizing"): ("foamlab.fabrication.__main__", ("sizing",), "servo and pulley sizing"),
    ("fabricate", "bom"): ("foamlab.fabrication.__main__", ("bom",), "bill of materials"),
    ("fabricate", "sewing"): ("foamlab.fabrication.__main__", ("sewing",), "1:1 sewing templates"),
    ("fabricate", "refinement"): ("foamlab.fabrication.__main__", ("refinement",), "mesh refinement study"),
    ("lab", "synthetic"): ("foamlab.lab.teleop", ("synthetic",), "a SYNTHETIC glove session"),
    ("bench",): ("foamlab.bench", (), "benchmark the solver (and the browser view)"),
}


def usage() -> str:
    """The command table ``foamlab --help`` prints."""
    width = max(len(" ".join(words)) for words in COMMANDS) + 2
    lines = ["usage: foamlab <command> [options]      (foamlab <command> --help: its options)", "",
             "design, simulate and control tendon-driven soft foam robot hands", "", "commands:"]
    lines += [f"  {' '.join(words):{width}s}{summary}" for words, (_, _, summary) in COMMANDS.items()]
    return "\n".join(lines)


def resolve(argv) -> tuple:
    """(command words, module, the argv its main gets) for a command line, or None: the
    longest run of leading words that names a command.

    Example
    -------
    >>> resolve(["ik", "compare", "--train", "a.npz"])[1:]
    ('foamlab.ik.evaluation', ['compare', '--train', 'a.npz'])
    >>> resolve(["hands"]) is None
    True
    """
    for k in range(min(2, len(argv)), 0, -1):
        words = tuple(argv[:k])
        if words in COMMANDS:
            module, lead, _ = COMMANDS[words]
            return words, module, list(lead) + list(argv[k:])
    return None


def main(argv=None) -> int:
    """Run a ``foamlab`` command line; returns its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    if argv[0] == "--version":
        print(f"foamlab {__version__}")
        return 0
    found = resolve(argv)
    if found is None:
        near = sorted({" ".join(w) for w in COMMANDS if w[0] == argv[0]})
        hint = f" ({argv[0]} takes: {', '.join(near)})" if near else ""
        print(f"foamlab: unknown command {' '.join(argv[:2])!r}{hint}\n\n{usage()}", file=sys.stderr)
        return 2
    _, module, rest = found
    status = importlib.import_module(module).main(rest)
    # a command's main may return what it made (a dataset, rows): only a number is a status
    return status if isinstance(status, int) and not isinstance(status, bool) else 0
