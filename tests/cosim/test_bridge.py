"""The libsumo bridge, against real SUMO: pose override, speed/acceleration, fuel, lifecycle.

libsumo runs one simulation per process, so every test closes its bridge (fixture)
and the tests run one after the other in the same pytest process.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from xml.etree import ElementTree

import libsumo
import numpy as np
import pytest

from cavmerge.control.geometry import MergeGeometry, RoadName
from cavmerge.cosim.bridge import (
    SumoBridge,
    SumoError,
    psi_to_sumo_angle,
    sumo_angle_to_psi,
)
from cavmerge.cosim.demand import Arrival, write_arrival_routes
from cavmerge.cosim.network import build_network, netconvert_binary

DT = 0.2  # [s]
POS_TOL_M = 1e-6
HEADING_TOL_RAD = 1e-9


@pytest.fixture(scope="module")
def geom() -> MergeGeometry:
    return MergeGeometry()


def start(bridge: SumoBridge, geom: MergeGeometry, path: Path, table: list[Arrival], **kw: object) -> None:
    bridge.start(build_network(geom), write_arrival_routes(path / "t.rou.xml", table), seed=1, **kw)


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2.0 * math.pi) - math.pi)


def offset_pose(geom: MergeGeometry, road: RoadName, s: float, lat: float, dpsi: float) -> tuple:
    """Point ``lat`` metres left of the centreline at ``s`` with heading tangent + ``dpsi``."""
    x, y = geom.point(road, s)
    psi = geom.heading(road, s)
    return x - lat * math.sin(psi), y + lat * math.cos(psi), psi + dpsi


def accel_profile(k: int) -> float:
    """A test input [m/s^2]: speed up, brake, cruise, speed up (within SPEC §2 bounds)."""
    return (1.5, -2.5, 0.0, 0.8)[(k // 12) % 4]


def test_angle_conversion() -> None:
    assert psi_to_sumo_angle(math.pi) == pytest.approx(270.0)  # west
    assert psi_to_sumo_angle(math.pi / 2) == pytest.approx(0.0)  # north
    assert psi_to_sumo_angle(0.0) == pytest.approx(90.0)  # east
    for psi in np.linspace(0.0, 2 * math.pi, 13)[:-1]:
        assert sumo_angle_to_psi(psi_to_sumo_angle(psi)) == pytest.approx(psi, abs=1e-12)


def test_pose_speed_and_acceleration_are_the_written_ones(
    bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path
) -> None:
    """Drive one CAV on each road from its origin to the end of the exit, off-centre."""
    start(bridge, geom, tmp_path, [Arrival(0.0, "main", 10.0), Arrival(6.0, "merge", 10.0)])
    state: dict[str, list[float]] = {}  # vid -> [s [m], v [m/s], steps driven]
    roads: dict[str, RoadName] = {}
    targets: dict[str, tuple[float, ...]] = {}
    edges: dict[str, set[str]] = {}
    arrived: set[str] = set()
    pos_err = head_err = v_err = a_err = 0.0
    while bridge.time < 60.0 and (len(roads) < 2 or state):
        bridge.step()
        arrived |= set(bridge.arrived())
        assert not bridge.collisions()
        for vid, (x, y, psi, v, a) in targets.items():
            px, py, ppsi, pv = bridge.pose(vid)
            pos_err = max(pos_err, math.hypot(px - x, py - y))
            head_err = max(head_err, angle_diff(ppsi, psi))
            v_err = max(v_err, abs(pv - v))
            a_err = max(a_err, abs(bridge.acceleration(vid) - a))
            edges[vid].add(bridge.edge(vid))
            assert libsumo.vehicle.getRoute(vid) == (
                roads[vid],
                "exit",
            )  # mapped on its own route (keepRoute=3)
        for dep in bridge.departed():
            bridge.take_control(dep.vid, v_mps=9.0)  # the run's drawn v0 replaces the insertion speed
            assert bridge.pose(dep.vid)[3] == pytest.approx(9.0)
            roads[dep.vid], state[dep.vid], edges[dep.vid] = dep.road, [0.0, 9.0, 0], set()
        targets = {}
        for vid, (s, v, k) in list(state.items()):
            a = accel_profile(int(k))
            s, v = s + v * DT + 0.5 * a * DT * DT, v + a * DT
            if s > geom.total_length(roads[vid]) - 0.5:  # leaves the CZ in this step
                bridge.remove(vid)
                del state[vid]
                continue
            lat, dpsi = 1.2 * math.sin(0.3 * k), 0.08 * math.cos(0.2 * k)
            x, y, psi = offset_pose(geom, roads[vid], s, lat, dpsi)
            bridge.set_pose(vid, x, y, psi, v)
            state[vid] = [s, v, k + 1]
            targets[vid] = (x, y, psi, v, a)
    bridge.step()
    arrived |= set(bridge.arrived())
    assert sorted(roads.values()) == ["main", "merge"]
    assert arrived == set(roads)  # removed vehicles are reported as arrived after the next step
    assert pos_err <= POS_TOL_M, f"max position error {pos_err:.3g} m"
    assert head_err <= HEADING_TOL_RAD, f"max heading error {head_err:.3g} rad"
    assert v_err <= 1e-9 and a_err <= 1e-9, (v_err, a_err)
    for vid, seen in edges.items():  # the poses covered the arc and the exit
        assert {roads[vid], "exit"} <= seen, seen


def driving_cycle_fuel(tmp_path: Path, speeds: list[float], accels: list[float]) -> np.ndarray:
    """HBEFA4/default fuel rate [mg/s] per (v, a) from SUMO's emissionsDrivingCycle tool."""
    timeline = tmp_path / "cycle.csv"
    rows = enumerate(zip(speeds, accels, strict=True))
    timeline.write_text("".join(f"{k * DT!r};{v!r};{a!r}\n" for k, (v, a) in rows))
    out = tmp_path / "cycle_out.csv"
    exe = netconvert_binary().with_name("emissionsDrivingCycle")
    subprocess.run(
        [str(exe), "-t", str(timeline), "-e", "HBEFA4/default", "-o", str(out)],
        check=True,
        capture_output=True,
    )
    # columns: time;v;a;slope;CO;CO2;HC;PMx;NOx;fuel;electricity
    return np.array([float(line.split(";")[9]) for line in out.read_text().splitlines() if line])


