"""The package's layout holds: no import cycles, chapters import only chapters below them,
and no module takes another chapter's private names.

The graph is built from the source (module-level and function-level imports alike), so
an import hidden inside a function cannot hide a cycle.
"""
import ast
import sys
from collections import defaultdict
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "foamlab"

# the chapters, bottom up: a chapter imports only from chapters of a lower rank (and itself)
RANK = {"model": 0, "sim": 1, "hands": 2, "view": 2, "design": 3, "lab": 3, "validation": 3, "ik": 3,
        "fabrication": 3}
# the package's own plumbing: shared helpers below every chapter, the command line and the
# benchmark (which drive every chapter) above them all
PLUMBING = {"_util": -1, "bench": 9, "cli": 9, "__main__": 10, "browser": 8}


def modules() -> dict:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("foamlab",) + path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(mods: dict) -> dict:
    """module -> {(imported module, name or None, line)} for every foamlab import in it."""
    edges = defaultdict(set)
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target != "foamlab" and not target.startswith("foamlab."):
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in mods:
                        edges[mod].add((sub, None, node.lineno))
                    else:
                        edges[mod].add((target, alias.name, node.lineno))
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("foamlab"):
                        edges[mod].add((alias.name, None, node.lineno))
    # importing a.b.c runs a.b's __init__ first: an edge to every package above the target
    # that the importing module is not itself inside
    for mod, targets in edges.items():
        for target, _, line in list(targets):
            parts = target.split(".")
            for k in range(2, len(parts)):
                pkg = ".".join(parts[:k])
                if pkg in mods and not (mod == pkg or mod.startswith(pkg + ".")):
                    targets.add((pkg, None, line))
    return edges


MODS = modules()
EDGES = imports(MODS)


def chapter(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def rank(mod: str) -> int:
    c = chapter(mod)
    return RANK[c] if c in RANK else PLUMBING.get(c, 9)


def cycles(edges) -> list:
    """Strongly connected components with more than one module (Tarjan)."""
    graph = {m: sorted({t for t, _, _ in ts if t in MODS and t != m}) for m, ts in edges.items()}
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return out


def test_every_chapter_is_known():
    for mod in MODS:
        c = chapter(mod)
        assert c in RANK or c in PLUMBING or c == "", f"{mod}: a module outside the chapters {sorted(RANK)}"


def test_no_import_cycles():
    found = cycles(EDGES)
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_graph_finds_a_cycle():
    # the test can fail: a cycle planted in a copy of the graph is found
    planted = {m: set(ts) for m, ts in EDGES.items()}
    planted["foamlab.model.hand"].add(("foamlab.sim.simulator", None, 0))
    assert any("foamlab.model.hand" in c for c in cycles(planted))


def test_chapters_import_only_below_them():
    wrong = []
    for mod, targets in EDGES.items():
        for target, _, line in targets:
            if target == "foamlab" or chapter(target) in ("", chapter(mod)):
                continue
            if rank(target) >= rank(mod):
                wrong.append(f"{mod}:{line} imports {target}")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_private_names_across_chapters():
    wrong = []
    for mod, targets in EDGES.items():
        for target, name, line in targets:
            if chapter(target) in ("_util",) or chapter(target) == chapter(mod):
                continue
            leaf = target.rsplit(".", 1)[-1]
            private_module = leaf.startswith("_") and not leaf.startswith("__")
            private_name = bool(name) and name.startswith("_") and not name.startswith("__")
            if private_module or private_name:
                wrong.append(f"{mod}:{line} takes {target}{'.' + name if name else ''}")
    assert not wrong, "\n".join(sorted(wrong))


@pytest.mark.parametrize("mod", sorted(MODS))
def test_imports_sit_at_the_top(mod):
    """Imports of foamlab's own modules sit at the top of a module, where a reader sees
    them; a function may import only heavy optional dependencies."""
    tree = ast.parse(MODS[mod].read_text())
    top = {id(n) for n in tree.body}
    inner = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
            roots = {n.split(".")[0] for n in names}
            if getattr(node, "level", 0) or roots & LIGHT:
                inner.append(node.lineno)
    assert not inner, f"{mod}: imports of foamlab or of light modules inside functions at lines {inner}"


# what a function need not defer: foamlab itself, the standard library (but termios, which only
# POSIX has) and the core's light numerical libraries; the rest (torch, scikit-learn, widgets,
# pyserial, ...) may load where it is first needed
LIGHT = ({"foamlab", "numpy", "scipy", "trimesh", "manifold3d"} | set(sys.stdlib_module_names)) - {"termios"}


# ------------------------------------------------------------ declared dependencies
def _third_party(chapters=None, top_only=False) -> set:
    found = set()
    for mod, path in MODS.items():
        if chapters is not None and chapter(mod) not in chapters:
            continue
        tree = ast.parse(path.read_text())
        body = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if top_only and id(node) not in body:
                continue
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                root = name.split(".")[0]
                if root and root != "foamlab" and root not in sys.stdlib_module_names:
                    found.add(root)
    return found


def _declared():
    import re
    import tomllib
    project = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["project"]
    norm = lambda req: re.split(r"[<>=!\[ ;]", req, maxsplit=1)[0].lower().replace("_", "-")
    core = {norm(r) for r in project["dependencies"]}
    extras = {k: {norm(r) for r in v} for k, v in project["optional-dependencies"].items()}
    return core, extras


def _distribution(module: str) -> str:
    from importlib.metadata import packages_distributions
    dists = packages_distributions().get(module, [module])
    return dists[0].lower().replace("_", "-")


def test_every_import_is_declared():
    core, extras = _declared()
    declared = core.union(*extras.values())
    missing = sorted(m for m in _third_party() if _distribution(m) not in declared)
    assert not missing, f"imported but declared in no pyproject.toml list: {missing}"


def test_the_simulator_installs_alone():
    # what `import foamlab` loads at module level (model, sim, hands) needs only the core list
    core, _ = _declared()
    needed = _third_party({"model", "sim", "hands", ""}, top_only=True) | {"numba", "cvxopt", "tetgen"}
    missing = sorted(m for m in needed if _distribution(m) not in core)
    assert not missing, f"the core (pip install .) lacks {missing}"
