"""The wheel installs one package, `tamaththul3d`, and its layers import only downwards, without cycles."""
from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: Layers, lowest first. A module may import its own layer and the layers below it, never one above.
LAYERS = ("tamaththul3d", "schemas", "kinematics", "synthetic", "operators", "workflow")
FOLDERS = {"tamaththul3d": ROOT / "tamaththul3d", **{n: ROOT / n for n in LAYERS[1:]}}


def module_name(root: Path, package: str, path: Path) -> str:
    """The dotted name of a module file under `root`, the folder of the package named `package`."""
    rel = path.relative_to(root).with_suffix("").parts
    rel = rel[:-1] if rel[-1] == "__init__" else rel
    return ".".join((package,) + rel)


def _imports(path: Path, module: str, is_package: bool = False, *, lazy: bool = True) -> list[tuple[int, str]]:
    """(line, dotted module) of every tamaththul3d import in a file: absolute and relative, at module level, in
    functions and in TYPE_CHECKING blocks, and `importlib.import_module` of a literal name. `module` is the file's
    own dotted name (relative imports resolve against it). `from pkg import name` yields `pkg.name` (a submodule,
    or a name the graph resolves back to `pkg`). lazy=False: only the imports outside functions."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if is_package else module.rpartition(".")[0]
    in_function = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                   for n in ast.walk(f) if n is not f}
    found = []
    for node in ast.walk(tree):
        if not lazy and id(node) in in_function:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == "tamaththul3d" or target.startswith("tamaththul3d."):
                found += [(node.lineno, f"{target}.{a.name}") for a in node.names if a.name != "*"]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith("tamaththul3d.")]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and node.args[0].value.startswith("tamaththul3d.")):
            found.append((node.lineno, node.args[0].value))
    return found


def package_modules(folders: dict[str, Path]) -> dict[str, Path]:
    """{dotted module name: file} of every module under `folders` ({package name: its folder})."""
    return {module_name(folder, name, path): path for name, folder in folders.items() for path in folder.rglob("*.py")}


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the package modules it imports}, every import form counted (`_imports`), with one exception: a
    package's __init__ importing its own submodules inside a function (a registry, e.g. schemas.registry()) is
    not an edge, since the submodules import the package to be defined and the registry only lists them."""
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        eager = {t for _, t in _imports(path, name, is_package, lazy=False)}
        deps = set()
        for _, target in _imports(path, name, is_package):
            registry = is_package and target not in eager and target.startswith(name + ".")
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and not registry:
                deps.add(target)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph as [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (cycle := visit(n)):
            return cycle
    return None


def _our_modules() -> dict[str, Path]:
    return package_modules({"tamaththul3d" if layer == "tamaththul3d" else f"tamaththul3d.{layer}": folder
                            for layer, folder in FOLDERS.items()})


def _layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else "tamaththul3d"


def test_no_import_from_a_lower_layer_to_a_higher_one():
    bad = []
    for name, path in sorted(_our_modules().items()):
        if path == ROOT / "tamaththul3d" / "__main__.py":
            continue  # `python -m tamaththul3d` is the command line: the top, above every layer
        layer = _layer_of(name)
        for line, module in _imports(path, name, path.name == "__init__.py"):
            target = _layer_of(module)
            if LAYERS.index(target) > LAYERS.index(layer):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({layer}) imports {module} ({target})")
    assert not bad, "imports that go up a layer:\n" + "\n".join(bad)


def test_no_relative_import_leaves_its_package():
    # Relative imports would hide a layer crossing from the check above.
    bad = []
    for layer, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            depth = len(path.relative_to(folder).parts) - 1
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.level > depth + 1:
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not bad, bad


def test_no_bare_top_level_imports_of_the_layers():
    # `import operators` would find another project's package (or a test folder), not ours.
    bad = []
    for path in sorted(p for f in ("tamaththul3d", *LAYERS[1:], "tests", "benchmarks") for p in (ROOT / f).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] in LAYERS[1:]]
    assert not bad, bad