def test_sumo_fuel_uses_our_speed_and_acceleration(
    bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path
) -> None:
    tripinfo = tmp_path / "tripinfo.xml"
    start(
        bridge, geom, tmp_path, [Arrival(0.0, "merge", 12.0)],
        tripinfo_file=tripinfo, extra_args=("--precision", "6"),
    )  # fmt: skip
    bridge.step()
    (dep,) = bridge.departed()
    vid = dep.vid
    bridge.take_control(vid, v_mps=7.0)
    s, v = 0.0, 7.0
    speeds, accels, rates = [], [], []
    k = 0
    while True:
        a = accel_profile(k)
        s, v = s + v * DT + 0.5 * a * DT * DT, v + a * DT
        if s > geom.total_length("merge") - 0.5:
            break
        x, y, psi = offset_pose(geom, "merge", s, 0.0, 0.0)
        bridge.set_pose(vid, x, y, psi, v)
        bridge.step()
        speeds.append(v)
        accels.append(a)
        rates.append(bridge.fuel_rate_mgps(vid))
        k += 1
    fuel = bridge.fuel_mg(vid)
    bridge.remove(vid)
    bridge.step()
    assert bridge.arrived() == [vid]
    assert bridge.fuel_mg(vid) == fuel  # kept after removal
    bridge.close()
    expected = driving_cycle_fuel(tmp_path, speeds, accels)
    # the tool prints 6 significant digits: relative agreement to 5e-6 (a 1 % error in
    # speed or acceleration would change the rate by far more)
    np.testing.assert_allclose(rates, expected, rtol=5e-6, atol=1e-9)
    assert fuel == pytest.approx(float(np.sum(expected)) * DT, rel=5e-6)
    assert min(rates) == 0.0 and max(rates) > 0.0  # braking steps cut fuel off, others burn
    trip = ElementTree.parse(tripinfo).getroot().find(f"tripinfo[@id='{vid}']")
    assert trip is not None, "no tripinfo for the removed vehicle"
    assert trip.get("vaporized") == ""  # removed as an arrival, not vaporised
    emissions = trip.find("emissions")
    assert emissions is not None
    assert float(emissions.get("fuel_abs", "nan")) == pytest.approx(fuel, abs=1e-3)  # the device agrees


def test_pose_past_the_end_of_the_exit_stays_on_it(
    bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path
) -> None:
    """keepRoute=3: a pose a few metres past the end of the exit (a CAV's pose at the end of
    the step it leaves the CZ in: at most v_max dt = 4 m) stays exact and on the exit's last
    lane position (SUMO lets ~5 m go off the network), with SUMO's fuel from
    the written speed; the vehicle does not arrive by itself, and its removal is its arrival
    (keepRoute=2 took it off the network: no lane, fuel 0)."""
    start(bridge, geom, tmp_path, [Arrival(0.0, "main", 10.0)])
    bridge.step()
    (dep,) = bridge.departed()
    bridge.take_control(dep.vid, v_mps=10.0)
    total, L = geom.total_length("main"), geom.road("main").arc_length_m
    s, past = 0.0, 0
    while s < total + 3.0:  # 10 m/s: 2 m a step, the last two poses 1.3 and 3.3 m past the end
        s += 2.0
        x, y = geom.point("main", s)
        bridge.set_pose(dep.vid, x, y, geom.heading("main", s), 10.0)
        bridge.step()
        assert bridge.arrived() == []
        px, py, _, pv = bridge.pose(dep.vid)
        assert math.hypot(px - x, py - y) <= POS_TOL_M and pv == pytest.approx(10.0)
        if s > L + 1.0:
            assert bridge.edge(dep.vid) == "exit"
            assert libsumo.vehicle.getLanePosition(dep.vid) == pytest.approx(min(s, total) - L, abs=1e-2)
            assert bridge.fuel_rate_mgps(dep.vid) > 0.0
        past += s > total
    assert past == 2
    bridge.remove(dep.vid)
    bridge.step()
    assert bridge.arrived() == [dep.vid]


