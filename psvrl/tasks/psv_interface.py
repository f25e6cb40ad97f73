"""The PSV interface-level task ``psv_interface`` (thesis §4.3.5, §4.4.2): everything task-specific in one place.

* schema: :class:`~psvrl.tasks.psv_interface_schema.PSVTaskConfig` (``psvrl/conf/task/psv_interface.yaml``);
* env: :func:`psvrl.envs.psv_factory.make_psv_env`;
* metrics: :func:`psvrl.psv_metrics.psv_metrics` (Tables 4.2-4.3, §4.4.4) and its table;
* baselines: ``pi``, the env's conventional interface PI played as a policy
  (:class:`~psvrl.controllers.psv_pi.PSVInterfacePIPolicy`);
* recording: interface, tailings density, recovery rate, F_m, F_t and the vessel drawing
  (figures 4.8-4.12).

* agent groups (:func:`psv_groups`): the interface agent, the root group ``agent`` (``"action"``,
  ``"reward"``), alone by default; with ``task.density_control=agent`` also the sanding agent
  ``psv_sanding`` on ``("sanding", ...)`` keys (§4.4.4, eqs 4.45-4.51), and with
  ``task.interface_control=pi`` the interface group acts by the interface PI, so the sanding
  agent trains alone (docs/psv_model.md, "The sanding agent").

* training: ``python -m psvrl.train task=psv_interface`` trains the interface agent with
  ``model=psv`` (§4.4.1's networks), ``algo=coerced`` (A2C plus ``loss_bc`` toward the
  expert PI's move, its weight decaying over phase 1), ``collector=psv`` and
  ``eval_every=10`` unless the command line sets them (``TaskSpec.train_overrides``);
  the collector's env coerces (eqs 4.52-4.53, ``task.coerce``) for its first hours
  (:func:`~psvrl.envs.psv_factory.make_psv_train_env`), validations run uncoerced episodes
  of ``task.train_episode_hours``, the final evaluation the 4000 h standard schedule.

It ships the interface agent of one default training run (``psvrl/pretrained/psv_interface.pt``,
``policy=pretrained``; docs/psv_model.md, "The scheduled-PI agent").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from tensordict.nn import TensorDictSequential

from psvrl.controllers.psv_pi import PSVInterfacePIPolicy, PSVPIGains, PSVSandingPIPolicy
from psvrl.envs.plants.psv import nominal_inputs
from psvrl.envs.psv import PSVPlantEnv
from psvrl.envs.psv_factory import (
    SANDING_OBSERVATION,
    SANDING_REWARD,
    low_level_minutes,
    make_psv_env,
    make_psv_train_env,
    make_psv_validation_env,
    psv_expert,
    psv_pi_gains,
    psv_plant_params,
)
from psvrl.groups import AgentGroup, default_groups
from psvrl.psv_metrics import format_psv_table, psv_costs, psv_metrics, psv_validation_score, step_hours
from psvrl.recording import SHARED_COLOR, Constraint, Drawing, Plot, RecordingSpec, Series, state_values
from psvrl.tasks import TaskSpec, model_plant_model, register_task
from psvrl.tasks.psv_interface_schema import PSVTaskConfig
from psvrl.tasks.psv_interface_tables import PSV_COMPARISON, PSV_REPORT

__all__ = ["PSV_ENVELOPE", "PSV_RECORDING", "PSV_SANDING_GROUP", "PSV_SANDING_THRESHOLD", "psv_groups"]


def _pi(task: Mapping[str, Any], env: Any, options: Any = None) -> tuple:
    """The env's interface PI (its gains: those of the env's expert) as the policy; with the
    sanding agent's keys (``task.density_control=agent``) the density PI plays its move too."""
    info = {"policy": "pi", "gains": str(psv_pi_gains(env))}
    if SANDING_GROUP_ACTION in env.full_action_spec.keys(True, True):
        return env, TensorDictSequential(PSVInterfacePIPolicy(), PSVSandingPIPolicy()), info
    return env, PSVInterfacePIPolicy(), info


# ---------------------------------------------------------------------- agent groups
SANDING_GROUP_ACTION = ("sanding", "action")


# the sanding agent (§4.3.5 "Sanding Prevention", §4.4.4): actor input eq 4.45 (+ the held F_t and
# the density change, task.sanding.observation), its critic reads the same, reward eq 4.51;
# the done entries are the env's (one episode clock for both agents)
def _sanding_actor_kwargs(env: Any) -> dict:
    """The sanding actor's task arguments: the control step in hours (no PI loops: ``head=move``)."""
    return {"dt": psv_expert(env).dt_hours}


