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


def test_from_residual_multiplies_each_field_and_clips_to_the_bounds() -> None:
    base = preset("conservative")  # gains 0.5 (rear, merge), 1 elsewhere; weights 0.1 / 1
    bounds = ThetaBounds()  # gains [0.1, 5], weights [1e-4, 1]
    assert Theta.from_residual(np.zeros(13), base, 4.0, bounds) == base
    up = Theta.from_residual(np.ones(13), base, 4.0, bounds)
    assert up.alpha_rear == pytest.approx(2.0) and up.alpha_speed == pytest.approx(4.0)
    assert up.w_accel == pytest.approx(0.4) and up.w_epsi == pytest.approx(1.0)  # 4 -> clipped at 1
    down = Theta.from_residual(-np.ones(13), base, 4.0, bounds)
    assert down.alpha_rear == pytest.approx(0.125) and down.c_v == pytest.approx(0.25)
    assert down.w_accel == pytest.approx(0.025) and down.w_epsi == pytest.approx(0.25)
    half = np.zeros(13)
    half[0] = 0.5  # sqrt(4) = 2
    assert Theta.from_residual(half, base, 4.0, bounds).alpha_rear == pytest.approx(1.0)
    # actions beyond [-1, 1] are clipped first, like the affine map's
    assert Theta.from_residual(np.full(13, 7.0), base, 4.0, bounds) == up
    with pytest.raises(ValueError, match="scale"):
        Theta.from_residual(np.zeros(13), base, 1.0, bounds)


def test_residual_fields_move_only_the_fields_named() -> None:
    base = preset("conservative")
    moved = Theta.from_residual(np.ones(13), base, 4.0, ThetaBounds(), fields=("c_v", "w_accel"))
    assert moved.c_v == pytest.approx(4.0) and moved.w_accel == pytest.approx(0.4)
    others = {k: v for k, v in moved.as_dict().items() if k not in ("c_v", "w_accel")}
    assert others == {k: v for k, v in base.as_dict().items() if k not in ("c_v", "w_accel")}
    down = Theta.from_residual(-np.ones(13), base, 4.0, ThetaBounds(), fields=("alpha_rear", "c_v"))
    assert down.alpha_rear == pytest.approx(base.alpha_rear / 4) and down.c_v == pytest.approx(0.25)
    assert down.alpha_merge == base.alpha_merge
    with pytest.raises(ConfigError, match="alpha_nope"):
        Theta.from_residual(np.zeros(13), base, 4.0, ThetaBounds(), fields=("alpha_nope",))
    with pytest.raises(ValueError, match="13 values, got 12"):
        Theta.from_residual(np.zeros(12), base, 4.0)


def test_field_mask_marks_the_named_fields_in_action_order() -> None:
    mask = Theta.field_mask(("c_v", "alpha_rear"))
    assert mask.dtype == bool and mask.shape == (13,)
    assert list(np.flatnonzero(mask)) == [0, 7]  # alpha_rear first, c_v eighth
    assert not Theta.field_mask(()).any()
    with pytest.raises(ConfigError, match=r"unknown θ field\(s\) a_nope, b_nope; fields: \('alpha_rear'"):
        Theta.field_mask(("b_nope", "c_v", "a_nope"))


def test_from_residual_scales_near_one_other_bounds_and_both_clips() -> None:
    base = preset("conservative")  # alpha_rear 0.5, alpha_speed 1, c_v 1, w_accel 0.1
    # any finite scale > 1 is valid, also below 2 (config r: 1.6): 0.5 * 1.5 = 0.75
    assert Theta.from_residual(np.ones(13), base, 1.5).alpha_rear == pytest.approx(0.75)
    # no bounds: the default ones (gains up to 5); given bounds: those (gains up to 3)
    assert Theta.from_residual(np.ones(13), base, 4.0).alpha_speed == pytest.approx(4.0)
    tight = ThetaBounds(gains=(0.1, 3.0))
    assert Theta.from_residual(np.ones(13), base, 4.0, tight).alpha_speed == 3.0
    # actions below -1 are clipped to -1 first: c_v = 1 / 4, not 4 ** -7 (or 4 ** -2)
    assert Theta.from_residual(np.full(13, -7.0), base, 4.0).c_v == pytest.approx(0.25)
    # a result below its lower bound is raised to it: 0.5 / 100 -> 0.1; 0.1 / 100 = 1e-3 stays
    low = Theta.from_residual(-np.ones(13), base, 100.0)
    assert low.alpha_rear == 0.1 and low.w_accel == pytest.approx(1e-3)


def test_the_batched_residual_map_gives_each_row_the_single_maps_doubles() -> None:
    """`from_residual_many` (the fleet's and the rl controller's path) == one `from_residual`
    per row, exactly, for field subsets, clipped actions and several bases."""
    rng = np.random.default_rng(4)
    bases = [preset(n) for n in ("conservative", "aggressive", "moderately-aggressive")]
    actions = rng.uniform(-1.6, 1.6, (9, Theta.size()))
    rows = np.array([bases[i % 3].to_array() for i in range(9)])
    for fields in ((), ("alpha_rear",), ("alpha_rear", "alpha_merge", "c_v")):
        many = Theta.from_residual_many(actions, rows, 2.0, ThetaBounds(), fields)
        one = [
            Theta.from_residual(a, bases[i % 3], 2.0, ThetaBounds(), fields) for i, a in enumerate(actions)
        ]
        assert many == one
        assert any(t != bases[i % 3] for i, t in enumerate(many))
    with pytest.raises(ValueError, match="shape"):
        Theta.from_residual_many(actions[:, :3], rows[:, :3], 2.0)
