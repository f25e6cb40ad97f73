"""The batched PSV interface-level env and its factory: specs, resets, seeds, action, reward, loops."""

from __future__ import annotations

import dataclasses
import pickle

import pytest
import torch
from omegaconf import OmegaConf
from omegaconf.errors import ValidationError
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy, closed_loop
from psvrl.envs.plants.psv import BITUMEN, PSVParams, from_thesis_level, nominal_inputs, ore_fractions
from psvrl.envs.psv import PSV_STANDARD_SCHEDULE, expand_level_schedule, read_level_schedule_csv
from psvrl.envs.psv_factory import PSV_OBSERVATIONS, make_psv_env, make_psv_hour_env
from psvrl.psv_metrics import psv_metrics
from psvrl.tasks.psv_interface_schema import PSVPlantConfig, PSVTaskConfig

HOURS = 12  # short schedules keep resets cheap; a step is 60 plant iterations (~10-30 ms)
P = PSVParams()
F_M_BAR = float(nominal_inputs(P)[1].middlings_flow)


def _drive(env, actions: list[torch.Tensor], td: TensorDict | None = None) -> tuple[TensorDict, TensorDict]:
    """Step ``env`` through ``actions`` (no auto-reset); the stacked steps and the last state."""
    td = env.reset() if td is None else td
    steps = []
    for a in actions:
        td = env.step(td.set("action", a))
        steps.append(td.clone())
        td = step_mdp(td)
    return torch.stack(steps, dim=-1), td


def _actions(n: int, batch: tuple[int, ...], seed: int = 1234) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [2 * torch.rand(*batch, 1, generator=gen) - 1 for _ in range(n)]


@pytest.fixture
def profile_csv(tmp_path):
    path = tmp_path / "ore.csv"
    path.write_text("time_h,bitumen_fraction,ore_flow\n0,0.11,0.66\n1,0.09,0.60\n3,0.13,0.70\n")
    return path


# --------------------------------------------------------------------------- specs
@pytest.mark.parametrize("batch", [(), (3,)], ids=["unbatched", "n3"])
@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"ore": "noise", "initial": "random", "setpoint_move_max": None},
        {"schedule": PSV_STANDARD_SCHEDULE, "density_control": "off", "dtype": torch.float64},
        {"ore": "profile", "schedule": 25.0},
    ],
    ids=["default", "noise_random_start", "fixed_schedule_f64", "profile"],
)
def test_base_env_passes_check_env_specs(batch, kwargs, profile_csv):
    if kwargs.get("ore") == "profile":
        kwargs = {**kwargs, "ore": profile_csv}
    env = make_psv_hour_env(batch_size=batch, episode_hours=HOURS, seed=0, **kwargs)
    check_env_specs(env, seed=0)
    assert env.reset()["measurement", "interface"].shape == (*batch, 1)


@pytest.mark.parametrize("num_envs", [0, 3], ids=["unbatched", "n3"])
@pytest.mark.parametrize("observation", sorted(PSV_OBSERVATIONS))
@pytest.mark.parametrize("critic", ["actor", "thesis"])
def test_factory_env_passes_check_env_specs(num_envs, observation, critic):
    task = PSVTaskConfig(episode_hours=HOURS, observation=observation, critic_observation=critic)
    env = make_psv_env(task, num_envs=num_envs)
    check_env_specs(env, seed=0)
    batch = (num_envs,) if num_envs else ()
    td = env.reset()
    width = {"thesis": 2, "markov": 4}[observation]  # eq 4.29; eq 4.29 + F_m, dI
    assert td["observation"].shape == (*batch, width) and td["observation"].dtype == torch.float32
    assert ("critic_observation" in td.keys()) == (critic == "thesis")
    if critic == "thesis":  # eq 4.34: the interface error alone, normalised
        torch.testing.assert_close(td["critic_observation"], td["setpoint", "interface_error"] / 2.35)
    # the nominal start (23.5 m, F_m-bar) is the centre of the fixed normalisation
    assert float(td["observation"][..., 0].abs().max()) < 1e-5
    if observation == "markov":
        assert float(td["observation"][..., 2].abs().max()) < 1e-5


