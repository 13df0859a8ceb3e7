"""No function in cavmerge/ is longer than 80 lines, but the NLP assembly and the reference
(issue 29: a step of named parts; STYLE.md habit 11). A function's length is its source
lines from ``def`` (decorators excluded) to its last line, nested functions included."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 80
# the two that build a whole optimisation problem in one place, on purpose
ALLOWED = {
    "cavmerge/control/mpc.py:_Problem.__init__",  # the NLP assembly (variables, constraints, solvers)
    "cavmerge/control/reference.py:stage_terms",  # the independent reference's stage terms
}


def long_functions(package: Path, limit: int = MAX_LINES) -> dict[str, int]:
    """``path:Class.function`` -> its length, for every function of ``package`` over ``limit`` lines."""
    out: dict[str, int] = {}

    def visit(node: ast.AST, where: str, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = child.end_lineno - child.lineno + 1  # type: ignore[operator]
                if n > limit:
                    out[f"{where}:{prefix}{child.name}"] = n
                visit(child, where, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, where, f"{prefix}{child.name}.")
            else:
                visit(child, where, prefix)

    for path in sorted(package.rglob("*.py")):
        visit(ast.parse(path.read_text()), path.relative_to(package.parent).as_posix(), "")
    return out


def test_no_function_over_80_lines_but_the_nlp_assembly_and_the_reference():
    found = long_functions(ROOT / "cavmerge")
    assert set(found) - ALLOWED == set(), {k: v for k, v in found.items() if k not in ALLOWED}
    assert ALLOWED <= set(found), ALLOWED - set(found)  # an allowed one made short leaves the list


def test_the_length_check_finds_a_long_function(tmp_path):
    pkg = tmp_path / "cavmerge"
    (pkg / "sub").mkdir(parents=True)
    body = "\n".join(f"    x{k} = {k}" for k in range(MAX_LINES))  # def + 80 lines = 81
    (pkg / "sub" / "m.py").write_text(
        f"class A:\n    def f(self):\n    {body.replace(chr(10), chr(10) + '    ')}\n"
    )
    (pkg / "short.py").write_text(
        "def g():\n" + "\n".join(f"    y{k} = {k}" for k in range(MAX_LINES - 1)) + "\n"
    )
    assert long_functions(pkg) == {"cavmerge/sub/m.py:A.f": MAX_LINES + 1}
