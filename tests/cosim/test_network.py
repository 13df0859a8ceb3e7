"""The generated SUMO network follows the analytic centrelines over the whole CZ (SPEC §1)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import sumolib

from cavmerge.control.geometry import ROADS, Arc, MergeGeometry, RoadName
from cavmerge.cosim import network
from cavmerge.cosim.network import build_network, check_repo_net, network_hash, route_edges

SHAPE_TOL_M = 0.05  # [m] SPEC §1


def _segment_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 2) to the polyline (m, 2) [m]."""
    a = poly[:-1][None, :, :]
    ab = (poly[1:] - poly[:-1])[None, :, :]
    ap = points[:, None, :] - a
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


def route_polyline(net: sumolib.net.Net, road: RoadName) -> np.ndarray:
    """Lane shapes along the route, approach lane + internal junction lane(s) + exit lane."""
    approach, exit_edge = route_edges(road)
    lane = net.getEdge(approach).getLanes()[0]
    conns = [c for c in lane.getOutgoing() if c.getToLane().getEdge().getID() == exit_edge]
    assert len(conns) == 1, f"{approach} must connect to {exit_edge} exactly once"
    pieces = [lane.getShape()]
    via = conns[0].getViaLaneID()
    while via:  # internal lanes, possibly split in several pieces
        internal = net.getLane(via)
        pieces.append(internal.getShape())
        nxt = internal.getOutgoing()
        via = nxt[0].getViaLaneID() if nxt else ""
    pieces.append(net.getEdge(exit_edge).getLanes()[0].getShape())
    for prev, cur in itertools.pairwise(pieces):
        gap = np.hypot(prev[-1][0] - cur[0][0], prev[-1][1] - cur[0][1])
        assert gap < 1e-6, f"lane pieces of route {road} are not contiguous (gap {gap} m)"
    return np.array([p for piece in pieces for p in piece], dtype=float)


def shape_error(geom: MergeGeometry, net_file: Path, road: RoadName) -> float:
    """Two-sided (Hausdorff) distance between SUMO's route polyline and the centreline [m]."""
    net = sumolib.net.readNet(str(net_file), withInternal=True)
    poly = route_polyline(net, road)
    total = geom.total_length(road)
    analytic = np.array([geom.point(road, s) for s in np.linspace(0.0, total, int(total / 0.05) + 1)])
    sumo_to_analytic = _segment_distance(poly, analytic).max()
    analytic_to_sumo = _segment_distance(analytic, poly).max()
    # the route covers the whole control zone: origin to the end of the exit
    assert np.linalg.norm(poly[0] - analytic[0]) < SHAPE_TOL_M
    assert np.linalg.norm(poly[-1] - analytic[-1]) < SHAPE_TOL_M
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
    assert length == pytest.approx(total, abs=SHAPE_TOL_M)
    return float(max(sumo_to_analytic, analytic_to_sumo))


def test_route_edges() -> None:
    assert route_edges("main") == ["main", "exit"]
    assert route_edges("merge") == ["merge", "exit"]


COMMITTED_NET = network.REPO_NET_DIR / network.NET_FILE


@pytest.mark.parametrize("road", ROADS)
def test_committed_net_matches_centreline(road: RoadName) -> None:
    geom = MergeGeometry()
    err = shape_error(geom, COMMITTED_NET, road)
    assert err < SHAPE_TOL_M, f"{road}: max shape error {err:.4f} m"


def test_committed_net_layout() -> None:
    geom = MergeGeometry()
    assert build_network(geom) == COMMITTED_NET  # a current sumo_net/ is used as it is
    net = sumolib.net.readNet(str(COMMITTED_NET), withInternal=True)
    assert tuple(net.getLocationOffset()) == (0.0, 0.0)  # --offset.disable-normalization
    for edge_id in network.EDGE_IDS:
        edge = net.getEdge(edge_id)
        assert len(edge.getLanes()) == 1
        assert edge.getLanes()[0].getWidth() == pytest.approx(geom.lane_width_m)
    assert net.getEdge("main").getToNode().getID() == network.JUNCTION_ID
    assert net.getEdge("merge").getToNode().getID() == network.JUNCTION_ID
    assert net.getEdge("exit").getFromNode().getID() == network.JUNCTION_ID
    record = json.loads((network.REPO_NET_DIR / network.PARAMS_FILE).read_text())
    assert record["hash"] == network_hash(geom)  # the committed net is the generated one