def test_task_schema_is_typed_and_reaches_the_plant():
    assert [f.name for f in dataclasses.fields(PSVPlantConfig)] == [f.name for f in dataclasses.fields(PSVParams)]
    cfg = OmegaConf.structured(PSVTaskConfig)
    cfg.episode_hours = 3
    cfg.plant.stratified_draw = True
    cfg.plant.bitumen_diameters = [1e-4, 3e-4, 6e-4]
    env = make_psv_env(cfg, num_envs=2)
    assert env.base_env.plant.stratified_draw and env.base_env.plant.bitumen_diameters == (1e-4, 3e-4, 6e-4)
    with pytest.raises(ValidationError):
        cfg.episode_hours = "abc"
    with pytest.raises(ValueError, match="unknown PSVParams"):
        make_psv_env({"plant": {"nozzle": 3.0}})
    with pytest.raises(ValueError, match="invalid PSV parameters"):
        make_psv_env({"plant": {"vessel_diameter": -1.0}})


# --------------------------------------------------------------------------- partial resets
def test_partial_reset_keeps_other_rows():
    def make():
        return make_psv_hour_env(batch_size=(4,), episode_hours=HOURS, seed=3, ore="noise", initial="random")

    env_a, env_b = make(), make()  # env_b is never partially reset: the reference
    actions = _actions(6, (4,))
    _, td_a = _drive(env_a, actions[:3])
    _, td_b = _drive(env_b, actions[:3])
    before = env_a.schedule.clone()
    td_a["_reset"] = torch.tensor([[False], [True], [False], [True]])
    td_a = env_a.reset(td_a)
    kept, reset = torch.tensor([0, 2]), torch.tensor([1, 3])
    for key in td_b.keys(True, True):
        assert torch.equal(td_a[key][kept], td_b[key][kept]), key
    assert (td_a["time_step"][reset] == 0).all() and (td_a["time_step"][kept] == 3).all()
    # fresh rows: the nominal state and flows, a new schedule, no PI memory kick
    state, _ = nominal_inputs(P)
    torch.testing.assert_close(td_a["plant", "froth"][reset], state.froth.float().expand(2, 6))
    torch.testing.assert_close(td_a["plant", "F_m"][reset], torch.full((2, 1), F_M_BAR))
    assert (td_a["measurement", "interface_change"][reset] == 0).all()
    after = env_a.schedule
    assert torch.equal(after[kept], before[kept]) and not torch.equal(after[reset], before[reset])
    torch.testing.assert_close(td_a["setpoint", "interface"][reset], after[reset, :1])
    # kept rows carry on exactly as if nothing had happened (the ore noise stream included)
    steps_a, _ = _drive(env_a, actions[3:], td_a)
    steps_b, _ = _drive(env_b, actions[3:], td_b)
    for key in steps_b.keys(True, True):
        assert torch.equal(steps_a[key][kept], steps_b[key][kept]), key
    assert steps_a["next", "time_step"][reset, -1].flatten().tolist() == [3, 3]


