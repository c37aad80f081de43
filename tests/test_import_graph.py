"""The package's import graph has no circle, counting every import a module makes at its
top level, those under ``if TYPE_CHECKING:`` included (a function's own imports, which run
on first call, and an ``if __name__ == "__main__":`` block, which runs only as a script,
are not counted): each layer imports only the ones below it."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_flowvla"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _is_main_guard(test: ast.expr) -> bool:
    return (
        isinstance(test, ast.Compare)
        and isinstance(test.left, ast.Name)
        and test.left.id == "__name__"
        and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in test.comparators)
    )


def _top_level_imports(body: list[ast.stmt]):
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If) and _is_main_guard(node.test):
            continue  # runs only as a script (a command's old path), never on import
        elif isinstance(node, ast.If | ast.Try):  # TYPE_CHECKING, optional imports
            for block in (node.body, node.orelse, getattr(node, "finalbody", [])):
                yield from _top_level_imports(block)
            for handler in getattr(node, "handlers", []):
                yield from _top_level_imports(handler.body)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports at its top level. ``from pkg import x``
    counts ``pkg`` and ``pkg.x``, except a module's own ancestors (which Python has
    initialized before it runs anyway)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        ancestors = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        edges = set()
        for node in _top_level_imports(ast.parse(path.read_text()).body):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:  # a relative import
                    stem = here[: len(here) - node.level + 1]
                    base = ".".join(stem + ([base] if base else []))
                targets = [base, *(f"{base}.{a.name}" for a in node.names)]
            edges |= {t for t in targets if t in modules and t != name and t not in ancestors}
        graph[name] = edges
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while (w := stack.pop()) != v:
                on.discard(w)
                comp.append(w)
            on.discard(v)
            if comp:
                out.append(sorted([v, *comp]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_circle():
    assert circles(import_graph()) == []


def test_the_circle_finder_sees_a_circle_under_type_checking(tmp_path):
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    code = (
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from torchrl_flowvla.x import Y\n"
    )
    assert [n.module for n in _top_level_imports(ast.parse(code).body)] == [
        "typing",
        "torchrl_flowvla.x",
    ]


LIBRARY = ("components", "data", "envs", "evaluation", "policies", "training", "integrations")


def test_the_library_layers_parse_no_arguments():
    """Only the commands (top-level modules such as ``evaluate``, ``write_demos``) import
    the CLI parser; a library module's ``__main__`` block may hand over to its command."""
    graph = import_graph()
    parsing = sorted(
        name
        for name, edges in graph.items()
        if name.split(".")[1:2] and name.split(".")[1] in LIBRARY and "torchrl_flowvla.cli" in edges
    )
    assert parsing == []
