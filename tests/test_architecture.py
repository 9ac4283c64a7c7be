"""The architecture of DESIGN.md, read from the code: every import of every module of every package (``ast``, imports
inside functions included) against the direction of the dependencies, cycles between packages and between the
modules of one package, private names read across packages, the test tree mirroring the packages, and each package's
front door (``__all__``, light to import).

DESIGN.md, *Packages*: the command line (``ocusim/cli.py``, ``ocusim/commands/``) -> ``training`` -> the rest of
``ocusim`` -> (``render``, ``biomech``, ``tracking``, ``calibration``) -> ``mechanical`` -> numpy; ``calibration`` ->
``tracking`` is allowed; ``render`` never imports ``biomech``; nothing imports ``ocusim`` except ``training``, the
command line and tests; nothing reads another package's private names.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# The layers of DESIGN.md, and which layers each may import (its own always).
CLI, TRAINING, OCUSIM = "the command line", "training", "ocusim"
ALLOWED = {
    CLI: {TRAINING, OCUSIM, "render", "biomech", "tracking", "calibration", "mechanical"},
    TRAINING: {OCUSIM, "render", "biomech", "tracking", "calibration", "mechanical"},
    OCUSIM: {"render", "biomech", "tracking", "calibration", "mechanical"},
    "render": {"mechanical"},
    "biomech": {"mechanical"},
    "tracking": {"mechanical"},
    "calibration": {"tracking", "mechanical"},
    "mechanical": set(),
}
# Folders of tests/ that hold no package's tests: recorded streams and their expected outputs, and the checks run by
# hand on the GPU machine (tests/device/README.md).
TEST_DATA_DIRS = {"data", "device"}
# Modules a package's `import` must not load (seconds to import, or a GPU, a display or hardware behind them).
HEAVY = ("torch", "kornia", "mrcal", "cv2", "warp", "pyrender", "OpenGL", "scipy", "mcap", "serial")


def layer(module: str) -> str:
    """The layer of DESIGN.md a module belongs to."""
    parts = module.split(".")
    if parts[0] == "ocusim" and (module in ("ocusim.cli", "ocusim.__main__") or parts[1:2] == ["commands"]):
        return CLI
    return parts[0]


@dataclass(frozen=True)
class Import:
    """One import statement's target: ``module`` (resolved, absolute), ``names`` imported from it, and where."""

    source: str
    target: str
    names: tuple[str, ...]
    line: int


def packages(root: Path) -> list[str]:
    """The top-level packages under ``root`` (folders with an ``__init__.py``), tests and examples left out."""
    return sorted(p.name for p in root.iterdir()
                  if (p / "__init__.py").is_file() and p.name not in ("tests", "examples"))


