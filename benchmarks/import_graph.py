"""The import graph of the unidepth_jax package: module -> the package modules it imports.

    python benchmarks/import_graph.py              # every module, then the layers
    python benchmarks/import_graph.py --only checkpoints,convert,formats,keymap
    python benchmarks/import_graph.py --root /tmp/other_checkout

Parses every module with `ast` (no imports run) and counts every import statement, also
those inside functions: a function-level import is still a dependency, only a later one. Not
counted: a module's `if __name__ == "__main__":` block, which runs only when that file is the
program, never when it is imported (it is the top of the graph, like a console script).
`from unidepth_jax import x` is an edge to the module `unidepth_jax.x` when that is a module
(else to the package's `__init__`); the implicit import of parent packages is not counted.
Layer 0 imports no package module; layer n imports only modules below n. Modules on a cycle
are printed as one group with the cycle named (tests/test_imports.py fails on any).
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "unidepth_jax"


def module_name(path: Path, root: Path) -> str:
    """unidepth_jax/train/step.py -> unidepth_jax.train.step; a package's __init__ -> its name."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_main_block(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Compare)
        and isinstance(node.test.left, ast.Name)
        and node.test.left.id == "__name__"
        and any(
            isinstance(c, ast.Constant) and c.value == "__main__" for c in node.test.comparators
        )
    )


def import_graph(root: Path = ROOT, package: str = PACKAGE) -> dict[str, set[str]]:
    """{module: package modules it imports anywhere in its source} for `root/package`."""
    files = {module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        tree = ast.parse(path.read_text(), filename=str(path))
        # The `if __name__ == "__main__":` block runs only when the file is the program
        # (`python -m unidepth_jax.convert` hands over to cli.py), never on import.
        tree.body = [n for n in tree.body if not _is_main_block(n)]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's own package upwards
                    pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    pkg = pkg[: len(pkg) - node.level + 1]
                    base = ".".join([*pkg, *([base] if base else [])])
                names = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names
                ]
            else:
                continue
            for name in names:
                # `import unidepth_jax.models.vit` names the module; trim to the longest known.
                while name and name not in files:
                    name = name.rpartition(".")[0]
                if name.split(".")[0] == package and name != mod:
                    deps.add(name)
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def layers(graph: dict[str, set[str]]) -> dict[str, int]:
    """Layer of each module: 0 without package imports, else 1 + the highest it imports.

    Modules on a cycle share one layer (the cycle is treated as one node).
    """
    group = {m: m for m in graph}
    for comp in cycles(graph):
        for m in comp:
            group[m] = comp[0]
    memo: dict[str, int] = {}

    def layer(g: str) -> int:
        if g not in memo:
            memo[g] = -1  # guards re-entry; cycles were merged above
            members = [m for m in graph if group[m] == g]
            deps = {group[d] for m in members for d in graph[m]} - {g}
            memo[g] = 1 + max((layer(d) for d in deps), default=-1)
        return memo[g]

    return {m: layer(group[m]) for m in graph}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default="", help="comma-separated module names to show (short)")
    p.add_argument("--root", default=str(ROOT), help="the checkout to read (default: this one)")
    args = p.parse_args()
    graph = import_graph(Path(args.root))
    short = lambda m: m.removeprefix(f"{PACKAGE}.")  # noqa: E731
    only = {f"{PACKAGE}.{m}" for m in args.only.split(",") if m}
    shown = [m for m in sorted(graph) if not only or m in only]
    print("module -> imports (function-level imports included)")
    for m in shown:
        print(f"  {short(m):26s} -> {', '.join(sorted(map(short, graph[m]))) or '-'}")
    lay = layers(graph)
    print("\nlayers (each imports only modules in lower layers)")
    for n in range(max(lay.values()) + 1):
        mods = [short(m) for m in shown if lay[m] == n]
        if mods:
            print(f"  {n:2d}: {' '.join(mods)}")
    found = cycles(graph)
    print(f"\ncycles: {len(found)}")
    for comp in found:
        print(f"  {' <-> '.join(map(short, comp))}")


if __name__ == "__main__":
    main()
