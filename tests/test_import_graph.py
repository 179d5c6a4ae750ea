"""The package's imports run one way: no cycle, no module using another's private name, and no
import inside a function of the LP core. Parsed with ``ast`` (nothing is imported)."""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "jaxforce"


def module_name(path, root):
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def resolve(module, level, current, is_package):
    """The absolute name of ``from <level dots><module> import ...`` inside ``current``."""
    if not level:
        return module
    base = current.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def import_graph(root):
    """``(edges, private_uses, inner_imports)`` of the package at ``root``: module -> set of
    package modules it imports; ``(module, name)`` pairs where a module reads another package
    module's ``_name``; ``(module, line)`` of imports inside functions."""
    files = {module_name(p, root): p for p in root.rglob("*.py")}
    edges = {m: set() for m in files}
    private, inner = [], []
    for mod, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        aliases = {}  # local name -> package module

        def add(target):
            # the module itself, or for "from pkg import name" a submodule of that name
            if target in files:
                edges[mod].add(target)
                return True
            return False

        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        inner.append((mod, sub.lineno))
            if isinstance(node, ast.Import):
                for a in node.names:
                    if add(a.name):
                        aliases[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom):
                source = resolve(node.module, node.level, mod, is_package)
                if source not in files:
                    continue
                for a in node.names:
                    sub = f"{source}.{a.name}"
                    if sub in files:
                        add(sub)
                        aliases[a.asname or a.name] = sub
                    else:
                        add(source)
                        if a.name.startswith("_") and not a.name.startswith("__"):
                            private.append((mod, f"{source}.{a.name}"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and aliases[node.value.id] != mod
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                private.append((mod, f"{aliases[node.value.id]}.{node.attr}"))
    return edges, private, inner


def cycles(edges):
    """Every import cycle, as a list of modules (empty if the graph is acyclic)."""
    found, state = [], {}

    def visit(m, stack):
        state[m] = "open"
        stack.append(m)
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                found.append(stack[stack.index(n) :] + [n])
            elif n not in state:
                visit(n, stack)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    return found


def write_package(root, files):
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_cycle_a_private_name_and_an_inner_import(tmp_path):
    pkg = tmp_path / "toy"
    write_package(
        pkg,
        {
            "__init__.py": "",
            "a.py": "from . import b\n\ndef f():\n    return b._hidden\n",
            "b.py": "from .a import f\n_hidden = 1\n",
            "c.py": "from .b import _hidden\n\ndef g():\n    from . import a\n    return a\n",
            "sub/__init__.py": "",
            "sub/d.py": "from ..c import g\n",
        },
    )
    edges, private, inner = import_graph(pkg)
    assert edges["toy.a"] == {"toy.b"} and edges["toy.b"] == {"toy.a"}
    assert edges["toy.sub.d"] == {"toy.c"}
    assert cycles(edges) == [["toy.a", "toy.b", "toy.a"]]
    assert sorted(private) == [("toy.a", "toy.b._hidden"), ("toy.c", "toy.b._hidden")]
    assert inner == [("toy.c", 4)]


def test_the_checker_passes_a_layered_package(tmp_path):
    pkg = tmp_path / "toy"
    write_package(
        pkg,
        {
            "__init__.py": "from .top import f\n",
            "base.py": "VALUE = 1\n_own = 2\n\ndef use():\n    return _own\n",
            "top.py": "from . import base\n\ndef f():\n    return base.VALUE\n",
        },
    )
    edges, private, inner = import_graph(pkg)
    assert cycles(edges) == [] and private == [] and inner == []


@pytest.fixture(scope="module")
def graph():
    return import_graph(PACKAGE)


def test_jaxforce_imports_have_no_cycle(graph):
    edges, _, _ = graph
    assert "jaxforce.lp.dispatch" in edges and edges["jaxforce.lp.dispatch"]
    assert cycles(edges) == []


def test_no_module_uses_another_modules_private_name(graph):
    _, private, _ = graph
    assert private == []


def test_the_lp_core_imports_nothing_inside_functions(graph):
    _, _, inner = graph
    assert [(m, line) for m, line in inner if m.startswith("jaxforce.lp")] == []
