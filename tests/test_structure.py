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



def _package_patches(tree) -> list[int]:
    """Lines of ``tree`` (a script) that rebind an attribute of a quieten module it imported:
    ``mod.NAME = ...``, ``mod.NAME += ...`` or ``setattr(mod, ...)``."""
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.asname or a.name.split(".")[0] for a in node.names
                     if a.name.split(".")[0] == "quieten"}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "quieten":
            mods |= {a.asname or a.name for a in node.names}
    lines = []
    for node in ast.walk(tree):
        targets = (node.targets if isinstance(node, ast.Assign) else
                   [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else [])
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id == "setattr" and node.args:
            targets = [ast.Attribute(value=node.args[0], attr="?")]
        for t in targets:
            base = t
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(t, ast.Attribute) and isinstance(base, ast.Name) and base.id in mods:
                lines.append(node.lineno)
    return lines


def test_no_script_patches_the_package():
    # what a script needs from the package is an option of it (issue 30), not a patched global
    bad = [f"{f.relative_to(ROOT)}:{line}" for f in sorted(SCRIPTS.glob("*.py"))
           for line in _package_patches(ast.parse(f.read_text(), str(f)))]
    assert bad == []


def test_the_patch_check_sees_one():
    src = ("import quieten.exr as exr\nfrom quieten import stages\nimport numpy as np\n"
           "exr.read_exr = None\nstages.nlm_filter.CPU_TILES = 1\nsetattr(exr, 'x', 1)\n"
           "np.x = 1\nd = {}\nd.x = 2\n")
    assert _package_patches(ast.parse(src)) == [4, 5, 6]

# ---- kernels/: the same bound on the OpenCL C sources (issue 30) ----
KERNELS = ROOT / "kernels"


def _blank_comments_and_directives(src: str) -> str:
    """The source with comments and preprocessor lines (with their continuations) blanked,
    newlines kept, so that braces count and line numbers stay."""
    out, i, n = [], 0, len(src)
    while i < n:
        if src.startswith("/*", i):
            j = src.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out.append("".join(ch if ch == "\n" else " " for ch in src[i:j]))
            i = j
        elif src.startswith("//", i):
            j = src.find("\n", i)
            j = n if j < 0 else j
            out.append(" " * (j - i))
            i = j
        else:
            out.append(src[i])
            i += 1
    lines = "".join(out).split("\n")
    directive = False
    for k, line in enumerate(lines):
        if directive or line.lstrip().startswith("#"):
            directive = line.rstrip().endswith("\\")
            lines[k] = ""
    return "\n".join(lines)


def _c_functions(src: str) -> list[tuple[str, int]]:
    """(name, lines from the line of its name to its closing brace) of every function defined
    at file level: a top-level brace whose preceding token is a parameter list's ')'."""
    text = _blank_comments_and_directives(src)
    found, depth, i = [], 0, 0
    while i < len(text):
        ch = text[i]
        if ch == "{" and depth == 0 and text[:i].rstrip().endswith(")"):
            close = len(text[:i].rstrip()) - 1
            level, j = 0, close
            while True:  # back to the '(' matching that ')'
                level += {")": 1, "(": -1}.get(text[j], 0)
                if level == 0:
                    break
                j -= 1
            head = text[:j].rstrip()
            k = len(head)
            while k > 0 and (head[k - 1].isalnum() or head[k - 1] == "_"):
                k -= 1
            start = text.count("\n", 0, k) + 1
            end, level = i, 0
            while True:  # forward to the matching '}'
                level += {"{": 1, "}": -1}.get(text[end], 0)
                if level == 0:
                    break
                end += 1
            found.append((head[k:], text.count("\n", 0, end) + 1 - start + 1))
            i = end + 1
            continue
        depth += {"{": 1, "}": -1}.get(ch, 0)
        i += 1
    return found


def test_the_kernel_function_parser_sees_functions():
    # guards the parser itself: a macro's braces, a comment's and a struct's are not functions
    src = ("#define M(a) { \\\n  a; }\n/* f() { */\ntypedef struct { int a; } s;\n"
           "inline int\nf(int a,\n  int b)\n{\n  if (a) { return b; }\n  return a;\n}\n"
           "__kernel void g(void) {}\n")
    assert _c_functions(src) == [("f", 6), ("g", 1)]


def test_no_kernel_function_over_80_lines():
    long = set()
    for f in sorted(KERNELS.glob("*.cl")) + sorted(KERNELS.glob("*.h")):
        for name, lines in _c_functions(f.read_text()):
            if lines > MAX_LINES:
                long.add(f"{f.name}:{name}")
    assert long == set(), f"functions over {MAX_LINES} lines: {sorted(long)}"
