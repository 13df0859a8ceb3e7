"""`cavmerge run --sumo-output` and ``[sumo] outputs``: SUMO's own XML in the run folder,
read back with sumolib and held against vehicles.csv (README "SUMO outputs").

What SUMO writes and how it relates to cavmerge's own numbers (the documented differences):

* tripinfo: a vehicle the entry protocol sent back to wait (inserted, then removed again
  before admission) has a short trip of its own (``vaporized="traci"``, route length 0);
  its real trip is the last one, which ends at the exit. Its ``depart`` is vehicles.csv's
  ``depart_time_s``; its ``arrival`` is the removal, 1 or 2 steps after the exit that
  cavmerge interpolates within a step (``exit_time_s``); ``fuel_abs`` is vehicles.csv's
  ``fuel_sumo_mg`` plus the step the vehicle leaves the CZ in (which ``fuel_sumo_mg`` does
  not count, for a CAV as for a human driver) and the one step SUMO adds at the removal;
* emission: per step and vehicle the fuel rate [mg/s] of the pinned emission class; the
  rates × dt of the steps after the departure step and before the exit sum to
  ``fuel_sumo_mg``;
* fcd: a pose per step from the departure to the last step before the removal.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd
import pytest

sumolib = pytest.importorskip("sumolib")

ROOT = Path(__file__).resolve().parents[1]
DT = 0.2  # tiny's mpc.dt_s = SUMO's step [s]
XML_ROUNDING = 0.005  # SUMO writes times and amounts with 2 decimals
KINDS = {"fcd": "sumo_fcd.xml", "tripinfo": "sumo_tripinfo.xml", "emission": "sumo_emission.xml"}


def cavmerge(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", *map(str, args)],
        capture_output=True, text=True, timeout=600, cwd=cwd,
    )  # fmt: skip


def _scratch_left() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob("cavmerge_sumo_*")}


@pytest.fixture(scope="module")
def run_with_outputs(tmp_path_factory):
    base = tmp_path_factory.mktemp("sumo_out")
    before = _scratch_left()
    p = cavmerge(
        "run", "tiny", "--sumo-output", "fcd,tripinfo,emission", "--out", base / "run", "--quiet", cwd=base
    )
    assert p.returncode == 0, p.stderr
    assert _scratch_left() <= before, "the run left its SUMO scratch folder in the temp dir"
    return base / "run"


def _final_trips(path: Path) -> dict[str, object]:
    """Each vehicle's last trip (the one that left by the exit), by id."""
    trips = {}
    for t in sumolib.xml.parse(str(path), "tripinfo"):
        if t.arrivalLane.startswith("exit"):
            trips[t.id] = t
    return trips


def _per_vehicle(path: Path, element: str, value: str | None) -> dict[str, list[tuple[float, float]]]:
    """``{vehicle: [(time, float(value) or 0), ...]}`` of an fcd or emission output."""
    out: dict[str, list[tuple[float, float]]] = {}
    for ts in sumolib.xml.parse(str(path), "timestep"):
        for veh in ts.getChild(element) if ts.hasChild(element) else []:
            out.setdefault(veh.id, []).append((float(ts.time), float(getattr(veh, value)) if value else 0.0))
    return out


def test_sumo_outputs_are_written_and_recorded(run_with_outputs):
    run = run_with_outputs
    meta = json.loads((run / "run.json").read_text())
    assert meta["sumo_outputs"] == KINDS
    assert meta["sumo_emission_class"] == "HBEFA4/PC_petrol_Euro-4"
    assert meta["scenario"]["sumo"]["outputs"] == list(KINDS)
    for name in KINDS.values():
        assert (run / name).stat().st_size > 0
    # the class SUMO used is the pinned one, for every vehicle and step
    classes = {
        veh.eclass
        for ts in sumolib.xml.parse(str(run / "sumo_emission.xml"), "timestep")
        for veh in (ts.getChild("vehicle") if ts.hasChild("vehicle") else [])
    }
    assert classes == {meta["sumo_emission_class"]}


