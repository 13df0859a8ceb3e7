"""Mutation score of the control core, the metrics, the traffic logic and the I/O (mutmut), as one JSON line.

    python benchmarks/mutations.py [--modules control|all|PATH ...] [--max-children 2]
                                   [--time-limit-s 3000] [--survivors FILE]

mutmut changes the source one small edit at a time (an operator, a constant, a
comparison, a dropped argument ...) and runs the tests that reach the changed function;
a mutant is *killed* when a test fails. The run happens in a temporary copy of the
package and the tests (mutmut writes its ``mutants/`` folder there, never into the
repository), under ``nice -n 15``, against a fast targeted test subset (`TESTS`: the
unit and property tests of the formulas; no SUMO, no closed loop, no C compilation; the
only solves are test_reference_values.py's horizon-2, non-JIT ones, ~0.1 s each), with
at most ``--max-children`` mutants in flight. mutmut 3 leaves decorated functions
unmutated (``entry._contract_function``, properties, ``solver_cache``'s context
managers, ``io``'s ``atomic_stream`` / ``_temporary_beside``); their tests are in the same
files. ``io.git_commit`` is left out on purpose (`EXCLUDE_FUNCTIONS`).

Printed: ``{"mutants": N, "killed": K, "survived": S, "score": K/N, ...}`` with
``killed`` = killed + timeout, ``survived`` = everything else (survived, no test reached
it, suspicious) except ``not_checked`` (mutants a run stopped by ``--time-limit-s`` never
reached; ``score`` is over the checked ones), per module as well, plus the wall time.
``--survivors FILE`` writes the surviving mutants' diffs (``mutmut show``) for review;
docs/testing.md lists the ones judged equivalent, with the reason.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MODULES = {
    "control": [
        "cavmerge/control/barriers.py",
        "cavmerge/control/dynamics.py",
        "cavmerge/control/geometry.py",
        "cavmerge/control/prediction.py",
        "cavmerge/control/theta.py",
        "cavmerge/control/mpc.py",  # its formulas only: see ONLY_FUNCTIONS
        "cavmerge/control/entry.py",
        "cavmerge/control/params.py",
        "cavmerge/control/reference.py",
        "cavmerge/control/solver_cache.py",
        "cavmerge/run/metrics.py",
        "cavmerge/cosim/traffic.py",  # the order through MP, the neighbours, the advance
        "cavmerge/io.py",  # all but git_commit: see EXCLUDE_FUNCTIONS
    ],
}
# In these files only the named top-level functions are mutated (the rest is marked
# ``# pragma: no mutate`` in the temporary copy): mpc.py's NLP assembly, solver calls,
# warm start and fallbacks need real MPC solves, which the closed-loop tests
# (tests/control/test_mpc.py, ~1 min) cover, too slow to repeat per mutant.
ONLY_FUNCTIONS = {"cavmerge/control/mpc.py": ("stage_function", "barrier_holds")}
# In these files the named top-level functions are NOT mutated: io.git_commit asks git
# about the package's checkout, and the temporary copy mutmut runs in is no checkout (it
# returns '' there whatever the mutant), so no test there can tell a mutant from it.
EXCLUDE_FUNCTIONS = {"cavmerge/io.py": ("git_commit",)}

TESTS = [
    "tests/control/test_barriers.py",
    "tests/control/test_barrier_values.py",
    "tests/control/test_dynamics.py",
    "tests/control/test_geometry.py",
    "tests/control/test_theta.py",
    "tests/control/test_model_values.py",
    "tests/control/test_properties.py",
    "tests/control/test_stage_function.py",
    "tests/control/test_entry_values.py",
    "tests/control/test_params_values.py",
    "tests/control/test_reference_values.py",  # a few horizon-2 IPOPT solves, ~0.1 s each
    "tests/control/test_solver_cache_unit.py",  # build's JIT path with a recording make
    "tests/test_metrics.py",
    "tests/cosim/test_traffic.py",  # hand-placed vehicles, no SUMO
    "tests/test_ordering.py",  # MergeSimulation's order / neighbours on a bare instance, no SUMO
    "tests/test_atomic_write.py",  # tmp_path only
    "tests/test_io_values.py",  # tmp_path and a private TMPDIR only
]

KILLED = {"killed", "timeout", "caught by type check", "segfault"}
NOT_CHECKED = "not checked"  # a run stopped by --time-limit-s: neither killed nor survived


def _config(targets: list[str], tests: list[str]) -> str:
    def arr(xs: list[str]) -> str:
        return "[" + ", ".join(json.dumps(x) for x in xs) + "]"

    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["cavmerge/"]\n'
        f"only_mutate = {arr(targets)}\n"
        f"pytest_add_cli_args_test_selection = {arr(tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]\n'
        "use_git_change_detection = false\n"
    )


def _mark(path: Path, functions: tuple[str, ...], only: bool) -> None:
    """Mark top-level blocks of ``path`` as not to be mutated: every block but the ``def``s
    ``functions`` (``only``), or just those ``def``s (each up to the next top-level line)."""
    out: list[str] = []
    off, header = False, True
    for line in path.read_text().splitlines():
        if header and line.startswith(("from ", "import ")):
            header = False
        top = not header and line[:1] not in ("", " ", "\t", ")", "]", "}", "#", '"', "'")
        if top:
            named = any(line.startswith(f"def {f}(") for f in functions)
            if named == only and off:
                out.append("# pragma: no mutate end")
                off = False
            elif named != only and not off:
                out.append("# pragma: no mutate start")
                off = True
        out.append(line)
    if off:
        out.append("# pragma: no mutate end")
    path.write_text("\n".join(out) + "\n")


def _statuses(work: Path) -> dict[str, str]:
    """mutant name -> status, from `mutmut results --all true`."""
    p = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=work,
        capture_output=True,
        text=True,
        check=False,
    )
    out: dict[str, str] = {}
    for line in p.stdout.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and "__mutmut_" in name:
            out[name] = status.strip()
    return out


def _module_of(mutant: str) -> str:
    return mutant.split(".x_")[0].split(".xǁ")[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", nargs="+", default=["control"], help="'control' or source paths")
    ap.add_argument("--max-children", type=int, default=2)
    ap.add_argument("--time-limit-s", type=float, default=3000.0)
    ap.add_argument("--survivors", type=Path, default=None, help="write the surviving mutants' diffs here")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy (its path is printed)")
    args = ap.parse_args(argv)
    targets: list[str] = []
    for m in args.modules:
        targets += MODULES.get(m, [m])
    work = Path(tempfile.mkdtemp(prefix="cavmerge_mutmut_"))
    t0 = time.perf_counter()
    try:
        shutil.copytree(ROOT / "cavmerge", work / "cavmerge", ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copytree(ROOT / "tests", work / "tests", ignore=shutil.ignore_patterns("__pycache__"))
        for rel, functions in ONLY_FUNCTIONS.items():
            if rel in targets:
                _mark(work / rel, functions, only=True)
        for rel, functions in EXCLUDE_FUNCTIONS.items():
            if rel in targets:
                _mark(work / rel, functions, only=False)
        tests = [t for t in TESTS if (ROOT / t).is_file()]
        (work / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text() + _config(targets, tests))
        env = {
            **os.environ,
            "PYTHONPATH": str(work),
            "OMP_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1",
            "CAVMERGE_JIT_CACHE": "0",
            "CAVMERGE_HYPOTHESIS_PROFILE": "mutation",  # 12 examples per property, not 60
        }
        cmd = [
            "nice",
            "-n",
            "15",
            sys.executable,
            "-m",
            "mutmut",
            "run",
            "--max-children",
            str(args.max_children),
        ]
        try:
            run = subprocess.run(
                cmd, cwd=work, env=env, capture_output=True, text=True, timeout=args.time_limit_s, check=False
            )
            timed_out = False
            if run.returncode != 0:
                print(run.stdout[-3000:], run.stderr[-3000:], file=sys.stderr)
        except subprocess.TimeoutExpired:
            timed_out = True
        wall = time.perf_counter() - t0
        statuses = _statuses(work)
        per: dict[str, dict[str, int]] = {}
        for name, status in statuses.items():
            d = per.setdefault(_module_of(name), {"mutants": 0, "killed": 0, "not_checked": 0})
            d["mutants"] += 1
            d["killed"] += status in KILLED
            d["not_checked"] += status == NOT_CHECKED
        n = len(statuses)
        k = sum(s in KILLED for s in statuses.values())
        unchecked = sum(s == NOT_CHECKED for s in statuses.values())
        survivors = sorted(m for m, s in statuses.items() if s not in KILLED and s != NOT_CHECKED)
        if args.survivors is not None and survivors:
            script = (
                "import sys\n"
                "from mutmut.__main__ import find_mutant, get_diff_for_mutant\n"
                "for name in sys.argv[1:]:\n"
                "    print('# ' + name)\n"
                "    print(get_diff_for_mutant(name, path=find_mutant(name).path))\n"
            )
            show = subprocess.run(
                [sys.executable, "-c", script, *survivors],
                cwd=work,
                capture_output=True,
                text=True,
                check=False,
            )
            args.survivors.write_text(show.stdout + show.stderr[-2000:])
        print(
            json.dumps(
                {
                    "mutants": n,
                    "killed": k,
                    "survived": n - k - unchecked,
                    "not_checked": unchecked,
                    # of the mutants checked (all of them unless the run was stopped)
                    "score": round(k / (n - unchecked), 4) if n > unchecked else None,
                    "per_module": {
                        mod: {
                            **d,
                            "score": round(d["killed"] / (d["mutants"] - d["not_checked"]), 4)
                            if d["mutants"] > d["not_checked"]
                            else None,
                        }
                        for mod, d in sorted(per.items())
                    },
                    "survivors": survivors,
                    "wall_s": round(wall, 1),
                    "timed_out": timed_out,
                    "max_children": args.max_children,
                }
            )
        )
        return 0
    finally:
        if args.keep:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
