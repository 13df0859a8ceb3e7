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
    from cavmerge.control.mpc import MPC, MPCSettings
    from cavmerge.control.theta import preset
    m = MPC(settings=MPCSettings(solver="fatrop")); g = m.geometry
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
    # the fatrop path JIT-compiles its solver through the cache (the sqp path's compiled
    # kernel has a cache of its own, `c_build`; its JIT-compiled fallbacks are built lazily)
    files = sorted((tmp_path / "jit").glob("mpc_*.casadi"))
    assert files and "built fatrop solver" in err1 and "loaded the compiled" not in err1
    second, err2 = run(tmp_path)
    assert "loaded the compiled fatrop solver from the cache" in err2 and "built " not in err2
    assert second == pytest.approx(first, abs=1e-9)
    for f in files:
        f.write_bytes(b"not a casadi file")
    third, err3 = run(tmp_path)
    assert "ignoring unreadable solver cache" in err3
    assert third == pytest.approx(first, abs=1e-9)
    assert all(f.stat().st_size > 1000 for f in files)  # replaced by good ones


def _square():
    import casadi as ca

    x = ca.SX.sym("x")
    return ca.Function("sq", [x], [x**2])


def test_cache_key_follows_the_problem_and_the_options(tmp_path, monkeypatch):
    import casadi as ca

    from cavmerge.control import solver_cache

    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(tmp_path))
    x = ca.SX.sym("x")
    cube = ca.Function("sq", [x], [x**3])
    a = solver_cache.cache_path(_square(), "fatrop", {"jit": True})
    assert a is not None and a.parent == tmp_path / "jit" and a.name.startswith("mpc_fatrop_")
    assert solver_cache.cache_path(_square(), "fatrop", {"jit": True}) == a  # deterministic
    assert solver_cache.cache_path(cube, "fatrop", {"jit": True}) != a  # another problem
    assert solver_cache.cache_path(_square(), "fatrop", {"jit": True, "tol": 1e-6}) != a  # other options
    assert solver_cache.cache_path(_square(), "ipopt", {"jit": True}) != a
    monkeypatch.setenv("CAVMERGE_JIT_CACHE", "0")
    assert solver_cache.cache_path(_square(), "fatrop", {"jit": True}) is None


def test_build_without_jit_never_touches_the_cache(tmp_path, monkeypatch):
    from cavmerge.control import solver_cache

    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(tmp_path))
    calls = []

    def make(opts):
        calls.append(opts)
        return _square()

    f = solver_cache.build("fatrop", _square(), {"print_time": False}, make)
    assert float(f(3.0)) == 9.0 and calls == [{"print_time": False}]
    assert not (tmp_path / "jit").exists()


def test_unreadable_cache_file_is_ignored(tmp_path, caplog):
    from cavmerge.control import solver_cache

    bad = tmp_path / "bad.casadi"
    bad.write_bytes(b"not a casadi file")
    assert solver_cache.load(bad) is None
    assert "ignoring unreadable solver cache" in caplog.text
    assert solver_cache.load(tmp_path / "missing.casadi") is None and solver_cache.load(None) is None


def test_jit_build_links_its_cached_library_and_leaves_no_litter(tmp_path, monkeypatch, caplog):
    """Main's behaviour, at the module level: ``jit_serialize = "link"``, the library kept in
    the cache folder beside the ``.casadi`` file, nothing in the CWD or the temp dir."""
    import logging
    import tempfile

    import casadi as ca

    from cavmerge.control import solver_cache

    if not solver_cache.has_compiler():
        pytest.skip("no C compiler: nothing is JIT-compiled")
    cache, cwd, tmp = tmp_path / "cache", tmp_path / "cwd", tmp_path / "tmp"
    for d in (cache, cwd, tmp):
        d.mkdir()
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(cache))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.chdir(cwd)
    opts = solver_cache.jit_options()
    assert opts["jit_serialize"] == "link"
    x = ca.SX.sym("x")

    def make(o):
        return ca.Function("sq", [x], [x**2], o)

    caplog.set_level(logging.DEBUG, logger="cavmerge.control.solver_cache")
    assert float(solver_cache.build("fatrop", _square(), opts, make)(3.0)) == 9.0
    (path,) = (cache / "jit").glob("mpc_fatrop_*.casadi")
    lib = path.with_suffix("")
    assert list(lib.glob("*.so")) and not list(lib.glob("*.o"))  # the linked library, beside it
    assert list(cwd.iterdir()) == [] and list(tmp.iterdir()) == []  # no jit_tmp*.c, no scratch
    again = solver_cache.build("fatrop", _square(), opts, make)
    assert "loaded the compiled fatrop solver from the cache" in caplog.text
    assert float(again(4.0)) == 16.0
    assert list(cwd.iterdir()) == [] and list(tmp.iterdir()) == []
