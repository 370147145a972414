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
    ("LAYOUTS", "gtcompile.datasets.layout"),
    ("HDF5_URL_MESSAGE", "gtcompile.store._remote"),
    ("LEASE_SECONDS", "gtcompile.store._remote"),
    ("STAGING", "gtcompile.store._files"),
    ("TMP_NAME", "gtcompile.store._files"),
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
    ("split_location", "gtcompile.locations"),
    ("names_hdf5", "gtcompile.locations"),
    ("parse_location", "gtcompile.store._remote"),
    ("url_to_fs", "gtcompile.store._remote"),
    ("store_exists", "gtcompile.store._store"),
    ("bytes_on_disk", "gtcompile.store._store"),
    ("Backend", "gtcompile.store._backend"),
    ("Files", "gtcompile.store._backend"),
    ("LocalFiles", "gtcompile.store._files"),
    ("FsspecFiles", "gtcompile.store._remote"),
    ("check_num_disp", "gtcompile.targets"),
    ("check_b", "gtcompile.targets"),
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


def docstrings(tree: ast.Module) -> set[int]:
    """``id`` of every docstring node in ``tree``."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def texts_naming_layouts(tree: ast.Module, names, at_least: int = 3) -> list[str]:
    """The string constants (docstrings apart) that name ``at_least`` of ``names``
    as words: a copy of the list of layouts."""
    import re

    skip = docstrings(tree)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and id(node) not in skip:
            words = set(re.findall(r"[a-z0-9]+", node.value))
            if len(words & set(names)) >= at_least:
                out.append(node.value)
    return out


def test_the_layout_list_check_sees_a_copy():
    tree = ast.parse('"""sceneflow, kitti2015, eth3d (a docstring)"""\n'
                     'HELP = "detected (sceneflow, kitti2015, kitti2012, middlebury)"\n')
    assert texts_naming_layouts(tree, ["sceneflow", "kitti2015", "kitti2012",
                                       "middlebury", "eth3d"]) == [
        "detected (sceneflow, kitti2015, kitti2012, middlebury)"]


def test_no_code_outside_the_registry_writes_the_list_of_layouts():
    # messages and --help texts list the layouts from LAYOUTS, never from a copy
    from gtcompile.datasets import LAYOUTS

    where = {m: texts_naming_layouts(t, list(LAYOUTS)) for m, t in ALL.items()}
    assert {m: t for m, t in where.items() if t} == {}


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
        if any(p.startswith("_") and not (p.startswith("__") and p.endswith("__"))
               for p in target[1:]):  # a dunder (__version__) is public
            bad.append(".".join(target))
    return bad


def test_the_private_name_check_sees_private_imports():
    # the check must flag a private module or name of another package, lazy or not,
    # and pass public names and the package's own files
    tree = ast.parse("from gtcompile.store._keys import validate_key\n"
                     "from gtcompile.store import open_store, _select_backend\n"
                     "from gtcompile.inspect._common import _open\n"
                     "import gtcompile.params\n"
                     "from gtcompile.version import __version__\n"
                     "def f():\n    from gtcompile import _fs\n")
    assert private_uses(tree, "gtcompile.inspect.x") == [
        "gtcompile.store._keys.validate_key", "gtcompile.store._select_backend",
        "gtcompile._fs"]


@pytest.mark.parametrize("module", sorted(ALL))
def test_no_module_imports_a_private_name_of_another_package(module):
    # modules meet through public names; the files of one subpackage may share theirs
    # (#13). Lazy imports inside functions count.
    assert private_uses(ALL[module], module) == []


def test_the_torch_valid_mask_is_written_once():
    # torch.isfinite(gt) & (gt > 0) & (gt < D): only valid_mask_torch spells it; the
    # losses, the kernels' inputs and the metrics call it
    def spells_it(tree):
        return any(isinstance(n, ast.Attribute) and n.attr == "isfinite"
                   and isinstance(n.value, ast.Name) and n.value.id == "torch"
                   for n in ast.walk(tree))

    where = sorted(m for m, tree in ALL.items() if spells_it(tree))
    assert where == ["gtcompile.torch.targets"]


def test_params_and_locations_are_leaves():
    # imported by every layer, so they import no gtcompile module themselves
    for m in ("gtcompile.params", "gtcompile.locations", "gtcompile.jit", "gtcompile.lazy"):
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


def test_no_import_cycle_among_the_library_modules():
    # every runtime import counts, lazy ones inside functions too (#13)
    assert cycles(import_graph()) == []


# ------------------------------------------------------------------ dataset layouts
#: The files of gtcompile/datasets/ that hold no layout: the package, what every
#: layout shares, the registry, discovery and detection, the trees, and the base of
#: the scene-folder layouts.
DATASET_INFRASTRUCTURE = {"gtcompile.datasets", "gtcompile.datasets.layout",
                          "gtcompile.datasets.registry", "gtcompile.datasets.discovery",
                          "gtcompile.datasets.tree", "gtcompile.datasets.scenes"}
LAYOUT_FILES = {m for m in ALL if m.startswith("gtcompile.datasets.")} - DATASET_INFRASTRUCTURE


def test_each_layout_has_its_own_file_named_after_it():
    from gtcompile.datasets import LAYOUTS

    homes: dict[str, list[str]] = {}
    for name, lay in LAYOUTS.items():
        mod = type(lay).__module__
        stem = mod.rsplit(".", 1)[-1]
        assert mod in LAYOUT_FILES, (name, mod)
        assert name.startswith(stem) or stem.startswith(name), (name, mod)
        homes.setdefault(mod, []).append(name)
    assert set(homes) == LAYOUT_FILES  # no file of the package is left over
    # one file per layout; KITTI 2015 and 2012 share theirs
    assert {m: n for m, n in homes.items() if len(n) > 1} == {
        "gtcompile.datasets.kitti": ["kitti2015", "kitti2012"]}


def test_adding_a_layout_touches_its_file_and_the_registry():
    # only the registry imports a layout's file, so nothing else has to learn of it
    importers = {m for m, deps in import_graph().items() if deps & LAYOUT_FILES}
    assert LAYOUT_FILES and importers == {"gtcompile.datasets.registry"}


def layout_name_tests(tree: ast.Module, names) -> list[str]:
    """Layout names compared with something (``x == "glob"``, ``x in ("list", ...)``)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for side in (node.left, *node.comparators):
                elts = side.elts if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [side]
                out += [e.value for e in elts
                        if isinstance(e, ast.Constant) and e.value in names]
    return out


