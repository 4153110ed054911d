"""The architecture in one place: the layers of the code base, bottom to top.

A module may import from its own unit and from any unit of a lower layer, never
from a unit of the same layer or of a layer above, neither at module level nor
inside a function nor under ``TYPE_CHECKING``. Within the library, modules form no
import cycle (a cycle means two modules are one concept split in two, or one of
them holds something that belongs lower down).

The wire package (``breathvl_wire``, protos/python) is the bottom unit: it imports
nothing first-party. The client (``breathvl_client``) installs alone, so it imports
nothing first-party but the wire package. Protobuf belongs to the services and the
client: the library imports no protobuf and no gRPC, and of the wire package only
its modules that import neither (:data:`WIRE_WITHOUT_PROTOBUF`).

The imports are read with ``ast`` from the source files, so the test needs
nothing to be importable and sees function-level imports too.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Bottom to top. A unit is a package (or module) name; a module belongs to the
# unit that is the longest prefix of its dotted name.
LAYERS: list[tuple[str, list[str]]] = [
    ("wire contract", ["breathvl_wire"]),
    ("base", ["breathvl", "breathvl.geometry", "breathvl.errors", "breathvl.progress"]),
    ("process settings", ["breathvl.thread_pools"]),
    ("files", ["breathvl.io"]),
    ("airway map", ["breathvl.airway"]),
    ("CT", ["breathvl.ct"]),
    ("simulator", ["breathvl.sim"]),
    ("metrics", ["breathvl.metrics"]),
    ("perception", ["breathvl.perception"]),
    ("registration and semantic loop", ["breathvl.registration", "breathvl.semantic"]),
    ("tracking", ["breathvl.tracking"]),
    ("harnesses", ["breathvl.evaluation", "breathvl.vqa", "breathvl.training"]),
    ("the VLM trained here", ["breathvl.vlm"]),
    ("command line", ["breathvl.cli"]),
    ("services' common code", ["services", "services.common"]),
    ("services", ["services.perception", "services.registration", "services.vlm",
                  "services.worker", "services.gateway"]),
    ("client", ["breathvl_client"]),
]

SOURCES = [  # (folder, dotted prefix of the modules in it)
    (ROOT / "protos" / "python" / "breathvl_wire", "breathvl_wire"),
    (ROOT / "breathvl", "breathvl"),
    (ROOT / "services", "services"),
    (ROOT / "clients" / "python" / "breathvl_client", "breathvl_client"),
]
GENERATED = ("breathvl_wire.v1",)
FIRST_PARTY = ("breathvl", "services", "breathvl_client", "breathvl_wire")
WIRE_WITHOUT_PROTOBUF = ("breathvl_wire", "breathvl_wire.records")
"""The modules of the wire package that import neither protobuf nor numpy (the
standard library only): the library may use them."""
PROTOBUF = ("google.protobuf", "grpc", "grpc_tools", "grpc_health", "grpc_reflection")


def _layer_of() -> dict[str, int]:
    return {unit: i for i, (_, units) in enumerate(LAYERS) for unit in units}


def unit_of(module: str) -> str | None:
    """The unit of a dotted module name (the longest matching prefix), or None."""
    units = _layer_of()
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        if name in units:
            return name
    return None


def iter_modules() -> Iterator[tuple[str, Path]]:
    """Every first-party module (dotted name, file), generated code left out."""
    for folder, prefix in SOURCES:
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [prefix, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join(parts)
            if not name.startswith(GENERATED):
                yield name, path


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The first-party modules ``module`` imports anywhere in its file.

    ``from package import name`` counts as an import of ``package.name`` when that
    is a module, else of ``package``.
    """
    return {m for m in all_imports(module, path, known) if m.split(".")[0] in FIRST_PARTY}


