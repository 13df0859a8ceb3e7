"""The ``rl`` controller's θ fallback, a setting of the policy file (`write_fallback`): off
for a file that does not set it; on, the θ of the policy's zero action first, then the θ
oracle's candidates. The fallback's solves themselves: tests/cosim/test_theta_fallback.py."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from cavmerge.config import Scenario
from cavmerge.control.theta import FALLBACK_RANDOM, fallback_candidates, preset
from cavmerge.controllers import ScheduledController, VehicleView
from cavmerge.errors import ConfigError
from cavmerge.rl.controller import DEFAULT_POLICY, RLController, load_policy, write_fallback
from cavmerge.rl.sac import DualRateSAC


def _view() -> VehicleView:
    return VehicleView(
        vid="e", road="main", x=np.array([0.0, 0.0, 0.0, 12.0]), u_prev=np.zeros(2),
        ip=np.array([12.0, 0.0, 0.0, 8.0]), ic=None, ic_road=None, time_s=0.0,
        ip_rear=np.array([9.0, 0.0, 0.0, 8.0]),
    )  # fmt: skip


def test_the_fallback_is_off_unless_the_policy_file_sets_it(tmp_path: Path) -> None:
    sc = Scenario()
    # the shipped policy (the thirteenth rule's choice) runs with it
    assert load_policy(DEFAULT_POLICY).theta_fallback is True
    off = write_fallback(DEFAULT_POLICY, tmp_path / "off.zip", on=False)
    assert load_policy(off).theta_fallback is False and RLController(off, sc).fallback_thetas is None
    # a file that does not record the setting: off
    model = DualRateSAC.load(off, device="cpu")
    model.action_settings = {k: v for k, v in model.action_settings.items() if k != "theta_fallback"}
    model.save(tmp_path / "unset.zip")
    assert load_policy(tmp_path / "unset.zip").theta_fallback is False
    on = write_fallback(off, tmp_path / "on.zip")
    assert load_policy(on).theta_fallback is True
    ctrl = RLController(on, sc)
    view = _view()
    tried = ctrl.fallback_thetas(view)
    # the shipped policy is a residual on the gain schedule of base gain 0.35: its zero
    # action is that schedule
    base = replace(preset("conservative"), alpha_rear=0.35, alpha_merge=0.35)
    assert tried[0] == ScheduledController(sc, base).thetas([view])[0]
    assert tried[1:] == fallback_candidates(preset("conservative"), FALLBACK_RANDOM, sc.theta_bounds_params())
    # the policy's own θ is unchanged by the setting
    assert ctrl.thetas([view]) == RLController(off, sc).thetas([view])


def test_a_policy_file_with_a_theta_fallback_that_is_not_a_bool_is_refused(tmp_path: Path) -> None:
    model = DualRateSAC.load(DEFAULT_POLICY, device="cpu")
    model.action_settings = {**model.action_settings, "theta_fallback": "yes"}
    bad = tmp_path / "bad.zip"
    model.save(bad)
    with pytest.raises(ConfigError, match=r"bad.zip: theta_fallback must be true or false, got 'yes'"):
        load_policy(bad)


def test_cavmerge_policy_fallback_writes_the_copy_and_refuses_overwriting_its_source(
    tmp_path: Path, capsys
) -> None:
    from cavmerge import cli

    out = tmp_path / "fb.zip"
    assert cli.main(["policy", "fallback", str(DEFAULT_POLICY), "--out", str(out)]) == 0
    assert load_policy(out).theta_fallback is True
    assert cli.main(["policy", "fallback", str(out), "--out", str(tmp_path / "off.zip"), "--off"]) == 0
    assert load_policy(tmp_path / "off.zip").theta_fallback is False
    capsys.readouterr()
    assert cli.main(["policy", "fallback", str(out), "--out", str(out)]) == 2
    assert cli.main(["policy", "fallback", str(tmp_path / "none.zip"), "--out", str(tmp_path / "x.zip")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "the policy file itself" in err[0] and "policy file not found" in err[1], err
    assert not (tmp_path / "x.zip").exists() and load_policy(out).theta_fallback is True
