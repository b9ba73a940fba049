"""The package's layers (benchmarks/import_graph.py): no import cycle, no import of a
layer above, only the core contract, the CLI and the public API at the top level."""

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "import_graph", Path(__file__).resolve().parent.parent / "benchmarks" / "import_graph.py"
)
graph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(graph)


def test_every_module_is_in_a_layer():
    for m in graph.modules():
        graph.layer(m)


def test_no_import_cycle():
    assert graph.cycles(graph.edges(graph.modules())) == []


def test_no_layer_imports_a_layer_above():
    assert graph.upward(graph.edges(graph.modules())) == []


def test_only_the_core_contract_cli_and_api_at_the_top_level():
    assert graph.stray_top_level(graph.modules()) == []
