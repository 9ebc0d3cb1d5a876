"""No module of `pipeline` uses an underscore name of another module of `pipeline` (issue 10):
neither ``from pipeline.x import _name`` nor ``x._name`` on an imported `pipeline` module. A
name another module needs is public (and documented) in the module that owns it."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "pipeline"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, here: str, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = here.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(path: Path) -> list[str]:
    here = _module_name(path)
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = []
    modules = {}  # local name -> pipeline module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            src = _resolve(node, here, path.name == "__init__.py")
            if not (src == "pipeline" or src.startswith("pipeline.")) or src == here:
                continue
            for a in node.names:
                if _private(a.name):
                    out.append(f"{path.relative_to(PKG.parent)}:{node.lineno}: from {src} import {a.name}")
                else:
                    modules[a.asname or a.name] = f"{src}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "pipeline" or a.name.startswith("pipeline."):
                    if any(_private(p) for p in a.name.split(".")):
                        out.append(f"{path.relative_to(PKG.parent)}:{node.lineno}: import {a.name}")
                    if a.asname:
                        modules[a.asname] = a.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and _private(node.attr)
            and isinstance(node.value, ast.Name)
            and node.value.id in modules
            and modules[node.value.id] != here
        ):
            out.append(f"{path.relative_to(PKG.parent)}:{node.lineno}: {node.value.id}.{node.attr}")
    return out


def test_no_module_of_pipeline_uses_another_modules_private_names():
    found = [u for p in sorted(PKG.rglob("*.py")) for u in private_uses(p)]
    assert not found, (
        "underscore names of another pipeline module used (make them public in the "
        "module that owns them):\n" + "\n".join(found)
    )


def test_the_check_finds_a_private_import(tmp_path):
    """The check itself: a private name imported, and one used as a module attribute."""
    p = PKG / "_probe_for_test_no_private_imports.py"
    assert not p.exists()
    try:
        p.write_text(
            "from pipeline.io.bags import _nope\nfrom pipeline.io import bags\nbags._x()\n"
            "from . import camera\nfrom .camera import _skew\n"
        )
        got = private_uses(p)
    finally:
        p.unlink()
    assert [g.split(": ", 1)[1] for g in got] == [
        "from pipeline.io.bags import _nope",
        "from pipeline.camera import _skew",
        "bags._x",
    ], got