def test_the_layout_name_check_sees_a_test_by_name():
    tree = ast.parse('if s.dataset == "sceneflow" or d in ("glob", "x"):\n    pass\n')
    assert layout_name_tests(tree, {"sceneflow", "glob", "list"}) == ["sceneflow", "glob"]


def test_no_code_asks_for_a_layout_by_name_outside_its_own_file():
    # what differs between layouts is a layout attribute or method (has_images,
    # no_flip_reason, passes, detects, ...), never a test of the dataset's name
    from gtcompile.datasets import LAYOUTS

    bad = {}
    for m, tree in ALL.items():
        own = {n for n, lay in LAYOUTS.items() if type(lay).__module__ == m}
        found = set(layout_name_tests(tree, set(LAYOUTS))) - own
        if found:
            bad[m] = sorted(found)
    assert bad == {}


def tree_members() -> set[str]:
    from gtcompile.datasets.tree import Tree

    return {n for n in vars(Tree) if not n.startswith("_")} | set(Tree.__annotations__)


def test_both_trees_implement_the_tree_interface():
    from gtcompile.datasets.tree import LocalTree, RemoteTree

    members = tree_members()
    assert {"listing", "walk", "stamp", "read_text", "remote"} <= members
    for cls in (LocalTree, RemoteTree):
        assert sorted(n for n in members if not hasattr(cls, n)) == [], cls


def test_the_layouts_ask_the_tree_only_what_its_interface_declares():
    used = set()
    for m in LAYOUT_FILES | DATASET_INFRASTRUCTURE - {"gtcompile.datasets.tree"}:
        for node in ast.walk(ALL[m]):
            if isinstance(node, ast.Attribute):
                v = node.value
                if (isinstance(v, ast.Name) and v.id == "tree") or (
                        isinstance(v, ast.Attribute) and v.attr == "tree"):
                    used.add(node.attr)
    assert {"listing", "walk", "join"} <= used
    assert used <= tree_members()


