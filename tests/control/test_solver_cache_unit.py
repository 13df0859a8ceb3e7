"""`solver_cache` without a compiler: the cache key, the library folder, load / save, the
scratch folders, and `build`'s JIT path driven by a ``make`` that records what it is
asked for (options, working directory) and returns a plain Function -- so the paths,
options, clean-up and fall-backs are checked in a few milliseconds, in ``tmp_path`` only.
(The real ``-O3`` compilation is `tests/control/test_solver_cache.py`'s.)"""

import hashlib
import logging
import os
import platform
import re
import tempfile
from pathlib import Path

import casadi as ca
import pytest

from cavmerge.control import solver_cache as sc

LOGGER = "cavmerge.control.solver_cache"


def _messages(caplog, level):
    """The solver cache's log messages of exactly ``level``, formatted."""
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == level]


def _fun(power=2, name="sq"):
    x = ca.SX.sym("x")
    return ca.Function(name, [x], [x**power])


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A cache folder in tmp_path, the cache on, the temp dir in tmp_path as well."""
    root = tmp_path / "cache"
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(root))
    monkeypatch.delenv("CAVMERGE_JIT_CACHE", raising=False)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return root


# ------------------------------------------------------------------- working folders


def test_working_dir_enters_and_restores_even_on_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    inner = tmp_path / "inner"
    inner.mkdir()
    with sc.working_dir(inner):
        assert Path.cwd() == inner
    assert Path.cwd() == tmp_path
    with pytest.raises(ZeroDivisionError), sc.working_dir(str(inner)):
        assert Path.cwd() == inner
        1 / 0  # noqa: B018
    assert Path.cwd() == tmp_path


def test_scratch_dir_is_fresh_entered_and_removed(cache):
    cwd = Path.cwd()
    with sc.scratch_dir() as folder:
        here = Path(folder)
        assert Path.cwd() == here and here.parent == Path(tempfile.gettempdir())
        assert here.name.startswith(f"{sc.SCRATCH_PREFIX}{os.getpid()}-") and list(here.iterdir()) == []
        (here / "jit_tmp1.c").write_text("int x;")
    assert Path.cwd() == cwd and not here.exists()
    assert list(Path(tempfile.gettempdir()).iterdir()) == []
    with pytest.raises(RuntimeError), sc.scratch_dir() as folder:
        raise RuntimeError("boom")
    assert Path.cwd() == cwd and not Path(folder).exists()


# --------------------------------------------------------------- compiler and options


@pytest.mark.parametrize(
    "found,want",
    [({}, False), ({"gcc"}, True), ({"cc"}, True), ({"gcc", "cc"}, True), ({"clang"}, False)],
)
def test_has_compiler_looks_for_gcc_or_cc(monkeypatch, found, want):
    monkeypatch.setattr(sc.shutil, "which", lambda name: f"/usr/bin/{name}" if name in found else None)
    assert sc.has_compiler() is want


def test_jit_options_compile_with_o3_and_link_the_library():
    assert sc.jit_options() == {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": ["-O3"], "verbose": False},
        "jit_serialize": "link",
    }
    assert sc.jit_options() is not sc.jit_options()  # a fresh dict each time (callers update it)


# -------------------------------------------------------------------------- the key


def test_cache_path_is_the_documented_key(cache):
    opts = {"jit": True, "b": [1, 2], "a": "x"}
    path = sc.cache_path(_fun(), "fatrop", opts)
    h = hashlib.sha256()
    h.update(_fun().serialize().encode())
    h.update(repr([("a", "'x'"), ("b", "[1, 2]"), ("jit", "True")]).encode())
    h.update(f"{ca.__version__}|fatrop|{platform.machine()}|{platform.python_version()}".encode())
    assert path == cache / "jit" / f"mpc_fatrop_{h.hexdigest()[:20]}.casadi"


def test_cache_path_follows_every_part_of_the_key(cache, monkeypatch):
    base = sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": 1e-6})
    assert sc.cache_path(_fun(), "fatrop", {"tol": 1e-6, "jit": True}) == base  # order is no key
    others = [
        sc.cache_path(_fun(3), "fatrop", {"jit": True, "tol": 1e-6}),  # the problem
        sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": 1e-7}),  # an option's value
        sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": "1e-06"}),  # its type (repr)
        sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": 1e-6, "x": 0}),  # one more option
        sc.cache_path(_fun(), "ipopt", {"jit": True, "tol": 1e-6}),  # the solver name
    ]
    for name, value in (("machine", "other-cpu"), ("python_version", "0.0.1")):
        with monkeypatch.context() as m:
            m.setattr(sc.platform, name, lambda v=value: v)
            others.append(sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": 1e-6}))
    with monkeypatch.context() as m:
        m.setattr(sc.ca, "__version__", "0.0.0")
        others.append(sc.cache_path(_fun(), "fatrop", {"jit": True, "tol": 1e-6}))
    assert len({base, *others}) == len(others) + 1
    assert all(p.parent == cache / "jit" and p.name.startswith("mpc_") for p in others)


def test_cache_path_folder_and_switch(tmp_path, monkeypatch):
    f, opts = _fun(), {"jit": True}
    monkeypatch.delenv("CAVMERGE_JIT_CACHE", raising=False)
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(tmp_path / "c"))
    name = sc.cache_path(f, "fatrop", opts).name
    assert sc.cache_path(f, "fatrop", opts) == tmp_path / "c" / "jit" / name
    # no CAVMERGE_CACHE_DIR (or an empty one): $XDG_CACHE_HOME/cavmerge, else ~/.cache/cavmerge
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert sc.cache_path(f, "fatrop", opts) == tmp_path / "xdg" / "cavmerge" / "jit" / name
    monkeypatch.delenv("CAVMERGE_CACHE_DIR")
    assert sc.cache_path(f, "fatrop", opts) == tmp_path / "xdg" / "cavmerge" / "jit" / name
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert sc.cache_path(f, "fatrop", opts) == tmp_path / "home" / ".cache" / "cavmerge" / "jit" / name
    for on in ("1", "yes", ""):
        monkeypatch.setenv("CAVMERGE_JIT_CACHE", on)
        assert sc.cache_path(f, "fatrop", opts) is not None
    monkeypatch.setenv("CAVMERGE_JIT_CACHE", "0")
    assert sc.cache_path(f, "fatrop", opts) is None
    assert not (tmp_path / "home").exists() and not (tmp_path / "xdg").exists()  # nothing made


# --------------------------------------------------------- library folder, load, save


def test_library_dir_is_made_beside_the_file(tmp_path):
    path = tmp_path / "a" / "b" / "mpc_x_0123.casadi"
    assert sc.library_dir(path) == tmp_path / "a" / "b" / "mpc_x_0123"
    assert (tmp_path / "a" / "b" / "mpc_x_0123").is_dir()
    assert sc.library_dir(path) == tmp_path / "a" / "b" / "mpc_x_0123"  # again: exists already


def test_library_dir_that_cannot_be_made_is_none(tmp_path, caplog):
    (tmp_path / "file").write_text("")
    path = tmp_path / "file" / "mpc_x.casadi"
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert sc.library_dir(path) is None
    (msg,) = _messages(caplog, logging.WARNING)
    assert re.fullmatch(
        rf"could not cache the compiled solver at {re.escape(str(path))} \(\[Errno \d+\] .+\)", msg
    )


def test_save_then_load_round_trip(tmp_path):
    path = tmp_path / "mpc_x.casadi"
    sc.save(path, _fun(3, "cube"))
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == ["mpc_x.casadi"]  # no temporary
    back = sc.load(path)
    assert back is not None and back.name() == "cube" and float(back(2.0)) == 8.0
    sc.save(path, _fun(2))  # replaced
    assert float(sc.load(path)(3.0)) == 9.0


def test_load_and_save_do_nothing_without_a_path(tmp_path):
    sc.save(None, _fun())
    assert sc.load(None) is None and sc.load(tmp_path / "missing.casadi") is None
    (tmp_path / "folder.casadi").mkdir()
    assert sc.load(tmp_path / "folder.casadi") is None  # not a file


def test_load_ignores_a_corrupt_file(tmp_path, caplog):
    bad = tmp_path / "bad.casadi"
    bad.write_bytes(b"not a casadi file")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert sc.load(bad) is None
    (msg,) = _messages(caplog, logging.WARNING)
    m = re.fullmatch(rf"ignoring unreadable solver cache {re.escape(str(bad))} \((.+)\)", msg, re.S)
    assert m and m.group(1) != "None"  # the reason is CasADi's message


def test_save_where_it_cannot_only_warns(tmp_path, caplog):
    (tmp_path / "file").write_text("")
    path = tmp_path / "file" / "mpc_x.casadi"
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        sc.save(path, _fun())  # no exception
    (msg,) = _messages(caplog, logging.WARNING)
    assert re.fullmatch(
        rf"could not cache the compiled solver at {re.escape(str(path))} \(\[Errno \d+\] .+\)", msg
    )


# ------------------------------------------------------------------------------ build

JIT = {
    "jit": True,
    "compiler": "shell",
    "jit_options": {"flags": ["-O3"], "verbose": False},
    "jit_serialize": "link",
    "print_time": False,
}


class Maker:
    """A ``make(opts)`` that records its options and working directory; with JIT options it
    leaves object files (and a library) in ``jit_options["directory"]`` as a compiler would."""

    def __init__(self, fail_jit=False):
        self.calls, self.cwds, self.fail_jit = [], [], fail_jit

    def __call__(self, opts):
        self.calls.append(opts)
        self.cwds.append(Path.cwd())
        if opts.get("jit"):
            if self.fail_jit:
                raise RuntimeError("compiler exploded")
            folder = Path(opts["jit_options"]["directory"])
            for name in ("lib.o", "lib.so", "orphan.o"):
                (folder / name).write_text("")
            (Path.cwd() / "jit_tmp1.c").write_text("int x;")
        return _fun()


def test_build_with_jit_compiles_once_then_loads(cache, caplog):
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    cwd = Path.cwd()
    make = Maker()
    f = sc.build("fatrop", _fun(3), JIT, make)
    assert float(f(3.0)) == 9.0 and len(make.calls) == 1
    path = sc.cache_path(_fun(3), "fatrop", JIT)
    lib = path.with_suffix("")
    (opts,) = make.calls
    # every option kept, the library into the cache folder, its C source cleaned up
    assert opts == {
        **JIT,
        "jit_options": {"flags": ["-O3"], "verbose": False, "directory": str(lib) + os.sep, "cleanup": False},
        "jit_cleanup": True,
    }
    assert JIT["jit_options"] == {"flags": ["-O3"], "verbose": False}  # the caller's dict untouched
    # compiled inside a scratch folder of the temp dir, removed since; the CWD left as it was
    scratch = make.cwds[0]
    assert scratch.parent == Path(tempfile.gettempdir()) and scratch.name.startswith(sc.SCRATCH_PREFIX)
    assert not scratch.exists() and Path.cwd() == cwd and list(cwd.iterdir()) == []
    assert list(Path(tempfile.gettempdir()).iterdir()) == []
    # the linked library's object file removed, another object file kept, the file saved
    assert sorted(p.name for p in lib.iterdir()) == ["lib.so", "orphan.o"]
    assert path.is_file() and float(sc.load(path)(2.0)) == 4.0
    built = [r for r in caplog.records if r.getMessage().startswith("built fatrop solver in ")]
    assert len(built) == 1 and 0 <= built[0].args[1] < 60
    assert "loaded the compiled fatrop solver from the cache" not in caplog.text
    # a second build loads it: make is not called
    again = sc.build("fatrop", _fun(3), JIT, make)
    assert float(again(5.0)) == 25.0 and len(make.calls) == 1
    assert "loaded the compiled fatrop solver from the cache" in _messages(caplog, logging.DEBUG)


def test_build_with_the_cache_off_compiles_in_scratch_only(cache, monkeypatch):
    monkeypatch.setenv("CAVMERGE_JIT_CACHE", "0")
    make = Maker()
    f = sc.build("fatrop", _fun(), JIT, make)
    assert float(f(3.0)) == 9.0
    (opts,) = make.calls
    scratch = make.cwds[0]
    assert opts["jit_options"]["directory"] == str(scratch) + os.sep and opts["jit_cleanup"] is False
    assert opts["jit_options"]["cleanup"] is False
    assert not scratch.exists() and not cache.exists() and list(Path.cwd().iterdir()) == []
    sc.build("fatrop", _fun(), JIT, make)
    assert len(make.calls) == 2  # nothing cached: compiled again


def test_build_with_an_unwritable_cache_compiles_in_scratch(tmp_path, cache, monkeypatch):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(tmp_path / "file"))
    make = Maker()
    assert float(sc.build("fatrop", _fun(), JIT, make)(3.0)) == 9.0
    (opts,) = make.calls
    assert opts["jit_options"]["directory"] == str(make.cwds[0]) + os.sep and opts["jit_cleanup"] is False
    assert (tmp_path / "file").is_file()


def test_build_falls_back_without_jit_when_compiling_fails(cache, caplog):
    make = Maker(fail_jit=True)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        f = sc.build("fatrop", _fun(), JIT, make)
    assert float(f(3.0)) == 9.0 and len(make.calls) == 2
    assert make.calls[1] == {"print_time": False}  # every JIT key dropped, the rest kept
    assert _messages(caplog, logging.WARNING) == [
        "JIT compilation failed (compiler exploded); building fatrop without JIT"
    ]
    path = sc.cache_path(_fun(), "fatrop", JIT)
    assert not path.exists()  # nothing saved
    assert list(Path.cwd().iterdir()) == [] and list(Path(tempfile.gettempdir()).iterdir()) == []


def test_build_without_jit_is_just_make(cache):
    make = Maker()
    opts = {"print_time": False, "jit": False}
    assert float(sc.build("fatrop", _fun(), opts, make)(2.0)) == 4.0
    assert make.calls == [opts] and make.cwds == [Path.cwd()]
    assert not cache.exists()
