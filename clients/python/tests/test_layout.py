"""The package's layout: no import cycles, and the facades keep the names they had.

The import graph is read from the source (every `import` / `from ... import` anywhere in a
module, function-level ones included, and `importlib.import_module("uspc_client...")` with a
constant name), so an import done lazily inside a function counts as an edge too. Importing a
submodule also runs its parent packages' `__init__`; those implicit edges are left out (a
package's `__init__` importing its own submodules is not a cycle)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import uspc_client

PACKAGE = "uspc_client"


def package_modules(root: Path, package: str) -> dict[str, tuple[Path, bool]]:
    """Every module under `root` (the package's folder): dotted name -> (file, is a package)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        modules[".".join([package, *parts])] = (path, is_pkg)
    return modules


def _resolve(name: str, is_pkg: bool, level: int, module: str | None) -> str:
    """The absolute name of `from <level dots><module> import ...` in module `name`."""
    if level == 0:
        return module or ""
    parts = name.split(".") if is_pkg else name.split(".")[:-1]
    if level > 1:
        parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts + ([module] if module else []))


def _targets(imported: str, modules: dict[str, tuple[Path, bool]]) -> set[str]:
    """The package's module that importing `imported` loads (its nearest module ancestor)."""
    parts = imported.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return {candidate}
        parts.pop()
    return set()


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """module -> the package's modules it imports (directly)."""
    modules = package_modules(root, package)
    graph: dict[str, set[str]] = {}
    for name, (path, is_pkg) in modules.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    edges |= _targets(alias.name, modules)
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_pkg, node.level, node.module)
                for alias in node.names:
                    # `from P import x`: the submodule P.x if there is one, else P itself.
                    sub = f"{base}.{alias.name}"
                    edges |= {sub} if sub in modules else _targets(base, modules)
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
            ):
                edges |= _targets(node.args[0].value, modules)
        edges.discard(name)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of `graph` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def _graph() -> dict[str, set[str]]:
    return import_graph(Path(uspc_client.__file__).parent, PACKAGE)


def test_the_package_has_no_import_cycles():
    graph = _graph()
    # The graph is real: the modules and the edges the checks below rely on are there.
    assert {"uspc_client.client", "uspc_client.worker", "uspc_client.cli", "uspc_client.runner",
            "uspc_client.ray.actor", "uspc_client.ray.supervisor"} <= set(graph)
    assert "uspc_client.stream" in graph["uspc_client.client"]
    assert "uspc_client.ray" in graph["uspc_client.cli"]  # the lazy `from .ray import run_cli`
    assert "uspc_client.runner" in graph["uspc_client.ray.actor"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_cycle_check_sees_lazy_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("from .b import g\n")
    (pkg / "sub" / "b.py").write_text("from ..a import f\n\ndef g():\n    pass\n")
    graph = import_graph(pkg, "pkg")
    assert graph["pkg.a"] == {"pkg.sub.b"}
    assert graph["pkg.sub"] == {"pkg.sub.b"}
    assert graph["pkg.sub.b"] == {"pkg.a"}
    assert find_cycle(graph) == ["pkg.a", "pkg.sub.b", "pkg.a"]
    (pkg / "sub" / "b.py").write_text("import importlib\n\ndef g():\n    importlib.import_module('pkg.a')\n")
    assert find_cycle(import_graph(pkg, "pkg")) == ["pkg.a", "pkg.sub.b", "pkg.a"]


def test_nothing_in_the_package_imports_the_worker_facade():
    # `uspc_client.worker` re-exports `runner` and `cli`: a module importing it would import
    # the command line (and through it the Ray package) back.
    importers = sorted(m for m, edges in _graph().items() if "uspc_client.worker" in edges)
    assert importers == []


def test_the_facades_keep_their_names():
    client = importlib.import_module("uspc_client.client")
    for name in ["UspcClient", "UspcError", "StreamError", "Undelivered", "WorkerIdReused", "ScoreResult",
                 "FilterResult", "env_spec_from_spaces", "open_channel", "pb", "pb_grpc"]:
        assert hasattr(client, name), name
        if hasattr(uspc_client, name):
            assert getattr(uspc_client, name) is getattr(client, name), name
    assert client.__all__ == ["UspcClient", "UspcError", "StreamError", "Undelivered", "WorkerIdReused",
                              "ScoreResult", "env_spec_from_spaces", "pb"]
    worker = importlib.import_module("uspc_client.worker")
    cli = importlib.import_module("uspc_client.cli")
    runner = importlib.import_module("uspc_client.runner")
    assert worker.main is cli.main and worker.build_parser is cli.build_parser
    assert worker.Worker is runner.Worker and worker.fresh_worker_id is runner.fresh_worker_id
