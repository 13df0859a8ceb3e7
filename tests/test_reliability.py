"""Reliability (issue 15): errors on the output side, the sweep folder's lock, cell ids,
no litter, file modes, strict types, `check` = what `run` reads, the summary's std.

Every CLI case runs the real command in a subprocess: bad input exits 2 with one line
on stderr, before any work (no progress bar shown), and writes nothing.
"""

import csv
import fcntl
import json
import os
import re
import shutil
import stat
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from cavmerge.config import parse_scenario
from cavmerge.errors import ConfigError
from cavmerge.study.sweep import load_sweep

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"


def cli(*args, cwd=None, env=None, umask=None, timeout=300, quiet=False):
    return subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", *map(str, args), *(["--quiet"] if quiet else [])],
        capture_output=True, text=True, timeout=timeout, cwd=cwd or ROOT, env=env,
        preexec_fn=(lambda: os.umask(umask)) if umask is not None else None,
    )  # fmt: skip


def assert_clean_error(p, *words):
    """Exit 2, one line on stderr naming ``words``, no traceback, no progress bar."""
    assert p.returncode == 2, p.stderr[-1500:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cavmerge: error: "), p.stderr[-1500:]
    for w in words:
        assert w in lines[0], lines[0]
    assert "vehicles:" not in p.stderr and "cells:" not in p.stderr


# ------------------------------------------------- one real run (item 5, 7, 10)
@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """tiny.toml with steps.csv, run from a fresh working directory with its own temp dir
    and a cold solver cache (the JIT compile happens here), under umask 027."""
    base = tmp_path_factory.mktemp("real")
    cwd, tmp, cache = base / "project", base / "tmp", base / "cache"
    for d in (cwd, tmp, cache):
        d.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "CAVMERGE_CACHE_DIR": str(cache)}
    first = cli("run", TINY, "--out", "out", "--steps", cwd=cwd, env=env, umask=0o027, quiet=True)
    assert first.returncode == 0, first.stderr
    left_after_compile = sorted(p.name for p in cwd.iterdir()), sorted(tmp.iterdir())
    again = cli("run", TINY, "--out", "again", cwd=cwd, env=env, quiet=True)  # loads the cached solver
    assert again.returncode == 0, again.stderr
    return {"out": cwd / "out", "cwd": cwd, "tmp": tmp, "cache": cache, "after_compile": left_after_compile}


@pytest.mark.slow
def test_no_litter_in_the_working_directory_or_the_temp_dir(real_run):
    names, tmp_left = real_run["after_compile"]
    assert names == ["out"] and tmp_left == []  # after compiling the solver
    assert sorted(p.name for p in real_run["cwd"].iterdir()) == ["again", "out"]  # after loading it
    assert list(real_run["tmp"].iterdir()) == []
    assert list((real_run["cache"] / "jit").glob("*.casadi"))  # the solver was cached, where asked


@pytest.mark.slow
def test_output_files_follow_the_umask(real_run, tmp_path):
    out = real_run["out"]
    for f in ("run.json", "vehicles.csv", "summary.csv", "steps.csv", "scenario.toml"):
        assert stat.S_IMODE((out / f).stat().st_mode) == 0o640, f  # 0666 & ~027
    from cavmerge.io import atomic_save, atomic_write

    old = os.umask(0o002)
    try:
        text = atomic_write(tmp_path / "a.txt", "x\n")
        binary = atomic_save(lambda p: p.write_bytes(b"z"), tmp_path / "b.zip")
    finally:
        os.umask(old)
    assert stat.S_IMODE(text.stat().st_mode) == stat.S_IMODE(binary.stat().st_mode) == 0o664
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.zip"]


@pytest.mark.slow
def test_summary_std_is_the_sample_std_of_vehicles_csv(real_run):
    with open(real_run["out"] / "vehicles.csv", newline="") as f:
        travel = [float(r["travel_time_s"]) for r in csv.DictReader(f)]
    with open(real_run["out"] / "summary.csv", newline="") as f:
        summary = next(csv.DictReader(f))
    assert len(travel) >= 3
    assert float(summary["travel_time_s_std"]) == pytest.approx(statistics.stdev(travel), rel=1e-12)
    assert float(summary["travel_time_s_std"]) != pytest.approx(statistics.pstdev(travel), rel=1e-6)


