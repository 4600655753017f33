"""The code's shape: no import circles (imports inside functions count), a core without
bpy that imports nothing of the operators, panels or scene layer, operators that stay
small, and a core whose module names are unique (tests/test_<module>.py is its own)."""

import ast
import pathlib

from conftest import ROOT

PACKAGES = ("facetissue_addon", "scene", "operators", "panels")
OPERATOR_LINES = 400


def modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            dotted = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[dotted.removesuffix(".__init__")] = path
    return out


def imports(name: str, path: pathlib.Path, known) -> set[str]:
    """The package's own modules ``name`` imports, anywhere in it (and absolute names)."""
    base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                up = base[:len(base) - (node.level - 1)]
                target = ".".join(up + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                full = f"{target}.{alias.name}"
                found.add(full if full in known else target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return found


def graph():
    mods = modules()
    return mods, {m: {t for t in imports(m, p, mods) if t in mods and t != m}
                  for m, p in mods.items()}


def test_no_import_circles():
    _mods, g = graph()
    circles = []
    for start in g:
        stack, seen = [(n, [start, n]) for n in g[start]], set()
        while stack:
            node, path = stack.pop()
            if node == start:
                circles.append(" -> ".join(path))
                break
            if node in seen:
                continue
            seen.add(node)
            stack += [(n, path + [n]) for n in g[node]]
    assert not circles, circles


def test_the_core_has_no_bpy_and_no_upward_imports():
    mods, _g = graph()
    for name, path in mods.items():
        if not name.startswith("facetissue_addon"):
            continue
        for target in imports(name, path, mods):
            top = target.split(".")[0]
            assert top not in ("bpy", "bmesh", "bpy_extras", "gpu", "blf"), (name, target)
            assert top not in ("scene", "operators", "panels"), (name, target)
    for name, path in mods.items():
        if name.startswith("scene"):
            assert not any(t.split(".")[0] in ("operators", "panels")
                           for t in imports(name, path, mods)), name


def test_operator_modules_stay_small():
    long = {p.name: n for p in (ROOT / "operators").glob("*.py")
            if (n := len(p.read_text().splitlines())) > OPERATOR_LINES}
    assert not long, long


def test_core_module_names_are_unique():
    names = [p.stem for p in (ROOT / "facetissue_addon").rglob("*.py") if p.stem != "__init__"]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)


def _top_level_names(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for target in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def test_every_module_attribute_used_exists():
    """`module.name` on one of the package's own modules names something that module
    defines: a function moved to another module is found here, not in an artist's panel
    (the CT panel's histogram called ct_series.histogram_collection after it moved)."""
    mods = modules()
    missing = []
    for name, path in mods.items():
        base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                up = base[:len(base) - (node.level - 1)]
                target = ".".join(up + ([node.module] if node.module else []))
                for alias in node.names:
                    full = f"{target}.{alias.name}"
                    if full in mods and not mods[full].name == "__init__.py":
                        aliases[alias.asname or alias.name] = full
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases:
                target = aliases[node.value.id]
                if node.attr not in _top_level_names(mods[target]):
                    missing.append(f"{name}: {node.value.id}.{node.attr} ({target})")
    assert not missing, missing
