"""Ore disturbances of the PSV (§4.4.2): white noise bounds, CSV profiles and their errors."""

from __future__ import annotations

import pytest
import torch

from psvrl.envs.plants.psv import PSVParams, ore_fractions, ore_fractions_by_volume
from psvrl.envs.plants.psv_disturbances import BlockOre, ConstantOre, ProfileOre, WhiteNoiseOre, load_ore_profile

P = PSVParams()


def test_white_noise_acts_on_the_bitumen_volume_fraction_and_is_seeded():
    a = WhiteNoiseOre(P, 0.3, seed=5, batch_shape=(256,))
    b = WhiteNoiseOre(P, 0.3, seed=5, batch_shape=(256,))
    x = torch.stack([a.bitumen_volume() for _ in range(20)])
    torch.testing.assert_close(x, torch.stack([b.bitumen_volume() for _ in range(20)]))
    nominal = P.ore_volume_fractions[0]  # alpha_b^ore of eq 4.12
    assert float(x.min()) >= 0.7 * nominal and float(x.max()) <= 1.3 * nominal
    assert float(x.max() - x.min()) > 0.5 * 0.6 * nominal
    fractions = a(0, 0)[0]
    assert float((fractions[..., :3].sum(-1) / nominal - 1).abs().max()) <= 0.3 + 1e-12
    # connate water's volume fraction is held: solids take the rest
    water = 1 - fractions.sum(-1)
    torch.testing.assert_close(water, torch.full_like(water, P.ore_volume_fractions[1]))
    torch.testing.assert_close(ore_fractions_by_volume(P, nominal), ore_fractions(P))


@pytest.mark.parametrize(
    "hold,same,differs", [("minute", None, (0, 1)), ("hour", (0, 59), (1, 0)), ("2h", (1, 59), (2, 0))]
)
def test_white_noise_holds_for_minute_hour_or_lab_sample(hold, same, differs):
    ore = WhiteNoiseOre(P, 0.3, seed=1, hold=hold)
    first = ore(0, 0)[0].clone()
    if same is not None:
        assert torch.equal(first, ore(*same)[0])
    assert not torch.equal(first, ore(*differs)[0])
    assert torch.equal(ConstantOre(P)(7, 3)[0], ore_fractions(P))
    with pytest.raises(ValueError, match="allowed"):
        WhiteNoiseOre(P, hold="step")


