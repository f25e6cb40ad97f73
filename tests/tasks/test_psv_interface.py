"""The psv_interface task trains: `python -m psvrl.train task=psv_interface` with coerced learning, end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from psvrl.tasks import get_task
from psvrl.train import with_task_overrides

REPO = Path(__file__).resolve().parents[2]


def test_the_task_picks_its_training_defaults_and_the_command_line_wins() -> None:
    spec = get_task("psv_interface")
    assert spec.trainable and spec.train_env is not None and spec.validation_env is not None
    argv = with_task_overrides(["train", "task=psv_interface", "model=tanh", "eval_every=2"])
    assert argv == ["train", "task=psv_interface", "model=tanh", "eval_every=2", "algo=coerced", "collector=psv"]
    # a plant variant's yaml names the task through its defaults
    assert "algo=coerced" in with_task_overrides(["train", "task=psv_interface_extended"])
    assert with_task_overrides(["train", "task=qt_servo"]) == ["train", "task=qt_servo"]
    assert with_task_overrides(["train"]) == ["train"]


def test_tiny_coerced_training_end_to_end(tmp_path: Path) -> None:
    """What `python -m psvrl.train task=psv_interface ...` runs, in process (the CLI itself is
    exercised by tests/test_bad_inputs.py's psv case): its overrides, Hydra's config, the run."""
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment

    run = tmp_path / "run"
    args = [
        "task=psv_interface", "progress=false", "collector.envs_per_worker=4",
        "collector.frames_per_batch=40", "collector.total_frames=120", "task.episode_hours=10",
        "task.train_episode_hours=10", "task.coerce.hours=15", "eval_every=0",
        "task.steps_per_hour=12",  # 5-min plant iterations: a fifth of the cost of the thesis's 1-min ones
        "checkpoint.every=0",
    ]  # fmt: skip
    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=with_task_overrides(["train", *args])[1:])
    Experiment(cfg, run, callbacks=[]).run()
    config = (run / "config.yaml").read_text()
    assert "name: coerced" in config and "head: scheduled_pi" in config  # the task's train_overrides
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 4 * 3  # 4 copies x 3 episodes of 10 h
    # loss_bc is logged with its weight, which falls linearly to 0 at the end of phase 1:
    # 15 coerced hours x 4 copies = 60 frames (algo.bc.decay_frames follows task.coerce.hours)
    weights = {int(r["frames"]): float(r["bc_weight"]) for r in rows}
    assert weights == pytest.approx({40: 1.0 - 40 / 60, 80: 0.0, 120: 0.0})
    # the share of each batch's steps in phase 1 (10 of 10, 5 of 10, 0 hours of each copy)
    active = {int(r["frames"]): float(r["coerce_active"]) for r in rows}
    assert active == {40: 1.0, 80: 0.5, 120: 0.0}
    assert all(0.0 <= float(r["coerce_expert"]) <= float(r["coerce_active"]) for r in rows)
    assert all(r["loss_bc"] != "" for r in rows)
    result = json.loads((run / "eval.json").read_text())
    assert set(result["interface"]) == {"mse", "iae", "vc"} and result["hours"] == 10
    assert "heldout_random_16" in result


# the plant-floor layering's PI (5-minute steps, beta 0) with the analyser's feedforward, which the
# expert folds into its e_prev (docs/psv_model.md, "The plant-floor layering")
PLANT_FLOOR = {"low_level_minutes": 5, "ore_analyser": "nir", "steps_per_hour": 12, "analyser_delay_minutes": 0}


@pytest.mark.parametrize("layering", ["hourly", "plant_floor"])
@pytest.mark.parametrize("head", ["residual_pi", "scheduled_pi"])
def test_the_pi_heads_start_as_the_interface_expert(head: str, layering: str) -> None:
    """``model.head=residual_pi|scheduled_pi`` on the PSV: the untrained actor plays the
    conventional interface PI (setpoint weighting included, and on a plant floor the analyser's
    feedforward) from the expert's error terms."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from psvrl.config import ModelConfig
    from psvrl.modules import make_actor

    spec = get_task("psv_interface")
    # setpoint moves every 10 h: the setpoint weighting acts (e_prev holds beta I_SP,prev)
    layout = {"steps_per_hour": 6} if layering == "hourly" else PLANT_FLOOR
    task = spec.schema(episode_hours=40, setpoints="random", ore="noise", setpoint_period_hours=10, **layout)
    env = spec.make_env(task, num_envs=3, seed=3)
    env, pi, _ = spec.baseline("pi")(task, env, None)
    actor = make_actor(
        ModelConfig(head=head, actor_hidden=[200], actor_activation="tanh", init_std=0.1),
        env.observation_spec["observation"].shape[-1], env.action_spec_unbatched, **spec.actor_kwargs(env),
    )  # fmt: skip
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = env.rollout(40, pi, break_when_any_done=False)
        replay = actor(rollout.exclude("action", "loc", "scale", "sample_log_prob").clone())
    moving = rollout["action"].abs() < 0.99
    assert moving.float().mean() > 0.9 and rollout["action"].abs().max() > 0.1  # the PI acts
    torch.testing.assert_close(replay["action"][moving], rollout["action"][moving], atol=1e-5, rtol=1e-4)


def _compose(args: list[str]):
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(REPO / "psvrl" / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=with_task_overrides(["train", *args])[1:])


TINY = [
    "task=psv_interface", "progress=false", "collector.envs_per_worker=4", "collector.frames_per_batch=40",
    "collector.total_frames=80", "task.episode_hours=10", "task.train_episode_hours=10", "eval_every=0",
    "task.steps_per_hour=12", "checkpoint.every=0", "task.density_control=agent", "task.ore=noise",
    "task.density_setpoint=1440",  # under the tailings' 1450 kg/m^3: the sanding agent acts from the start
]  # fmt: skip


def test_the_sanding_agent_trains_alone_then_jointly_and_evaluates_from_its_checkpoint(tmp_path: Path) -> None:
    """`python -m psvrl.train task=psv_interface task.density_control=agent task.interface_control=pi`
    trains the group psv_sanding with the interface PI in the interface's place; a joint run
    starts from that checkpoint and trains both groups; `psvrl.evaluate policy=PATH` acts with
    both stored groups and reports the sanding agent's figures."""
    import torch
    from omegaconf import OmegaConf

    from psvrl.checkpoint import load_checkpoint
    from psvrl.evaluate import evaluate
    from psvrl.experiment import Experiment

    alone = tmp_path / "alone"
    experiment = Experiment(_compose([*TINY, "task.interface_control=pi"]), alone, callbacks=[])
    assert [g.name for g in experiment.groups] == ["agent", "psv_sanding"]
    assert list(experiment.learners) == ["psv_sanding"]
    start = {k: v.clone() for k, v in experiment.learners["psv_sanding"].actor.state_dict().items()}
    experiment.run()
    last = load_checkpoint(alone / "last.pt")
    assert sorted(last["groups"]) == ["psv_sanding"]  # the interface PI has no weights
    assert any(not torch.equal(v, start[k]) for k, v in last["groups"]["psv_sanding"]["actor"].items())
    rows = list(csv.DictReader((alone / "metrics.csv").open()))
    assert rows and all(r["loss_bc"] != "" for r in rows)  # algo=coerced: loss_bc toward the density PI's move
    result = json.loads((alone / "eval.json").read_text())
    assert result["sanding"]["active_hours"] > 0 and "interface_return" in result

    joint = tmp_path / "joint"
    cfg = _compose([*TINY, "algo.train_groups=[agent,psv_sanding]", f"init_policy={alone / 'best.pt'}"])
    experiment = Experiment(cfg, joint, callbacks=[])
    assert [learner.group.name for learner in experiment.trained] == ["agent", "psv_sanding"]
    loaded = experiment.learners["psv_sanding"].actor.state_dict()
    best = load_checkpoint(alone / "best.pt")["groups"]["psv_sanding"]["actor"]
    assert all(torch.equal(loaded[k], v) for k, v in best.items())  # the sanding agent starts where it left
    experiment.run()
    header = (joint / "metrics.csv").read_text().splitlines()[0]
    assert "agent/loss_objective" in header and "psv_sanding/loss_objective" in header
    both = load_checkpoint(joint / "best.pt")
    assert sorted(both["groups"]) == ["agent", "psv_sanding"]

    # evaluate the checkpoint of both groups without naming the task's group keys: the checkpoint fixes them
    out = tmp_path / "eval.json"
    evaluated = evaluate(OmegaConf.create({
        "task": {**dict(cfg.task), "density_control": "pi"}, "policy": str(joint / "best.pt"), "seed": 0,
        "out": str(out),
    }))  # fmt: skip
    assert evaluated["hours"] == 10 and "sanding" in evaluated
    assert evaluated["episode_return"] == pytest.approx(
        evaluated["interface_return"] + evaluated["sanding"]["episode_return"], rel=1e-9
    )