def modules(root: Path, package: str) -> dict[str, Path]:
    """Every module of ``package``: dotted name -> file."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(module: str, path: Path, known: set[str]) -> list[Import]:
    """Every import in ``path`` (at any depth: in functions, classes, ``if`` blocks), resolved to absolute names.

    ``from pkg import name`` where ``pkg.name`` is a module in ``known`` counts as an import of that module.
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [Import(module, a.name, (), node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            plain = []
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in known:
                    out.append(Import(module, sub, (), node.lineno))
                else:
                    plain.append(a.name)
            if plain:
                out.append(Import(module, target, tuple(plain), node.lineno))
    return out


def private_attributes(module: str, path: Path, known: set[str]) -> list[tuple[str, str, int]]:
    """``alias._name`` reads where ``alias`` was bound to a module of ``known``: (module read, name, line)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in known:
                    bound[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                if f"{node.module}.{a.name}" in known:
                    bound[a.asname or a.name] = f"{node.module}.{a.name}"
    out = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound
                and _private(node.attr)):
            out.append((bound[node.value.id], node.attr, node.lineno))
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _where(root: Path, mods: dict[str, Path], imp: Import) -> str:
    return f"{mods[imp.source].relative_to(root)}:{imp.line}"


def check(root: Path) -> dict[str, list[str]]:
    """Every breach of DESIGN.md's architecture under ``root``, by kind: ``direction``, ``package cycles``,
    ``module cycles``, ``private``, ``tests mirror``."""
    pkgs = packages(root)
    mods = {name: path for p in pkgs for name, path in modules(root, p).items()}
    known = set(mods)
    found: dict[str, list[str]] = {"direction": [], "package cycles": [], "module cycles": [], "private": [],
                                   "tests mirror": []}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    layers: dict[str, set[str]] = {}
    for p in pkgs:
        if p not in ALLOWED:
            found["direction"].append(f"{p}/: a package DESIGN.md gives no place in the dependency order")
    for name, path in mods.items():
        for imp in imports(name, path, known):
            top = imp.target.split(".")[0]
            if top not in pkgs:
                continue  # the standard library or a third-party package
            src, dst = layer(name), layer(imp.target)
            if imp.target in known:
                graph[name].add(imp.target)
            if src != dst:
                layers.setdefault(src, set()).add(dst)
                if src in ALLOWED and dst not in ALLOWED[src]:
                    found["direction"].append(f"{_where(root, mods, imp)}: {name} ({src}) imports {imp.target} "
                                              f"({dst}), against DESIGN.md's direction")
            if top != name.split(".")[0]:
                private = [n for n in imp.names if _private(n)]
                private += [part for part in imp.target.split(".") if _private(part)]
                for n in private:
                    found["private"].append(f"{_where(root, mods, imp)}: {name} imports {n} from {imp.target}, "
                                            f"a private name of another package")
        for target, attr, line in private_attributes(name, path, known):
            if target.split(".")[0] != name.split(".")[0]:
                found["private"].append(f"{path.relative_to(root)}:{line}: {name} reads {target}.{attr}, a private "
                                        f"name of another package")
    for scc in _cycles(layers):
        found["package cycles"].append("packages import each other: " + " -> ".join(scc + [scc[0]]))
    for scc in _cycles(graph):
        found["module cycles"].append("modules import each other: " + " -> ".join(scc + [scc[0]]))
    tests = root / "tests"
    if tests.is_dir():
        for d in sorted(p for p in tests.iterdir() if p.is_dir() and p.name != "__pycache__"):
            if d.name not in pkgs and d.name not in TEST_DATA_DIRS:
                found["tests mirror"].append(f"tests/{d.name}/: no package {d.name} to mirror")
        for p in pkgs:
            if not (tests / p).is_dir():
                found["tests mirror"].append(f"{p}/: no tests/{p}/")
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (or a node importing itself), each as a cycle
    through them (Tarjan's algorithm, then a path found inside the component)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    sccs: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(comp) > 1 or v in graph.get(v, ()):
                sccs.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_cycle_in(graph, comp) for comp in sccs]


def _cycle_in(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """A simple cycle through the first node of a strongly connected component (breadth-first, inside it)."""
    start, inside = comp[0], set(comp)
    parent: dict[str, str] = {}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph.get(v, ())):
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                return path[::-1]
            if w in inside and w not in parent:
                parent[w] = v
                queue.append(w)
    return comp


# --- the repository -----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def found() -> dict[str, list[str]]:
    return check(REPO)


@pytest.mark.parametrize("kind", ["direction", "package cycles", "module cycles", "private", "tests mirror"])
def test_repository(found, kind):
    assert not found[kind], f"{kind}:\n" + "\n".join(found[kind])


@pytest.mark.parametrize("package", ["mechanical", "tracking", "calibration"])
def test_front_door(package):
    """``__all__`` names the public API, every name in it resolves, and ``import package`` loads nothing heavy."""
    mod = importlib.import_module(package)
    assert mod.__all__ and all(not _private(n) for n in mod.__all__)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, name
    code = f"import sys, {package}; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "", f"import {package} loads {out.stdout.strip()}"


# --- the checker, on a small tree built here --------------------------------------------------------------------

def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


CLEAN = {
    "mechanical/__init__.py": "",
    "mechanical/rig.py": "import numpy as np\n",
    "tracking/__init__.py": "",
    "tracking/tracker.py": "from mechanical.rig import np\nfrom . import spots\n",
    "tracking/spots.py": "",
    "calibration/__init__.py": "",
    "calibration/solve.py": "from tracking import tracker\n",
    "render/__init__.py": "",
    "render/scene.py": "import mechanical.rig\n",
    "biomech/__init__.py": "",
    "ocusim/__init__.py": "",
    "ocusim/cli.py": "from ocusim.commands import demo\n",
    "ocusim/commands/__init__.py": "",
    "ocusim/commands/demo.py": "import ocusim.session\nimport render.scene\n",
    "ocusim/session.py": "import tracking.tracker\nimport biomech\n",
    **{f"tests/{p}/test_x.py": "" for p in ("mechanical", "tracking", "calibration", "render", "biomech", "ocusim")},
    "tests/data/stream.mcap": "",
}


def test_checker_passes_a_clean_tree(tmp_path):
    assert check(_tree(tmp_path, CLEAN)) == {k: [] for k in
                                             ("direction", "package cycles", "module cycles", "private",
                                              "tests mirror")}


@pytest.mark.parametrize(("files", "kind", "expect"), [
    # mechanical is the bottom: it imports no other package, even inside a function.
    ({"mechanical/rig.py": "def f():\n    import tracking.tracker\n"}, "direction",
     "mechanical/rig.py:2: mechanical.rig (mechanical) imports tracking.tracker (tracking)"),
    ({"render/scene.py": "from biomech import anything\n"}, "direction", "render.scene (render) imports biomech"),
    ({"tracking/spots.py": "import calibration.solve\n"}, "direction", "imports calibration.solve (calibration)"),
    ({"tracking/spots.py": "from ocusim import session\n"}, "direction", "imports ocusim.session (ocusim)"),
    ({"ocusim/session.py": "from ocusim.commands.demo import run\n"}, "direction",
     "ocusim.session (ocusim) imports ocusim.commands.demo (the command line)"),
    ({"newpkg/__init__.py": ""}, "direction", "newpkg/: a package DESIGN.md gives no place"),
    # A cycle between packages, and one between the modules of a package (relative imports resolved).
    ({"mechanical/rig.py": "import tracking\n"}, "package cycles", "mechanical -> tracking -> mechanical"),
    ({"ocusim/bench.py": "from .bench_x import y\n", "ocusim/bench_x.py": "if True:\n    from ocusim import bench\n"},
     "module cycles", "ocusim.bench -> ocusim.bench_x -> ocusim.bench"),
    # Private names of another package, imported or read off a module alias; a package's own are its business.
    ({"calibration/solve.py": "from tracking.spots import _P_HI\n"}, "private", "imports _P_HI from tracking.spots"),
    ({"calibration/solve.py": "from tracking import _helpers\n"}, "private", "imports _helpers from tracking"),
    ({"calibration/solve.py": "import tracking.spots as s\nx = s._cache\n"}, "private", "reads tracking.spots._cache"),
    ({"tests/stuff/test_y.py": ""}, "tests mirror", "tests/stuff/: no package stuff"),
    ({"biomech/x.py": ""}, None, None),
])
def test_checker_finds_bad_imports(tmp_path, files, kind, expect):
    found = check(_tree(tmp_path, CLEAN | files))
    if kind is None:
        assert not any(found.values()), found
        return
    assert any(expect in line for line in found[kind]), found


def test_checker_allows_a_package_its_own_private_names(tmp_path):
    found = check(_tree(tmp_path, CLEAN | {"tracking/tracker.py": "from tracking.spots import _P_HI\n"}))
    assert not any(found.values()), found


def test_checker_wants_a_test_folder_per_package(tmp_path):
    files = dict(CLEAN)
    del files["tests/biomech/test_x.py"]
    assert check(_tree(tmp_path, files))["tests mirror"] == ["biomech/: no tests/biomech/"]