def test_partial_reset_with_profile_gives_each_copy_its_own_clock(profile_csv):
    env = make_psv_hour_env(batch_size=(2,), episode_hours=HOURS, seed=0, ore=profile_csv)
    zero = [torch.zeros(2, 1)] * 2
    steps, td = _drive(env, zero)
    low = ore_fractions(P, 0.09)[BITUMEN].sum()
    hour_1 = steps["next", "measurement", "ore_bitumen"][:, 1]
    torch.testing.assert_close(hour_1, low.float().expand(2, 1))  # the profile's 0.09 from hour 1
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    steps, _ = _drive(env, [torch.zeros(2, 1)], td)
    nominal = ore_fractions(P, 0.11)[BITUMEN].sum()
    got = steps["next", "measurement", "ore_bitumen"][:, 0, 0]
    torch.testing.assert_close(got, torch.stack([nominal, low]).float())  # row 0 at hour 0 again, row 1 at hour 2


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_rollout_different_seed_differs():
    task = PSVTaskConfig(
        episode_hours=4, ore="noise", initial="random", setpoint_move_max=None, setpoint_period_hours=2
    )
    actions = _actions(6, (2,))  # crosses a truncation and an auto-reset

    def roll(seed):
        env = make_psv_env(task, num_envs=2, seed=seed)
        td = env.reset()
        out = []
        for a in actions:
            step, td = env.step_and_maybe_reset(td.set("action", a))
            out.append(step.clone())
        return torch.stack(out, -1)

    a, b, c = roll(0), roll(0), roll(1)
    assert (a == b).all()
    assert a["next", "truncated"].any()
    assert not torch.equal(a["setpoint", "interface"], c["setpoint", "interface"])
    assert not torch.equal(a["next", "measurement", "ore_bitumen"], c["next", "measurement", "ore_bitumen"])


def test_set_seed_reproduces_and_env_survives_pickling():
    env = make_psv_hour_env(batch_size=(2,), episode_hours=HOURS, ore="noise", initial="random")
    actions = _actions(2, (2,))
    env.set_seed(11)
    first, _ = _drive(env, actions)
    clone = pickle.loads(pickle.dumps(env))
    env.set_seed(11)
    second, _ = _drive(env, actions)
    clone.set_seed(11)
    third, _ = _drive(clone, actions)
    assert (first == second).all() and (first == third).all()


# --------------------------------------------------------------------------- action, reward, schedule
def test_action_moves_f_m_by_its_scale_and_eq_4_33_clips_it():
    env = make_psv_hour_env(batch_size=(2,), episode_hours=HOURS, seed=0, schedule="constant")
    steps, _ = _drive(env, [torch.tensor([[1.0], [-3.0]])] * 3)  # row 1 beyond the action bound
    f_m = steps["next", "plant", "F_m"][:, :, 0].double() / F_M_BAR
    # eq 4.32 with dF_m = 0.2 F_m-bar per unit action: one move reaches the eq 4.33 bound, which holds
    expected = torch.tensor([[1.2] * 3, [0.8] * 3], dtype=torch.float64)
    torch.testing.assert_close(f_m, expected, rtol=1e-6, atol=0)
    half = make_psv_hour_env(batch_size=(1,), episode_hours=HOURS, seed=0)
    out = half.step(half.reset().set("action", torch.tensor([[0.5]])))
    assert float(out["next", "plant", "F_m"]) / F_M_BAR == pytest.approx(1.1, rel=1e-6)
    # more middlings withdrawal, less froth overflow: the froth (interface) rises (docs/psv_model.md)
    level = steps["next", "measurement", "interface"][:, :, 0]
    assert (level[0].diff() > 0).all() and float(level[0, 0]) > 23.5 + 5
    # with less, it falls until the froth reaches its floor (0.05 m: 14.57 m on the thesis scale)
    floor = 23.5 + (P.min_layer_thickness - P.froth_thickness) * P.thesis_level_per_metre
    assert float(level[1, 0]) < 23.5 - 5 and float(level[1, -1]) == pytest.approx(floor, abs=1e-3)


def test_reward_is_eq_4_37_and_lambda_adds_the_move():
    rewards = []
    for lam in (0.0, 0.5):
        schedule = [(0.0, 25.9), (1.0, 22.0)]  # the setpoint moves when the first hour ends
        env = make_psv_hour_env(batch_size=(2,), episode_hours=HOURS, seed=0, reward_lambda=lam, schedule=schedule)
        td = env.reset()
        out = env.step(td.set("action", torch.tensor([[0.4], [-0.2]])))
        by_hand = -(out["next", "measurement", "interface"] - 25.9).abs()  # the setpoint the hour was run for
        assert (out["next", "setpoint", "interface"] == 22.0).all()
        if lam == 0.0:
            torch.testing.assert_close(out["next", "reward"], by_hand)
            error = td["measurement", "interface"] - 25.9  # eq 4.35
            torch.testing.assert_close(td["setpoint", "interface_error"], error)
        rewards.append(out["next", "reward"])
    torch.testing.assert_close(rewards[0] - rewards[1], 0.5 * torch.tensor([[0.4], [0.2]]))