def test_sumo_outputs_agree_with_vehicles_csv(run_with_outputs):
    run = run_with_outputs
    vehicles = pd.read_csv(run / "vehicles.csv").set_index("vehicle_id")
    done = vehicles[vehicles["exit_time_s"].map(math.isfinite) & (vehicles["is_cav"] == 1)]
    assert len(done) >= 3, "too few vehicles left the CZ to compare"
    trips = _final_trips(run / "sumo_tripinfo.xml")
    fuel_rates = _per_vehicle(run / "sumo_emission.xml", "vehicle", "fuel")
    poses = _per_vehicle(run / "sumo_fcd.xml", "vehicle", None)
    assert set(done.index) <= set(trips)
    for vid, row in done.iterrows():
        t = trips[vid]
        depart, arrival = float(t.depart), float(t.arrival)
        # times: the same departure; SUMO's arrival is the removal, 1-2 steps after the exit
        assert depart == pytest.approx(row.depart_time_s, abs=XML_ROUNDING), vid
        assert 0 < arrival - row.exit_time_s <= 2 * DT + XML_ROUNDING, vid
        assert float(t.duration) == pytest.approx(arrival - depart, abs=2 * XML_ROUNDING)
        in_sumo = row.travel_time_s - (row.depart_time_s - row.arrival_time_s)  # exit - depart
        assert 0 < float(t.duration) - in_sumo <= 2 * DT + 2 * XML_ROUNDING, vid
        # fuel: the emission output's rates x dt after the departure step and up to the step
        # it leaves the CZ in (a rate is SUMO's at the end of its step) are fuel_sumo_mg ...
        steps = [(time, rate) for time, rate in fuel_rates[vid] if depart + 1e-9 < time < row.exit_time_s]
        assert steps, vid
        assert sum(rate * DT for _, rate in steps) == pytest.approx(
            row.fuel_sumo_mg, abs=len(steps) * XML_ROUNDING * DT + 0.01
        ), vid
        # ... and SUMO did burn fuel in that step, which tripinfo's total adds, with the one
        # step SUMO counts at the removal
        later = [rate for time, rate in fuel_rates[vid] if time > row.exit_time_s]
        assert later and later[0] > 0, (vid, later)
        extra = float(t.emissions[0].fuel_abs) - row.fuel_sumo_mg
        assert (
            later[0] * DT - XML_ROUNDING <= extra <= 2 * max(rate for _, rate in steps) * DT + XML_ROUNDING
        ), (
            vid,
            extra,
        )
        # fcd: a pose from the departure to the step of (or just after) the exit
        times = [time for time, _ in poses[vid] if time >= depart - 1e-9]
        assert times[0] == pytest.approx(depart, abs=XML_ROUNDING)
        assert row.exit_time_s - XML_ROUNDING <= times[-1] <= row.exit_time_s + DT + XML_ROUNDING, vid


def test_scenario_key_and_the_flag_that_replaces_it(tmp_path):
    text = (ROOT / "scenarios" / "tiny.toml").read_text()
    sc = tmp_path / "tiny_trips.toml"
    sc.write_text(text + '\n[sumo]\noutputs = ["tripinfo"]\n')
    p = cavmerge("run", sc, "--out", tmp_path / "a", "--quiet", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert {f.name for f in (tmp_path / "a").glob("sumo_*")} == {"sumo_tripinfo.xml"}
    # the same folder again without them: the new run's folder holds no SUMO file of the old one
    p = cavmerge("run", sc, "--sumo-output", "", "--out", tmp_path / "a", "--quiet", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert not list((tmp_path / "a").glob("sumo_*"))
    assert json.loads((tmp_path / "a" / "run.json").read_text())["sumo_outputs"] == {}


@pytest.mark.parametrize(
    ("where", "value"),
    [("flag", "fcd,nope"), ("flag", "fcd,fcd"), ("file", '["fcd", "fcd"]'), ("file", '"fcd"')],
)
def test_bad_outputs_are_one_line_exit_2_and_write_nothing(tmp_path, where, value):
    args = ["run", "tiny", "--out", tmp_path / "run", "--quiet"]
    if where == "flag":
        args += ["--sumo-output", value]
    else:
        sc = tmp_path / "bad.toml"
        sc.write_text((ROOT / "scenarios" / "tiny.toml").read_text() + f"\n[sumo]\noutputs = {value}\n")
        args[1] = sc
    p = cavmerge(*args, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "sumo" in p.stderr.lower(), p.stderr
    assert not (tmp_path / "run").exists()
