"""The compiled-solver cache: a second process loads the JIT-compiled solver instead of
compiling it again, gets the same solutions, and a corrupt cache file is rebuilt; neither
building nor loading leaves files (jit_tmp*.c) in the working directory."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json, logging, numpy as np
    logging.basicConfig(level=logging.DEBUG)
    from cavmerge.control.mpc import MPC
    from cavmerge.control.theta import preset
    m = MPC(); g = m.geometry
    x = np.array([*g.point("merge", 0.0), g.heading("merge", 0.0), 9.0])
    us = [m.solve("v", x, "merge", preset("aggressive")).u.tolist() for _ in range(3)]
    import os
    print(json.dumps(sorted(os.listdir("."))))  # what the solver left in the CWD (must be nothing)
    print(json.dumps([c for u in us for c in u]))
    """
)


def run(cache_dir):
    env = dict(os.environ, CAVMERGE_CACHE_DIR=str(cache_dir))
    cwd = cache_dir / "cwd"
    cwd.mkdir(exist_ok=True)
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300, cwd=cwd
    )
    assert p.returncode == 0, p.stderr
    *_, left, us = p.stdout.strip().splitlines()
    # building or loading the JIT solver writes jit_tmp*.c only inside a scratch folder
    assert json.loads(left) == [], left
    assert list(cwd.iterdir()) == []
    return json.loads(us), p.stderr


@pytest.mark.slow
def test_second_process_loads_the_compiled_solver(tmp_path):
    import shutil

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: the solver is not JIT-compiled, nothing is cached")
    first, err1 = run(tmp_path)
    files = list((tmp_path / "jit").glob("mpc_fatrop_*.casadi"))
    assert len(files) == 1 and "loaded the compiled fatrop solver" not in err1
    second, err2 = run(tmp_path)
    assert "loaded the compiled fatrop solver from the cache" in err2
    assert second == pytest.approx(first, abs=1e-9)
    files[0].write_bytes(b"not a casadi file")
    third, err3 = run(tmp_path)
    assert "ignoring unreadable solver cache" in err3
    assert third == pytest.approx(first, abs=1e-9)
    assert files[0].stat().st_size > 1000  # replaced by a good one
