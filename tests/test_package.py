"""The package's shape: no private names across modules, imports follow the data flow, cheap start-up."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import torchhand

ROOT = Path(torchhand.__file__).parent

#: Which parts of the package each part may import. Data moves one way: nothing upstream imports anything
#: downstream (the hand knows nothing of voxels, the estimator nothing of files or cameras). The foundation
#: modules are shared by every stage; the applications on top may import anything.
FOUNDATION = {"errors", "layout", "atomic", "so3", "solver", "lazy"}
ALLOWED = {
    "foundation": {"foundation"},
    "hand": {"foundation", "hand"},
    "observe": {"foundation", "hand", "observe"},
    "estimate": {"foundation", "hand", "estimate"},
    "nn": {"foundation", "hand", "estimate", "nn"},
    "data": {"foundation", "hand", "observe", "estimate", "data"},
    "eval": {"foundation", "hand", "observe", "estimate", "nn", "data", "eval", "bench", "apps"},
    "apps": {"foundation", "hand", "observe", "estimate", "nn", "data", "eval", "bench", "apps"},
    "bench": {"foundation", "hand", "observe", "estimate", "nn", "data", "eval", "bench", "apps"},
}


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
    if first in ("hand", "observe", "estimate", "nn", "data", "eval", "bench"):
        return first
    return "apps"  # cli, demo, viz, pipeline, __main__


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
    for expected in ("torchhand.hand.model", "torchhand.observe.sfs", "torchhand.estimate.ecm", "torchhand.layout"):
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


def test_imports_follow_the_data_flow():
    bad = []
    for module, path in _modules():
        src = _part(module)
        tree = ast.parse(path.read_text(), str(path))
        for lineno, name, _ in _imports(tree):
            dst = _part(name)
            if name == "torchhand" and src != "apps":
                dst = "apps"
            if dst not in ALLOWED[src]:
                bad.append(f"{module}:{lineno} ({src}) imports {name} ({dst})")
    assert not bad, "imports against the data flow:\n" + "\n".join(bad)


def test_the_checker_sees_a_violation(tmp_path):
    """The scan is not vacuous: a private import and an upstream import are both caught."""
    tree = ast.parse("from torchhand.estimate.mixture import _private\nimport torchhand.data.sequence\n")
    found = list(_imports(tree))
    assert [n for _, _, names in found for n in names or [] if n.startswith("_")] == ["_private"]
    assert _part(found[1][1]) not in ALLOWED[_part("torchhand.hand.model")]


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
