"""The layering: no import circles, and the pure parts import without SUMO or torch.

`cavmerge.table` and `cavmerge.plot` read CSVs; `cavmerge.control` is numerics; the
I/O module is the bottom layer. Each is imported in a fresh interpreter in which
``libsumo`` and ``traci`` cannot be imported.
"""

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cavmerge"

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
        "cavmerge.table",
        "cavmerge.plot",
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
                     or m in ("cavmerge.cosim.bridge", "cavmerge.cosim.simulation", "cavmerge.experiment"))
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


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the cavmerge modules it imports, at module level or inside functions."""
    modules = {_module_name(f): f for f in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[name] = {d for d in deps if d in modules and d != name and d != "cavmerge"}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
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


def test_no_import_circles():
    graph = import_graph()
    assert "cavmerge.rl.cli" in graph["cavmerge.cli"]  # the graph sees imports
    assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]  # and the search finds circles
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])
