"""The layering: a declared order of layers, imports only downwards, no import loop, and the
pure parts import without SUMO or torch.

The import graph (`import_graph`) sees every way a module of the package reaches another:
``import`` and ``from ... import`` at module level or inside functions, relative imports,
imports of the package root (``from cavmerge import name``, ``import cavmerge`` and its
attributes: the root's ``__getattr__`` loads `cavmerge.api`), ``importlib.import_module``
(and ``__import__``) of a string, and entry-point strings ``"cavmerge.module:attribute"``
(the controller registry's). `test_the_checks_find_a_planted_loop` plants loops in a copy
of the package and sees them found.

`cavmerge.study.table` and `cavmerge.study.plot` read CSVs; `cavmerge.control` is numerics; the I/O
module is the bottom layer. Each is imported in a fresh interpreter in which ``libsumo``
and ``traci`` cannot be imported.
"""

import ast
import fnmatch
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cavmerge"

# The layers, top first (docs/architecture.md draws them): a module imports modules of its
# own layer and of the layers below, never above. Patterns are fnmatch patterns of module
# names; each module of the package matches exactly one layer.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("package root", ("cavmerge",)),  # the API's names, loaded on first use (`__getattr__`)
    ("command line", ("cavmerge.cli", "cavmerge.rl.cli")),
    ("Python API", ("cavmerge.api",)),
    (
        "training and policy release",
        (
            "cavmerge.rl.train",
            "cavmerge.rl.train_config",
            "cavmerge.rl.checkpoints",
            "cavmerge.rl.callbacks",
            "cavmerge.rl.fleet",
            "cavmerge.rl.release",
        ),
    ),
    ("study tools", ("cavmerge.study", "cavmerge.study.*")),
    ("one run", ("cavmerge.run", "cavmerge.run.experiment", "cavmerge.run.steplog", "cavmerge.run.visual")),
    ("learned controller", ("cavmerge.rl", "cavmerge.rl.controller", "cavmerge.rl.sac")),
    ("Gymnasium envs", ("cavmerge.env", "cavmerge.env.*")),
    (
        "co-simulation",
        (
            "cavmerge.cosim",
            "cavmerge.cosim.simulation",
            "cavmerge.cosim.bridge",
            "cavmerge.cosim.traffic",
            "cavmerge.cosim.fez",
        ),
    ),
    ("controllers", ("cavmerge.controllers",)),
    ("settings", ("cavmerge.config", "cavmerge.scenarios")),
    ("SUMO inputs", ("cavmerge.cosim.demand", "cavmerge.cosim.network")),
    ("metrics", ("cavmerge.run.metrics",)),
    ("control core", ("cavmerge.control", "cavmerge.control.*")),
    ("base", ("cavmerge.io", "cavmerge.errors", "cavmerge.lazy", "cavmerge.interrupts", "cavmerge.version")),
)

BLOCK = textwrap.dedent(
    """
    import sys
    class Blocked:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("libsumo", "traci"):
                raise ImportError(f"{name} is blocked in this test")
    sys.meta_path.insert(0, Blocked())
    """
)


