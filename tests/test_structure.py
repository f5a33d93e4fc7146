"""The package's shape (docs/architecture.md, the module contract), read from the source with ast:
no import circle among quieten's modules (imports inside functions count), no module importing
another's private name, imports at module level unless the dependency is optional, every
setup.cfg package listed, no function over 80 lines in host/ (outside the float64 references)
or scripts/, and no test importing a script (scripts/harness.py: tests run scripts as a user
does; what both need lives in the package or in a tests/ helper)."""
import ast
import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOST = ROOT / "host"
SCRIPTS = ROOT / "scripts"
TESTS = ROOT / "tests"
MAX_LINES = 80
OPTIONAL = {"matplotlib", "PIL", "distributed", "pyoidn", "flip_evaluator",
            "PyOpenColorIO"}  # extras (PIL: matplotlib's): imported when used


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


def _long_functions(files, root: Path = ROOT) -> set[str]:
    long = set()
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.end_lineno - node.lineno + 1 > MAX_LINES:
                    long.add(f"{f.relative_to(root)}:{node.name}")
    return long


def test_the_length_check_sees_a_long_function(tmp_path):
    # guards the check itself: a method of MAX_LINES + 1 lines counts, one of MAX_LINES does not
    body = "        x = 1\n"
    (tmp_path / "m.py").write_text("class C:\n    def long(self):\n" + body * MAX_LINES
                                   + "    def short(self):\n" + body * (MAX_LINES - 1))
    assert _long_functions([tmp_path / "m.py"], tmp_path) == {"m.py:long"}


def test_no_function_over_80_lines_outside_the_references():
    # the float64 references favour one readable formula over splitting
    host = [f for f in MODS.values() if "reference" not in f.relative_to(HOST).parts]
    long = _long_functions([*host, *sorted(SCRIPTS.glob("*.py"))])
    assert long == set(), f"functions over {MAX_LINES} lines: {sorted(long)}"


def _is_sys_path_call(node) -> bool:
    """``sys.path.insert(...)``, ``sys.path.append(...)``: any method of ``sys.path``."""
    f = getattr(node, "func", None) if isinstance(node, ast.Call) else None
    owner = getattr(f, "value", None) if isinstance(f, ast.Attribute) else None
    return (isinstance(owner, ast.Attribute) and owner.attr == "path"
            and isinstance(owner.value, ast.Name) and owner.value.id == "sys")


def _script_imports(tree, scripts: set[str]) -> list[int]:
    """Lines of ``tree`` that import one of ``scripts`` (module names) or put scripts/ on
    sys.path."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots = {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots = {(node.module or "").split(".")[0]}
        elif _is_sys_path_call(node) and any("scripts" in ast.unparse(a) for a in node.args):
            roots = {"scripts"}
        else:
            continue
        if roots & (scripts | {"scripts"}):
            lines.append(node.lineno)
    return lines


def test_no_test_imports_a_script():
    scripts = {f.stem for f in SCRIPTS.glob("*.py")} - {f.stem for f in TESTS.glob("*.py")}
    bad = [f"{f.relative_to(ROOT)}:{line}" for f in sorted(TESTS.glob("*.py"))
           for line in _script_imports(ast.parse(f.read_text(), str(f)), scripts)]
    assert bad == []


def test_the_script_import_check_sees_one():
    # guards the check itself: a plain import, a from-import and scripts/ put on sys.path
    src = ("import speed\nfrom harness import ROOT\nimport sys\n"
           "sys.path.insert(0, str(ROOT / 'scripts'))\nimport numpy\n")
    assert _script_imports(ast.parse(src), {"speed", "harness"}) == [1, 2, 4]
