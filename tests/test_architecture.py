"""docs/architecture.md's import rules, checked on the source with ast (every import, also inside functions),
and no module-level mutable state in the pure numerics (sim/, flight/)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = ("model", "link", "sim", "flight", "agents", "gcs", "scenarios")
ALLOWED = {
    "model": {"model"},
    "link": {"link"},
    "sim": {"sim", "model"},
    "flight": {"flight", "model"},
    "agents": {"agents", "model", "link", "sim", "flight"},
    "gcs": {"gcs", "model", "link", "flight", "scenarios"},
}
FORBIDDEN_MODULES = {"gcs": {"scenarios.offline"}}
NO_IO = {"sim": {"socket", "pymavlink", "zenoh", "time", "selectors", "asyncio", "threading", "subprocess"},
         "flight": {"socket", "pymavlink", "zenoh", "time", "datetime", "selectors", "asyncio", "threading",
                    "subprocess"}}


def _files(pkg: str) -> list[Path]:
    return sorted(p for p in (ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, root: Path = ROOT) -> list[tuple[str, int]]:
    """Absolute dotted names imported by a file (``from a import b`` gives a and a.b), with line numbers."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    mod = _module_name(path, root)
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            if prefix:
                out.append((prefix, node.lineno))
            out += [(f"{prefix}.{a.name}" if prefix else a.name, node.lineno) for a in node.names if a.name != "*"]
    return out


@pytest.mark.timeout(30)
def test_every_source_file_parses():
    n = 0
    for pkg in OURS:
        for f in _files(pkg):
            ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
            n += 1
    assert n >= 20


@pytest.mark.timeout(30)
@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_import_rules(pkg):
    bad = []
    for f in _files(pkg):
        for name, line in _imports(f):
            top = name.split(".")[0]
            if top in OURS and top not in ALLOWED[pkg]:
                bad.append(f"{f.relative_to(ROOT)}:{line} imports {name}")
            for forbidden in FORBIDDEN_MODULES.get(pkg, ()):
                if name == forbidden or name.startswith(forbidden + "."):
                    bad.append(f"{f.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("pkg", sorted(NO_IO))
def test_pure_numerics_do_no_io(pkg):
    bad = [f"{f.relative_to(ROOT)}:{line} imports {name}"
           for f in _files(pkg) for name, line in _imports(f) if name.split(".")[0] in NO_IO[pkg]]
    assert not bad, "\n".join(bad)


def _mutable_value(node: ast.AST) -> bool:
    if isinstance(node, (ast.List, ast.Dict, ast.Set, ast.ListComp, ast.DictComp, ast.SetComp)):
        return True
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id in {"list", "dict", "set", "defaultdict", "deque", "bytearray"})


@pytest.mark.timeout(30)
@pytest.mark.parametrize("pkg", ["sim", "flight"])
def test_no_module_level_mutable_state(pkg):
    bad = []
    for f in _files(pkg):
        tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
        for node in tree.body:
            if isinstance(node, ast.Assign):
                targets, value = node.targets, node.value
            elif isinstance(node, ast.AnnAssign) and node.value is not None:
                targets, value = [node.target], node.value
            else:
                continue
            if not _mutable_value(value):
                continue
            for t in targets:
                names = [t] if isinstance(t, ast.Name) else [e for e in getattr(t, "elts", []) if isinstance(e, ast.Name)]
                for nm in names:
                    if nm.id != "__all__" and nm.id.lower() == nm.id:
                        bad.append(f"{f.relative_to(ROOT)}:{node.lineno} {nm.id}")
    assert not bad, "module-level mutable state:\n" + "\n".join(bad)


@pytest.mark.timeout(10)
def test_the_checker_sees_violations(tmp_path):
    """The checker itself: relative imports and imports inside functions are resolved and caught."""
    pkg = tmp_path / "flight"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .lqr import lqr_gain\n")
    (pkg / "x.py").write_text("from . import y\nfrom .. import gcs\nfrom .sub import z\n"
                              "def f():\n    import sim.fleet\n")
    names = {n for n, _ in _imports(pkg / "x.py", tmp_path)}
    assert names == {"flight", "flight.y", "gcs", "flight.sub", "flight.sub.z", "sim.fleet"}
    names = {n for n, _ in _imports(pkg / "__init__.py", tmp_path)}
    assert names == {"flight.lqr", "flight.lqr.lqr_gain"}
    assert _mutable_value(ast.parse("x = []").body[0].value)
    assert _mutable_value(ast.parse("x = {k: 1 for k in 'ab'}").body[0].value)
    assert not _mutable_value(ast.parse("x = (1, 2)").body[0].value)


def _resolve(name: str) -> Path | None:
    """The source file of one of our dotted module names (None for a non-module name such as a class)."""
    p = ROOT.joinpath(*name.split("."))
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    return None


@pytest.mark.timeout(30)
def test_gcs_never_loads_sim_agents_or_the_offline_runner_even_indirectly():
    """Following our own imports from every gcs module (parent packages included) never reaches sim, agents or
    scenarios.offline: the ground station could run with those packages absent."""
    seen: set[Path] = set()
    todo = list(_files("gcs"))
    chains: dict[Path, str] = {f: _module_name(f) for f in todo}
    bad = []
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        mod = _module_name(f)
        if mod.split(".")[0] in ("sim", "agents") or mod == "scenarios.offline" or mod.startswith("scenarios.offline."):
            bad.append(chains[f])
            continue
        for name, _ in _imports(f):
            if name.split(".")[0] not in OURS:
                continue
            parts = name.split(".")
            for k in range(1, len(parts) + 1):  # importing a.b.c runs a, a.b and a.b.c
                g = _resolve(".".join(parts[:k]))
                if g is not None and g not in seen:
                    chains.setdefault(g, chains[f] + " -> " + _module_name(g))
                    todo.append(g)
    assert not bad, "\n".join(sorted(bad))
