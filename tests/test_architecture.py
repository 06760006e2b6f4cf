"""The package's shape, measured from the source (docs/architecture.md, "Layers"):

- imports run one way, down the layers (entry points → training / evaluation / experiments / inference →
  datasets / checkpoints / masks → networks / geometry / losses → io / options / devices / errors), with only
  the listed sideways imports between the top-layer packages, and no module imports itself back through others
  (no circle), counting imports inside functions too (not those under ``if TYPE_CHECKING:``, which never run);
- an import inside a function carries a comment on its line that says why it is there (an optional package, or
  torch / a heavy module kept out of a ``--help``);
- no source file over 500 lines and no function over 80 lines, unless its docstring says why it is longer
  ("Longer than 80 lines: ...").

Every check reads the files with ``ast``; nothing is imported.
"""

import ast
import io
import os
import re
import sys
import tokenize
from collections import defaultdict
from typing import Dict, List, Set, Tuple

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "endoufm")

LAYERS: Tuple[Tuple[str, ...], ...] = (
    ("endoufm", "endoufm.errors", "endoufm.options", "endoufm.devices", "endoufm.distributed", "endoufm.cli",
     "endoufm.io"),
    ("endoufm.networks", "endoufm.geometry", "endoufm.losses"),
    ("endoufm.datasets", "endoufm.checkpoints", "endoufm.masks"),
    ("endoufm.training", "endoufm.evaluation", "endoufm.experiments", "endoufm.inference"),
)
SIDEWAYS_TOP = {("endoufm.training", "endoufm.evaluation"), ("endoufm.experiments", "endoufm.training"),
                ("endoufm.experiments", "endoufm.evaluation"), ("endoufm.inference", "endoufm.evaluation")}
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80
LONG_FUNCTION_MARK = "Longer than 80 lines:"
CODE_ROOTS = ("endoufm", "scripts", "benchmarks", "train.py", "evaluate_depth.py", "evaluate_pose.py")


def _module_files() -> Dict[str, str]:
    mods = {}
    for folder, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                mods[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return mods


MODULES = _module_files()


def _owner(module: str) -> Tuple[int, str]:
    """(layer index, the layer entry the module belongs to: the longest matching prefix)."""
    best = (-1, "")
    for i, layer in enumerate(LAYERS):
        for entry in layer:
            inside = module == entry or (entry != "endoufm" and module.startswith(entry + "."))
            if inside and len(entry) > len(best[1]):
                best = (i, entry)
    assert best[0] >= 0, f"{module} is in no layer: add it to LAYERS in this test and to docs/architecture.md"
    return best


def _imports(module: str) -> List[Tuple[str, int, bool, str]]:
    """(imported endoufm module, line, inside a function, the source line) for every import in ``module``."""
    path = MODULES[module]
    with open(path) as f:
        text = f.read()
    lines = text.split("\n")
    tree = ast.parse(text)
    package = module if path.endswith("__init__.py") else module.rsplit(".", 1)[0]
    inside: Set[int] = set()
    type_only: Set[int] = set()  # under ``if TYPE_CHECKING:``: annotations only, never run
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            type_only |= {id(sub) for sub in ast.walk(node)}
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for sub in ast.walk(node):
                if isinstance(sub, (ast.Import, ast.ImportFrom)):
                    inside.add(id(sub))
    out = []
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        for target in targets:
            out.append((target, node.lineno, id(node) in inside, lines[node.lineno - 1]))
    return out


GRAPH: Dict[str, Set[str]] = {m: {t for t, *_ in _imports(m) if t.startswith("endoufm") and t != m}
                              for m in MODULES}


def test_every_module_has_a_layer():
    for module in MODULES:
        _owner(module)


def test_imports_run_down_the_layers():
    bad = []
    for module, targets in GRAPH.items():
        layer, entry = _owner(module)
        for target in targets:
            if target not in MODULES and not any(target.startswith(m + ".") for m in MODULES):
                continue  # a name inside a module (from x import name) resolves to x
            t_layer, t_entry = _owner(target)
            if t_layer > layer:
                bad.append(f"{module} (layer {layer}) imports {target} (layer {t_layer})")
            elif t_layer == layer == len(LAYERS) - 1 and t_entry != entry and (entry, t_entry) not in SIDEWAYS_TOP:
                bad.append(f"{module} imports {target}: sideways between top-layer packages not in SIDEWAYS_TOP")
    assert not bad, "\n".join(bad)


def test_no_import_circle():
    state: Dict[str, int] = defaultdict(int)  # 0 new, 1 on the path, 2 done
    path: List[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        path.append(m)
        for t in sorted(GRAPH.get(m, ())):
            if t not in GRAPH:
                continue
            if state[t] == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(t):] + [t]))
            if state[t] == 0:
                visit(t)
        path.pop()
        state[m] = 2

    for module in sorted(GRAPH):
        if state[module] == 0:
            visit(module)