def fresh(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", BLOCK + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


@pytest.mark.parametrize(
    "module",
    [
        "cavmerge.study.table",
        "cavmerge.study.plot",
        "cavmerge.control.mpc",
        "cavmerge.io",
        "cavmerge.config",
        "cavmerge.cosim.traffic",
    ],
)
def test_pure_modules_import_without_sumo(module):
    p = fresh(
        f"""
        import {module}
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("libsumo", "traci", "torch")
                     or m in ("cavmerge.cosim.bridge", "cavmerge.cosim.simulation", "cavmerge.run.experiment"))
        print(bad)
        """
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", f"{module} pulls in {p.stdout.strip()}"


def test_the_block_holds():  # so the test above can fail: the co-simulation needs libsumo
    p = fresh("import cavmerge.cosim.simulation")
    assert p.returncode != 0 and "needs libsumo" in p.stderr


def test_rl_controller_does_not_import_the_training_module():
    p = subprocess.run(
        [sys.executable, "-c", "import sys, cavmerge.rl.controller; print('cavmerge.rl.train' in sys.modules)"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False"


# ------------------------------------------------------------------ the graph
def _module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _longest_module(dotted: str, modules: set[str]) -> str | None:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        if (cand := ".".join(parts[:k])) in modules:
            return cand
    return None


IMPORT_CALLS = {"import_module", "__import__"}


def imports_of(name: str, path: Path, modules: set[str], top: str = "cavmerge") -> set[str]:
    """The modules of the package that module ``name`` (file ``path``) imports, by any of the
    ways of the module doc; the package root ``top`` only where ``name`` uses one of its own
    names (importing ``top.x`` loads the root's ``__init__`` but not its ``__getattr__``)."""
    tree = ast.parse(path.read_text())
    deps: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package of `name`
                pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join([*pkg, *([node.module] if node.module else [])])
            if base.split(".")[0] != top:
                continue
            for a in node.names:  # a submodule, or a name of `base` itself (its __init__, __getattr__)
                deps.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == top and a.name != top:
                    deps.add(_longest_module(a.name, modules) or top)
        elif isinstance(node, ast.Call):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            arg = node.args[0] if node.args else None
            if fname in IMPORT_CALLS and isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                if (m := _longest_module(arg.value, modules)) is not None:
                    deps.add(m)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            module, colon, attr = node.value.partition(":")
            if colon and attr.isidentifier() and module.split(".")[0] == top:  # an entry point
                if (m := _longest_module(module, modules)) is not None:
                    deps.add(m)
        elif isinstance(node, ast.Attribute):  # top.a.b...: the longest module, or a root name
            chain, n = [], node
            while isinstance(n, ast.Attribute):
                chain.append(n.attr)
                n = n.value
            if isinstance(n, ast.Name) and n.id == top and _binds_root(tree, top):
                deps.add(_longest_module(".".join([top, *reversed(chain)]), modules) or top)
    deps.discard(name)
    return deps


def _binds_root(tree: ast.AST, top: str) -> bool:
    return any(
        isinstance(n, ast.Import) and any(a.name.split(".")[0] == top and a.asname is None for a in n.names)
        for n in ast.walk(tree)
    )


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (`imports_of`)."""
    files = {_module_name(package.parent, f): f for f in package.rglob("*.py")}
    modules = set(files)
    return {n: imports_of(n, p, modules, package.name) for n, p in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return [*stack[stack.index(d) :], d]
            if d not in state and (found := visit(d)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def layer_of(module: str) -> int:
    found = [k for k, (_, pats) in enumerate(LAYERS) if any(fnmatch.fnmatchcase(module, p) for p in pats)]
    assert len(found) == 1, f"{module} is in {len(found)} layers (add it to exactly one of LAYERS)"
    return found[0]


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``a -> b`` for every import from a lower layer to a higher one."""
    return sorted(
        f"{a} ({LAYERS[layer_of(a)][0]}) -> {b} ({LAYERS[layer_of(b)][0]})"
        for a, deps in graph.items()
        for b in deps
        if layer_of(b) < layer_of(a)
    )


def test_no_import_loops():
    graph = import_graph()
    assert "cavmerge.rl.cli" in graph["cavmerge.cli"]  # the graph sees imports
    assert "cavmerge.api" in graph["cavmerge"]  # ... the root's __getattr__'s
    assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]  # and the search finds loops
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_imports_point_down_the_declared_layers():
    graph = import_graph()
    for module in graph:
        layer_of(module)  # each module in exactly one layer
    assert upward_imports(graph) == []


def test_only_rl_imports_the_envs():
    graph = import_graph()
    importers = {a for a, deps in graph.items() for b in deps if b.startswith("cavmerge.env")}
    assert {a for a in importers if not a.startswith(("cavmerge.env", "cavmerge.rl."))} == set()


def test_no_module_of_the_package_uses_the_package_root():  # it is the users' facade
    graph = import_graph()
    assert sorted(a for a, deps in graph.items() if "cavmerge" in deps) == []


PLANTS = {
    "root": (
        "io.py",
        "\n\ndef _planted():\n    from cavmerge import run_scenario  # root __getattr__ -> api\n",
    ),
    "root attribute": ("io.py", "\n\ndef _planted():\n    import cavmerge\n\n    return cavmerge.load_run\n"),
    "importlib": (
        "control/theta.py",
        "\n\ndef _planted():\n    import importlib\n\n    return importlib.import_module('cavmerge.cosim.simulation')\n",
    ),
    "entry point": ("config.py", "\n\n_PLANTED = 'cavmerge.run.experiment:run_scenario'\n"),
    "relative": ("controllers.py", "\n\ndef _planted():\n    from .cosim import simulation\n"),
}


@pytest.mark.parametrize("how", sorted(PLANTS))
def test_the_checks_find_a_planted_loop(tmp_path, how):
    copy = tmp_path / "cavmerge"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "policies", "scenarios"))
    (copy / "scenarios").mkdir()
    (copy / "scenarios" / "__init__.py").write_text((PACKAGE / "scenarios" / "__init__.py").read_text())
    assert find_cycle(import_graph(copy)) is None  # the copy as it is: no loop
    file, code = PLANTS[how]
    target = copy / file
    target.write_text(target.read_text() + code)
    graph = import_graph(copy)
    cycle = find_cycle(graph)
    assert cycle is not None, f"a loop through {how} was not found"
    assert upward_imports(graph), "nor an import up the layers"
