"""Properties of the code's layout (docs/architecture.md), read from the source with
``ast``: constants, parsers and formulas that have one home keep it, and the layers
that talk through public names keep doing so."""
from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
LIBRARY = ROOT / "gtcompile"
CLI = ROOT / "cli"


def modules(*tops: pathlib.Path) -> dict[str, ast.Module]:
    """``{dotted module name: parsed source}`` of every .py file under ``tops``
    (the cli/ folder is installed as ``gtcompile_cli``)."""
    out = {}
    for top in tops:
        pkg = "gtcompile_cli" if top == CLI else top.name
        for path in sorted(top.rglob("*.py")):
            rel = path.relative_to(top).with_suffix("")
            parts = [pkg, *rel.parts]
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = ast.parse(path.read_text(encoding="utf-8"), str(path))
    return out


ALL = modules(LIBRARY, CLI)


def top_level_assignments(tree: ast.Module) -> dict[str, ast.expr]:
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    out[t.id] = node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) \
                and node.value is not None:
            out[node.target.id] = node.value
    return out


def defined_functions(tree: ast.Module) -> set[str]:
    return {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}


def test_the_walk_finds_the_package():
    # guards the tests below against an empty or wrong walk
    assert {"gtcompile", "gtcompile.params", "gtcompile.locations", "gtcompile.store._parts",
            "gtcompile.inspect.verify", "gtcompile_cli.main"} <= set(ALL)


@pytest.mark.parametrize("name,home", [
    ("STORE_FORMAT", "gtcompile.store._parts"),
    ("LOCAL_PROTOCOLS", "gtcompile.locations"),
    ("HDF5_SUFFIXES", "gtcompile.locations"),
    ("STORE_BACKENDS", "gtcompile.locations"),
    ("SEMANTICS", "gtcompile.params"),
    ("FORMAT_VERSION", "gtcompile.table"),
    ("LAYOUTS", "gtcompile.datasets"),
])
def test_each_constant_is_assigned_in_exactly_one_module(name, home):
    where = sorted(m for m, tree in ALL.items() if name in top_level_assignments(tree))
    assert where == [home]


def test_the_store_format_string_is_written_once():
    where = sorted(m for m, tree in ALL.items()
                   if any(isinstance(n, ast.Constant) and n.value == "gtcompile-mode-store"
                          for n in ast.walk(tree)))
    assert where == ["gtcompile.store._parts"]


@pytest.mark.parametrize("name,home", [
    ("TableParams", "gtcompile.params"),
    ("parse_window", "gtcompile.params"),
    ("params_text", "gtcompile.params"),
    ("is_url", "gtcompile.locations"),
    ("store_format", "gtcompile.locations"),
    ("mixture_np", "gtcompile.targets"),
    ("laplacian_np", "gtcompile.targets"),
    ("mode_weights", "gtcompile.table"),
    ("mode_weights_torch", "gtcompile.torch.batch"),
    ("valid_mask", "gtcompile.cluster"),
    ("check_num_disp", "gtcompile.targets"),
    ("target_distribution", "gtcompile.torch.targets"),
    ("laplacian_torch", "gtcompile.torch.targets"),
    ("valid_mask_torch", "gtcompile.torch.targets"),
])
def test_each_rule_and_formula_is_defined_in_exactly_one_module(name, home):
    where = sorted(m for m, tree in ALL.items() if name in defined_functions(tree))
    assert where == [home]


def test_the_dataset_names_come_from_the_registry():
    # build.DATASETS is derived, and the CLI's --dataset choice reads the registry
    assert isinstance(top_level_assignments(ALL["gtcompile.build"])["DATASETS"], ast.Call)
    assert "DATASETS" not in top_level_assignments(ALL["gtcompile_cli.main"])
    from gtcompile.build import DATASETS
    from gtcompile.datasets import LAYOUTS
    from gtcompile_cli.main import DatasetChoice

    assert DATASETS == tuple(LAYOUTS) == DatasetChoice().choices


