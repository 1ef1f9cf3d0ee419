"""The package's imports go one way: no cycles (function-level imports counted), and the
model, the file formats, the key mapping and the loader never import what sits above them."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).parent.parent
_spec = importlib.util.spec_from_file_location(
    "import_graph", ROOT / "benchmarks" / "import_graph.py"
)
graph_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(graph_tool)

P = "unidepth_jax."
# module (prefix) -> package modules (prefixes) it may not import, and why.
FORBIDDEN = {
    P + "models.": ([P + "convert", P + "checkpoints", P + "keymap", P + "formats", P + "train"],
                    "the model knows nothing of checkpoints or training"),
    P + "formats": ([P], "file formats know no model: no package imports at all"),
    P + "keymap": ([P + "checkpoints", P + "convert", P + "train", P + "cli"], "below loading"),
    P + "checkpoints": ([P + "convert", P + "train", P + "cli"], "below the job and training"),
}  # fmt: skip


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Every forbidden edge of `graph`, and every import of training code from outside it."""
    out = []
    for mod, deps in sorted(graph.items()):
        for prefix, (banned, why) in FORBIDDEN.items():
            if mod == prefix or (prefix.endswith(".") and mod.startswith(prefix)):
                out += [
                    f"{mod} -> {d} ({why})" for d in sorted(deps) if d.startswith(tuple(banned))
                ]
        if not mod.startswith(P + "train"):
            out += [
                f"{mod} -> {d} (training is the top)"
                for d in sorted(deps)
                if d.startswith(P + "train")
            ]
    return out


def test_no_import_cycles():
    graph = graph_tool.import_graph(ROOT)
    assert len(graph) > 30 and P + "convert" in graph[P + "cli"]  # it parsed the package
    assert graph_tool.cycles(graph) == []


def test_layers_are_respected():
    assert violations(graph_tool.import_graph(ROOT)) == []


def test_the_checks_catch_a_cycle_and_a_forbidden_import(tmp_path):
    """A function-level import that closes a cycle, and a model that imports the converter."""
    pkg = tmp_path / "unidepth_jax"
    (pkg / "models").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "models" / "__init__.py").write_text("")
    main = "if __name__ == '__main__':\n    from unidepth_jax import cli\n"  # not an import
    (pkg / "convert.py").write_text("from unidepth_jax import checkpoints\n" + main)
    (pkg / "checkpoints.py").write_text("def load():\n    from unidepth_jax import convert\n")
    (pkg / "models" / "net.py").write_text("from unidepth_jax.convert import x\n")
    (pkg / "cli.py").write_text("def run():\n    from unidepth_jax import convert\n")
    graph = graph_tool.import_graph(tmp_path)
    assert graph_tool.cycles(graph) == [[P + "checkpoints", P + "convert"]]
    assert violations(graph) == [
        f"{P}checkpoints -> {P}convert (below the job and training)",
        f"{P}models.net -> {P}convert (the model knows nothing of checkpoints or training)",
    ]