def _snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    return {f.name: (f.stat().st_mtime_ns, f.read_bytes()) for f in sorted(folder.iterdir())}


def test_committed_net_is_the_generator_output() -> None:
    """sumo_net/ holds exactly what the generator writes (checked, never rewritten)."""
    before = _snapshot(network.REPO_NET_DIR)
    assert check_repo_net() == []
    assert _snapshot(network.REPO_NET_DIR) == before


def test_a_hand_edited_net_is_reported(tmp_path: Path) -> None:
    copy = tmp_path / "sumo_net"
    copy.mkdir()
    for name in (network.NODES_FILE, network.EDGES_FILE, network.NET_FILE, network.PARAMS_FILE):
        (copy / name).write_bytes((network.REPO_NET_DIR / name).read_bytes())
    assert check_repo_net(copy) == []
    edges = copy / network.EDGES_FILE
    edges.write_text(edges.read_text().replace('priority="1"', 'priority="3"'))
    (copy / network.NET_FILE).write_text((copy / network.NET_FILE).read_text() + "<!-- edit -->\n")
    problems = check_repo_net(copy)
    assert [p.split(": ")[0] for p in problems] == [str(edges), str(copy / network.NET_FILE)]


def test_a_stale_committed_net_is_caught_and_not_rewritten(tmp_path: Path, monkeypatch) -> None:
    """With the generator changed, the check fails and build_network leaves sumo_net/ alone."""
    before = _snapshot(network.REPO_NET_DIR)
    monkeypatch.setattr(network, "GENERATOR_VERSION", network.GENERATOR_VERSION + 1)
    problems = check_repo_net()
    assert problems and "hash" in problems[0] and network.PARAMS_FILE in problems[0]
    geom = MergeGeometry()
    net_file = build_network(geom, cache_dir=tmp_path)  # the stale one is not used
    assert net_file == tmp_path / network_hash(geom) / network.NET_FILE
    record = json.loads((net_file.parent / network.PARAMS_FILE).read_text())
    assert record["params"]["generator_version"] == network.GENERATOR_VERSION
    assert _snapshot(network.REPO_NET_DIR) == before


def test_check_command_exit_status(capsys, monkeypatch) -> None:
    assert network.main(["--check"]) == 0
    assert "generator's output" in capsys.readouterr().out
    monkeypatch.setattr(network, "GENERATOR_VERSION", network.GENERATOR_VERSION + 1)
    assert network.main(["--check"]) == 1
    assert "stale" in capsys.readouterr().out


def test_other_geometry_gets_its_own_cached_net(tmp_path: Path) -> None:
    geom = MergeGeometry(
        main=Arc(radius_m=600.0, arc_length_m=80.0),
        merge=Arc(radius_m=60.0, arc_length_m=70.0),
        exit_length_m=25.0,
        lane_width_m=3.5,
    )
    net_file = build_network(geom, cache_dir=tmp_path)
    assert net_file == tmp_path / network_hash(geom) / network.NET_FILE
    assert network_hash(geom) != network_hash(MergeGeometry())
    for road in ROADS:
        err = shape_error(geom, net_file, road)
        assert err < SHAPE_TOL_M, f"{road}: max shape error {err:.4f} m"
    net = sumolib.net.readNet(str(net_file))
    assert net.getEdge("exit").getLanes()[0].getWidth() == pytest.approx(3.5)
    mtime = net_file.stat().st_mtime_ns
    assert build_network(geom, cache_dir=tmp_path) == net_file  # cache hit: not rebuilt
    assert net_file.stat().st_mtime_ns == mtime
    assert not [p for p in net_file.parent.iterdir() if p.name.startswith(".build-")]


def test_stale_cache_is_rebuilt(tmp_path: Path) -> None:
    geom = MergeGeometry(exit_length_m=30.0)
    net_file = build_network(geom, cache_dir=tmp_path)
    params = net_file.parent / network.PARAMS_FILE
    params.write_text(json.dumps({"hash": "stale"}))
    assert build_network(geom, cache_dir=tmp_path) == net_file
    assert json.loads(params.read_text())["hash"] == network_hash(geom)
