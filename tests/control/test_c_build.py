"""The compiled kernels' build-and-cache (`control.c_build`): a source named by an id is written
only when it must be compiled, and the cache is keyed by that id (real gcc, a scratch cache)."""

import ctypes
import shutil

import pytest

from cavmerge.control import c_build

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None and shutil.which("cc") is None, reason="needs a C compiler"
)

FLAGS = ("-O1", "-shared", "-fPIC")


def test_a_source_named_by_an_id_is_written_only_for_a_build(tmp_path, monkeypatch):
    monkeypatch.setenv("CAVMERGE_CACHE_DIR", str(tmp_path))
    written = []

    def source(value):
        def write():
            written.append(value)
            return f"int cavmerge_answer(void) {{ return {value}; }}\n"

        return write

    def load(path):
        return ctypes.CDLL(str(path)).cavmerge_answer()

    assert c_build.build("t", source(41), FLAGS, load, "a test kernel", source_id="a") == 41
    assert written == [41]
    # the same id: the cached library, its source not written again (even if it would differ)
    assert c_build.build("t", source(7), FLAGS, load, "a test kernel", source_id="a") == 41
    assert written == [41]
    # another id: built, from its own source
    assert c_build.build("t", source(42), FLAGS, load, "a test kernel", source_id="b") == 42
    assert written == [41, 42]
    assert len(list((tmp_path / "kernels").glob("t_*.so"))) == 2
    # without an id a callable source is written for its key, every time
    assert c_build.build("t", source(43), FLAGS, load, "a test kernel") == 43
    assert c_build.build("t", source(43), FLAGS, load, "a test kernel") == 43
    assert written == [41, 42, 43, 43]


def test_the_sqp_kernels_id_changes_with_its_functions():
    import casadi as ca

    from cavmerge.control import sqp_kernel

    w, p = ca.SX.sym("w", 2), ca.SX.sym("p", 1)
    finish = ca.Function("finish", [w, p], [w])
    a = sqp_kernel.source_id(ca.Function("derivs", [w, p], [w * p]), finish)
    assert a == sqp_kernel.source_id(ca.Function("derivs", [w, p], [w * p]), finish)  # deterministic
    assert a != sqp_kernel.source_id(ca.Function("derivs", [w, p], [w + p]), finish)