def all_imports(module: str, path: Path, known: set[str]) -> set[str]:
    """Every module ``module`` imports anywhere in its file, first-party or not (as
    :func:`imports_of`)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in known else target)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = dict(iter_modules())
    known = set(modules)
    return {name: imports_of(name, path, known) for name, path in modules.items()}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """One line per import that goes up a layer or sideways to a peer unit."""
    layers = _layer_of()
    problems = []
    for module, targets in sorted(graph.items()):
        src = unit_of(module)
        assert src is not None, f"{module} is in no layer: add it to LAYERS"
        for target in sorted(targets):
            dst = unit_of(target)
            if dst is None:
                continue
            if dst == src or (layers[dst] < layers[src]):
                continue
            # a unit nested in another of a lower layer (e.g. services.common in
            # services) is its own unit; the parent package may not import it.
            how = "up" if layers[dst] > layers[src] else "sideways"
            problems.append(f"{module} imports {target}: {how} from "
                            f"'{LAYERS[layers[src]][0]}' to '{LAYERS[layers[dst]][0]}'")
    return problems


def import_cycles(graph: dict[str, set[str]], prefix: str = "breathvl") -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    nodes = [m for m in graph if m.startswith(prefix)]
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph or not w.startswith(prefix):
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for node in sorted(nodes):
        if node not in index:
            visit(node)
    return cycles


def test_every_module_is_in_a_layer() -> None:
    missing = [m for m, _ in iter_modules() if unit_of(m) is None]
    assert not missing, f"modules in no layer (add them to LAYERS): {missing}"


def test_no_import_goes_up_or_sideways() -> None:
    problems = layer_violations(import_graph())
    assert not problems, "imports against the layers:\n" + "\n".join(problems)


def _is(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_wire_package_imports_nothing_first_party() -> None:
    bad = [f"{m} imports {t}" for m, targets in import_graph().items()
           if m.startswith("breathvl_wire") for t in targets if not _is(t, ("breathvl_wire",))]
    assert not bad, "\n".join(bad)


def test_the_client_imports_only_the_wire_package() -> None:
    bad = [f"{m} imports {t}" for m, targets in import_graph().items()
           if m.startswith("breathvl_client") for t in targets
           if not _is(t, ("breathvl_wire", "breathvl_client"))]
    assert not bad, "the client installs alone:\n" + "\n".join(bad)


def test_the_library_imports_no_protobuf() -> None:
    modules = dict(iter_modules())
    known = set(modules)
    bad = []
    for name, path in modules.items():
        targets = all_imports(name, path, known)
        if name in WIRE_WITHOUT_PROTOBUF:
            bad += [f"{name} imports {t}" for t in targets
                    if t.split(".")[0] in ("numpy", *FIRST_PARTY, *PROTOBUF)
                    and t not in WIRE_WITHOUT_PROTOBUF]
        if name.startswith("breathvl.") or name == "breathvl":
            bad += [f"{name} imports {t}" for t in targets
                    if _is(t, PROTOBUF) or (_is(t, ("breathvl_wire",))
                                            and t not in WIRE_WITHOUT_PROTOBUF)]
    assert not bad, "protobuf belongs to the services and the client:\n" + "\n".join(bad)


@pytest.mark.parametrize("prefix", ["breathvl", "services", "breathvl_client",
                                    "breathvl_wire"])
def test_no_import_cycle(prefix: str) -> None:
    cycles = import_cycles(import_graph(), prefix)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_check_sees_a_function_level_upward_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from breathvl.tracking.tracker import Tracker\n")
    graph = {"breathvl.io.bad": imports_of("breathvl.io.bad", bad,
                                            {"breathvl.tracking.tracker"})}
    assert layer_violations(graph) == [
        "breathvl.io.bad imports breathvl.tracking.tracker: up from 'files' to 'tracking'"]


def test_the_check_sees_a_peer_import_and_a_cycle(tmp_path: Path) -> None:
    graph = {"breathvl.semantic.a": {"breathvl.registration.cost"},
             "breathvl.airway.x": {"breathvl.airway.y"},
             "breathvl.airway.y": {"breathvl.airway.x"}}
    assert layer_violations(graph) == [
        "breathvl.semantic.a imports breathvl.registration.cost: sideways from "
        "'registration and semantic loop' to 'registration and semantic loop'"]
    assert import_cycles(graph) == [["breathvl.airway.x", "breathvl.airway.y"]]