def imports_of(tree: ast.Module) -> list[tuple[str, str | None]]:
    """``(module imported from, name or None)`` of every absolute import, lazy ones
    (inside functions) included. gtcompile uses no relative imports."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "relative import: extend imports_of"
            out += [(node.module, a.name) for a in node.names]
    return out


def private_uses(tree: ast.Module, module: str) -> list[str]:
    """Private names (a ``_`` component) of another top-level module or subpackage
    that ``module`` imports. The files of one subpackage may share theirs."""
    own = module.split(".")[:2]
    bad = []
    for src, name in imports_of(tree):
        if src.split(".")[0] not in ("gtcompile", "gtcompile_cli"):
            continue
        target = src.split(".") + ([name] if name else [])
        if target[:2] == own:
            continue
        if any(p.startswith("_") for p in target[1:]):
            bad.append(".".join(target))
    return bad


def test_the_private_name_check_sees_private_imports():
    # the check must flag a private module or name of another package, lazy or not,
    # and pass public names and the package's own files
    tree = ast.parse("from gtcompile.store._keys import validate_key\n"
                     "from gtcompile.store import open_store, _select_backend\n"
                     "from gtcompile.inspect._common import _open\n"
                     "import gtcompile.params\n"
                     "def f():\n    from gtcompile import _fs\n")
    assert private_uses(tree, "gtcompile.inspect.x") == [
        "gtcompile.store._keys.validate_key", "gtcompile.store._select_backend",
        "gtcompile._fs"]


#: Modules that already talk to the rest only through public names.
PUBLIC_ONLY = sorted(m for m in ALL if m.startswith(("gtcompile_cli", "gtcompile.params",
                                                      "gtcompile.locations",
                                                      "gtcompile.targets",
                                                      "gtcompile.report")))
#: gtcompile._fs is the one private module the inspection commands still use: the
#: dataset tree interface it holds is to move into the datasets/ package (#13).
INSPECT_ALLOWED = {"gtcompile._fs"}


@pytest.mark.parametrize("module", PUBLIC_ONLY)
def test_these_modules_import_no_private_name_of_another_package(module):
    assert private_uses(ALL[module], module) == []


#: FASTMATH moves to the public gtcompile.jit (#13, the speed work); until that merges
#: the torch package reads it from _numba_setup, in one module.
TORCH_ALLOWED = {"gtcompile._numba_setup.FASTMATH"}


@pytest.mark.parametrize("module", sorted(m for m in ALL if m.startswith("gtcompile.torch")))
def test_the_torch_package_imports_no_private_name_of_another_package(module):
    assert set(private_uses(ALL[module], module)) <= TORCH_ALLOWED


def test_the_torch_package_reads_fastmath_in_one_place():
    where = sorted(m for m in ALL if m.startswith("gtcompile.torch")
                   and set(private_uses(ALL[m], m)) & TORCH_ALLOWED)
    assert where == ["gtcompile.torch._cpu"]


def test_the_torch_valid_mask_is_written_once():
    # torch.isfinite(gt) & (gt > 0) & (gt < D): only valid_mask_torch spells it; the
    # losses, the kernels' inputs and the metrics call it
    def spells_it(tree):
        return any(isinstance(n, ast.Attribute) and n.attr == "isfinite"
                   and isinstance(n.value, ast.Name) and n.value.id == "torch"
                   for n in ast.walk(tree))

    where = sorted(m for m, tree in ALL.items() if spells_it(tree))
    assert where == ["gtcompile.torch.targets"]


@pytest.mark.parametrize("module", sorted(m for m in ALL if m.startswith("gtcompile.inspect")))
def test_the_inspect_package_imports_no_private_name_but_the_tree_module(module):
    assert set(private_uses(ALL[module], module)) <= INSPECT_ALLOWED


def test_params_and_locations_are_leaves():
    # imported by every layer, so they import no gtcompile module themselves
    for m in ("gtcompile.params", "gtcompile.locations"):
        assert [s for s, _ in imports_of(ALL[m]) if s.startswith("gtcompile")] == []


def test_importing_the_cli_imports_no_library_module():
    code = ("import sys, gtcompile_cli.main; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'gtcompile'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def import_graph() -> dict[str, set[str]]:
    """gtcompile module -> the gtcompile modules it imports, lazy imports included.
    A submodule's implicit import of its parent package is not an edge."""
    lib = {m: t for m, t in ALL.items() if m.split(".")[0] == "gtcompile"}
    graph = {m: set() for m in lib}
    for m, tree in lib.items():
        for src, name in imports_of(tree):
            target = f"{src}.{name}" if f"{src}.{name}" in lib else src
            if target in lib and target != m:
                graph[m].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_the_new_homes_are_in_no_import_cycle():
    # (build <-> distributed and cluster <-> _numba_setup, where window_modes asks
    # ensure_kernels to compile a cold cache in two processes, remain: #13's pipeline
    # and speed work, docs/architecture.md)
    in_cycle = set().union(*cycles(import_graph()))
    new = {m for m in ALL if m.startswith(("gtcompile.params", "gtcompile.locations",
                                           "gtcompile.targets", "gtcompile.inspect",
                                           "gtcompile.report", "gtcompile.table",
                                           "gtcompile.datasets", "gtcompile.torch"))}
    assert new and not (new & in_cycle)
