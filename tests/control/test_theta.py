"""θ: named fields, bounds, the affine action map and the baseline presets (SPEC §6)."""

import numpy as np
import pytest

from cavmerge.control.theta import PRESETS, Theta, ThetaBounds, preset
from cavmerge.errors import ConfigError


def test_action_map_sends_minus_one_and_one_to_the_bounds():
    b = ThetaBounds()
    n = Theta.size()
    assert np.allclose(Theta.from_action(-np.ones(n)).to_array(), b.lower)
    assert np.allclose(Theta.from_action(np.ones(n)).to_array(), b.upper)
    assert Theta.from_action(np.ones(n)).alpha_rear == 5.0
    assert Theta.from_action(-np.ones(n)).w_accel == 1e-4


def test_action_map_round_trip_and_clipping():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, Theta.size())
    assert np.allclose(Theta.from_action(a).to_action(), a)
    assert Theta.from_action(np.full(Theta.size(), 7.0)) == Theta.from_action(np.ones(Theta.size()))


def test_bounds_overrides_and_validation():
    b = ThetaBounds(overrides=(("alpha_rear", 0.2, 2.0),))
    assert b.field_bounds("alpha_rear") == (0.2, 2.0)
    assert Theta.from_action(np.ones(Theta.size()), b).alpha_rear == 2.0
    with pytest.raises(ConfigError, match="unknown θ field"):
        ThetaBounds(overrides=(("nope", 0.1, 1.0),))
    with pytest.raises(ConfigError, match="gains"):
        ThetaBounds(gains=(1.0, 0.5))


def test_presets_match_the_paper_table():
    gains = {
        "conservative": 0.5,
        "moderately-conservative": 1.0,
        "moderately-aggressive": 3.0,
        "aggressive": 4.0,
    }
    for name, g in gains.items():
        th = preset(name)
        assert th.alpha_rear == th.alpha_merge == g
        assert th.alpha_speed == th.alpha1_left == th.alpha2_right == 1.0
        ThetaBounds().check(th)
    assert set(PRESETS) == set(gains)
    with pytest.raises(ConfigError, match="unknown baseline"):
        preset("reckless")


def test_groups():
    assert Theta.group("alpha_merge") == "c" and Theta.group("c_v") == "c"
    assert Theta.group("w_accel") == "o" and Theta.group("w_ev") == "e"