PSV_SANDING_GROUP = AgentGroup(
    "psv_sanding",
    observation_key=SANDING_OBSERVATION,
    action_key=SANDING_GROUP_ACTION,
    critic_key=SANDING_OBSERVATION,
    reward_key=SANDING_REWARD,
    episode_reward_key=("sanding", "episode_reward"),
    # the density PI is not written in the PI heads' form (psvrl.modules.models.LoopGains):
    # the sanding actor is the thesis's move head whatever model.head the interface agent has
    model=(("head", "move"),),
    actor_kwargs=_sanding_actor_kwargs,
    # algo.terms=[constraint]: the sanding agent keeps the tailings' limit (the interface's is the interface agent's)
    costs=("sanding", "sanding_excess"),
)


def psv_groups(env: Any) -> tuple[AgentGroup, ...]:
    """The PSV task's agent groups on ``env`` (``TaskSpec.groups``).

    The interface agent is the root group ``agent`` (the single-agent case of every other
    task, so a checkpoint of the interface agent alone loads into it by name); it acts by the
    interface PI where ``task.interface_control=pi``. ``task.density_control=agent`` adds the
    sanding agent ``psv_sanding`` after it: the collector's policy moves F_m first, then F_t,
    and the env applies them in that order (docs/psv_model.md, "The sanding agent").
    """
    controls = getattr(env, "psv_controls", {"interface": "agent", "density": "pi"})
    (interface,) = default_groups(env)
    # algo.terms=[constraint]: the interface agent keeps the interface's range, the density loop the tailings'
    interface = dataclasses.replace(interface, costs=("interface_outside", "interface_excess"))
    if controls["interface"] == "pi":
        interface = dataclasses.replace(interface, controller=_interface_pi)
    if controls["density"] != "agent":
        return (interface,)
    return interface, PSV_SANDING_GROUP


def _interface_pi(env: Any) -> PSVInterfacePIPolicy:
    return PSVInterfacePIPolicy()


def actor_kwargs(env: Any) -> dict:
    """:func:`psvrl.modules.make_actor`'s task arguments: the interface PI's loop (``model.head=
    residual_pi`` or ``scheduled_pi`` start as the expert), the control step in hours (1 h;
    ``task.low_level_minutes`` / 60 on a plant floor)."""
    return {"loop_gains": psv_expert(env).loop_gains(), "dt": psv_expert(env).dt_hours}


# ---------------------------------------------------------------------- recording
PSV_SANDING_THRESHOLD = 1480.0  # kg/m^3, §4.4.4: tailings denser than this sand the vessel
PSV_SECONDS_PER_STEP = 3600.0  # one env step is the 1 h control step of §4.3.5
# the interface limits of §4.3.5 drawn in the recording (18.8 / 28.2 m, the default setpoint range)
PSV_ENVELOPE = {"interface_low": 18.8, "interface_high": 28.2}


def _psv_params(task: Mapping[str, Any]) -> Any:
    return psv_plant_params(task)


def _psv_middlings_flow(task: Mapping[str, Any]) -> float:
    """F_m-bar (m^3/s), the centre of eq 4.33's bounds."""
    return float(nominal_inputs(_psv_params(task))[1].middlings_flow)


def _psv_tailings_bound() -> float:
    return float(PSVPIGains().bound)  # eq 4.49 (make_psv_env runs the env with the default gains)


def _coerce_share(batch: Any, expert: bool) -> float:
    """Share of a batch's steps in coerced learning's first phase, or (``expert``) where the
    demultiplexer applied the expert's move (eq 4.52's first case); NaN without the keys."""
    active = batch.get(("next", "coerce", "active"), None)
    if active is None:
        return float("nan")
    if expert:
        active = active & batch["next", "coerce", "in_band"]
    return float(active.float().mean())


# metrics.csv's columns of coerced learning (TaskSpec.train_stats)
PSV_TRAIN_STATS = (
    ("coerce_active", lambda batch: _coerce_share(batch, expert=False)),
    ("coerce_expert", lambda batch: _coerce_share(batch, expert=True)),
)