def test_the_package_never_imports_scripts_or_benchmarks():
    bad = [f"{m}:{line}" for m in MODULES for t, line, _, _ in _imports(m)
           if t.split(".")[0] in ("benchmarks", "scripts", "common", "train", "evaluate_depth", "evaluate_pose")]
    assert not bad, bad


def test_imports_inside_functions_say_why():
    bad = [f"{os.path.relpath(MODULES[m], ROOT)}:{line}: {src.strip()}" for m in MODULES
           for _, line, inside, src in _imports(m) if inside and "#" not in src]
    assert not bad, "an import inside a function needs a comment saying why:\n" + "\n".join(sorted(set(bad)))


def _code_files() -> List[str]:
    files = []
    for entry in CODE_ROOTS:
        path = os.path.join(ROOT, entry)
        if os.path.isfile(path):
            files.append(path)
            continue
        for folder, _, names in os.walk(path):
            files += [os.path.join(folder, n) for n in names if n.endswith(".py")]
    return sorted(files)


def test_no_source_file_over_500_lines():
    long = []
    for path in _code_files():
        with open(path) as f:
            n = sum(1 for _ in f)
        if n > MAX_FILE_LINES:
            long.append(f"{os.path.relpath(path, ROOT)}: {n} lines")
    assert not long, long


def test_no_function_over_80_lines_without_a_reason():
    long = []
    for path in _code_files():
        with open(path) as f:
            tree = ast.parse(f.read())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and LONG_FUNCTION_MARK not in (ast.get_docstring(node) or ""):
                    long.append(f"{os.path.relpath(path, ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, long


def test_every_module_says_what_it_owns():
    missing = []
    for module, path in MODULES.items():
        with open(path) as f:
            tree = ast.parse(f.read())
        if not (ast.get_docstring(tree) or "").strip():
            missing.append(module)
    assert not missing, f"modules without a docstring: {missing}"


def _comments_and_docstrings(path: str) -> List[Tuple[int, str]]:
    """(line, text) of every comment and docstring of a file (strings a program prints are not comments)."""
    with open(path) as f:
        text = f.read()
    out = [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(text).readline)
           if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                out.append((first.lineno, first.value.value))
    return out


def test_no_comment_points_outside_the_repository():
    bad = [f"{os.path.relpath(path, ROOT)}:{line}" for path in _code_files()
           for line, text in _comments_and_docstrings(path) if re.search(r"REFERENCE(\.md)? ?§", text)]
    assert not bad, "cite the paper's section/equation or a docs/ page instead: " + ", ".join(bad)


@pytest.mark.parametrize("fault", ["upward", "circle", "silent_inner"])
def test_the_checks_catch_what_they_are_for(fault, monkeypatch):
    """Each check fails on an injected fault (a graph edge or an import line), so it is not vacuous."""
    graph = {m: set(t) for m, t in GRAPH.items()}
    if fault == "upward":
        graph["endoufm.io.atomic"].add("endoufm.training.run_folder")
        monkeypatch.setattr(sys.modules[__name__], "GRAPH", graph)
        with pytest.raises(AssertionError, match="layer 0\\) imports endoufm.training"):
            test_imports_run_down_the_layers()
    elif fault == "circle":
        graph["endoufm.errors"].add("endoufm.io.atomic")
        monkeypatch.setattr(sys.modules[__name__], "GRAPH", graph)
        with pytest.raises(AssertionError, match="import circle"):
            test_no_import_circle()
    else:
        real = _imports

        def with_silent_inner(module):
            out = real(module)
            return out + [("torch", 1, True, "    import torch")] if module == "endoufm.errors" else out

        monkeypatch.setattr(sys.modules[__name__], "_imports", with_silent_inner)
        with pytest.raises(AssertionError, match="needs a comment"):
            test_imports_inside_functions_say_why()
