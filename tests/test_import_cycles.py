"""No import cycles in ``ac2vla_rl``: the package's import graph, built from the source (AST),
counting every import statement wherever it is (module level, inside functions, under
``if TYPE_CHECKING:``), has no cycle.

Edges: ``import a.b.c`` is an edge to ``a.b.c``; ``from a.b import c`` is an edge to the module
``a.b.c`` when there is one, else to ``a.b`` (so a package ``__init__`` importing its
submodules is an edge to each, and ``from ac2vla_rl.eval.x import y`` is an edge to
``ac2vla_rl.eval.x``, not to the package ``ac2vla_rl.eval`` that Python runs first).

Run as a script (``python tests/test_import_cycles.py [PREFIX ...]``) it prints the cycles among
the modules under the prefixes (default: ``ac2vla_rl.eval`` and ``ac2vla_rl.viz``), one shortest
cycle per strongly connected component.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import deque
from collections.abc import Iterable, Mapping
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ac2vla_rl"


def modules(root: Path = PACKAGE) -> dict[str, Path]:
    """Module name -> source file of every module of the package at ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _known(name: str, known: Mapping[str, Path]) -> str | None:
    """The longest prefix of the dotted ``name`` that is a module of the package."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in known:
            return ".".join(parts)
        parts.pop()
    return None


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (every import statement, at any depth)."""
    known = modules(root)
    graph: dict[str, set[str]] = {m: set() for m in known}
    for mod, path in known.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                for a in node.names:
                    sub = f"{source}.{a.name}"
                    targets.append(sub if sub in known else source)
            for t in targets:
                hit = _known(t, known)
                if hit is not None and hit != mod:
                    graph[mod].add(hit)
    return graph


def components(graph: Mapping[str, Iterable[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = set()
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        comp.add(m)
                        if m == node:
                            break
                    if len(comp) > 1:
                        out.append(frozenset(comp))
    return sorted(out, key=sorted)


def shortest_cycle(graph: Mapping[str, Iterable[str]], comp: frozenset[str]) -> list[str]:
    """A shortest cycle through the component's first module (``[a, b, ..., a]``)."""
    start = min(comp)
    prev: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for nxt in sorted(graph[node]):
            if nxt not in comp:
                continue
            if nxt == start:
                path = [node]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return [*reversed(path), start]
            if nxt not in prev:
                prev[nxt] = node
                queue.append(nxt)
    return [start]


def _cycle_text(graph: Mapping[str, Iterable[str]], comp: frozenset[str]) -> str:
    return f"{len(comp)} modules: {', '.join(sorted(comp))}; e.g. " + " -> ".join(
        shortest_cycle(graph, comp)
    )


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    bad = components(graph)
    assert not bad, "import cycles:\n" + "\n".join(_cycle_text(graph, c) for c in bad)


def test_the_recorder_imports_first_in_a_fresh_interpreter():
    """``ac2vla_rl.viz.record`` imports ``ac2vla_rl.eval.success``, whose package re-exports
    the suite: that is safe while the suite imports the recorder only inside its functions."""
    code = "import ac2vla_rl.viz.record, ac2vla_rl.eval.suite as s; print(s.figure4.__module__)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ac2vla_rl.eval.suite.figures"


def test_the_graph_counts_imports_inside_functions_and_package_inits(tmp_path):
    pkg = tmp_path / "ac2vla_rl"
    (pkg / "eval").mkdir(parents=True)
    (pkg / "viz").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "eval" / "__init__.py").write_text("from ac2vla_rl.eval.suite import run\n")
    (pkg / "eval" / "suite.py").write_text("def run():\n    from ac2vla_rl.viz import record\n")
    (pkg / "eval" / "success.py").write_text("")
    (pkg / "viz" / "__init__.py").write_text("")
    (pkg / "viz" / "record.py").write_text("from ..eval.success import x\n")
    graph = import_graph(pkg)
    assert graph["ac2vla_rl.eval"] == {"ac2vla_rl.eval.suite"}
    assert graph["ac2vla_rl.eval.suite"] == {"ac2vla_rl.viz.record"}
    assert graph["ac2vla_rl.viz.record"] == {"ac2vla_rl.eval.success"}
    assert components(graph) == []  # record -> eval.success is not an edge to eval
    (pkg / "viz" / "record.py").write_text("from ac2vla_rl.eval import suite\n")
    comps = components(import_graph(pkg))
    assert comps == [frozenset({"ac2vla_rl.eval.suite", "ac2vla_rl.viz.record"})]


def main(argv: list[str]) -> int:
    prefixes = argv or ["ac2vla_rl.eval", "ac2vla_rl.viz"]
    graph = import_graph()

    def inside(m: str) -> bool:
        return any(m == p or m.startswith(p + ".") for p in prefixes)

    sub = {m: {t for t in ts if inside(t)} for m, ts in graph.items() if inside(m)}
    found = components(sub)
    for comp in found:
        print(_cycle_text(sub, comp))
    print(f"{len(found)} cycles among {', '.join(prefixes)}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