def _psv_summary(rollout: Any) -> dict:
    """Per agent, mean over episodes: interface tracking, sanding, recovery, time outside the envelope."""
    interface = rollout["next", "measurement", "interface"][..., 0].double()
    setpoint = rollout["setpoint", "interface"][..., 0].double()
    density = rollout["next", "measurement", "tailings_density"][..., 0].double()
    low = float(PSV_ENVELOPE["interface_low"])
    high = float(PSV_ENVELOPE["interface_high"])
    outside_level = (interface < low) | (interface > high)
    sanding = density > PSV_SANDING_THRESHOLD
    dt = step_hours(rollout)  # hours a step (1; a plant-floor layering's low_level_minutes / 60)
    return {
        "interface_mae": float((interface - setpoint).abs().mean()),
        "max_tailings_density": float(density.amax(-1).mean()),
        # bitumen out over bitumen in over the episode (psv_metrics.rr_mean), not the mean of the
        # hourly eq 4.13 ratios, which a noisy ore biases upward (0.781 against 0.758 seen)
        "mean_recovery_rate": float(psv_metrics(rollout)["rr_mean"]),
        "hours_outside_interface_limits": float(outside_level.double().sum(-1).mean()) * dt,
        "hours_over_sanding_threshold": float(sanding.double().sum(-1).mean()) * dt,
        "hours_outside_envelope": float((outside_level | sanding).double().sum(-1).mean()) * dt,
        "episode_return": float(rollout["next", "reward"].double().sum(dim=(-2, -1)).mean()),
        "hours": round(interface.shape[-1] * dt),
    }


