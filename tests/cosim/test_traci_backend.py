"""The TraCI backend (the `sumo` binary over a socket, the code path of `--gui`) gives the
CSVs of libsumo on the tiny scenario; the GUI needs TraCI."""

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cavmerge.cosim.bridge import SumoBridge, sumo_binary
from cavmerge.errors import ConfigError
from cavmerge.run.experiment import run_scenario

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "scenarios" / "tiny.toml"
TIMING = {"solve_ms", "solve_ms_median", "solve_ms_p95", "wall_s"}


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_traci_gives_the_csvs_of_libsumo(tmp_path):
    for backend in ("libsumo", "traci"):
        run_scenario(TINY, seed=5, out_dir=tmp_path / backend, steps=True, sumo_backend=backend)
    for name in ("vehicles.csv", "summary.csv", "steps.csv"):
        a, b = read(tmp_path / "libsumo" / name), read(tmp_path / "traci" / name)
        assert len(a) == len(b) > 0, name
        assert list(a[0]) == list(b[0])
        for x, y in zip(a, b, strict=True):
            assert {k: v for k, v in x.items() if k not in TIMING} == {
                k: v for k, v in y.items() if k not in TIMING
            }, name
    assert int(read(tmp_path / "traci" / "summary.csv")[0]["n_vehicles"]) == 6


def test_the_gui_needs_traci_and_the_binaries_ship(tmp_path):
    with pytest.raises(ConfigError, match="TraCI"):
        SumoBridge(backend="libsumo", gui=True)
    with pytest.raises(ConfigError, match="backend"):
        SumoBridge(backend="nope")  # type: ignore[arg-type]
    for gui in (False, True):
        assert Path(sumo_binary(gui)).is_file()
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(TINY), "--gui", "--sumo-backend", "libsumo",
         "--out", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2 and "--gui" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
    if sys.platform.startswith("linux"):  # no display: one line that names the way out, before any work
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
        p = subprocess.run(
            [sys.executable, "-m", "cavmerge.cli", "run", str(TINY), "--gui", "--out", str(tmp_path / "x")],
            capture_output=True, text=True, timeout=120, env=env,
        )  # fmt: skip
        assert p.returncode == 2 and "DISPLAY is not set" in p.stderr and "--animate" in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()


@pytest.mark.skipif(
    shutil.which("xvfb-run") is None, reason="needs Xvfb (apt-get install xvfb) for a display"
)
def test_gui_under_a_virtual_display_gives_the_csvs_of_libsumo(tmp_path):
    """`cavmerge run --gui`: sumo-gui on an Xvfb display, the CAVs driven and coloured over
    TraCI; the run folder is the headless one's."""
    cmd = [sys.executable, "-m", "cavmerge.cli", "run", str(TINY), "--steps", "--quiet", "--seed", "5"]
    p = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1280x800x24", *cmd, "--gui", "--out", str(tmp_path / "gui")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    subprocess.run([*cmd, "--out", str(tmp_path / "headless")], check=True, capture_output=True, timeout=300)
    for name in ("vehicles.csv", "steps.csv"):
        a, b = read(tmp_path / "headless" / name), read(tmp_path / "gui" / name)
        assert [{k: v for k, v in x.items() if k not in TIMING} for x in a] == [
            {k: v for k, v in y.items() if k not in TIMING} for y in b
        ]
    assert json.loads((tmp_path / "gui" / "run.json").read_text())["sumo_backend"] == "traci"