# ----------------------------------------------- output-side errors (item 2)
def read_only(folder: Path, *args, **kw):
    """Run the CLI with ``folder`` read-only (root ignores modes: a read-only bind mount)."""
    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            return cli(*args, **kw)
        finally:
            folder.chmod(0o755)
    if shutil.which("unshare") is None:
        pytest.skip("root without unshare: cannot make a read-only folder")
    cmd = " ".join(f"'{a}'" for a in [sys.executable, "-m", "cavmerge.cli", *map(str, args)])
    script = f"mount --bind '{folder}' '{folder}' && mount -o remount,bind,ro '{folder}' && exec {cmd}"
    p = subprocess.run(
        ["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    if "mount:" in p.stderr:
        pytest.skip(f"cannot mount read-only here: {p.stderr.strip()}")
    return p


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    base = tmp_path_factory.mktemp("fsweep")
    sweep = base / "s.toml"
    sweep.write_text(f'base = "{TINY.as_posix()}"\n[overrides]\ndemand.n_vehicles = 2\n[grid]\nseed = [0]\n')
    p = cli("sweep", sweep, "--out", base / "out", quiet=True)
    assert p.returncode == 0, p.stderr
    return sweep, base / "out"


def test_run_into_a_path_under_a_file_is_refused_before_the_run(tmp_path):
    (tmp_path / "somefile").write_text("x")
    assert_clean_error(cli("run", TINY, "--out", tmp_path / "somefile" / "sub"), "--out", "is a file")
    assert_clean_error(cli("run", TINY, "--out", tmp_path / "somefile"), "not a folder")


def test_run_into_a_read_only_folder_is_refused_before_the_run(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    assert_clean_error(read_only(ro, "run", TINY, "--out", ro / "sub"), "--out", "cannot write")
    assert list(ro.iterdir()) == []


def test_sweep_output_errors(finished_sweep, tmp_path):
    sweep, out = finished_sweep
    (tmp_path / "f").write_text("x")
    assert_clean_error(cli("sweep", sweep, "--out", tmp_path / "f" / "sub"), "is a file")
    ro = tmp_path / "ro"
    ro.mkdir()
    assert_clean_error(read_only(ro, "sweep", sweep, "--out", ro / "new"), "cannot write")
    before = (out / "sweep.json").read_text()
    assert_clean_error(read_only(out, "sweep", sweep, "--out", out, "--resume"), "cannot write")
    assert (out / "sweep.json").read_text() == before


@pytest.mark.slow
def test_table_and_plot_output_errors(finished_sweep, real_run, tmp_path):
    _, sweep_out = finished_sweep
    assert_clean_error(read_only(sweep_out, "table", sweep_out), "cannot write")
    assert not (sweep_out / "table.csv").exists()
    assert_clean_error(read_only(sweep_out, "plot", sweep_out), "cannot write")
    (tmp_path / "f").write_text("x")
    run_out = real_run["out"]
    assert_clean_error(cli("plot", run_out, "--out", tmp_path / "f" / "png"), "is a file")
    assert_clean_error(cli("plot", sweep_out, "--out", tmp_path / "f"), "not a folder")
    assert_clean_error(read_only(run_out, "plot", run_out), "cannot write")
    assert not list(run_out.glob("*.png"))


@pytest.mark.slow
def test_plot_time_outside_the_run_is_refused(real_run, tmp_path):
    for t in ("99999", "-5"):
        assert_clean_error(cli("plot", real_run["out"], "--time", t, "--out", tmp_path / "p"), "--time")
    assert not (tmp_path / "p").exists()


# --------------------------------------------------- the sweep's lock (item 3)
SWEEP = 'base = "{base}"\n[overrides]\ndemand.n_vehicles = 2\n[grid]\nseed = [0]\n'


@pytest.mark.slow
def test_a_sweep_killed_before_sweep_json_can_be_rerun_and_resumed(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(SWEEP.format(base=TINY.as_posix()))
    for flags in ((), ("--resume",)):
        out = tmp_path / f"out{len(flags)}"
        out.mkdir()
        (out / ".sweep.lock").write_text("")  # what a sweep killed in that window leaves
        (out / ".sweep.json.abc123.tmp").write_text("{")
        p = cli("sweep", sweep, "--out", out, *flags, quiet=True)
        assert p.returncode == 0, p.stderr
        assert "1 ok, 0 failed" in p.stdout and not list(out.glob(".*.tmp"))


def test_the_second_of_two_sweeps_is_told_another_is_writing(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(SWEEP.format(base=TINY.as_posix()))
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".sweep.lock", "w") as lock:  # the first sweep: locked, sweep.json not yet written
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_clean_error(cli("sweep", sweep, "--out", out), "another sweep is writing")


# ----------------------------------------------------------- cell ids (item 4)
def test_cell_ids_keep_the_minus_sign(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(
        f'base = "{TINY.as_posix()}"\n[grid]\nvehicle.a_min_mps2 = [-5.0, -4.0]\nvehicle.a_max_mps2 = [4.0]\n'
    )
    ids = [c.cell_id for c in load_sweep(sweep).cells]
    assert ids == ["a_min_mps2=-5.0__a_max_mps2=4.0", "a_min_mps2=-4.0__a_max_mps2=4.0"]
    sweep.write_text(f'base = "{TINY.as_posix()}"\n[grid]\nseed = [1, -1]\n')
    with pytest.raises(ConfigError, match=r"cell seed=-1: .*seed"):
        load_sweep(sweep)


# ------------------------------------------------------- strict types (item 6)
@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"mpc": {"jit": "yes"}}, "mpc.jit"),
        ({"mpc": {"jit": "off"}}, "mpc.jit"),
        ({"mpc": {"jit": 0}}, "mpc.jit"),
        ({"demand": {"n_vehicles": True}}, "demand.n_vehicles"),
        ({"demand": {"n_vehicles": 5.0}}, "demand.n_vehicles"),
        ({"demand": {"rate_main_vps": "0.3"}}, "demand.rate_main_vps"),
        ({"seed": True}, "seed"),
        ({"seed": 2**31}, "seed"),
        ({"name": "../../escaped"}, "name"),
        ({"name": "a/b"}, "name"),
        ({"name": ".."}, "name"),
    ],
)
def test_loose_types_and_path_names_are_refused(data, key):
    with pytest.raises(ConfigError, match="^" + re.escape(f"x.toml: {key}: ")):
        parse_scenario(data, "x.toml")


def test_integers_are_numbers_and_arrays_are_pairs():
    sc = parse_scenario({"demand": {"time_cap_s": 300}, "theta_bounds": {"gains": [0.1, 5]}, "name": "a-1.b"})
    assert sc.demand.time_cap_s == 300.0 and sc.theta_bounds.gains == (0.1, 5.0)


def test_an_escaping_name_is_refused_by_run(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text('name = "../../escaped"\n[demand]\nn_vehicles = 2\n')
    assert_clean_error(cli("run", scen, cwd=tmp_path), f"{scen}: name")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


# ------------------------------------------------------------ smaller (item 8)
def test_check_reads_the_arrivals_rows_as_run_does(tmp_path):
    (tmp_path / "arr.csv").write_text("time_s,road,v0_mps\n0.0,main,10\n1.0,sideways,10\n")
    scen = tmp_path / "s.toml"
    scen.write_text('[demand]\narrivals_csv = "arr.csv"\n')
    assert_clean_error(cli("check", scen), "arr.csv line 3", "road", "sideways")
    assert_clean_error(cli("run", scen, "--out", tmp_path / "out"), "arr.csv line 3")
    assert not (tmp_path / "out").exists()


def test_seed_out_of_sumos_range_and_a_folder_as_scenario(tmp_path):
    assert_clean_error(
        cli("run", TINY, "--seed", "2147483648", "--out", tmp_path / "o"), "--seed", "2147483647"
    )
    assert_clean_error(cli("run", TINY, "--seed", "-1", "--out", tmp_path / "o"), "--seed")
    assert_clean_error(cli("run", tmp_path, "--out", tmp_path / "o"), "is a folder")
    assert_clean_error(cli("check", tmp_path), "is a folder")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_summary_line_has_units(real_run, tmp_path):
    run_json = json.loads((real_run["out"] / "run.json").read_text())
    assert run_json["steps_csv"] is True
    p = cli("run", TINY, "--out", tmp_path / "units", quiet=True)  # not in real_run's cwd: its litter check
    assert p.returncode == 0, p.stderr
    for unit in (" s (mean±sample std)", " m²/s³", " mL", " steps", " ms median"):
        assert unit in p.stdout, p.stdout
