"""The package's shape: no private names across modules, imports follow the data flow, cheap start-up."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import torchhand

ROOT = Path(torchhand.__file__).parent

#: The components in the one order data flows through them: a module may import its own component and those
#: before it, never one after it (the hand knows nothing of voxels, the estimator nothing of files or cameras).
#: The foundation modules are shared by every stage; the applications (cli, demo, view, viz, generate and the
#: package root, which names the public API) come last. Imports inside functions count like any other.
ORDER = ("foundation", "hand", "observe", "estimate", "nn", "data", "eval", "apps")
FOUNDATION = {"errors", "layout", "atomic", "so3", "solver", "lazy", "runtime", "version"}


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        out.append((".".join(["torchhand", *parts]), path))
    return out


def _part(module: str) -> str:
    """The part of the package a dotted ``torchhand...`` module name belongs to."""
    parts = module.split(".")
    if len(parts) == 1:
        return "apps"  # torchhand/__init__.py: the public names of everything
    first = parts[1]
    if first in FOUNDATION:
        return "foundation"
    if first in ORDER:
        return first
    return "apps"  # cli, demo, view, viz, generate, __main__


MODULES = {m for m, _ in _modules()}


def _imports(tree: ast.Module):
    """``(lineno, imported module, imported names or None)`` of every torchhand import in ``tree``; a name that
    is itself a module (``from torchhand import so3``) counts as an import of that module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "torchhand":
            names = [a.name for a in node.names]
            submodules = [n for n in names if f"{node.module}.{n}" in MODULES]
            for n in submodules:
                yield node.lineno, f"{node.module}.{n}", []
            if len(submodules) < len(names):
                yield node.lineno, node.module, [n for n in names if n not in submodules]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "torchhand":
                    yield node.lineno, a.name, None


def test_imports_are_absolute():
    relative = []
    for module, path in _modules():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level:
                relative.append(f"{module}:{node.lineno}")
    assert not relative, f"relative imports (the scans below read absolute ones): {relative}"


def test_the_modules_are_found():
    names = {m for m, _ in _modules()}
    for expected in ("torchhand.hand.model", "torchhand.observe.sfs", "torchhand.estimate.em", "torchhand.layout"):
        assert expected in names


