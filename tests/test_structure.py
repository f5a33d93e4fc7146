"""The package's shape (docs/architecture.md, the module contract), read from the source with ast:
no import circle among quieten's modules (imports inside functions count), no module importing
another's private name, imports at module level unless the dependency is optional, every
setup.cfg package listed, and no function over 80 lines in host/ outside the float64 references."""
import ast
import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOST = ROOT / "host"
MAX_LINES = 80
OPTIONAL = {"matplotlib", "PIL", "distributed", "pyoidn", "flip_evaluator",
            "PyOpenColorIO"}  # extras (PIL: matplotlib's): imported when used
# Functions still over MAX_LINES: a shrinking list (issue 30); remove an entry when it is split.
LONG_ALLOWED = {"report.py:_html", "report.py:build_report", "farm.py:run_farm", "synthetic.py:write"}


def _modules() -> dict[str, Path]:
    mods = {}
    for f in sorted(HOST.rglob("*.py")):
        parts = [p for p in f.relative_to(HOST).with_suffix("").parts if p != "__init__"]
        mods[".".join(["quieten", *parts])] = f
    return mods


MODS = _modules()
TREES = {name: ast.parse(f.read_text(), str(f)) for name, f in MODS.items()}


def _owner(name: str) -> str | None:
    while name and name not in MODS:
        name = name.rpartition(".")[0]
    return name or None


def _imports(name: str):
    """(imported module, imported name or None, node) for every quieten import of ``name``."""
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "quieten":
            for a in node.names:
                full = f"{node.module}.{a.name}"
                yield (full, None, node) if full in MODS else (_owner(node.module), a.name, node)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "quieten":
                    yield _owner(a.name), None, node


def _edges() -> dict[str, set[str]]:
    edges = {}
    for name in MODS:
        deps = {m for m, _, _ in _imports(name) if m and m != name}
        # a package's own __init__ is imported with any of its modules: not an edge back
        edges[name] = {d for d in deps if not (name.startswith(d + ".") and MODS[d].name == "__init__.py")}
    return edges


def _circles(edges) -> list[list[str]]:
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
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
                found.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def test_no_import_circle():
    assert _circles(_edges()) == []


def test_the_circle_check_sees_a_circle():
    # guards the check itself: a two-module circle and one through a function-level import
    assert _circles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
    tree = ast.parse("def f():\n    from quieten.cli import main\n")
    assert any(isinstance(n, ast.ImportFrom) for n in ast.walk(tree))


def test_no_import_of_another_modules_private_name():
    bad = [f"{name}: {mod}.{what}" for name in MODS for mod, what, _ in _imports(name)
           if what and what.startswith("_") and not what.endswith("__") and mod != name]
    assert bad == []


def _function_level(tree):
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    yield node


def test_imports_at_module_level_unless_optional():
    bad = []
    for name, tree in TREES.items():
        for node in _function_level(tree):
            roots = ([a.name.split(".")[0] for a in node.names] if isinstance(node, ast.Import)
                     else [(node.module or "").split(".")[0]])
            if not set(roots) <= OPTIONAL:
                bad.append(f"{MODS[name].relative_to(ROOT)}:{node.lineno}")
    assert bad == []


def test_every_package_is_in_setup_cfg():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    packages = {name for name, f in MODS.items() if f.name == "__init__.py"}
    assert packages <= listed, packages - listed


def test_no_function_over_80_lines_outside_the_references():
    long = set()
    for name, f in MODS.items():
        if "reference" in f.relative_to(HOST).parts:
            continue  # the float64 references favour one readable formula over splitting
        for node in ast.walk(TREES[name]):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.end_lineno - node.lineno + 1 > MAX_LINES:
                    long.add(f"{f.relative_to(HOST)}:{node.name}")
    assert long <= LONG_ALLOWED, f"functions over {MAX_LINES} lines: {sorted(long - LONG_ALLOWED)}"
    assert LONG_ALLOWED <= long, f"split now, drop from LONG_ALLOWED: {sorted(LONG_ALLOWED - long)}"