def test_thesis_state_eq_4_29_is_not_markov_and_the_held_f_m_tells_apart():
    # Two copies with the same [I, I_SP] (eq 4.29) but different held F_m: the same action
    # leads to different next levels, so eq 4.29 cannot be a Markov state of this plant.
    env = make_psv_env(PSVTaskConfig(episode_hours=HOURS, setpoints="constant"), num_envs=2)
    td = env.reset()
    td["plant", "F_m"] = torch.tensor([[0.9], [1.1]]) * F_M_BAR
    out = env.step(td.set("action", torch.zeros(2, 1)))["next"]
    thesis_obs = td["observation"][:, :2]
    assert torch.equal(thesis_obs[0], thesis_obs[1])
    level = out["measurement", "interface"][:, 0]
    assert float(level[1] - level[0]) > 1.0  # thesis m, one hour
    assert not torch.equal(out["observation"][0, 2:], out["observation"][1, 2:])


def test_random_schedule_moves_every_400_h_within_range_and_eq_4_41():
    env = make_psv_hour_env(batch_size=(64,), episode_hours=4000, seed=5)
    env.reset()
    sp = env.schedule.double()
    assert float(sp.min()) >= 18.8 - 1e-5 and float(sp.max()) <= 28.2 + 1e-5  # §4.3.5
    changes = (sp.diff(dim=-1).abs() > 0).nonzero()[:, 1] + 1
    assert set(changes.tolist()) <= set(range(400, 4000, 400))  # §4.4.2
    moves = torch.cat([sp[:, :1] - 23.5, sp[:, 400::400] - sp[:, 399:-1:400]], dim=-1)
    assert float(moves.abs().max()) <= 1.2 + 1e-5 and float(moves.abs().max()) > 1.0  # eq 4.41
    uniform = make_psv_hour_env(batch_size=(64,), episode_hours=800, seed=5, setpoint_move_max=None)
    uniform.reset()
    first = uniform.schedule[:, 0].double()
    assert float(first.max() - first.min()) > 7.0  # spread over the 9.4 m range


def test_fixed_schedules_hold_and_csv_is_checked(tmp_path):
    rows = [(0.0, 23.5), (2.0, 25.0)]
    env = make_psv_hour_env(episode_hours=4, schedule=rows, seed=0)
    td, seen = env.reset(), []
    for _ in range(6):
        seen.append(float(td["setpoint", "interface"]))
        td = step_mdp(env.step(td.set("action", torch.zeros(1))))
    assert seen == [23.5, 23.5, 25.0, 25.0, 25.0, 25.0]  # the last value holds past the end
    assert expand_level_schedule(PSV_STANDARD_SCHEDULE, 4000).unique().numel() == 9
    good = tmp_path / "sp.csv"
    good.write_text("time_h,interface_setpoint\n0,23.5\n10,24.7\n")
    assert read_level_schedule_csv(good) == [(0.0, 23.5), (10.0, 24.7)]
    bad = tmp_path / "bad.csv"
    bad.write_text("time_h,interface_setpoint\n0,23.5\n0,24.7\n")
    with pytest.raises(ValueError, match="line 3"):
        read_level_schedule_csv(bad)
    with pytest.raises(ValueError, match="setpoints="):
        make_psv_env(PSVTaskConfig(setpoints="nonsense"))