def test_profile_zero_order_hold(tmp_path):
    path = tmp_path / "ore.csv"
    path.write_text("time_h,bitumen_fraction,ore_flow\n0,0.10,0.6\n2.5,0.12,0.7\n")
    prof = load_ore_profile(path)
    ore = ProfileOre(P, prof)
    f, flow = ore(2, 29)  # 2.483 h
    torch.testing.assert_close(f, ore_fractions(P, 0.10))
    assert float(flow) == pytest.approx(0.6)
    f, flow = ore(2, 30)  # 2.5 h
    torch.testing.assert_close(f, ore_fractions(P, 0.12))
    assert float(flow) == pytest.approx(0.7)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty"),
        ("time,bitumen\n0,0.1\n", "line 1: header"),
        ("time_h,bitumen_fraction\n", "no data rows"),
        ("time_h,bitumen_fraction\n1,0.1\n", "line 2: the first time_h must be 0"),
        ("time_h,bitumen_fraction\n0,0.1\n0,0.2\n", "line 3: time_h=0.0 is not after"),
        ("time_h,bitumen_fraction\n0,0.1\n1,abc\n", "line 3: bitumen_fraction='abc' is not a number"),
        ("time_h,bitumen_fraction\n0,0.1\n1,0.9\n", "line 3: bitumen_fraction=0.9 must lie in"),
        ("time_h,bitumen_fraction\n0,nan\n", "line 2: bitumen_fraction='nan' is not finite"),
        ("time_h,bitumen_fraction,ore_flow\n0,0.1,-1\n", "line 2: ore_flow=-1.0 must be > 0"),
        ("time_h,bitumen_fraction\n0,0.1,3\n", "line 2: 3 values, expected 2"),
    ],
)
def test_bad_profiles_are_rejected_naming_the_line(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_ore_profile(path)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_ore_profile(tmp_path / "nope.csv")


def test_ore_profile_with_a_byte_order_mark_and_one_too_large(tmp_path) -> None:
    path = tmp_path / "excel.csv"  # "CSV UTF-8" as spreadsheet programs write it
    path.write_bytes("time_h,bitumen_fraction\r\n0,0.11\r\n10,0.09\r\n".encode("utf-8-sig"))
    profile = load_ore_profile(path)
    assert profile is not None
    huge = tmp_path / "huge.csv"
    with huge.open("wb") as handle:  # sparse: over the limit without the disk space
        handle.write(b"time_h,bitumen_fraction\n0,0.11\n")
        handle.truncate(65 * 2**20)
    with pytest.raises(ValueError, match=r"ore profile .*huge.csv.* the limit is 64 MiB"):
        load_ore_profile(huge)


def _grades(ore, hours: int, start: int = 0) -> torch.Tensor:
    """The ore's bitumen volume fraction ``[hours, *batch]`` over ``hours`` hours of the env's clock."""
    return torch.stack([ore(h, 0)[0][..., :3].sum(-1) for h in range(start, start + hours)])


def test_block_ore_is_persistent_within_its_envelope_and_at_random_phase():
    """Mine blocks of tens to hundreds of hours, moved between linearly, plus a slow drift: the
    hour-to-hour change is small (autocorrelated, unlike the white noise), the grade stays in
    the ±30 % envelope (plus the drift), each copy's first change comes at its own hour."""
    nominal = P.ore_volume_fractions[0]
    ore = BlockOre(P, 0.3, seed=3, batch_shape=(64,))
    x = _grades(ore, 1000) / nominal - 1  # [hours, copies]
    assert float(x.abs().max()) <= 0.45 + 1e-12 and float(x.abs().max()) > 0.2
    steps = (x[1:] - x[:-1]).abs()
    assert float(steps.median()) < 0.01  # most hours: within a block, drift only
    lag1 = torch.corrcoef(torch.stack([x[:-1].flatten(), x[1:].flatten()]))[0, 1]
    assert float(lag1) > 0.95
    first_change = (steps > 0.3 / 6 * 0.5).float().argmax(0)  # the first hour of a transition
    assert len(set(first_change.tolist())) > 20  # not aligned to the clock: phases differ by copy
    white = _grades(WhiteNoiseOre(P, 0.3, seed=3, hold="12h", batch_shape=(64,)), 1000) / nominal - 1
    assert float((white[12::12] - white[11:-1:12]).abs().median()) > 0.1  # the 12 h draws jump


def test_block_ore_is_seeded_and_resumes_its_blocks():
    a, b = BlockOre(P, 0.3, seed=9, batch_shape=(4,)), BlockOre(P, 0.3, seed=9, batch_shape=(4,))
    torch.testing.assert_close(_grades(a, 300), _grades(b, 300))
    state, generator = a.state_dict(), a.generator.get_state()
    period, value = a._last_period, a._value
    ahead = _grades(a, 200, start=300)
    c = BlockOre(P, 0.3, seed=0, batch_shape=(4,))
    c.load_state_dict(state)
    c.generator.set_state(generator)
    c._last_period, c._value = period, value
    torch.testing.assert_close(_grades(c, 200, start=300), ahead)  # what a resumed run draws
    a.generator.manual_seed(9)
    a._last_period = None  # a reseeded env: the same blocks from the start
    torch.testing.assert_close(_grades(a, 300), _grades(b.__class__(P, 0.3, seed=9, batch_shape=(4,)), 300))


def test_mixed_ore_puts_half_the_copies_on_each_family_and_resumes():
    """``task.ore=mix``: copies alternate between the independent draws and the mine blocks (an
    even batch split evenly, the offset the seed's draw); each family's copies follow that ore's
    own sequence; a saved state goes on with the same ore; a reseed starts the same ore again."""
    from psvrl.envs.plants.psv_disturbances import MixedOre

    mix = MixedOre(P, 0.3, seed=5, hold="12h", batch_shape=(8,))
    on = mix.on_blocks
    assert int(on.sum()) == 4 and bool((on[1:] != on[:-1]).all())  # alternating
    grades = _grades(mix, 200)
    white = _grades(WhiteNoiseOre(P, 0.3, seed=5, hold="12h", batch_shape=(8,)), 200)
    blocks = _grades(BlockOre(P, 0.3, seed=6, batch_shape=(8,)), 200)
    torch.testing.assert_close(grades[:, on], blocks[:, on])
    torch.testing.assert_close(grades[:, ~on], white[:, ~on])
    state = mix.state_dict()
    ahead = _grades(mix, 100, start=200)
    other = MixedOre(P, 0.3, seed=0, hold="12h", batch_shape=(8,))
    other.load_state_dict(state)
    torch.testing.assert_close(_grades(other, 100, start=200), ahead)
    mix.generator.manual_seed(5)
    mix._last_period = None
    torch.testing.assert_close(_grades(mix, 200), grades)
    offsets = {bool(MixedOre(P, 0.3, seed=s, batch_shape=()).on_blocks) for s in range(8)}
    assert offsets == {True, False}  # a single copy's family is the seed's draw


def test_a_mixed_ore_env_resumes_to_the_same_ore():
    """The env's resume state (psvrl.resume's env state) carries the mixed ore: a copy built anew
    and loaded with it draws what the original draws next, on both families."""
    from psvrl.envs.psv_factory import make_psv_env
    from psvrl.gym_qt import task_dict
    from psvrl.resume import _env_state, _restore_env_state
    from psvrl.tasks.psv_interface_schema import PSVTaskConfig

    task = task_dict(PSVTaskConfig(), {"ore": "mix", "ore_hold": "12h", "episode_hours": 60, "steps_per_hour": 6})
    env = make_psv_env(task, num_envs=4, seed=2)
    env.rollout(30, break_when_any_done=False)
    state = _env_state(env)
    ahead = env.rollout(20, break_when_any_done=False, auto_reset=False, tensordict=env.reset())
    other = make_psv_env(task, num_envs=4, seed=9)
    _restore_env_state(other, state)
    again = other.rollout(20, break_when_any_done=False, auto_reset=False, tensordict=other.reset())
    torch.testing.assert_close(again["next", "measurement", "ore_bitumen"], ahead["next", "measurement", "ore_bitumen"])
