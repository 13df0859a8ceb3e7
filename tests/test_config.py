"""Scenario validation: every broken scenario exits 2 with one line and writes nothing."""

import subprocess
import sys
from pathlib import Path

import pytest

from cavmerge.config import Scenario, load_scenario
from cavmerge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_scenarios_validate():
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    assert paper.demand.n_vehicles == 50
    assert paper.demand.rate_main_vps == paper.demand.rate_merge_vps == 0.3
    assert paper.geometry_params().merge.radius_m == 100.0
    tiny = load_scenario(ROOT / "scenarios" / "tiny.toml")
    assert tiny.demand.n_vehicles < 10


def test_paths_resolve_relative_to_the_scenario_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "arr.csv").write_text("time_s,road,v0_mps\n0.0,main,10\n")
    f = tmp_path / "sub" / "s.toml"
    f.write_text('[demand]\narrivals_csv = "arr.csv"\n')
    sc = load_scenario(f)
    assert sc.demand.arrivals_csv == (tmp_path / "sub" / "arr.csv").resolve()


def test_overrides_are_validated(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("")
    assert load_scenario(f, {"demand.rate_main_vps": 0.1}).demand.rate_main_vps == 0.1
    with pytest.raises(ConfigError, match="rate_main_vps"):
        load_scenario(f, {"demand.rate_main_vps": -0.1})


BROKEN = {
    "unknown key": ("[demand]\nrate_mian_vps = 0.3\n", "demand.rate_mian_vps: unknown key"),
    "unknown top-level table": ("[demandd]\nx = 1\n", "demandd: unknown key"),
    "negative rate": ("[demand]\nrate_main_vps = -1.0\n", "demand.rate_main_vps"),
    "both rates zero": ("[demand]\nrate_main_vps = 0.0\nrate_merge_vps = 0.0\n", "must be > 0"),
    "wrong type": ('[demand]\nn_vehicles = "fifty"\n', "demand.n_vehicles"),
    "N = 0": ("[demand]\nn_vehicles = 0\n", "demand.n_vehicles"),
    "missing file": ('[demand]\narrivals_csv = "nowhere.csv"\n', "file not found"),
    "equal radii": ("[geometry.merge]\nradius_m = 1000.0\narc_length_m = 50.0\n", "must differ"),
    "arc too long": ("[geometry.merge]\nradius_m = 100.0\narc_length_m = 400.0\n", "pi/2"),
    "lane wider than radius": ("[geometry]\nlane_width_m = 300.0\n", "radius_m"),
    "v0 range inverted": ("[demand]\nv0_min_mps = 12.0\nv0_max_mps = 6.0\n", "v0_min_mps"),
    "bad sequencing": ('sequencing = "lifo"\n', "sequencing"),
    "bad class-K": ('[barriers]\nclass_k = "sigmoid"\n', "class_k"),
    "not TOML": ("[demand\n", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_scenario_is_refused_by_the_loader(tmp_path, case):
    text, needle = BROKEN[case]
    f = tmp_path / "broken.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(f)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg


@pytest.mark.parametrize(
    "case", ["unknown key", "negative rate", "missing file", "wrong type", "N = 0", "equal radii"]
)
def test_broken_scenario_through_the_cli_exits_2_and_writes_nothing(tmp_path, case):
    text, needle = BROKEN[case]
    f = tmp_path / "broken.toml"
    f.write_text(text)
    out = tmp_path / "out"
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(f), "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in p.stderr
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["broken.toml"]


def test_bad_cli_arguments_exit_2(tmp_path):
    for args, needle in (
        (["run", str(ROOT / "scenarios" / "tiny.toml"), "--controller", "nope"], "unknown controller"),
        (["run", str(ROOT / "scenarios" / "tiny.toml"), "--seed", "-1"], "--seed"),
        (["run", str(ROOT / "scenarios" / "missing.toml")], "not found"),
        (["run"], "scenario"),
    ):
        p = subprocess.run(
            [sys.executable, "-m", "cavmerge.cli", *args],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert p.returncode == 2, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and needle in p.stderr, p.stderr
    assert list(tmp_path.iterdir()) == []


def test_every_shipped_scenario_and_sweep_file_is_valid():
    import tomllib

    from cavmerge.sweep import load_sweep

    files = sorted((ROOT / "scenarios").rglob("*.toml"))
    assert len(files) >= 10
    for f in files:
        data = tomllib.loads(f.read_text())
        if "grid" in data:
            assert load_sweep(f).cells, f.name
        else:
            load_scenario(f)
    # the default protocol, in the code and stated in the paper scenario
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    default = Scenario()
    for sc in (paper, default):
        assert (sc.entry.mode, sc.sequencing, sc.mpc.state_barriers) == ("admission", "fifo_entry", "inside")
    # the old open-entry protocol differs from it only in those three keys (and the name)
    old = load_scenario(ROOT / "scenarios" / "open" / "paper.toml")
    assert (old.entry.mode, old.sequencing, old.mpc.state_barriers) == ("open", "fifo", "always")
    same = {"name": paper.name, "entry": paper.entry, "sequencing": paper.sequencing, "mpc": paper.mpc}
    assert old.model_copy(update=same) == paper
    inside = load_scenario(ROOT / "scenarios" / "open" / "paper_inside.toml")
    assert inside.mpc.state_barriers == "inside"
    assert inside.model_copy(update={"name": old.name, "mpc": old.mpc}) == old
    entry = load_scenario(ROOT / "scenarios" / "open" / "paper_entry_inside.toml")
    assert entry.sequencing == "fifo_entry" and entry.mpc == inside.mpc
    assert entry.model_copy(update={"name": old.name, "mpc": old.mpc, "sequencing": "fifo"}) == old