def test_truncation_after_episode_hours():
    env = make_psv_env(PSVTaskConfig(episode_hours=3), num_envs=2)
    rollout = env.rollout(7, lambda td: td.set("action", torch.zeros(2, 1)), break_when_any_done=False)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated.nonzero()[:, 1].unique().tolist() == [2, 5]
    assert not rollout["next", "terminated"].any()
    assert (rollout["time_step"][:, 3] == 0).all()
    torch.testing.assert_close(rollout["next", "episode_reward"][:, 2], rollout["next", "reward"][:, :3].sum(1))


# --------------------------------------------------------------------------- the loops inside
def test_expert_action_reproduces_the_conventional_closed_loop():
    """Driven by its ("expert", "action"), the env is psv_pi.closed_loop: both PI loops, same plant."""
    hours, sp = 8, torch.tensor([23.5] * 2 + [25.9] * 6, dtype=torch.float64)
    env = make_psv_hour_env(episode_hours=hours, schedule=sp, density_setpoint=1445.0, dtype=torch.float64)
    td, levels, densities, f_t = env.reset(), [], [], []
    for _ in range(hours):
        td = step_mdp(env.step(td.set("action", td["expert", "action"])))
        levels.append(td["measurement", "interface"])
        densities.append(td["measurement", "tailings_density"])
        f_t.append(td["plant", "F_t"])
    state, inputs = nominal_inputs(P)
    trace = closed_loop(P, state, inputs, from_thesis_level(sp, P), density_setpoint=1445.0)
    torch.testing.assert_close(torch.cat(levels), trace.thesis_interface_level[1:], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.cat(densities), trace.tailings_density[1:], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.cat(f_t), trace.tailings_flow[1:], rtol=0, atol=1e-12)
    assert float(trace.tailings_flow[-1]) > P.tailings_flow  # the density loop acted (1450 > 1445)
    assert abs(float(levels[-1]) - 25.9) < abs(23.5 - 25.9)  # and the interface loop tracks


def test_density_loop_raises_f_t_only_when_on():
    f_t = {}
    for mode in ("pi", "off"):
        env = make_psv_hour_env(episode_hours=HOURS, density_control=mode, density_setpoint=1400.0, seed=0)
        steps, _ = _drive(env, [torch.zeros(1)] * 3)
        f_t[mode] = steps["next", "plant", "F_t"]
    assert (f_t["off"] == P.tailings_flow).all()
    assert (f_t["pi"].diff(dim=-2) > 0).all() and float(f_t["pi"][-1]) <= 1.2 * P.tailings_flow + 1e-6  # eq 4.49


@pytest.mark.parametrize("hold", ["minute", "hour", "2h"])
def test_ore_noise_stays_within_30_percent_of_the_bitumen_volume_fraction(hold):
    env = make_psv_hour_env(batch_size=(8,), episode_hours=HOURS, seed=0, ore="noise", ore_hold=hold)
    steps, _ = _drive(env, [torch.zeros(8, 1)] * 4)
    b = steps["next", "measurement", "ore_bitumen"][..., 0]  # hourly means of the draws, [8, 4]
    nominal = P.ore_volume_fractions[0]  # alpha_b^ore of eq 4.12
    assert float(b.min()) >= 0.7 * nominal - 1e-6 and float(b.max()) <= 1.3 * nominal + 1e-6
    assert float(b.std()) > 0
    if hold == "minute":  # hourly means of 60 draws: well inside the band
        assert float((b / nominal - 1).abs().max()) < 0.15
    else:  # a draw holds for whole hours: the hourly mean is the draw
        assert float((b / nominal - 1).abs().max()) > 0.2
    if hold == "2h":
        torch.testing.assert_close(b[:, 0], b[:, 1])
        assert not torch.equal(b[:, 1], b[:, 2])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"episode_hours": 0},
        {"setpoint_range": (28.2, 18.8)},
        {"setpoint_move_max": 6.0},
        {"initial": "hot"},
        {"density_control": "maybe"},
        {"schedule": "zigzag"},
        {"ore": "no_such_profile.csv"},
    ],
)
def test_bad_arguments_are_rejected(kwargs):
    with pytest.raises(ValueError):
        make_psv_hour_env(**kwargs)


