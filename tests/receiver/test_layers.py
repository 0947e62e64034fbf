"""The import graph of receiver/ and trainer/ runs one way (README, "Layout").

Read from the source (every ``import`` and ``from ... import``, at module level or inside a function),
so the test needs neither torch nor the trainer's packages.  Two properties are checked: each module
imports only modules of its own layer folder or of a lower layer, and the graph has no cycle (a cycle
closed by a function-local import is a cycle too).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# receiver: phy at the bottom, then types, frontend, equalizers, decoder, the second look, pipeline and the
# message layer;
# io beside the chain (it may use phy and types only); the transmitter (tx) above them; tools and
# service on top, neither importing the other.
RECEIVER_LAYERS = {
    "receiver": 0,  # the package itself: its version
    "receiver.phy": 1,
    "receiver.types": 2,
    "receiver.io": 3,
    "receiver.frontend": 3,
    "receiver.equalizers": 4,
    "receiver.decoder": 5,
    "receiver.second_look": 6,  # a second equalizer over the packet train's empty slots: on the decoder
    "receiver.pipeline": 7,
    "receiver.messages": 6,  # the message layer: after decoding, before the sinks (imports phy only)
    "receiver.tx": 8,  # occ-tx: built on phy and messages; occ-sim (tools) reads its waveforms
    "receiver.tools": 9,
    "receiver.service": 9,
}
IO_MAY_IMPORT = {"receiver", "receiver.phy", "receiver.types", "receiver.io"}

# trainer: generator, data, nets (one registry), config, checkpoint and the chip check, export, train; the
# orchestration (make_models, quantize, reproduce, hpo) on top, imported by nothing.
TRAINER_LAYERS = {
    "trainer": 0,
    "trainer.generator": 1,
    "trainer.data": 2,
    "trainer.nets": 3,
    "trainer.config": 4,
    "trainer.checkpoint": 5,
    "trainer.check": 5,
    "trainer.export": 6,
    "trainer.int8": 6,
    "trainer.train": 7,
    # the scene-general CAE (issue 12, the cae branch): its data beside the nets, its nets above them,
    # its training and export beside trainer.train
    "trainer.general_data": 3,
    "trainer.general_nets": 4,
    "trainer.general": 7,
    "trainer.make_models": 8,
    "trainer.quantize": 8,
    "trainer.reproduce": 8,
    "trainer.hpo": 8,
    "trainer.entry": 8,  # occ-train's entry point: says what is missing where torch is not installed
}
ORCHESTRATION = {m for m, layer in TRAINER_LAYERS.items() if layer == 8}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in ("receiver", "trainer"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The receiver/trainer modules ``name`` imports (a ``from pkg import sub`` of a submodule counts as sub)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.add(sub if sub in MODULES else base)
    return {m for m in found if m.split(".")[0] in ("receiver", "trainer") and m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer_key(name: str, layers: dict[str, int]) -> str:
    """The longest layer prefix of a module name."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in layers:
            return key
    raise AssertionError(f"{name} is in no layer of the README's layout; add it to this test's table")


def test_every_module_sits_in_a_layer():
    for name in MODULES:
        _layer_key(name, RECEIVER_LAYERS if name.startswith("receiver") else TRAINER_LAYERS)


def test_receiver_imports_run_down_the_chain():
    bad = []
    for name, deps in GRAPH.items():
        if not name.startswith("receiver"):
            continue
        own = _layer_key(name, RECEIVER_LAYERS)
        for dep in deps:
            if dep.startswith("trainer"):
                bad.append(f"{name} imports {dep} (the receiver never imports the trainer)")
                continue
            other = _layer_key(dep, RECEIVER_LAYERS)
            if other == own:
                continue
            if own == "receiver.io" and other not in IO_MAY_IMPORT:
                bad.append(f"{name} imports {dep} (io sits beside the chain: phy and types only)")
            elif other != "receiver" and RECEIVER_LAYERS[other] >= RECEIVER_LAYERS[own]:
                bad.append(f"{name} ({own}) imports {dep} ({other}), a layer not below it")
    assert not bad, "\n".join(bad)


def test_trainer_imports_run_one_way_and_nothing_imports_the_orchestration():
    bad = []
    for name, deps in GRAPH.items():
        for dep in deps:
            if not dep.startswith("trainer"):
                continue
            if not name.startswith("trainer"):
                bad.append(f"{name} imports {dep}")
                continue
            own, other = _layer_key(name, TRAINER_LAYERS), _layer_key(dep, TRAINER_LAYERS)
            if other in ORCHESTRATION:
                bad.append(f"{name} imports {dep}: the orchestration is imported by nothing")
            elif own != other and other != "trainer" and TRAINER_LAYERS[other] >= TRAINER_LAYERS[own]:
                bad.append(f"{name} ({own}) imports {dep} ({other}), a layer not below it")
    assert not bad, "\n".join(bad)


def test_there_is_no_import_cycle():
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(GRAPH.get(node, ())):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state:
                cycle = visit(dep)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for name in sorted(GRAPH):
        if name not in state:
            cycle = visit(name)
            assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("name", ["receiver.phy.framing", "receiver.pipeline", "trainer.train"])
def test_the_graph_reader_sees_relative_and_absolute_imports(name):
    # the checks above are only as good as the graph: known edges must be in it
    expected = {"receiver.phy.framing": {"receiver.phy.manchester"},
                "receiver.pipeline": {"receiver.decoder", "receiver.equalizers", "receiver.types"},
                "trainer.train": {"trainer.data", "trainer.export", "trainer.nets", "trainer.checkpoint",
                                  "trainer.config"}}[name]
    assert expected <= GRAPH[name]
