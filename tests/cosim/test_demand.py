"""Demand: SUMO's Poisson flows and explicit arrival tables, run through real SUMO (SPEC §3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from cavmerge.config import DemandConfig
from cavmerge.control.geometry import ROADS, MergeGeometry
from cavmerge.cosim.bridge import Departure, SumoBridge
from cavmerge.cosim.demand import (
    CAV_TYPE,
    HUMAN_TYPE,
    Arrival,
    PoissonDemand,
    load_arrivals_csv,
    poisson_routes_xml,
    write_arrival_routes,
    write_poisson_routes,
)
from cavmerge.cosim.network import SHAPE_STEP_M, build_network
from cavmerge.errors import ConfigError

HORIZON_S = 2000.0  # [s] long enough for ~600 gaps at 0.3 veh/s
DRAIN_S = 5.0  # [s] extra time for insertions due just before the end


def run_departures(
    bridge: SumoBridge, route_file: Path, seed: int, until_s: float, remove: bool = False
) -> list[Departure]:
    """All departures of a SUMO run until ``until_s``.

    SUMO drives every vehicle; with ``remove`` each one is taken out right after its
    departure, so traffic never blocks an insertion and every vehicle departs within a
    step or two of its due time (the arrival process is then observed completely).
    """
    bridge.start(build_network(MergeGeometry()), route_file, seed=seed, step_length=0.2)
    out: list[Departure] = []
    while bridge.time < until_s:
        bridge.step()
        out += bridge.departed()
        if remove:
            for d in bridge.departed():
                bridge.remove(d.vid)
    bridge.close()
    return out


def scheduled(deps: list[Departure], road: str) -> np.ndarray:
    return np.sort([d.scheduled_s for d in deps if d.road == road])


@pytest.mark.parametrize(
    ("rate_main", "rate_merge", "share", "seed"),
    [(0.3, 0.3, 0.5, 11), (0.6, 0.0, 1.0, 12)],
)
def test_poisson_arrivals_are_exponential(
    bridge: SumoBridge, tmp_path: Path, rate_main: float, rate_merge: float, share: float, seed: int
) -> None:
    demand = PoissonDemand(
        DemandConfig(rate_main_vps=rate_main, rate_merge_vps=rate_merge, cav_share=share), end_s=HORIZON_S
    )
    route = write_poisson_routes(tmp_path / "d.rou.xml", demand)
    deps = run_departures(bridge, route, seed, HORIZON_S + DRAIN_S, remove=True)
    for road in ROADS:
        times = scheduled(deps, road)
        rate = demand.rate(road)
        if rate == 0:
            assert times.size == 0, f"{road} has rate 0 but {times.size} vehicles"
            continue
        # SUMO draws the first gap from the flow's begin, too (memoryless process)
        gaps = np.diff(np.concatenate([[demand.begin_s], times]))
        n = gaps.size
        assert times[-1] < demand.end_s
        mean = 1.0 / rate
        # the mean of n exponential gaps has std mean/sqrt(n): allow 4 sigma (p ~ 6e-5)
        assert abs(gaps.mean() - mean) < 4.0 * mean / math.sqrt(n), (road, gaps.mean(), mean, n)
        ks = stats.kstest(gaps, "expon", args=(0.0, mean))
        assert ks.pvalue > 0.01, f"{road}: KS p = {ks.pvalue:.3g} (n={n}, mean gap {gaps.mean():.3f} s)"
        # CAV share: each arrival is a CAV with probability share (binomial, 4 sigma)
        cav = np.array([d.is_cav for d in deps if d.road == road])
        assert abs(cav.mean() - share) <= 4.0 * math.sqrt(share * (1 - share) / n) + 1e-12
        assert {d.type_id for d in deps if d.road == road} <= {CAV_TYPE, HUMAN_TYPE}
    # a departure happens at or shortly after its due time; table-only fields are absent
    assert all(0.0 <= d.depart_s - d.scheduled_s < 1.0 for d in deps)
    assert all(d.v0_mps is None and d.lateral_offset_m is None for d in deps)


def test_same_seed_same_arrivals(bridge: SumoBridge, tmp_path: Path) -> None:
    demand = PoissonDemand(DemandConfig(rate_main_vps=0.3, rate_merge_vps=0.2, cav_share=0.5), end_s=300.0)
    route = write_poisson_routes(tmp_path / "d.rou.xml", demand)

    def arrivals(seed: int) -> list[tuple[str, float, str]]:
        return [(d.road, d.scheduled_s, d.type_id) for d in run_departures(bridge, route, seed, 330.0)]

    first = arrivals(7)
    assert len(first) > 100
    assert arrivals(7) == first
    other = arrivals(8)
    assert other != first
    assert [t for _, t, _ in other] != [t for _, t, _ in first]


def test_number_cap_and_depart_position(bridge: SumoBridge, tmp_path: Path) -> None:
    demand = PoissonDemand(DemandConfig(rate_main_vps=1.0, rate_merge_vps=1.0), max_vehicles_per_road=4)
    geom = MergeGeometry()
    bridge.start(build_network(geom), write_poisson_routes(tmp_path / "d.rou.xml", demand), seed=3)
    deps: list[Departure] = []
    while bridge.time < 60.0:
        bridge.step()
        for d in bridge.departed():
            deps.append(d)
            x, y, psi, v = bridge.pose(d.vid)  # front bumper at the road's origin, lane centre
            assert math.hypot(x - geom.road(d.road).origin[0], y - geom.road(d.road).origin[1]) < 1e-6
            # SUMO's own heading is the direction of the first shape segment, a chord
            # whose direction is the tangent's half a segment further on
            assert psi == pytest.approx(geom.heading(d.road, SHAPE_STEP_M / 2.0), abs=1e-5)
            assert v == pytest.approx(demand.depart_speed_mps)
            assert bridge.edge(d.vid) == d.road
    assert sorted(d.road for d in deps) == ["main"] * 4 + ["merge"] * 4
    assert [d.vid for d in deps if d.road == "main"] == [f"main.{k}" for k in range(4)]


def test_zero_rate_road_has_no_flow() -> None:
    xml = poisson_routes_xml(PoissonDemand(DemandConfig(rate_main_vps=0.0, rate_merge_vps=0.2)))
    assert '<flow id="merge"' in xml and '<flow id="main"' not in xml
    assert 'period="exp(0.2)"' in xml


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"max_vehicles_per_road": 0}, "max_vehicles_per_road"),
        ({"begin_s": 10.0, "end_s": 5.0}, "begin_s < end_s"),
    ],
)
def test_bad_demand_is_refused(kwargs: dict, key: str) -> None:
    # the rates and the CAV share are [demand] keys, checked where they are declared
    # (config.DemandConfig; tests/test_config.py): only the flows' own settings here
    with pytest.raises(ConfigError, match=key):
        PoissonDemand(DemandConfig(), **kwargs)


def test_arrival_table_replayed_exactly(bridge: SumoBridge, tmp_path: Path) -> None:
    table = [
        Arrival(time_s=4.0, road="merge", v0_mps=12.5, lateral_offset_m=0.4, heading_offset_rad=-0.02),
        Arrival(time_s=1.3, road="main", v0_mps=8.0),
        Arrival(time_s=1.3, road="main", v0_mps=8.0, cav=False),  # same place and time: delayed
        Arrival(time_s=7.25, road="main", v0_mps=14.0, lateral_offset_m=-0.3),
    ]
    route = write_arrival_routes(tmp_path / "t.rou.xml", table)
    deps = {d.vid: d for d in run_departures(bridge, route, seed=1, until_s=30.0)}
    assert set(deps) == {"arr00000", "arr00001", "arr00002", "arr00003"}
    for i, arr in enumerate(table):
        d = deps[f"arr{i:05d}"]
        assert d.road == arr.road
        assert d.scheduled_s == pytest.approx(arr.time_s, abs=1e-9)
        assert d.v0_mps == arr.v0_mps
        assert d.lateral_offset_m == arr.lateral_offset_m
        assert d.heading_offset_rad == arr.heading_offset_rad
        assert d.is_cav == arr.cav and d.type_id == (CAV_TYPE if arr.cav else HUMAN_TYPE)
    # SUMO inserts at the first step at or after the due time
    assert deps["arr00000"].depart_s == pytest.approx(4.0)
    assert deps["arr00001"].depart_s == pytest.approx(1.4)
    assert deps["arr00002"].depart_s > deps["arr00001"].depart_s  # waited for space
    assert deps["arr00003"].depart_s == pytest.approx(7.4)


def test_arrival_table_too_fast_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="human top speed"):
        write_arrival_routes(tmp_path / "t.rou.xml", [Arrival(0.0, "main", 19.0, cav=False)])
    with pytest.raises(ConfigError, match="empty"):
        write_arrival_routes(tmp_path / "t.rou.xml", [])


def test_csv_loader(tmp_path: Path) -> None:
    path = tmp_path / "arrivals.csv"
    path.write_text(
        "# recorded traffic\n"
        "time_s, road, v0_mps, lateral_offset_m, heading_offset_rad\n"
        "0.0, main, 10.0, 0.5, 0.01\n"
        "\n"
        "2.5, merge, 12.0, , \n"
    )
    rows = load_arrivals_csv(path)
    assert rows == [
        Arrival(0.0, "main", 10.0, 0.5, 0.01),
        Arrival(2.5, "merge", 12.0, 0.0, 0.0),
    ]
    minimal = tmp_path / "minimal.csv"
    minimal.write_text("time_s,road,v0_mps,cav\n1,merge,9,0\n")
    assert load_arrivals_csv(minimal) == [Arrival(1.0, "merge", 9.0, cav=False)]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("time_s,road\n0,main\n", "missing column(s) v0_mps"),
        ("time_s,road,v0_mps,colour\n0,main,1,red\n", "unknown column(s) colour"),
        ("time_s,road,v0_mps\n0,main,10\n1,side,10\n", "line 3, column road"),
        ("time_s,road,v0_mps\n0,main,fast\n", "line 2, column v0_mps: 'fast'"),
        ("time_s,road,v0_mps\n-1,main,10\n", "line 2, column time_s"),
        ("time_s,road,v0_mps\n0,main,-3\n", "line 2, column v0_mps"),
        ("time_s,road,v0_mps,heading_offset_rad\n0,main,3,nan\n", "column heading_offset_rad"),
        ("time_s,road,v0_mps\n0,main,3,4\n", "line 2: 4 fields"),
        ("time_s,road,v0_mps\n", "no rows"),
        ("", "empty file"),
    ],
)
def test_bad_csv_names_row_and_column(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_arrivals_csv(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_csv(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read arrival table"):
        load_arrivals_csv(tmp_path / "nope.csv")