def test_module_import_graph_has_no_cycle():
    # Every import form counts (relative, inside functions, TYPE_CHECKING): a cycle closed only by a function-level
    # import still ties the modules into one unit that cannot be read, tested or changed apart.
    cycle = find_cycle(import_graph(_our_modules()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _write_package(root: Path, files: dict[str, str]) -> dict[str, Path]:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return package_modules({"tamaththul3d.fake": root})


@pytest.mark.parametrize("closing_import", [
    "from .a import thing",                                      # relative, module level
    "def late():\n    from . import a\n",                        # relative, inside a function
    "def late():\n    from ..fake.a import thing\n",            # relative two levels up
    "import tamaththul3d.fake.a\n",                              # absolute
    "def late():\n    from tamaththul3d.fake import a\n",       # absolute, a submodule by name
    "import importlib\nA = importlib.import_module('tamaththul3d.fake.a')\n",
])
def test_cycle_check_finds_an_injected_cycle(tmp_path, closing_import):
    # The check above must be able to fail: a generated package whose a -> sub.b edge is closed by b's import.
    files = {"__init__.py": "", "a.py": "from .sub.b import other\nthing = 1\n", "sub/__init__.py": "",
             "sub/b.py": "other = 2\n" + closing_import.replace("from .a", "from ..a").replace(
                 "from . import a", "from .. import a").replace("from ..fake.a", "from ...fake.a")}
    modules = _write_package(tmp_path / "fake", files)
    cycle = find_cycle(import_graph(modules))
    assert cycle is not None and {"tamaththul3d.fake.a", "tamaththul3d.fake.sub.b"} <= set(cycle), cycle


def test_cycle_check_passes_a_package_without_a_cycle(tmp_path):
    modules = _write_package(tmp_path / "fake", {
        "__init__.py": "def registry():\n    from . import a\n    return a\n",   # a lazy registry of its own
        "a.py": "from tamaththul3d import fake\nfrom .sub.b import other\n", "sub/__init__.py": "from . import b\n",
        "sub/b.py": "import numpy\ndef late():\n    from tamaththul3d.fake.sub import c\n",
        "sub/c.py": "x = 1\n"})
    graph = import_graph(modules)
    assert graph["tamaththul3d.fake.a"] == {"tamaththul3d.fake", "tamaththul3d.fake.sub.b"}
    assert graph["tamaththul3d.fake.sub.b"] == {"tamaththul3d.fake.sub.c"}
    assert find_cycle(graph) is None


def test_pyproject_declares_what_is_true():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11"  # tomllib
    imported = set()
    for folder in FOLDERS.values():
        for path in folder.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    imported |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    imported.add(node.module.split(".")[0])
    # Declared only because another package needs it at import time (see the comments in pyproject.toml).
    indirect = {"protobuf", "attrs", "absl-py", "flatbuffers", "matplotlib", "mcap-protobuf-support", "pandas",
                "foxglove-schemas-protobuf"}
    import_name = {"opencv-python-headless": "cv2", "ray": "ray", "psutil": "psutil"}
    unused = []
    for req in project["dependencies"]:
        dist = req.split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip()
        if dist in indirect:
            continue
        if import_name.get(dist, dist.replace("-", "_")) not in imported:
            unused.append(dist)
    assert not unused, f"declared but never imported: {unused}"


@pytest.mark.slow
def test_wheel_installs_one_top_level_package(tmp_path):
    # Build from a copy: setuptools writes build/ and *.egg-info next to pyproject.toml.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "runs", "out", "build", "*.egg-info",
                                                            "__pycache__", ".pytest_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("tamaththul3d-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"tamaththul3d"}, top
    for sub in LAYERS[1:]:
        assert f"tamaththul3d/{sub}/__init__.py" in names, sub
    assert "tamaththul3d/operators/backends/__init__.py" in names
    assert not [n for n in names if n.startswith(("tamaththul3d/tests", "tamaththul3d/benchmarks"))]
    # Every module of every layer is installed (a subpackage missing from pyproject's list would be left out).
    expected = {f"tamaththul3d/{p.relative_to(ROOT / 'tamaththul3d').as_posix()}"
                for p in (ROOT / "tamaththul3d").rglob("*.py")}
    for sub in LAYERS[1:]:
        expected |= {f"tamaththul3d/{sub}/{p.relative_to(ROOT / sub).as_posix()}" for p in (ROOT / sub).rglob("*.py")}
    assert expected <= set(names), sorted(expected - set(names))


def _private_imports(path: Path, module: str, is_package: bool) -> list[str]:
    """`from other import _name` and `other_module._name` in a module of the package, as "file:line ..."."""
    return [f"{path.relative_to(ROOT)}:{b}" for b in _private_names(path)]


def _private_names(path: Path) -> list[str]:
    """"line imports _name" and "line uses module._name" of a file, for package imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    bad, module_aliases = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            bad += [f"{node.lineno} imports {n}" for n in names
                    if n.startswith("_") and not n.startswith("__")]
            if node.level or (node.module or "").startswith("tamaththul3d"):
                module_aliases |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            module_aliases |= {a.asname or a.name.split(".")[0] for a in node.names
                               if a.name.startswith("tamaththul3d")}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in module_aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            bad.append(f"{node.lineno} uses {node.value.id}.{node.attr}")
    return bad


def test_no_module_imports_another_modules_private_name():
    # A leading underscore says "this module's own": a caller elsewhere ties itself to what may change unannounced.
    bad = [b for name, path in sorted(_our_modules().items())
           for b in _private_imports(path, name, path.name == "__init__.py")]
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_private_name_check_finds_both_forms(tmp_path):
    modules = _write_package(tmp_path / "fake", {"__init__.py": "", "a.py": "_x = 1\n",
                                                 "b.py": "from .a import _x\nfrom . import a\ny = a._x\n"})
    assert _private_names(modules["tamaththul3d.fake.b"]) == ["1 imports _x", "3 uses a._x"]
    assert _private_names(modules["tamaththul3d.fake.a"]) == []


def test_the_fitting_wing_imports_no_operator():
    # operators/fit is shared by align, refine and smooth: it may import kinematics, schemas and itself only.
    allowed = ("tamaththul3d.kinematics", "tamaththul3d.schemas", "tamaththul3d.operators.fit")
    bad = [f"{path.relative_to(ROOT)}:{line} imports {target}"
           for name, path in sorted(_our_modules().items()) if name.startswith("tamaththul3d.operators.fit")
           for line, target in _imports(path, name, path.name == "__init__.py")
           if not target.startswith(allowed)]
    assert not bad, "the wing imports an operator:\n" + "\n".join(bad)


#: The longest a function may be, in lines from its `def` to its last line (docstring and comments included).
MAX_FUNCTION_LINES = 120


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int]]:
    """(qualified name, lines) of every function or method in a file longer than `limit` lines."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef) and child.end_lineno - child.lineno + 1 > limit:
                    found.append((name, child.end_lineno - child.lineno + 1))
                visit(child, name + ".")

    visit(tree, "")
    return found


def test_no_function_is_longer_than_the_limit():
    bad = [f"{path.relative_to(ROOT)}:{name} ({lines} lines)" for path in sorted(_our_modules().values())
           for name, lines in long_functions(path)]
    assert not bad, f"functions longer than {MAX_FUNCTION_LINES} lines:\n" + "\n".join(bad)


def test_function_length_check_counts_nested_and_methods(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(5))
    path = tmp_path / "m.py"
    path.write_text(f"def short():\n{body}\nclass C:\n    def method(self):\n" + body.replace("    ", "        ")
                    + "        def inner():\n" + body.replace("    ", "            "))
    assert long_functions(path, limit=6) == [("C.method", 12)]
    assert long_functions(path, limit=100) == []