# ------------------------------------------------------------------ the build pipeline
#: The build pipeline: gtcompile/pipeline/, the 0.4 import paths that re-export it,
#: and the version module it brought.
PIPELINE = sorted(m for m in ALL if m.startswith(("gtcompile.pipeline", "gtcompile.build",
                                                   "gtcompile.distributed",
                                                   "gtcompile.version")))


def test_the_pipeline_walk_finds_its_modules():
    assert {"gtcompile.pipeline", "gtcompile.pipeline.plan", "gtcompile.pipeline.sample",
            "gtcompile.pipeline.commit", "gtcompile.pipeline.local", "gtcompile.pipeline.dask",
            "gtcompile.pipeline.options", "gtcompile.build",
            "gtcompile.distributed"} <= set(PIPELINE)


def test_the_dask_executor_reaches_no_private_helper_of_the_local_one():
    # the six helpers distributed.py once took from build.py through importlib
    dask = ALL["gtcompile.pipeline.dask"]
    assert "importlib" not in {s for s, _ in imports_of(dask)}
    assert not any(s in ("gtcompile.build", "gtcompile.pipeline.local")
                   for s, _ in imports_of(dask))


def test_one_commit_loop_serves_both_executors():
    # the executors hand results to pipeline.commit.Committer; neither writes a sample
    # or a failure to the store itself
    writes = {"put", "put_encoded", "record_failure", "commit_part"}
    for m in ("gtcompile.pipeline.local", "gtcompile.pipeline.dask"):
        calls = {n.func.attr for n in ast.walk(ALL[m])
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
        assert not (calls & writes), m
        assert "Committer" in {name for _, name in imports_of(ALL[m])}


# ------------------------------------------------------------------------ the store
def names_used(tree: ast.Module) -> set[str]:
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | \
        {a.name if a.asname is None else a.asname
         for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}


def test_a_new_stores_backend_is_chosen_by_one_rule():
    # the suffixes are read by locations alone, and the store asks store_format
    users = sorted(m for m, t in ALL.items() if "HDF5_SUFFIXES" in names_used(t))
    assert users == ["gtcompile.locations"]
    select = next(n for n in ALL["gtcompile.store._store"].body
                  if isinstance(n, ast.FunctionDef) and n.name == "_select_backend")
    calls = {c.func.id for c in ast.walk(select)
             if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
    assert {"store_format", "parse_location"} <= calls


def test_local_and_fsspec_zarr_share_one_code_path():
    # RemoteZarrBackend only configures the shared ZarrBackend: it overrides nothing
    cls = next(n for n in ALL["gtcompile.store._remote"].body
               if isinstance(n, ast.ClassDef) and n.name == "RemoteZarrBackend")
    assert [b.id for b in cls.bases] == ["ZarrBackend"]
    assert {n.name for n in cls.body if isinstance(n, ast.FunctionDef)} == {"__init__"}


def test_the_store_side_parses_locations_with_the_shared_parser():
    # no second parser: the store reads a location's parts from locations.split_location
    src = {m: t for m, t in ALL.items() if m.startswith("gtcompile.store")}
    assert not any(isinstance(n, ast.Constant) and n.value in ("://", "::")
                   for t in src.values() for n in ast.walk(t))
    assert not any("get_protocol" in names_used(t) for t in src.values())
    assert "split_location" in names_used(ALL["gtcompile.store._remote"])


def test_no_module_with_jitted_functions_defers_numpy():
    # numba types a jitted function's globals itself: a stand-in from
    # lazy.on_first_use in place of numpy would not compile (docs/architecture.md)
    def jits(tree):
        return any(isinstance(d, (ast.Name, ast.Attribute, ast.Call))
                   and "jit" in ast.unparse(d)
                   for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)
                   for d in n.decorator_list)

    deferring = {m for m, t in ALL.items() if ("gtcompile.lazy", "on_first_use") in imports_of(t)}
    assert "gtcompile.table" in deferring and "gtcompile.store._codec" in deferring
    assert {m for m in ALL if jits(ALL[m])} >= {"gtcompile.store._kernels"}
    assert sorted(m for m in deferring if jits(ALL[m])) == []
