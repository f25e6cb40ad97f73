"""Rerun recordings of PSV interface-level episodes, read back and checked against the rollout."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from psvrl.envs.psv_factory import make_psv_env
from psvrl.record import record
from psvrl.recording import read_recording
from psvrl.tasks.psv_interface import PSV_RECORDING
from psvrl.tasks.psv_interface_schema import PSVTaskConfig
from tests.test_record import _compose

REPO = Path(__file__).resolve().parents[1]
HOURS = 48
HOUR_S = 3600.0
SCHEDULE = "time_h,interface_setpoint\n0,23.5\n12,25.0\n30,21.5\n"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    """The conventional controller on 48 h with two setpoint moves from a CSV file, recorded."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("psvrec")
    csv = folder / "moves.csv"
    csv.write_text(SCHEDULE)
    out = folder / "psv.rrd"
    cfg = _compose(
        "task=psv_interface", "policy=pi", f"task.episode_hours={HOURS}", f"task.setpoints={csv}", f"out={out}"
    )
    result = record(cfg)
    return result, read_recording(out)


def _described(episodes: int = 1, agents: tuple[str, ...] = ("policy",)) -> set[str]:
    return {
        f"/{root}/episode_{k}/{s.path}"
        for k in range(episodes)
        for s in PSV_RECORDING.series
        if not s.optional  # the sanding agent's, absent without task.density_control=agent
        for root in (["schedule"] if s.shared else agents)
    }


def test_entities_timelines_and_lengths_match_the_episode(recorded) -> None:
    result, rec = recorded
    assert rec.application_id == "psvrl_psv_interface" and rec.timelines == {"step", "time"}
    expected = {"state": HOURS + 1, "input": HOURS, "outcome": HOURS}
    first = {"state": 0, "input": 0, "outcome": 1}
    for series in (s for s in PSV_RECORDING.series if not s.optional):
        entity = f"/{'schedule' if series.shared else 'policy'}/episode_0/{series.path}"
        s = rec.scalars[entity]
        assert len(s.values) == expected[series.timing], series.path
        np.testing.assert_array_equal(s.step, np.arange(first[series.timing], first[series.timing] + len(s.values)))
        np.testing.assert_allclose(s.time, s.step * HOUR_S)  # simulated hours on a seconds timeline
        assert "SeriesLines:names" in rec.static[entity]
    drawing = {f"/policy/episode_0/vessel/{p}" for p in ("walls", "layers", "setpoint")}
    constraints = {f"/constraints/{c.path}" for c in PSV_RECORDING.constraints}
    assert rec.entities == _described() | drawing | constraints | {"/summary", "/__properties"}
    assert rec.rows["/policy/episode_0/vessel/layers"] == HOURS + 1
    assert rec.rows["/policy/episode_0/vessel/setpoint"] == HOURS + 1
    assert result["rollouts"]["policy"].shape == (HOURS,)


def test_values_are_those_of_the_rollout(recorded) -> None:
    result, rec = recorded
    rollout = result["rollouts"]["policy"]
    for path, key in (("interface", ("measurement", "interface")), ("flow/F_m", ("plant", "F_m"))):
        values = torch.cat([rollout[key][:1], rollout[("next", *key)]])[:, 0].double().numpy()
        np.testing.assert_array_equal(rec.scalars[f"/policy/episode_0/{path}"].values, values)
    reward = rec.scalars["/policy/episode_0/interface_agent/reward"].values
    np.testing.assert_array_equal(reward, rollout["next", "reward"][:, 0].double().numpy())
    np.testing.assert_allclose(reward.sum(), result["metrics"]["policy"]["episode_return"], rtol=1e-6)
    # the CSV's moves, hour by hour
    setpoint = rec.scalars["/schedule/episode_0/setpoint/interface"].values
    np.testing.assert_allclose(setpoint, [23.5] * 12 + [25.0] * 18 + [21.5] * 18)
    # the PI follows them: the interface ends nearer the last setpoint than where it started
    interface = rec.scalars["/policy/episode_0/interface"].values
    assert abs(interface[-1] - 21.5) < 0.5 < abs(interface[0] - 21.5)
    # metrics from the file agree with those of the rollout
    m = result["metrics"]["policy"]
    np.testing.assert_allclose(np.abs(interface[1:] - setpoint).mean(), m["interface_mae"], rtol=1e-6)
    density = rec.scalars["/policy/episode_0/tailings_density"].values
    np.testing.assert_allclose(density[1:].max(), m["max_tailings_density"], rtol=1e-9)
    assert m["hours"] == HOURS and 0 < m["mean_recovery_rate"] < 1
    assert m["hours_outside_envelope"] == 0  # the PI keeps 18.8-28.2 m and under 1480 kg/m^3 here


def test_constraints_match_the_env_bounds(recorded) -> None:
    _, rec = recorded
    env = make_psv_env(PSVTaskConfig(episode_hours=HOURS)).base_env
    f_t = env.observation_spec["plant", "F_t"].space
    expected = {
        "interface_low": 18.8,
        "interface_high": 28.2,
        "sanding": 1480.0,
        "F_m_min": env.middlings_bounds[0],
        "F_m_max": env.middlings_bounds[1],
        "F_t_min": float(f_t.low.flatten()[0]),
        "F_t_max": float(f_t.high.flatten()[0]),
    }
    for name, value in expected.items():
        s = rec.scalars[f"/constraints/{name}"]
        np.testing.assert_allclose(s.values, [value, value], rtol=1e-6, err_msg=name)
        np.testing.assert_array_equal(s.time, [0.0, HOURS * HOUR_S])
    # the F_m the PI runs stays inside eq 4.33's bounds
    f_m = rec.scalars["/policy/episode_0/flow/F_m"].values
    assert expected["F_m_min"] - 1e-9 <= f_m.min() and f_m.max() <= expected["F_m_max"] + 1e-9


