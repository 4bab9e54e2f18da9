"""Nothing outside a class's module sets its objects' attributes: an object
is changed through its methods and constructor (hooks and protocol members),
never by another module reaching in (``parts.sensing.source = ...``), so a
renamed attribute cannot break a caller at run time.

An AST walk like the layering test: every attribute a visform class assigns
(``self.name = ...`` in its methods, or a dataclass field) is owned by that
class's module; a store ``obj.name = ...`` or ``setattr(obj, ...)`` of an
owned name in another module is a violation. Attributes of third-party
objects (pymunk bodies, PyAV streams, OpenCV parameters) are not owned here.
Tests may monkeypatch; the package may not."""

from __future__ import annotations

import ast
import pathlib

import visform

ROOT = pathlib.Path(visform.__file__).parent
# receivers that are third-party objects whose attribute names a visform class also uses
THIRD_PARTY = {("camera/codec.py", "stream"),      # a PyAV stream (width, height)
               ("world/space.py", "body")}          # a pymunk body (position, angle)


def _owned(trees: dict[str, ast.AST]) -> dict[str, set[str]]:
    """Attribute name -> the modules whose classes assign or declare it."""
    owners: dict[str, set[str]] = {}
    for module, tree in trees.items():
        for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
            for node in cls.body:                                                # methods
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    owners.setdefault(node.name, set()).add(module)
            for node in ast.walk(cls):
                if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                    owners.setdefault(node.target.id, set()).add(module)        # a field
                targets = node.targets if isinstance(node, ast.Assign) else \
                    [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
                for t in targets:
                    for sub in ast.walk(t):
                        if isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Name) \
                                and sub.value.id == "self":
                            owners.setdefault(sub.attr, set()).add(module)
    return owners


def _stores(tree: ast.AST):
    """(line, text, receiver, attribute) of every attribute store not on self or cls."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "setattr":
            name = node.args[1].value if isinstance(node.args[1], ast.Constant) else "*"
            yield node.lineno, f"setattr({ast.unparse(node.args[0])}, ...)", ast.unparse(node.args[0]), name
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
        for t in targets:
            for sub in ast.walk(t):
                if isinstance(sub, ast.Attribute) and isinstance(sub.ctx, ast.Store) and not (
                        isinstance(sub.value, ast.Name) and sub.value.id in ("self", "cls")):
                    yield node.lineno, ast.unparse(sub), ast.unparse(sub.value), sub.attr


def violations(root: pathlib.Path = ROOT) -> list[str]:
    trees = {str(p.relative_to(root)): ast.parse(p.read_text(), str(p)) for p in sorted(root.rglob("*.py"))}
    owners = _owned(trees)
    bad = []
    for module, tree in trees.items():
        for line, text, receiver, name in _stores(tree):
            mine = owners.get(name, set())
            if (module, receiver) in THIRD_PARTY:
                continue
            if name == "*" or (mine and module not in mine):
                bad.append(f"{module}:{line}: {text} = ... (owned by {', '.join(sorted(mine)) or '?'})")
    return bad


def test_no_module_sets_another_modules_attributes():
    assert violations() == []


def test_the_check_catches_surgery(tmp_path):
    """The same walk on two modules, one of which sets the other's attribute."""
    pkg = tmp_path / "visform"
    pkg.mkdir()
    (pkg / "owner.py").write_text("class Parts:\n    def __init__(self, log):\n        self.log = log\n"
                                  "        self.log.rows = 0\n")
    (pkg / "caller.py").write_text("def instrument(parts):\n    parts.log = None\n"
                                   "    space.gravity = (0, 0)\n")
    assert violations(pkg) == ["caller.py:2: parts.log = ... (owned by owner.py)"]