def test_no_module_imports_another_modules_private_names():
    """``from torchhand.x import _y`` and ``x._y`` on an imported torchhand module are both refused."""
    bad = []
    for _module, path in _modules():
        tree = ast.parse(path.read_text(), str(path))
        aliases = {}
        for lineno, name, names in _imports(tree):
            for n in names or []:
                if n.startswith("_") and n != "__version__":
                    bad.append(f"{path.name}:{lineno} imports {name}.{n}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("torchhand"):
                        aliases[a.asname or a.name.split(".")[0]] = a.name
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchhand"):
                for a in node.names:
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                if isinstance(node.value, ast.Name) and node.value.id in aliases:
                    target = aliases[node.value.id]
                    if target.split(".")[-1][:1].islower():  # a module (classes are CamelCase)
                        bad.append(f"{path.name}:{node.lineno} uses {target}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    """Every module's torchhand imports (at module level, inside functions and under ``TYPE_CHECKING``)."""
    graph = {}
    for module, path in _modules():
        tree = ast.parse(path.read_text(), str(path))
        graph[module] = {name for _, name, _ in _imports(tree)} - {module}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph`` (one per strongly connected component of more than one module, or a module
    importing itself), each as a path ``[a, b, ..., a]``."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(_path_through(graph, set(component)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _path_through(graph, component: set[str]) -> list[str]:
    """A cycle inside ``component``, found by walking from its smallest member (for the error message)."""
    start = min(component)
    path, seen = [start], {start}
    while True:
        nxt = min(w for w in graph[path[-1]] if w in component)
        if nxt in seen:
            return path[path.index(nxt) :] + [nxt]
        path.append(nxt)
        seen.add(nxt)


def test_imports_follow_the_one_order_of_components():
    bad = []
    for module, path in _modules():
        src = _part(module)
        tree = ast.parse(path.read_text(), str(path))
        for lineno, name, _ in _imports(tree):
            dst = _part(name)
            if ORDER.index(dst) > ORDER.index(src):
                bad.append(f"{module}:{lineno} ({src}) imports {name} ({dst})")
    assert not bad, "imports against the order " + " < ".join(ORDER) + ":\n" + "\n".join(bad)


def test_no_import_cycle_between_modules():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_a_violation(tmp_path):
    """The scans are not vacuous: a private import, an import against the order (inside a function too) and a
    cycle are all caught."""
    tree = ast.parse("from torchhand.estimate.mixture import _private\ndef f():\n    import torchhand.data.sequence\n")
    found = list(_imports(tree))
    assert [n for _, _, names in found for n in names or [] if n.startswith("_")] == ["_private"]
    assert ORDER.index(_part(found[1][1])) > ORDER.index(_part("torchhand.hand.model"))
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_benchmarks_and_examples_live_outside_the_package():
    assert not (ROOT / "bench").exists()
    assert (ROOT.parent / "scripts" / "benchmarks" / "runner.py").is_file()
    assert (ROOT.parent / "scripts" / "train_refiner.py").is_file()


def test_no_module_is_over_600_lines():
    long = {
        str(p.relative_to(ROOT.parent)): n for p in ROOT.rglob("*.py") if (n := len(p.read_text().splitlines())) > 600
    }
    assert not long, f"modules over 600 lines (split them by job): {long}"


@pytest.mark.parametrize("name", torchhand.__all__)
def test_public_names_resolve(name):
    assert getattr(torchhand, name) is not None


def test_import_and_help_are_cheap():
    """``import torchhand`` and building the CLI's help import none of the heavy optional layers."""
    code = (
        "import sys, json, torchhand\n"
        "from torchhand.cli import build_parser\n"
        "build_parser().format_help()\n"
        "heavy = ('h5py', 'kornia', 'matplotlib', 'pytorch_kinematics', 'rerun', 'datafusion')\n"
        "print(json.dumps(sorted(m for m in heavy if m in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_lazy_exports_resolve_on_first_use_and_refuse_unknown_names():
    import torchhand.hand as hand

    assert "HandModel" in dir(hand) and "motions" in dir(hand)
    assert hand.motions.__name__ == "torchhand.hand.motions"  # a module export
    assert hand.HandModel.__module__ == "torchhand.hand.model"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        hand.nope  # noqa: B018


def test_no_public_name_is_shadowed_by_a_module():
    """``from torchhand.estimate import ecm`` is the function whatever was imported before: with every module of
    the package imported, each package's public names are still what they name, not a submodule of that name
    (a submodule import sets the package attribute of its name)."""
    code = (
        "import importlib, json, pkgutil, types, torchhand\n"
        "mods = [m.name for m in pkgutil.walk_packages(torchhand.__path__, 'torchhand.')]\n"
        "mods = [m for m in mods if m != 'torchhand.__main__']\n"
        "for m in mods: importlib.import_module(m)\n"
        "bad = []\n"
        "for pkg in ['torchhand'] + [m for m in mods if hasattr(importlib.import_module(m), '__path__')]:\n"
        "    p = importlib.import_module(pkg)\n"
        "    for n in getattr(p, '__all__', []):\n"
        "        v = getattr(p, n)\n"
        "        target = getattr(p, '_LAZY', {}).get(n)\n"
        "        if isinstance(v, types.ModuleType) and v.__name__ != target:\n"
        "            bad.append(f'{pkg}.{n} is the module {v.__name__}')\n"
        "print(json.dumps([len(mods), bad]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    count, bad = json.loads(out.stdout.strip().splitlines()[-1])
    assert count > 60 and not bad, bad