# --------------------------------------------------------------------------- recovery over a window
def test_drawdown_raises_window_rr_but_not_the_inventory_corrected_rr():
    # 28.2 -> 18.8 m under the interface PI, faithful plant: the froth drains, so the bitumen
    # leaving with the froth over a 2 h window exceeds the steady 0.7557; the corrected RR
    # (froth output plus the change of froth holdup, over ore bitumen) stays at the regulated value
    hours, move = 60, 36  # the PI needs ~30 h to bring the interface from its 23.5 m start to 28.2 m
    schedule = torch.full((hours,), 28.2)
    schedule[move:] = 18.8
    env = make_psv_hour_env(episode_hours=hours, schedule=schedule, dtype=torch.float64)
    rollout = env.rollout(hours, PSVInterfacePIPolicy(), break_when_any_done=False)
    m = rollout["next", "measurement"]
    regulated = float(m["recovery_rate_window"][move - 1])
    assert abs(regulated - 0.7557) < 1e-3
    raw = m["recovery_rate_window"][move:, 0]
    corrected = m["recovery_rate_corrected"][move:, 0]
    assert float(raw.max()) > regulated + 0.15
    assert float((corrected - regulated).abs().max()) < 0.005
    # the hourly integrals are those of the plant's state: froth holdup change, and the window
    plant, before = rollout["next", "plant"], rollout["plant"]

    def froth_bitumen(p):
        return p["froth_volume"][..., 0] * p["froth"][..., BITUMEN].sum(-1)

    torch.testing.assert_close(m["froth_bitumen_change"][..., 0], froth_bitumen(plant) - froth_bitumen(before))
    k = move + 1
    window = (m["bitumen_froth"][k - 1 : k + 1].sum() + m["froth_bitumen_change"][k - 1 : k + 1].sum()) / m[
        "bitumen_in"
    ][k - 1 : k + 1].sum()
    torch.testing.assert_close(m["recovery_rate_corrected"][k, 0], window)
    # whole-plant bitumen balance of the hour: what came in and did not leave with the froth
    # was either held or drawn with the middlings and tailings (a share >= 0, below 1)
    lost = (m["bitumen_in"] - m["bitumen_froth"] - m["bitumen_held_change"]) / m["bitumen_in"]
    assert float(lost.min()) > 0.0 and float(lost.max()) < 1.0


def test_flows_are_cut_to_the_feed_and_the_cut_is_recorded(tmp_path):
    # a lean feed (ore flow 0.3 m^3/s) under full F_m and raised F_t: F_m + F_t > F_fd, so the
    # env cuts F_m explicitly, holds the effective flow and records the cut
    path = tmp_path / "lean.csv"
    path.write_text("time_h,bitumen_fraction,ore_flow\n0,0.11,0.66\n2,0.11,0.30\n")
    env = make_psv_hour_env(episode_hours=6, schedule=23.5, ore=path, density_control="off", dtype=torch.float64)
    td, _ = _drive(env, [torch.ones(1)] * 6)
    nxt = td["next"]
    feed = 0.30 + P.flood_flow
    f_m, f_t = nxt["plant", "F_m"][..., 0], nxt["plant", "F_t"][..., 0]
    cut = nxt["measurement", "flow_cut"][..., 0]
    assert float(cut[:2].abs().max()) == 0.0  # the nominal feed carries any admissible F_m
    assert bool((cut[2:] > 0).all())
    torch.testing.assert_close(f_m[2:] + f_t[2:], torch.full((4,), feed, dtype=torch.float64))
    assert float(nxt["measurement", "froth_flow"].min()) >= 0.0
    # the cut is the commanded flow (the move on the held, effective F_m, clipped by eq 4.33)
    # minus the effective one
    commanded = (td["plant", "F_m"][..., 0] + 0.2 * F_M_BAR).clamp(*env.middlings_bounds)  # action_scale 0.2
    torch.testing.assert_close(cut, commanded - f_m)
    assert psv_metrics(td.unsqueeze(0))["flow_cut_hours"] == 4.0


