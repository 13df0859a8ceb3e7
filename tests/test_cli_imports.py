"""`cavmerge --help` and `cavmerge check` start without the heavy numerics (issue 28).

Each command runs in a fresh interpreter; the modules it imported are listed at exit.
Neither may load scipy, torch or CasADi (CasADi is bound lazily by `cavmerge.lazy`: the
control dataclasses that `config` is made from live in modules that build CasADi
expressions). A run does load CasADi (the test can fail: it checks a module that is
loaded)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "torch", "casadi", "stable_baselines3", "gymnasium", "libsumo")


def _loaded_by(args: list[str]) -> tuple[int, set[str]]:
    code = textwrap.dedent(
        f"""
        import atexit, sys, types
        def report():  # a lazy module not yet used is no ModuleType (its class is LazyLoader's)
            loaded = sorted(m for m in sys.modules
                            if m.split(".")[0] in {HEAVY!r} and type(sys.modules[m]) is types.ModuleType)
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


@pytest.mark.parametrize("args", [["--help"], ["check", "scenarios/tiny.toml"], ["check", "paper"]])
def test_help_and_check_load_no_heavy_numerics(args):
    rc, loaded = _loaded_by(args)
    assert rc == 0
    assert loaded == set(), f"cavmerge {' '.join(args)} loaded {sorted(loaded)}"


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