def _psv_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """The ``/summary`` table of :func:`_psv_summary` results, one row per agent."""
    lines = [
        (
            "| controller | mean abs interface error [m] | max tailings density [kg/m³] | mean recovery rate | "
            f"h outside {PSV_ENVELOPE['interface_low']:g}–{PSV_ENVELOPE['interface_high']:g} m | "
            f"h over {PSV_SANDING_THRESHOLD:g} kg/m³ | h outside envelope | return |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for agent, m in metrics.items():
        lines.append(
            f"| {labels[agent]} | {m['interface_mae']:.3f} | {m['max_tailings_density']:.1f} | "
            f"{m['mean_recovery_rate']:.4f} | {m['hours_outside_interface_limits']:.0f} | "
            f"{m['hours_over_sanding_threshold']:.0f} | {m['hours_outside_envelope']:.0f} of {m['hours']} | "
            f"{m['episode_return']:.1f} |"
        )
    return "\n".join(lines)


PSV_VESSEL_WIDTH = 12.0  # drawing units: metres of height are drawn 1:1, the width is schematic


def _psv_layers(task: Mapping[str, Any]) -> tuple[float, float, float]:
    """(area m^2, settling height m, tailings height m) of the vessel drawing."""
    p = _psv_params(task)
    return float(p.area), float(p.settling_height), float(p.tailings_volume / p.area)


def _density_colors(density: np.ndarray) -> np.ndarray:
    """Tailings colour per sample: sand-yellow at the density setpoint's side, red at the 1480 threshold."""
    t = np.clip((density - 1400.0) / (PSV_SANDING_THRESHOLD - 1400.0), 0.0, 1.0)[:, None]
    light, dark = np.array([230.0, 200.0, 120.0]), np.array([200.0, 30.0, 30.0])
    return np.round(light + (dark - light) * t).astype(np.uint8)


def _psv_log_vessel(rec: Any, entity: str, episode: Any, task: Mapping[str, Any], indexes: list) -> None:
    """Froth over middlings in the settling zone, tailings below coloured by their density; y grows down."""
    import rerun as rr  # here: a recording is rare, and rerun takes ~0.5 s to import

    area, height, tail = _psv_layers(task)
    w = PSV_VESSEL_WIDTH
    rec.log(
        f"{entity}/walls",
        rr.Boxes2D(
            centers=[(w / 2, height / 2), (w / 2, height + tail / 2)],
            half_sizes=[(w / 2, height / 2), (w / 2, tail / 2)],
            colors=[(120, 120, 120)],
            labels=["settling zone", "tailings"],
        ),
        static=True,
    )
    froth = np.clip(state_values(episode, ("plant", "froth_volume"))[:, 0] / area, 0.0, height)
    density = state_values(episode, ("measurement", "tailings_density"))[:, 0]
    steps = froth.shape[0]
    inner = w / 2 - 0.3
    centers = np.empty((steps, 3, 2))
    half = np.empty((steps, 3, 2))
    centers[:, :, 0], half[:, :, 0] = w / 2, inner
    centers[:, 0, 1], half[:, 0, 1] = froth / 2, np.maximum(froth / 2, 1e-3)  # froth on top
    centers[:, 1, 1], half[:, 1, 1] = (froth + height) / 2, np.maximum((height - froth) / 2, 1e-3)  # middlings
    centers[:, 2, 1], half[:, 2, 1] = height + tail / 2, tail / 2 - 0.15  # tailings
    colors = np.empty((steps, 3, 4), dtype=np.uint8)
    colors[:, 0] = (60, 40, 20, 255)  # bitumen froth
    colors[:, 1] = (150, 130, 100, 255)  # middlings
    colors[:, 2, :3], colors[:, 2, 3] = _density_colors(density), 255
    rec.send_columns(
        f"{entity}/layers",
        indexes=indexes,
        columns=rr.Boxes2D.columns(
            centers=centers.reshape(-1, 2), half_sizes=half.reshape(-1, 2), colors=colors.reshape(-1, 4)
        ).partition([3] * steps),
    )
    # the interface setpoint, mapped from the thesis scale onto the drawn froth thickness
    p = _psv_params(task)
    sp = episode["setpoint", "interface"].reshape(-1).numpy().astype(np.float64)
    sp = np.concatenate([sp, sp[-1:]])  # the last state keeps the last setpoint
    y = np.clip(p.froth_thickness + (sp - p.thesis_level_nominal) / p.thesis_level_per_metre, 0.0, height)
    strips = np.empty((steps, 2, 2))
    strips[:, 0, 0], strips[:, 1, 0], strips[:, :, 1] = -1.0, w + 1.0, y[:, None]
    rec.log(f"{entity}/setpoint", rr.LineStrips2D.from_fields(colors=[SHARED_COLOR], radii=[0.08]), static=True)
    rec.send_columns(
        f"{entity}/setpoint",
        indexes=indexes,
        columns=rr.LineStrips2D.columns(strips=list(strips)).partition([1] * steps),
    )


def _psv_vessel_view(entity: str, name: str, task: Mapping[str, Any]) -> Any:
    import rerun.blueprint as rrb  # here: a recording is rare, and rerun takes ~0.5 s to import

    _, height, tail = _psv_layers(task)
    return rrb.Spatial2DView(
        origin=entity,
        name=name,
        visual_bounds=rrb.VisualBounds2D(x_range=[-2.0, PSV_VESSEL_WIDTH + 2.0], y_range=[-1.0, height + tail + 1.0]),
    )


PSV_RECORDING = RecordingSpec(
    task="psv_interface",
    series=(
        Series("interface", ("measurement", "interface"), 0, "state", "interface"),
        Series("tailings_density", ("measurement", "tailings_density"), 0, "state", "tailings density"),
        Series("recovery_rate", ("measurement", "recovery_rate"), 0, "state", "recovery rate"),
        Series("flow/F_m", ("plant", "F_m"), 0, "state", "F_m"),
        Series("flow/F_t", ("plant", "F_t"), 0, "state", "F_t"),
        # each agent under its own entity path: the interface agent's move and reward, the sanding agent's
        Series("interface_agent/action", ("action",), 0, "input", "ΔF_m (normalised)", step_after=True),
        Series("interface_agent/reward", ("reward",), 0, "outcome", "interface reward"),
        Series(
            "sanding_agent/action",
            SANDING_GROUP_ACTION,
            0,
            "input",
            "ΔF_t (normalised)",
            step_after=True,
            optional=True,
        ),
        Series("sanding_agent/reward", ("sanding", "reward"), 0, "outcome", "sanding reward (eq 4.51)", optional=True),
        Series(
            "setpoint/interface",
            ("setpoint", "interface"),
            0,
            "input",
            "interface setpoint",
            shared=True,
            step_after=True,
        ),
        Series(
            "setpoint/tailings_density",
            ("setpoint", "tailings_density"),
            0,
            "input",
            "density setpoint",
            shared=True,
            step_after=True,
        ),
        Series("ore/bitumen", ("measurement", "ore_bitumen"), 0, "state", "ore bitumen fraction", shared=True),
    ),
    constraints=(
        Constraint("interface_low", "interface low limit", lambda task: PSV_ENVELOPE["interface_low"]),
        Constraint("interface_high", "interface high limit", lambda task: PSV_ENVELOPE["interface_high"]),
        Constraint("sanding", "sanding threshold", lambda task: PSV_SANDING_THRESHOLD),
        Constraint(
            "F_m_min",
            "F_m −20 % (eq 4.33)",
            lambda task: (1 - float(task["middlings_bound"])) * _psv_middlings_flow(task),
        ),
        Constraint(
            "F_m_max",
            "F_m +20 % (eq 4.33)",
            lambda task: (1 + float(task["middlings_bound"])) * _psv_middlings_flow(task),
        ),
        Constraint(
            "F_t_min", "F_t −20 % (eq 4.49)", lambda task: (1 - _psv_tailings_bound()) * _psv_params(task).tailings_flow
        ),
        Constraint(
            "F_t_max", "F_t +20 % (eq 4.49)", lambda task: (1 + _psv_tailings_bound()) * _psv_params(task).tailings_flow
        ),
    ),
    columns=(
        (  # figures 4.9-4.12: interface against its setpoint, tailings density, recovery rate
            Plot(
                "interface against setpoint [m]",
                ("setpoint/interface", "interface"),
                ("interface_low", "interface_high"),
            ),
            Plot("tailings density [kg/m³]", ("setpoint/tailings_density", "tailings_density"), ("sanding",)),
            Plot("recovery rate (eq 4.13)", ("recovery_rate",)),
            Plot("ore bitumen (volume fraction)", ("ore/bitumen",)),
        ),
        (
            Plot("F_m, middlings [m³/s]", ("flow/F_m",), ("F_m_min", "F_m_max")),
            Plot("F_t, tailings [m³/s]", ("flow/F_t",), ("F_t_min", "F_t_max")),
            Plot("move ΔF_m (normalised action)", ("interface_agent/action",)),
            Plot("reward per hour (eq 4.37)", ("interface_agent/reward",)),
            Plot("sanding agent: move ΔF_t (normalised action)", ("sanding_agent/action",)),
            Plot("sanding agent: reward per hour (eq 4.51)", ("sanding_agent/reward",)),
        ),
    ),
    drawing=Drawing("vessel", _psv_log_vessel, _psv_vessel_view),
    summary=_psv_summary,
    markdown=_psv_markdown,
    dt=lambda task: PSV_SECONDS_PER_STEP * low_level_minutes(task) / 60,
    episode_steps=lambda task: int(task["episode_hours"]) * 60 // low_level_minutes(task),
)


# the default budgets: what the interface PI (the regulated interface, §4.4.2) spends on the task's
# evaluation episode: none (python -m psvrl.evaluate task=psv_interface policy=pi: 0 h outside the
# range, 0 h above 1480 kg/m^3 over the 4000 h of the standard schedule with constant ore)
PSV_INTERFACE_COSTS = psv_costs()

register_task(
    TaskSpec(
        name="psv_interface",
        schema=PSVTaskConfig,
        controller_model=model_plant_model,
        costs=PSV_INTERFACE_COSTS,
        cost_step_hours=lambda env: float(env.base_env.control_hours),  # 1 h (§4.3.5), shorter on a plant floor
        make_env=make_psv_env,
        metrics=psv_metrics,
        format_table=format_psv_table,
        summary_keys=("interface", "violations", "rho_t_max", "rr_mean", "episode_return"),
        baselines={"pi": _pi},
        actor_kwargs=actor_kwargs,
        recording=PSV_RECORDING,
        trainable=True,
        base_env_type=PSVPlantEnv,
        pretrained="psv_interface.pt",
        groups=psv_groups,
        group_keys=("density_control", "interface_control", "sanding"),
        # a checkpoint acts at the rate and on the observation it was trained with (the plant-floor layering)
        checkpoint_keys=("observation", "low_level_minutes", "ore_analyser"),
        train_env=make_psv_train_env,
        validation_env=make_psv_validation_env,
        # what `python -m psvrl.train task=psv_interface` trains with (docs/psv_model.md, "Training")
        train_overrides={"model": "psv", "algo": "coerced", "collector": "psv", "eval_every": "10"},
        train_stats=PSV_TRAIN_STATS,
        comparison=PSV_COMPARISON,  # psvrl.compare's and psvrl.report's tables (psv_interface_tables.py)
        report=PSV_REPORT,
        validation_score=psv_validation_score,  # hours outside the constraints first, then the return
    )
)