def test_param_spread_gives_each_copy_its_own_settling_physics():
    task = PSVTaskConfig(episode_hours=4, setpoints="constant", param_spread=0.2)
    env = make_psv_env(task, num_envs=3, seed=5)
    base = env.base_env._coeffs.stokes_numerator
    assert not torch.allclose(base[0], base[1])  # per-copy particle sizes
    again = make_psv_env(task, num_envs=3, seed=5).base_env._coeffs.stokes_numerator
    torch.testing.assert_close(base, again)  # seeded
    rollout = env.rollout(4, lambda td: td.set("action", torch.zeros(3, 1)), break_when_any_done=False)
    level = rollout["next", "measurement", "interface"][:, -1, 0]
    assert float(level.max() - level.min()) > 1e-3  # the same moves, different plants
    plain = make_psv_env(PSVTaskConfig(episode_hours=4, setpoints="constant"), num_envs=3, seed=5)
    assert torch.equal(plain.base_env._coeffs.stokes_numerator[0], plain.base_env._coeffs.stokes_numerator[2])
    with pytest.raises(ValueError, match="param_spread"):
        make_psv_env(PSVTaskConfig(param_spread=1.5), num_envs=2)
    with pytest.raises(ValueError, match="only"):
        make_psv_hour_env(batch_size=(2,), episode_hours=4, plant_copies=[P, P.replace(vessel_diameter=30.0)])


def test_extended_task_yaml_is_the_extended_variant():
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.envs.plants.psv import psv_variant
    from psvrl.envs.psv_factory import psv_plant_params

    register_configs()
    conf = Path(__file__).resolve().parents[2] / "psvrl" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=["task=psv_interface_extended"])
    task = OmegaConf.to_container(cfg.task, resolve=True)
    assert task["name"] == "psv_interface"
    assert psv_plant_params(task) == psv_variant("extended")


def test_setpoint_csv_with_a_byte_order_mark_and_one_too_large(tmp_path) -> None:
    path = tmp_path / "excel.csv"  # "CSV UTF-8" as spreadsheet programs write it
    path.write_bytes("time_h,interface_setpoint\r\n0,23.5\r\n400,24.7\r\n".encode("utf-8-sig"))
    assert read_level_schedule_csv(path) == [(0.0, 23.5), (400.0, 24.7)]
    huge = tmp_path / "huge.csv"
    with huge.open("wb") as handle:
        handle.write(b"time_h,interface_setpoint\n0,23.5\n")
        handle.truncate(65 * 2**20)
    with pytest.raises(ValueError, match=r"huge.csv.* the limit is 64 MiB"):
        read_level_schedule_csv(huge)


def test_partial_reset_through_torchrl_keeps_the_other_copies_schedules():
    # TorchRL's reset hands the env only "_reset": the schedules, the env's own per-copy memory,
    # must survive for the copies that go on (they were zeroed once: setpoint 0 m after a reset)
    env = make_psv_env(PSVTaskConfig(episode_hours=HOURS, setpoint_period_hours=2), num_envs=3, seed=4)
    td = env.reset()
    before = env.base_env.schedule.clone()
    for _ in range(2):
        td = step_mdp(env.step(td.set("action", torch.zeros(3, 1))))
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    td = env.reset(td)
    assert torch.equal(env.base_env.schedule[1:], before[1:])
    td = env.step(td.set("action", torch.zeros(3, 1)))
    torch.testing.assert_close(td["next", "setpoint", "interface"][1:, 0], before[1:, 3])


def test_the_plant_env_imports_no_controller():
    # the sanding PI and the expert are modules the factory wires in (psv_hour_transforms)
    import subprocess
    import sys

    code = "import sys, psvrl.envs.psv; print(any(m.startswith('psvrl.controllers') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
