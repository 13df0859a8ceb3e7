"""`cavmerge --help` and `cavmerge check` start without the heavy numerics (issue 28).

Each command runs in a fresh interpreter; the modules it imported are listed at exit.

* ``--help`` loads none of NumPy, pydantic, pandas, SciPy, torch, CasADi, SB3, Gymnasium,
  libsumo: it builds the parser only (its ``train``/``policy`` parsers come from
  `cavmerge.rl`, whose import registers controller ``rl`` in `cavmerge.controllers`; the
  registry and the θ presets bind NumPy lazily, `cavmerge.lazy`).
* ``check`` may load pydantic (the scenario config is pydantic models made of the control
  dataclasses), none of the others, NumPy included: the control modules bind CasADi and
  NumPy lazily (`cavmerge.lazy`; they build CasADi expressions and arrays only in a run).

A run does load CasADi (the test can fail: it checks a module that is loaded)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "torch", "casadi", "stable_baselines3", "gymnasium", "libsumo", "pandas")
CHECK_MAY_LOAD = ("pydantic",)  # and `--help` neither
WATCHED = (*HEAVY, "numpy", *CHECK_MAY_LOAD)


def _loaded_by(args: list[str]) -> tuple[int, set[str]]:
    code = textwrap.dedent(
        f"""
        import atexit, sys, types
        def report():  # a lazy module not yet used is no ModuleType (its class is LazyLoader's)
            loaded = sorted(m for m in sys.modules
                            if m.split(".")[0] in {WATCHED!r} and type(sys.modules[m]) is types.ModuleType)
            sys.__stderr__.write("LOADED " + " ".join(loaded) + "\\n")
        atexit.register(report)
        sys.argv = ["cavmerge", *{args!r}]
        from cavmerge.cli import main
        raise SystemExit(main())
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    line = next(ln for ln in proc.stderr.splitlines() if ln.startswith("LOADED"))
    return proc.returncode, {m.split(".")[0] for m in line.split()[1:]}


def test_help_loads_no_numerics_at_all():
    rc, loaded = _loaded_by(["--help"])
    assert rc == 0
    assert loaded == set(), f"cavmerge --help loaded {sorted(loaded)}"


@pytest.mark.parametrize("args", [["check", "scenarios/tiny.toml"], ["check", "paper"]])
def test_check_loads_no_heavy_numerics(args):
    rc, loaded = _loaded_by(args)
    assert rc == 0
    assert loaded <= set(CHECK_MAY_LOAD), (
        f"cavmerge {' '.join(args)} loaded {sorted(loaded - set(CHECK_MAY_LOAD))}"
    )


def test_the_lazy_casadi_is_the_module_and_loads_on_use():
    code = textwrap.dedent(
        """
        import sys, types
        from cavmerge.control import barriers, dynamics, mpc
        assert type(sys.modules["casadi"]) is not types.ModuleType  # bound, not loaded
        import casadi
        assert type(casadi) is types.ModuleType
        assert barriers.ca is casadi and dynamics.ca is casadi and mpc.ca is casadi
        x = casadi.SX.sym("x", 4)
        u = casadi.SX.sym("u", 2)
        f = dynamics.rhs(x, u, 0.78, barriers.ca)
        print(type(f).__name__, f.shape)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "SX (4, 1)"


def test_a_run_writes_its_tables_without_pandas(tmp_path):
    """``cavmerge run --steps`` writes vehicles.csv, summary.csv and steps.csv without pandas
    (`io.rows_csv_text`, `metrics.column_stat`, `steplog.steps_csv_text`;
    `experiment.LazyFrames` builds DataFrames only when read). It does
    load CasADi and libsumo (the watch sees modules that are loaded: the test can fail)."""
    rc, loaded = _loaded_by(
        ["run", "scenarios/tiny.toml", "--quiet", "--steps", "--out", str(tmp_path / "run")]
    )
    assert rc == 0
    assert "pandas" not in loaded
    assert {"casadi", "libsumo", "numpy"} <= loaded