def test_blueprint_is_laid_out_like_the_thesis_figures(recorded) -> None:
    _, rec = recorded
    assert rec.has_blueprint
    assert sorted(kind for kind, _ in rec.views.values()) == ["2D", "TextDocument"] + ["TimeSeries"] * 8
    for name, (kind, contents) in rec.views.items():
        if kind == "TimeSeries":  # no dangling paths
            assert contents and set(contents) <= rec.entities, name
    assert rec.views["interface against setpoint [m]"][1] == [
        "/schedule/episode_0/setpoint/interface", "/policy/episode_0/interface",
        "/constraints/interface_low", "/constraints/interface_high",
    ]  # fmt: skip
    assert "/constraints/sanding" in rec.views["tailings density [kg/m³]"][1]
    assert {"/constraints/F_t_min", "/constraints/F_t_max"} <= set(rec.views["F_t, tailings [m³/s]"][1])
    assert rec.views["vessel (PI)"][0] == "2D"


def test_noise_ore_and_several_random_episodes(tmp_path: Path) -> None:
    out = tmp_path / "noise.rrd"
    cfg = _compose(
        "task=psv_interface", "policy=pi", "task.episode_hours=6", "task.ore=noise", "task.setpoints=random",
        "task.setpoint_period_hours=2", "episodes=2", "drawing=false", f"out={out}",
    )  # fmt: skip
    record(cfg)
    rec = read_recording(out)
    assert rec.entities >= _described(episodes=2)
    assert not any("vessel" in e for e in rec.entities)
    ore = [rec.scalars[f"/schedule/episode_{k}/ore/bitumen"].values for k in range(2)]
    assert len(ore[0]) == 7 and np.ptp(ore[0]) > 0  # the ore's bitumen varies from hour to hour
    setpoints = [rec.scalars[f"/schedule/episode_{k}/setpoint/interface"].values for k in range(2)]
    assert not np.array_equal(setpoints[0], setpoints[1])
    assert "interface against setpoint [m] · episode 1" in rec.views


@pytest.mark.parametrize("extra", [(), ("compare=pi",)])
def test_pretrained_is_refused_naming_what_is_allowed(extra: tuple[str, ...], tmp_path: Path) -> None:
    """A task that ships no policy (the CSTR) refuses ``policy=pretrained`` before simulating."""
    cfg = _compose("task=cstr_servo", "policy=pretrained", f"out={tmp_path / 'x.rrd'}", *extra)
    with pytest.raises(ValueError, match=r"policy='pretrained': task 'cstr_servo' ships no pretrained policy; "
                       r"allowed for it are 'pi'"):  # fmt: skip
        record(cfg)
    assert list(tmp_path.iterdir()) == []


def test_the_shipped_interface_policy_records_beside_the_pi(tmp_path: Path) -> None:
    result = record(_compose(
        "task=psv_interface", "policy=pretrained", "compare=pi", "task.episode_hours=4", f"out={tmp_path / 'x.rrd'}"
    ))  # fmt: skip
    assert result["labels"] == {"policy": "pretrained", "pi": "PI"} and (tmp_path / "x.rrd").is_file()


def test_cli_exits_2_for_pretrained_and_leaves_out_untouched(tmp_path: Path) -> None:
    out = tmp_path / "keep.rrd"
    out.write_bytes(b"keep me")
    proc = subprocess.run(
        [sys.executable, "-m", "psvrl.record", "task=cstr_servo", "policy=pretrained", f"out={out}"],
        cwd=REPO, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "ships no pretrained policy" in proc.stderr and "allowed for it are 'pi'" in proc.stderr
    assert out.read_bytes() == b"keep me"


def test_each_agent_has_its_own_entity_path(tmp_path: Path) -> None:
    """With the sanding agent (``task.density_control=agent``) its move and reward are recorded
    under ``sanding_agent/`` beside the interface agent's ``interface_agent/``, with plots of
    their own; without it neither its entities nor its plots appear."""
    out = tmp_path / "both.rrd"
    cfg = _compose("task=psv_interface", "policy=pi", "task.episode_hours=6", "task.density_control=agent",
                   "task.ore=noise", "task.density_setpoint=1440", f"out={out}")  # fmt: skip
    result = record(cfg)
    rec = read_recording(out)
    rollout = result["rollouts"]["policy"]
    for agent in ("interface_agent", "sanding_agent"):
        assert {f"/policy/episode_0/{agent}/action", f"/policy/episode_0/{agent}/reward"} <= rec.entities
    np.testing.assert_array_equal(
        rec.scalars["/policy/episode_0/sanding_agent/reward"].values,
        rollout["next", "sanding", "reward"][:, 0].double().numpy(),
    )
    assert "sanding agent: reward per hour (eq 4.51)" in rec.views
    alone = tmp_path / "alone.rrd"
    record(_compose("task=psv_interface", "policy=pi", "task.episode_hours=6", f"out={alone}"))
    rec = read_recording(alone)
    assert not any("sanding_agent" in e for e in rec.entities)
    assert not any(v.startswith("sanding agent") for v in rec.views)
