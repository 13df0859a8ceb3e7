"""Scenario validation: every broken scenario exits 2 with one line and writes nothing."""

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Literal

import pytest
from pydantic import ValidationError

from cavmerge.config import Scenario, load_scenario, parse_scenario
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
    "CAV share above 1": ("[demand]\ncav_share = 1.5\n", "demand.cav_share: must be <= 1 (got 1.5)"),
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

    from cavmerge.study.sweep import load_sweep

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


# ---- each setting defined once: the control dataclasses are the scenario tables' source
def test_scenario_defaults_are_the_control_dataclasses_defaults():
    from cavmerge.control.barriers import BarrierParams
    from cavmerge.control.dynamics import VehicleLimits
    from cavmerge.control.geometry import MergeGeometry
    from cavmerge.control.mpc import MPCSettings
    from cavmerge.control.theta import ThetaBounds

    sc = Scenario()
    assert sc.limits() == VehicleLimits() and sc.barrier_params() == BarrierParams()
    assert sc.mpc_settings() == MPCSettings() and sc.theta_bounds_params() == ThetaBounds()
    assert sc.geometry_params() == MergeGeometry()
    # every field is a key of its table, but for the settings that are not scenario keys
    from cavmerge.config import MPC_INTERNAL

    tables = {"vehicle": VehicleLimits, "barriers": BarrierParams, "mpc": MPCSettings}
    for table, cls in tables.items():
        keys = set(type(getattr(sc, table)).model_fields)
        fields = {f.name for f in dataclasses.fields(cls)} - MPC_INTERNAL
        model = type(getattr(sc, table))
        assert fields <= keys and keys - fields == model._only_here, (table, keys ^ fields)


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("mpc", "horizon", 0),
        ("mpc", "dt_s", 1.5),
        ("vehicle", "a_min_mps2", 1.0),
        ("barriers", "delta_m", -1.0),
    ],
)
def test_a_range_is_the_dataclass_check_with_its_message(tmp_path, table, key, value):
    from cavmerge.control.barriers import BarrierParams
    from cavmerge.control.dynamics import VehicleLimits
    from cavmerge.control.mpc import MPCSettings

    cls = {"mpc": MPCSettings, "vehicle": VehicleLimits, "barriers": BarrierParams}[table]
    with pytest.raises(ConfigError) as direct:
        cls(**{key: value})
    f = tmp_path / "s.toml"
    f.write_text(f"[{table}]\n{key} = {value}\n")
    with pytest.raises(ConfigError) as loaded:
        load_scenario(f)
    assert str(loaded.value) == f"{f}: {direct.value}"


def test_a_new_dataclass_field_is_a_validated_key_by_itself():
    """The recipe "add a scenario key" for the core's tables: a field in the dataclass."""
    from cavmerge.config import one_line_error, settings_model

    @dataclasses.dataclass(frozen=True)
    class Knobs:
        gain_per_s: float = 2.0
        mode: Literal["a", "b"] = "a"

        def __post_init__(self):
            if not self.gain_per_s > 0:
                raise ConfigError(f"knobs.gain_per_s must be > 0 1/s, got {self.gain_per_s}")

    model = settings_model("Knobs", Knobs, "[knobs]", module=__name__)
    assert model().params() == Knobs() and model(gain_per_s=3).params() == Knobs(gain_per_s=3.0)
    for data, message in (
        ({"gain_per_s": -1.0}, "knobs.gain_per_s must be > 0 1/s, got -1.0"),
        ({"mode": "c"}, "mode: must be one of 'a', 'b' (got 'c')"),
        ({"gain_per_s": "2"}, "gain_per_s: must be a number (got '2')"),
        ({"gian_per_s": 1.0}, "gian_per_s: unknown key"),
    ):
        with pytest.raises(ValidationError) as exc:
            model.model_validate(data)
        assert one_line_error(exc.value) == message


def test_a_fifo_order_with_human_drivers_is_refused_naming_both_keys() -> None:
    """SUMO's human drivers keep their own order at MP: with them only ``sdf`` (the FIFO
    orders gave breaches and a collision at 0.57 veh/s per road, 64 % CAVs)."""
    for seq in ("fifo", "fifo_entry"):
        with pytest.raises(ConfigError, match=rf"sequencing = '{seq}' with demand.cav_share = 0.7 < 1"):
            parse_scenario({"sequencing": seq, "demand": {"cav_share": 0.7}}, "s.toml")
    assert parse_scenario({"sequencing": "sdf", "demand": {"cav_share": 0.7}}, "s.toml").sequencing == "sdf"
    assert parse_scenario({"sequencing": "fifo_entry"}, "s.toml").demand.cav_share == 1.0
