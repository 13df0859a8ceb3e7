"""A residual policy's reach κ (``residual_reach`` in the policy file): the ``rl``
controller runs the trained network with its actions a scaled to κ·a, i.e. the residual
map with ``residual_scale ** κ``; `write_reach` writes such a copy, and a file holding a
reach outside (0, 1] is refused with one line. On the shipped (residual) policy."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from cavmerge.config import Scenario
from cavmerge.controllers import ActionMap, VehicleView
from cavmerge.errors import ConfigError
from cavmerge.rl.controller import DEFAULT_POLICY, RLController, load_policy, write_reach
from cavmerge.rl.sac import DualRateSAC


def _views() -> list[VehicleView]:
    """Three CAVs: alone, closing on an i_p, and one with an i_c on the other road."""
    ego = np.array([0.0, 0.0, 0.0, 12.0])
    return [
        VehicleView(vid="a", road="main", x=ego, u_prev=np.zeros(2), ip=None, ic=None, ic_road=None, time_s=0.0),
        VehicleView(
            vid="b", road="main", x=ego, u_prev=np.zeros(2), ip=np.array([12.0, 0.0, 0.0, 8.0]), ic=None,
            ic_road=None, time_s=0.0, ip_rear=np.array([9.0, 0.0, 0.0, 8.0]),
        ),
        VehicleView(
            vid="c", road="merge", x=np.array([20.0, 0.0, 0.0, 14.0]), u_prev=np.array([0.5, 0.0]),
            ip=None, ic=np.array([25.0, 0.0, 0.0, 13.0]), ic_road="main", time_s=3.0, ic_d_mp_m=60.0,
        ),
    ]  # fmt: skip


def test_a_reach_copy_runs_the_same_network_with_the_residual_scaled(tmp_path: Path) -> None:
    sc = Scenario()
    # the shipped policy at its trained reach (it ships at a reach of its own)
    full = RLController(write_reach(DEFAULT_POLICY, tmp_path / "one.zip", 1.0), sc)
    assert full.trained.action_map == "residual" and full.trained.residual_reach == 1.0
    half = RLController(write_reach(DEFAULT_POLICY, tmp_path / "half.zip", 0.5), sc)
    t = half.trained
    assert (t.residual_reach, t.residual_scale) == (0.5, full.trained.residual_scale)
    views = _views()
    a = full.actions(views)
    np.testing.assert_array_equal(half.actions(views), a)  # the same network
    assert np.abs(a).max() > 0.05  # the policy moves θ here, so a change of reach shows
    want = ActionMap(sc, replace(t.actions, residual_scale=t.residual_scale**0.5)).thetas(views, a)
    assert half.thetas(views) == want
    assert half.thetas(views) != full.thetas(views)
    # the same θ as the full-reach map given κ·a (a clipped to [-1, 1] first, as the map does)
    got = [th.to_array() for th in full.action_map.thetas(views, 0.5 * np.clip(a, -1, 1))]
    np.testing.assert_allclose(got, [th.to_array() for th in want], rtol=1e-12)


@pytest.mark.parametrize("reach", [0.0, -0.5, 1.5, float("nan"), True, "0.5"])
def test_write_reach_refuses_a_reach_outside_zero_one(tmp_path: Path, reach: object) -> None:
    with pytest.raises(ConfigError, match=r"--reach must be a number in \(0, 1\]"):
        write_reach(DEFAULT_POLICY, tmp_path / "p.zip", reach)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_a_policy_file_with_a_bad_reach_is_refused_with_one_line(tmp_path: Path) -> None:
    model = DualRateSAC.load(DEFAULT_POLICY, device="cpu")
    model.action_settings = {**model.action_settings, "residual_reach": 2.0}
    bad = tmp_path / "bad.zip"
    model.save(bad)
    with pytest.raises(ConfigError, match=r"bad\.zip: residual_reach must be a number in \(0, 1\], got 2\.0"):
        load_policy(bad)


def test_a_fields_copy_moves_only_those_fields_and_refuses_others(tmp_path: Path) -> None:
    sc = Scenario()
    full = RLController(write_reach(DEFAULT_POLICY, tmp_path / "one.zip", 1.0), sc)
    moved = full.trained.residual_fields
    assert len(moved) >= 2  # the shipped policy moves several fields: narrowing them shows
    keep = moved[:1]
    narrow = RLController(write_reach(DEFAULT_POLICY, tmp_path / "n.zip", 1.0, keep), sc)
    assert narrow.trained.residual_fields == keep and narrow.trained.residual_reach == 1.0
    views = _views()
    a = full.actions(views)
    for got, all_fields, base in zip(
        narrow.thetas(views), full.thetas(views), full.action_map.thetas(views, np.zeros_like(a)), strict=True
    ):
        for name in moved:
            want = getattr(all_fields, name) if name in keep else getattr(base, name)
            assert getattr(got, name) == pytest.approx(want, rel=1e-12), name
    for bad in ([], ["w_nope"], ["alpha_speed"] if "alpha_speed" not in moved else ["w_ev"]):
        with pytest.raises(ConfigError, match="--fields must be a non-empty subset"):
            write_reach(DEFAULT_POLICY, tmp_path / "x.zip", 1.0, bad)
    assert not (tmp_path / "x.zip").exists()