def test_centre_reference(geom: MergeGeometry, tmp_path: Path) -> None:
    bridge = SumoBridge(reference="centre")
    try:
        start(bridge, geom, tmp_path, [Arrival(0.0, "merge", 10.0)])
        bridge.step()
        vid = bridge.departed()[0].vid
        bridge.take_control(vid)
        x, y, psi = offset_pose(geom, "merge", 30.0, 0.5, 0.1)
        bridge.set_pose(vid, x, y, psi, 10.0)
        bridge.step()
        px, py, ppsi, _ = bridge.pose(vid)
        assert math.hypot(px - x, py - y) < POS_TOL_M and angle_diff(ppsi, psi) < HEADING_TOL_RAD
        fx, fy = libsumo.vehicle.getPosition(vid)  # SUMO's own point is the front bumper
        half = 0.5 * libsumo.vehicle.getLength(vid)
        assert math.hypot(fx - (x + half * math.cos(psi)), fy - (y + half * math.sin(psi))) < POS_TOL_M
    finally:
        bridge.close()


def test_start_close_start_again_and_single_simulation_guard(
    bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path
) -> None:
    for run, road in enumerate(("main", "merge")):
        (tmp_path / str(run)).mkdir()
        start(bridge, geom, tmp_path / str(run), [Arrival(0.0, road, 10.0)])
        other = SumoBridge()
        with pytest.raises(SumoError, match="already running"):
            other.start(build_network(geom), tmp_path / str(run) / "t.rou.xml", seed=1)
        bridge.step()  # the first simulation is untouched by the refused start
        (dep,) = bridge.departed()
        assert dep.road == road and bridge.time == pytest.approx(0.0)
        bridge.take_control(dep.vid)
        x, y, psi = offset_pose(geom, road, 2.0, 0.0, 0.0)
        bridge.set_pose(dep.vid, x, y, psi, 10.0)  # a pending move just before close()
        bridge.close()
        bridge.close()  # idempotent
        assert not bridge.running
    with pytest.raises(SumoError, match="not running"):
        bridge.step()


def test_collisions_are_reported_and_not_acted_on(
    bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path
) -> None:
    start(bridge, geom, tmp_path, [Arrival(0.0, "main", 10.0), Arrival(0.0, "merge", 10.0)])
    bridge.step()
    leader, follower = (d.vid for d in sorted(bridge.departed(), key=lambda d: d.road))
    for vid in (leader, follower):
        bridge.take_control(vid)
    seen = []
    for k in range(5):  # the follower's front is 2 m behind the leader's front: bodies overlap
        xl = -5.0 - 2.0 * k
        bridge.set_pose(leader, xl, 0.0, math.pi, 10.0)
        bridge.set_pose(follower, xl + 2.0, 0.0, math.pi, 10.0)
        bridge.step()
        seen += bridge.collisions()
        for vid, x in ((leader, xl), (follower, xl + 2.0)):  # still there, where we put them
            px, py, _, pv = bridge.pose(vid)
            assert math.hypot(px - x, py) < POS_TOL_M and pv == pytest.approx(10.0)
    assert seen, "SUMO reported no collision for overlapping vehicles"
    assert {(c.collider, c.victim) for c in seen} == {(follower, leader)}
    assert all(c.lane == "exit_0" for c in seen)
    assert set(bridge.vehicle_ids()) == {leader, follower}
    assert not bridge.arrived()


def test_errors_are_actionable(bridge: SumoBridge, geom: MergeGeometry, tmp_path: Path) -> None:
    with pytest.raises(Exception, match="route file not found"):
        bridge.start(build_network(geom), tmp_path / "missing.rou.xml", seed=1)
    start(bridge, geom, tmp_path, [Arrival(0.0, "main", 10.0)])
    bridge.step()
    vid = bridge.departed()[0].vid
    with pytest.raises(SumoError, match="take_control"):
        bridge.set_pose(vid, 0.0, 0.0, math.pi, 1.0)
    with pytest.raises(SumoError, match="not in the network"):
        bridge.pose("ghost")
