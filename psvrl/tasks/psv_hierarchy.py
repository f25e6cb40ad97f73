"""The PSV hierarchy ``psv_hierarchy`` (thesis §4.3.6, §4.4.3, eqs 4.38-4.44, Table 4.3).

A supervisory agent moves the interface setpoint every 2 h (the lab sample's period, §4.3.6)
over the low-level loops of the interface task, which run every hour on the plant's
1-minute iterations: the interface loop (the PI, the shipped interface agent or a
checkpoint, ``task.interface_policy``) and the sanding loop (the PI in the env or a
checkpoint's sanding agent, ``task.sanding_policy``), one after the other each hour. The env
is :class:`psvrl.envs.hierarchy.HierarchicalEnv` over :func:`psvrl.envs.psv_factory.make_psv_env`
(the interface task's env with the setpoint held, ``setpoints=held``): nesting is
configuration.

* The supervisor's observation (``task.supervisor_observation``): ``thesis`` is eq 4.38,
  ``[RR, RR_SP]``, RR the block's windowed recovery (bitumen out with the froth over bitumen
  in, over the 2 h) and RR_SP the regulated steady recovery (23.5 m, nominal ore);
  ``lab`` (default) adds the 2-hourly lab sample of the ore's bitumen (the block's mean
  volume fraction: §4.3.6's reason for the 2 h step), the setpoint and the interface, without
  which an incremental setpoint move has no state to act from.
* The action (``task.supervisor_action``): ``move`` is eqs 4.40-4.41's, ``ΔI_SP = 1.2 a`` m,
  ``a`` in [-1, 1]; ``target`` (default) names a setpoint in 18.8-28.2 m that the setpoint moves
  toward by at most 1.2 m per step (eq 4.41's bound kept; the policy's mean is then the
  setpoint, a static map from the lab sample, which A2C learns where the increments did not:
  docs/psv_model.md, "The hierarchy"). Either way the setpoint stays in 18.8-28.2 m.
* The reward (``task.reward``): ``thesis``, eq 4.44 as printed, ``ΔRR - 0.5 ΔI_SP`` (signed:
  it pays for lowering the setpoint, docs/psv_model.md "The hierarchy"); ``economic``, the
  block's economic objective (:func:`psvrl.psv_metrics.economic_rate`), inventory-corrected
  (the froth's change of bitumen and of water + solids counted as if it had overflowed), as a
  percentage gain over the regulated steady objective, less ``task.move_penalty |ΔI_SP|``.
* The critic (``task.supervisor_critic``): the actor's input, or eqs 4.42-4.43's ``[ΔRR, -ΔI_SP]``.
* Baselines (``policy=``): ``regulated`` or ``pi`` (23.5 m, Table 4.3's comparison), ``fixed:X`` (any
  fixed setpoint, reached at the eq 4.41 rate), ``best_fixed`` (the fixed setpoint best on
  the training ore, by a simulated sweep), ``oracle`` (the steady-state optimum of the present
  ore, :func:`psvrl.psv_optimum.oracle_table`, re-solved every 2 h).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, RewardSum, TransformedEnv

from psvrl.config import as_dict, check_choice, plain
from psvrl.controllers.psv_pi import PSVInterfacePIPolicy
from psvrl.envs.hierarchy import HierarchicalEnv, SetpointMove, low_steps
from psvrl.envs.plants.psv import BITUMEN, psv_variant
from psvrl.envs.psv import GENERATED_ORES
from psvrl.envs.psv_factory import flat_normalised, make_psv_env, psv_plant_params
from psvrl.envs.transforms import Aggregate
from psvrl.groups import compose_policy
from psvrl.metrics import cost_report
from psvrl.psv_metrics import (
    PSV_SANDING_THRESHOLD,
    PSVPrices,
    economic_rate,
    format_psv_table,
    psv_costs,
    psv_metrics,
)
from psvrl.tasks import TaskSpec, model_plant_model, register_task
from psvrl.tasks.psv_hierarchy_schema import PSVHierarchyConfig
from psvrl.tasks.psv_interface_schema import PSVTaskConfig

__all__ = [
    "REGULATED_SETPOINT",
    "SUPERVISOR_OBSERVATIONS",
    "SetpointTarget",
    "best_fixed_setpoint",
    "make_psv_hierarchy_env",
    "psv_hierarchy_metrics",
]

REGULATED_SETPOINT = 23.5  # thesis m: the regulated interface of Table 4.3 (the nominal level)
SUPERVISOR = "supervisor"
INTERFACE_SP = ("setpoint", "interface")
REWARDS = ("thesis", "economic")
_S = SUPERVISOR

# The supervisor's flat input "observation" (task.supervisor_observation).
SUPERVISOR_OBSERVATIONS: dict[str, list] = {
    "thesis": [(_S, "recovery_rate"), (_S, "rr_setpoint")],  # eq 4.38
    "lab": [(_S, "recovery_rate"), (_S, "rr_setpoint"), (_S, "ore_sample"), (_S, "setpoint"), (_S, "interface")],
}
SUPERVISOR_CRITICS: dict[str, list | None] = {
    "actor": None,
    "thesis": [(_S, "rr_error"), (_S, "negative_move")],  # eqs 4.42-4.43
}
# the block's sums and means of the hour's outputs (what the supervisor sees of its 2 h)
SUPERVISOR_AGGREGATES = {
    (_S, "bitumen_in"): Aggregate("sum", ("measurement", "bitumen_in")),
    (_S, "bitumen_froth"): Aggregate("sum", ("measurement", "bitumen_froth")),
    (_S, "froth_water_solids"): Aggregate("sum", ("measurement", "froth_water_solids")),
    (_S, "froth_bitumen_change"): Aggregate("sum", ("measurement", "froth_bitumen_change")),
    (_S, "ore_sample"): Aggregate("mean", ("measurement", "ore_bitumen")),  # the 2-hourly lab sample
    # the block's extremes of every minute, for the constraints (§4.3.5 limits, §4.4.4 threshold)
    (_S, "interface_max"): Aggregate("max", ("measurement", "interface_max")),
    (_S, "interface_min"): Aggregate("min", ("measurement", "interface_min")),
    (_S, "tailings_density_max"): Aggregate("max", ("measurement", "tailings_density_max")),
    # the block's costs (the low env's hourly cost vector, summed: hours and integrals of its 2 h)
    "cost": Aggregate("sum", "cost"),
}
_EXTRA = ("recovery_rate", "recovery_rate_corrected", "rr_setpoint", "rr_error", "economic", "economic_gain",
          "economic_corrected", "economic_gain_corrected", "setpoint", "interface", "setpoint_move",
          "negative_move")  # fmt: skip
_HIERARCHY_ONLY = {f for f in PSVHierarchyConfig.__dataclass_fields__} - set(PSVTaskConfig.__dataclass_fields__)


def _task(task: Any) -> dict:
    task = {**as_dict(PSVHierarchyConfig()), **as_dict(task)}
    check_choice(task, "reward", {r: None for r in REWARDS})
    check_choice(task, "supervisor_observation", SUPERVISOR_OBSERVATIONS)
    check_choice(task, "supervisor_critic", SUPERVISOR_CRITICS)
    check_choice(task, "supervisor_action", {m: None for m in SetpointMove.MODES})
    hours = task["supervisor_hours"]
    if not (isinstance(hours, int) and not isinstance(hours, bool) and hours >= 1):
        raise ValueError(f"task.supervisor_hours={hours!r} must be an integer >= 1")
    for key in ("episode_hours", "train_episode_hours"):
        value = task[key]
        if value is not None and int(value) % hours:
            raise ValueError(
                f"task.{key}={value!r} must be a multiple of task.supervisor_hours={hours} (whole supervisory steps)"
            )
    move = task["setpoint_move"]
    if not (isinstance(move, (int, float)) and 0 < move <= (task["setpoint_high"] - task["setpoint_low"]) / 2):
        raise ValueError(f"task.setpoint_move={move!r} must be a number in (0, half the setpoint range]")
    for key in ("move_penalty", "limit_penalty"):
        penalty = task[key]
        if not (
            isinstance(penalty, (int, float))
            and not isinstance(penalty, bool)
            and math.isfinite(penalty)
            and penalty >= 0
        ):
            raise ValueError(f"task.{key}={penalty!r} must be a finite number >= 0")
    return task


@functools.lru_cache(maxsize=16)
def _references(plant_json: str) -> tuple[float, float]:
    """(RR_SP, J_ref): the regulated steady recovery (eq 4.13) and objective ($/h) at 23.5 m, nominal ore."""
    from psvrl.psv_optimum import steady_objective

    params = psv_plant_params({"plant": json.loads(plant_json)})
    objective, rr = steady_objective(params, torch.tensor([REGULATED_SETPOINT], dtype=torch.float64), PSVPrices())
    return float(rr[0]), float(objective[0])


SANDING_PRETRAINED = "psv_sanding.pt"  # the shipped sanding agent (a psv_interface checkpoint, group psv_sanding)


def _sanding_spec(spec: str) -> str:
    """``task.sanding_policy``'s checkpoint: ``pretrained`` is the shipped sanding agent."""
    if spec == "pretrained":
        from importlib import resources

        return str(resources.files("psvrl") / "pretrained" / SANDING_PRETRAINED)
    return spec


def _low_task(task: Mapping) -> dict:
    """The low env's task: the interface task's keys, the setpoint held, the checkpoints' layouts."""
    from psvrl.policies import checkpoint_task_overrides

    low = {k: v for k, v in task.items() if k not in _HIERARCHY_ONLY}
    low["name"], low["setpoints"] = "psv_interface", "held"
    if task["interface_policy"] != "pi":
        saved = checkpoint_task_overrides(task["interface_policy"], "psv_interface")
        # the low level's controllers keep the hierarchy's own model (its checkpoint's, else its
        # plant), not the interface checkpoint's: the shipped interface agent was trained on the
        # thesis plant, and the hierarchy's supervisor was trained over it with the extended
        # plant's F_m-bar (1.7 % lower) as its model (docs/design.md, "A policy carries its own model")
        saved.pop("model_plant", None)
        low.update(saved)
    if task["sanding_policy"] != "pi":
        low["density_control"] = "agent"
        saved = checkpoint_task_overrides(_sanding_spec(task["sanding_policy"]), "psv_interface")
        low["sanding"] = saved.get("sanding", low["sanding"])
    return low


def _low_policy(task: Mapping, low_env: Any) -> TensorDictModuleBase:
    """The interface loop, then the sanding loop (each hour one after the other, §4.4.4)."""
    from psvrl.policies import group_actor_from_checkpoint, load_task_checkpoint

    modules = []
    if task["interface_policy"] == "pi":
        modules.append(PSVInterfacePIPolicy())
    else:
        checkpoint = load_task_checkpoint(task["interface_policy"], "psv_interface", what="task.interface_policy")
        modules.append(group_actor_from_checkpoint(checkpoint, "agent", low_env))
    if task["sanding_policy"] != "pi":
        checkpoint = load_task_checkpoint(
            _sanding_spec(task["sanding_policy"]), "psv_interface", what="task.sanding_policy"
        )
        modules.append(group_actor_from_checkpoint(checkpoint, "psv_sanding", low_env))
    return compose_policy(modules).eval()


def _observe(rr_setpoint: float, j_ref: float, hours: int):
    def observe(out: TensorDictBase, step_input: TensorDictBase | None) -> TensorDictBase:
        low = out.get("low")
        b_in, b_froth = out.get((_S, "bitumen_in")), out.get((_S, "bitumen_froth"))
        started = b_in > 0  # at reset nothing has flowed yet: eq 4.13 at the reset state
        safe_in = torch.where(started, b_in, torch.ones_like(b_in))
        instantaneous = low.get(("measurement", "recovery_rate"))
        rr = torch.where(started, b_froth / safe_in, instantaneous)
        corrected = torch.where(started, (b_froth + out.get((_S, "froth_bitumen_change"))) / safe_in, instantaneous)
        water_solids = out.get((_S, "froth_water_solids"))
        economic = economic_rate(b_froth, water_solids) / hours  # $/h over the block
        economic = torch.where(started, economic, torch.full_like(economic, j_ref))
        setpoint = low.get(INTERFACE_SP)
        if step_input is None:
            move, corrected_economic = torch.zeros_like(setpoint), economic
        else:
            move = setpoint - step_input.get(("low", *INTERFACE_SP))
            # the froth held back (or drained) over the block, valued as if it had overflowed
            bitumen_held, water_solids_held = _froth_holdup(low)
            bitumen_before, water_solids_before = _froth_holdup(step_input.get("low"))
            corrected_economic = (
                economic_rate(
                    b_froth + bitumen_held - bitumen_before, water_solids + water_solids_held - water_solids_before
                )
                / hours
            )
        values = {
            "recovery_rate": rr,
            "recovery_rate_corrected": corrected,
            "rr_setpoint": torch.full_like(rr, rr_setpoint),
            "rr_error": rr - rr_setpoint,  # eq 4.43
            "economic": economic,
            "economic_gain": 100.0 * (economic / j_ref - 1.0),  # % over the regulated steady objective
            "economic_corrected": corrected_economic,
            "economic_gain_corrected": 100.0 * (corrected_economic / j_ref - 1.0),
            "setpoint": setpoint,
            "interface": low.get(("measurement", "interface")),
            "setpoint_move": move,  # dI_SP applied at the block's start (m)
            "negative_move": -move,  # eq 4.42's -dI_SP
        }
        for key, value in values.items():
            out.set((_S, key), value)
        return out

    return observe


def _froth_holdup(low: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Bitumen, and water + solids, held in the froth layer (m^3, ``[*B, 1]``)."""
    volume = low.get(("plant", "froth_volume"))
    bitumen = volume * low.get(("plant", "froth"))[..., BITUMEN].sum(-1, keepdim=True)
    return bitumen, volume - bitumen


def _reward(kind: str, move_penalty: float, limit_penalty: float, limits: tuple[float, float]):
    low, high = limits

    def excursion(out: TensorDictBase) -> torch.Tensor:
        """m by which the block's interface left the limits, plus 20 kg/m^3 of density over 1480 as 1."""
        above = (out.get((_S, "interface_max")) - high).clamp_min(0.0)
        below = (low - out.get((_S, "interface_min"))).clamp_min(0.0)
        sanding = (out.get((_S, "tailings_density_max")) - PSV_SANDING_THRESHOLD).clamp_min(0.0) / 20.0
        return above + below + sanding

    if kind == "thesis":  # eq 4.44 as printed: dRR - 0.5 dI_SP (signed)
        return lambda out, step_input: out.get((_S, "rr_error")) - 0.5 * out.get((_S, "setpoint_move"))
    # the inventory-corrected gain: holding froth back or draining it earns nothing by itself
    return lambda out, step_input: (
        out.get((_S, "economic_gain_corrected"))
        - move_penalty * out.get((_S, "setpoint_move")).abs()
        - limit_penalty * excursion(out)
    )


def _norm(keys: list, task: Mapping, rr_setpoint: float, ore_nominal: float) -> tuple[torch.Tensor, torch.Tensor]:
    low, high = float(task["setpoint_low"]), float(task["setpoint_high"])
    loc, scale = [], []
    for key in keys:
        leaf = key[-1]
        if leaf in ("recovery_rate", "rr_setpoint"):
            loc.append(rr_setpoint), scale.append(0.05)
        elif leaf == "rr_error":
            loc.append(0.0), scale.append(0.05)
        elif leaf == "ore_sample":  # ±30 % -> ±2
            loc.append(ore_nominal), scale.append(0.15 * ore_nominal)
        elif leaf == "negative_move":
            loc.append(0.0), scale.append(float(task["setpoint_move"]))
        else:  # setpoint, interface: the range -> ±2
            loc.append((low + high) / 2), scale.append((high - low) / 4)
    return torch.tensor(loc), torch.tensor(scale)


def _command(task: Mapping) -> SetpointMove:
    """The supervisor's action on the interface setpoint (eq 4.41's bound, the 18.8-28.2 m range)."""
    return SetpointMove(
        INTERFACE_SP, float(task["setpoint_move"]), float(task["setpoint_low"]), float(task["setpoint_high"]),
        mode=task["supervisor_action"], held_key=(_S, "setpoint"),
    )  # fmt: skip


def make_psv_hierarchy_env(
    task: Any,
    *,
    num_envs: int = 0,
    seed: int = 0,
    setpoints: str | None = None,
    device: str | torch.device = "cpu",
    role: str = "evaluate",
    trace: bool = True,
) -> TransformedEnv:
    """The supervisor's env of ``task`` (a :class:`PSVHierarchyConfig`, DictConfig or mapping).

    The arguments are every task's (:attr:`psvrl.tasks.TaskSpec.make_env`); ``setpoints`` is
    the supervisor's to set: ``held``, ``standard`` and ``random`` (the entry points' defaults)
    mean it, anything else is refused. ``trace``: keep the hours under each step (for the
    evaluation's figures, :func:`psvrl.envs.hierarchy.low_steps`).
    """
    task = _task(task)
    spec = setpoints or task["setpoints"]
    if spec not in ("held", "standard", "random"):
        raise ValueError(
            f"task.setpoints={spec!r}: in psv_hierarchy the supervisor sets the interface setpoint (allowed: 'held')"
        )
    low_task = _low_task(task)
    low_env = make_psv_env(low_task, num_envs=num_envs, seed=seed, setpoints="held", device=device, role=role)
    hours = int(task["supervisor_hours"])
    # the low level's steps in a supervisory block: hours in the thesis's layering, more on a plant floor
    steps = hours * 60 // low_env.base_env.control_minutes
    rr_setpoint, j_ref = _references(json.dumps(as_dict(task["plant"]), sort_keys=True))
    env = HierarchicalEnv(
        low_env,
        _low_policy(task, low_env),
        _command(task),
        steps=steps,
        aggregate=SUPERVISOR_AGGREGATES,
        observe=_observe(rr_setpoint, j_ref, hours),
        extra_observation={(_S, k): Unbounded(shape=(1,)) for k in _EXTRA},
        reward=_reward(
            task["reward"],
            float(task["move_penalty"]),
            float(task["limit_penalty"]),
            (float(task["setpoint_low"]), float(task["setpoint_high"])),
        ),
        trace=trace,
    )
    ore_nominal = float(low_env.base_env.plant.ore_volume_fractions[0])
    keys = SUPERVISOR_OBSERVATIONS[task["supervisor_observation"]]
    loc, scale = _norm(keys, task, rr_setpoint, ore_nominal)
    transforms = flat_normalised(keys, "observation", loc, scale, device)
    critic = SUPERVISOR_CRITICS[task["supervisor_critic"]]
    if critic is not None:
        c_loc, c_scale = _norm(critic, task, rr_setpoint, ore_nominal)
        transforms += flat_normalised(critic, "critic_observation", c_loc, c_scale, device)
    transforms.append(RewardSum())
    return TransformedEnv(env, Compose(*transforms))


# what a supervisor's checkpoint fixes when evaluated: its inputs, and the low-level layering it
# was trained over (the plant floor's)
SUPERVISOR_CHECKPOINT_KEYS = (
    "observation", "supervisor_observation", "supervisor_action", "supervisor_critic",
    "low_level_minutes", "ore_analyser",
)  # fmt: skip


def _block_hours(env: Any) -> float:
    """The hours of a supervisory step of ``env``: its block of low-level steps times their hours."""
    base = env.base_env
    return float(base.steps) * float(base.low_env.base_env.control_hours)


def make_psv_hierarchy_train_env(task: Any, **kwargs: Any) -> TransformedEnv:
    """The collector's env: ``task.train_episode_hours`` long, no hourly trace."""
    return make_psv_hierarchy_env(task, role="train", trace=False, **kwargs)


def make_psv_hierarchy_validation_env(task: Any, **kwargs: Any) -> TransformedEnv:
    """The validations' env: ``task.train_episode_hours`` long, with the hourly trace the metrics read."""
    return make_psv_hierarchy_env(task, role="validate", **kwargs)


# ---------------------------------------------------------------------- metrics
# A deliberate setpoint move: above 0.05 m in a supervisory step (about 4 % of eq 4.41's 1.2 m
# bound, and the resolution best_fixed is found to); a policy's jitter below it is not a move.
SETPOINT_MOVE_THRESHOLD = 0.05  # thesis m
# A signal varies when its standard deviation exceeds this share of its magnitude: float32
# round-off of a constant (about 6e-8 relative) must not read as a variation.
VARIES_RTOL = 1e-5


def psv_hierarchy_metrics(rollout: TensorDictBase) -> dict:
    """The interface task's figures of the hours under the supervisor (:func:`psv_metrics`), and the supervisor's.

    ``episode_return`` is the supervisor's (validation picks ``best.pt`` by it); the low level's
    is ``low_episode_return``. ``supervisor``: ``setpoint_mean`` (m, over the hours),
    ``setpoint_final`` (m), ``setpoint_moves`` (supervisory steps that moved it by more than
    :data:`SETPOINT_MOVE_THRESHOLD`), ``ore_tracking`` (the correlation over every step of the lab
    sample it read and the setpoint it set; NaN, written ``null``, where either is constant), and the
    means over its steps of the windowed RR, the inventory-corrected RR and the economic gain (%).
    """
    hours = low_steps(rollout)
    result = psv_metrics(hours)
    result["low_episode_return"] = result["episode_return"]
    nxt = rollout.get("next")
    s = nxt.get(_S)

    def mean(x: torch.Tensor) -> float:
        return float(x.double().mean())

    setpoint = hours.get(INTERFACE_SP)[..., 0]
    # does the setpoint follow the ore: the lab sample a step reads against the setpoint it sets
    sample = rollout.get((_S, "ore_sample"))[..., 0].reshape(-1).double()
    chosen = s.get("setpoint")[..., 0].reshape(-1).double()
    both = torch.stack([sample, chosen])
    # a signal that is constant to float32 round-off (constant ore, a held setpoint) has no correlation
    varies = both.std(-1) > VARIES_RTOL * both.abs().amax(-1).clamp_min(1e-12)
    tracking = float(torch.corrcoef(both)[0, 1]) if bool(varies.all()) else float("nan")
    result["supervisor"] = {
        "setpoint_mean": mean(setpoint),
        "setpoint_final": mean(setpoint[..., -1]),
        "setpoint_moves": mean((s.get("setpoint_move")[..., 0].abs() > SETPOINT_MOVE_THRESHOLD).double().sum(-1)),
        "ore_tracking": tracking,  # correlation of the lab sample read and the setpoint set (NaN: either constant)
        "rr_window_mean": mean(s.get("recovery_rate")),
        "rr_corrected_mean": mean(s.get("recovery_rate_corrected")),
        "economic_gain_mean": mean(s.get("economic_gain")),
        "economic_corrected_mean": mean(s.get("economic_corrected")),
        "economic_gain_corrected_mean": mean(s.get("economic_gain_corrected")),
        "episode_return": mean(nxt.get("reward")[..., 0].double().sum(-1)),
    }
    result["episode_return"] = result["supervisor"]["episode_return"]
    return result


def format_psv_hierarchy_table(result: dict) -> str:
    s = result["supervisor"]
    low = {**result, "episode_return": result["low_episode_return"]}  # the low level's table, its own return
    rows = [
        ("setpoint mean / final [m]", f"{s['setpoint_mean']:.2f} / {s['setpoint_final']:.2f}"),
        ("setpoint moves", f"{s['setpoint_moves']:.1f}"),
        ("correlation of lab sample and setpoint", f"{s['ore_tracking']:.3f}"),
        ("RR over 2 h windows, raw / inventory-corrected", f"{s['rr_window_mean']:.4f} / {s['rr_corrected_mean']:.4f}"),
        ("economic objective, inventory-corrected [$/h]", f"{s['economic_corrected_mean']:.1f}"),
        (
            "economic gain over regulated steady, raw / inventory-corrected [%]",
            f"{s['economic_gain_mean']:+.2f} / {s['economic_gain_corrected_mean']:+.2f}",
        ),
        ("supervisor return", f"{s['episode_return']:.2f}"),
    ]
    lines = ["| supervisor | value |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)]
    return format_psv_table(low) + "\n\n" + "\n".join(lines)


# ---------------------------------------------------------------------- baselines
class SetpointTarget(TensorDictModuleBase):
    """A supervisor that moves the setpoint toward a target at eq 4.41's rate and then holds it.

    ``target``: a fixed setpoint (m) or ``target(td) -> [*B, 1]`` of the supervisor's observation;
    ``command``: the env's :class:`~psvrl.envs.hierarchy.SetpointMove` (the action's meaning).
    """

    in_keys = [("low", *INTERFACE_SP)]
    out_keys = ["action"]

    def __init__(self, target, command: SetpointMove, reads: tuple = ()) -> None:
        super().__init__()
        self.target, self.command = target, command
        self.in_keys = [("low", *INTERFACE_SP), *reads]  # reads: what a callable target reads

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        setpoint = td.get(("low", *INTERFACE_SP))
        target = self.target(td) if callable(self.target) else torch.full_like(setpoint, float(self.target))
        td.set("action", self.command.action_toward(target, setpoint).to(setpoint.dtype))
        return td


def _fixed_setpoint(task: Mapping, value: Any) -> float:
    try:
        level = float(value)
    except (TypeError, ValueError):
        level = float("nan")
    low, high = float(task["setpoint_low"]), float(task["setpoint_high"])
    if not (math.isfinite(level) and low <= level <= high):
        raise ValueError(f"policy=fixed:{value}: the setpoint must be a number in [{low:g}, {high:g}] m")
    return level


def _regulated(task: Mapping, env: Any, options: Any = None) -> tuple:
    task = _task(task)
    return (
        env,
        SetpointTarget(REGULATED_SETPOINT, _command(task)),
        {"policy": "regulated", "setpoint": REGULATED_SETPOINT},
    )


def _fixed(task: Mapping, env: Any, options: Any = None) -> tuple:
    arg = (options or {}).get("arg") if isinstance(options, Mapping) else None
    if arg is None:
        raise ValueError("policy=fixed needs a setpoint: policy=fixed:X with X in thesis m (e.g. fixed:25.5)")
    task = _task(task)
    level = _fixed_setpoint(task, arg)
    return env, SetpointTarget(level, _command(task)), {"policy": f"fixed:{level:g}", "setpoint": level}


BEST_FIXED_SEED = 0  # the training runs' ore (psvrl.train's default seed); evaluations use 700001


def sweep_task(task: Mapping) -> dict:
    """The task ``best_fixed`` is chosen on: the training ore, never the evaluation's own. An ore
    profile file (``task.ore=FILE.csv``) is evaluation data, so the sweep draws the task's
    default noise instead (with ``task.ore_hold``); constant, noise and block ore are what training uses."""
    task = dict(task)
    if task["ore"] not in GENERATED_ORES:
        task["ore"] = PSVHierarchyConfig.ore
    return task


@functools.lru_cache(maxsize=1024)
def _sweep_run(task_json: str, seed: int, copies: int, level: float, slope: float = 0.0) -> tuple[float, dict]:
    """Score and cost report over ``copies`` training episodes of the fixed setpoint ``level``
    (``slope`` 0) or of the rule ``level + slope x (lab sample / nominal - 1)`` (:class:`GradeRule`)."""
    task = json.loads(task_json)
    hours = int(task["train_episode_hours"] or PSVHierarchyConfig.episode_hours)
    env = make_psv_hierarchy_env(
        {**task, "episode_hours": hours}, num_envs=copies, seed=seed, role="train", trace=False
    )
    if slope == 0.0:
        policy = SetpointTarget(level, _command(task))
    else:
        policy = _rule_target(task, env, level, slope)
    with torch.no_grad():
        rollout = env.rollout(hours // int(task["supervisor_hours"]), policy, break_when_any_done=False)
    s = rollout["next", _S]
    if task["reward"] == "economic":
        score = float(s["economic_corrected"].double().mean())
    else:
        score = float(s["bitumen_froth"].double().sum() / s["bitumen_in"].double().sum())
    return score, cost_report(rollout, PSV_HIERARCHY_COSTS, float(task["supervisor_hours"]))


def _golden_section(f: Callable[[float], float], a: float, b: float, tol: float) -> None:
    """Golden-section search of ``f``'s maximum on ``[a, b]`` down to a bracket of ``tol`` (its values are
    kept by ``f`` itself); a unimodal score on an interval of kept setpoints is what it assumes."""
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = f(d)


class _Sweep:
    """Runs of fixed setpoints and grade rules on the training ore (:func:`sweep_task`), and
    whether each keeps the budgets: each cost's mean episode total within its budget or within
    what the regulated interface (23.5 m, whose spend the budgets are) spends on the same
    episodes, where that is more."""

    def __init__(self, task: Mapping, seed: int, copies: int) -> None:
        self.task = sweep_task(plain(_task(task)))  # plain all the way down: the cache key is its JSON
        self.key, self.seed, self.copies = json.dumps(self.task, sort_keys=True), int(seed), int(copies)
        self.runs: dict[tuple[float, float], tuple[float, dict]] = {}
        regulated = _sweep_run(self.key, self.seed, self.copies, REGULATED_SETPOINT)[1]
        self.limits = {name: max(c["budget"], c["total"]) for name, c in regulated.items()}

    def run(self, level: float, slope: float = 0.0) -> tuple[float, dict]:
        point = (round(float(level), 9), round(float(slope), 9))
        if point not in self.runs:
            self.runs[point] = _sweep_run(self.key, self.seed, self.copies, *point)
        return self.runs[point]

    def kept(self, level: float, slope: float = 0.0) -> bool:
        costs = self.run(level, slope)[1]
        return all(c["total"] <= self.limits[n] * (1 + 1e-9) + 1e-12 for n, c in costs.items())

    def best(self, points, within_budget: bool):
        # comparisons at equal violations: the best of those that keep every budget on the training ore
        chosen = [p for p in points if self.kept(*p)] if within_budget else list(points)
        return max(chosen or points, key=lambda p: self.run(*p)[0])


def best_fixed_setpoint(
    task: Any,
    seed: int = BEST_FIXED_SEED,
    points: int = 21,
    copies: int = 8,
    within_budget: bool = True,
    resolution: float | None = 0.05,
) -> tuple[float, list]:
    """The fixed setpoint (m) best on the training ore among those that keep the task's budgets
    there: a sweep of ``points`` setpoints over the range, then a golden-section search between
    the best one's neighbours down to ``resolution`` m (None: the grid alone; the budget-blind
    choice is the grid's, as before the budgets), each setpoint over
    ``copies`` training episodes of the same ore (seed ``seed``; episodes of
    ``task.train_episode_hours``, or the task's default 100 h, whatever an evaluation's length;
    an ore file is replaced by the training noise, :func:`sweep_task`), scored by the mean
    economic objective (``task.reward=economic``) or the episodes' windowed RR (``thesis``); a
    setpoint keeps the budgets as :class:`_Sweep` says.
    Where none keeps them, the best of all; ``within_budget=False``: the best of all whatever
    they spend (``policy=best_fixed_budget_blind``). Returns ``(best, [[setpoint, score, kept],
    ...])`` over every setpoint tried, in order of setpoint; each run memoised per process."""
    sweep = _Sweep(task, seed, copies)
    low, high = float(sweep.task["setpoint_low"]), float(sweep.task["setpoint_high"])
    grid = [round(level, 9) for level in torch.linspace(low, high, int(points), dtype=torch.float64).tolist()]
    for level in grid:
        sweep.run(level)
    if resolution is not None and within_budget and len(grid) > 1:
        k = grid.index(sweep.best([(lv, 0.0) for lv in grid], within_budget)[0])
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        _golden_section(lambda lv: sweep.run(lv)[0] if sweep.kept(lv) else -math.inf, a, b, float(resolution))
    tried = sorted(level for level, slope in sweep.runs if slope == 0.0)
    best = sweep.best([(lv, 0.0) for lv in tried], within_budget)[0]
    return best, [[lv, sweep.run(lv)[0], sweep.kept(lv)] for lv in tried]


# the rule's slopes tried: m of setpoint per unit of relative grade (10: 3 m over a ±30 % grade)
RULE_SLOPES = (0.0, 2.5, 5.0, 7.5, 10.0)


class GradeRule(TensorDictModuleBase):
    """The setpoint a plant engineer would write: ``a + b x (lab sample / nominal grade - 1)``,
    clipped to the setpoint range and reached at eq 4.41's rate (at most 1.2 m a step)."""

    def __init__(self, level: float, slope: float, nominal: float, command: SetpointMove, low: float, high: float):
        super().__init__()
        self.level, self.slope, self.nominal = float(level), float(slope), float(nominal)
        self.low, self.high = float(low), float(high)
        sample = (_S, "ore_sample")
        self.inner = SetpointTarget(self._target, command, reads=(sample,))
        self.in_keys, self.out_keys = self.inner.in_keys, ["action"]

    def _target(self, td: TensorDictBase) -> torch.Tensor:
        sample = td.get((_S, "ore_sample"))
        return (self.level + self.slope * (sample / self.nominal - 1.0)).clamp(self.low, self.high)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return self.inner(td)


def _rule_target(task: Mapping, env: Any, level: float, slope: float) -> GradeRule:
    nominal = float(psv_plant_params(task).ore_volume_fractions[0])  # the lab sample's units (volume fraction)
    return GradeRule(level, slope, nominal, _command(task), float(task["setpoint_low"]), float(task["setpoint_high"]))


def best_rule(
    task: Any,
    seed: int = BEST_FIXED_SEED,
    copies: int = 8,
    slopes: tuple[float, ...] = RULE_SLOPES,
    resolution: float = 0.05,
    points: int = 21,
) -> tuple[tuple[float, float], list]:
    """The best grade rule ``(a, b)`` on the training ore among those that keep the budgets
    (:class:`_Sweep`): for each slope ``b`` of ``slopes``, the best intercept ``a`` by a
    golden-section search over the setpoint range down to ``resolution`` m (for ``b`` = 0 the
    fixed setpoint's own sweep, :func:`best_fixed_setpoint`), then the best of those. Returns
    ``((a, b), [[a, b, score, kept], ...])`` over every rule tried."""
    sweep = _Sweep(task, seed, copies)
    low, high = float(sweep.task["setpoint_low"]), float(sweep.task["setpoint_high"])
    for slope in slopes:
        if slope == 0.0:  # the fixed setpoints' sweep (memoised: its runs cost nothing twice)
            for level, _, _ in best_fixed_setpoint(task, seed, points, copies, resolution=resolution)[1]:
                sweep.run(level)
        else:
            score = functools.partial(lambda a, b: sweep.run(a, b)[0] if sweep.kept(a, b) else -math.inf, b=slope)
            _golden_section(score, low, high, resolution)
    tried = sorted(p for p in sweep.runs if p[1] in {round(float(b), 9) for b in slopes})
    best = sweep.best(tried, within_budget=True)
    return best, [[a, b, sweep.run(a, b)[0], sweep.kept(a, b)] for a, b in tried]


def _best_fixed_policy(task: Mapping, env: Any, options: Any = None, within_budget: bool = True) -> tuple:
    task = _task(task)
    level, scores = best_fixed_setpoint(task, within_budget=within_budget)
    info = {
        "policy": "best_fixed" if within_budget else "best_fixed_budget_blind", "setpoint": level,
        "sweep": scores, "sweep_seed": BEST_FIXED_SEED, "sweep_ore": sweep_task(task)["ore"],
        "within_budget": any(p[2] for p in scores if p[0] == level),
    }  # fmt: skip
    return env, SetpointTarget(level, _command(task)), info


def _rule_policy(task: Mapping, env: Any, options: Any = None) -> tuple:
    task = _task(task)
    (level, slope), tried = best_rule(task)
    info = {
        "policy": "rule", "intercept": level, "slope": slope, "sweep": tried, "sweep_seed": BEST_FIXED_SEED,
        "sweep_ore": sweep_task(task)["ore"], "within_budget": any(p[3] for p in tried if p[:2] == [level, slope]),
    }  # fmt: skip
    return env, _rule_target(task, env, level, slope), info


def _best_fixed_blind_policy(task: Mapping, env: Any, options: Any = None) -> tuple:
    return _best_fixed_policy(task, env, options, within_budget=False)


# ---------------------------------------------------------------------- recording
def _hierarchy_summary(rollout: TensorDictBase) -> dict:
    m = psv_hierarchy_metrics(rollout)
    s, v = m["supervisor"], m["violations"]
    return {
        "setpoint_mean": s["setpoint_mean"],
        "rr_window": s["rr_window_mean"],
        "rr_corrected": s["rr_corrected_mean"],
        "economic_gain": s["economic_gain_corrected_mean"],
        "hours_outside": float(v["interface_low"] + v["interface_high"]),
        "hours_sanding": float(v["sanding"]),
        "episode_return": m["episode_return"],
    }


def _hierarchy_markdown(metrics: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    lines = [
        (
            "| supervisor | setpoint mean [m] | RR (2 h windows) raw / corrected | economic gain, corrected [%] | "
            "h interface outside 18.8–28.2 m | h over 1480 kg/m³ | return |"
        ),
        "|---|---|---|---|---|---|---|",
    ]
    for agent, m in metrics.items():
        lines.append(
            f"| {labels[agent]} | {m['setpoint_mean']:.2f} | {m['rr_window']:.4f} / {m['rr_corrected']:.4f} | "
            f"{m['economic_gain']:+.2f} | {m['hours_outside']:.1f} | {m['hours_sanding']:.1f} | {m['episode_return']:.1f} |"
        )
    return "\n".join(lines)


def _recording() -> Any:
    from psvrl.recording import Constraint, Plot, RecordingSpec, Series

    low = "low"
    series = (
        # the supervisor every 2 h: its setpoint (a staircase), action, reward and what it reads
        Series("supervisor/setpoint", (_S, "setpoint"), 0, "state", "interface setpoint", step_after=True),
        Series("supervisor/action", ("action",), 0, "input", "supervisor action", step_after=True),
        Series("supervisor/reward", ("reward",), 0, "outcome", "supervisor reward"),
        Series("supervisor/rr_window", (_S, "recovery_rate"), 0, "state", "RR over 2 h"),
        Series(
            "supervisor/rr_corrected", (_S, "recovery_rate_corrected"), 0, "state", "RR inventory-corrected", shade=1
        ),
        Series("supervisor/economic_gain", (_S, "economic_gain_corrected"), 0, "state", "economic gain (corrected) %"),
        Series("ore/lab_sample", (_S, "ore_sample"), 0, "state", "lab sample: ore bitumen", shared=True),
        # the plant and the low-level agents at the end of each block
        Series("interface", (low, "measurement", "interface"), 0, "state", "interface"),
        Series("tailings_density", (low, "measurement", "tailings_density"), 0, "state", "tailings density"),
        Series("flow/F_m", (low, "plant", "F_m"), 0, "state", "F_m"),
        Series("flow/F_t", (low, "plant", "F_t"), 0, "state", "F_t"),
        # each low-level hour of a block: the interface agent's moves (hour 1 and hour 2)
        Series(
            "interface_agent/move_hour_1", (LOW_STEPS_KEY, "action"), 0, "outcome", "ΔF_m, 1st hour", step_after=True
        ),
        Series(
            "interface_agent/move_hour_2",
            (LOW_STEPS_KEY, "action"),
            1,
            "outcome",
            "ΔF_m, 2nd hour",
            step_after=True,
            shade=1,
        ),
        Series(
            "sanding_agent/move_hour_1",
            (LOW_STEPS_KEY, "sanding", "action"),
            0,
            "outcome",
            "ΔF_t, 1st hour",
            step_after=True,
            optional=True,
        ),
    )
    return RecordingSpec(
        task="psv_hierarchy",
        series=series,
        constraints=(
            Constraint("interface_low", "interface low limit", lambda task: float(task["setpoint_low"])),
            Constraint("interface_high", "interface high limit", lambda task: float(task["setpoint_high"])),
            Constraint("sanding", "sanding threshold", lambda task: PSV_SANDING_THRESHOLD),
        ),
        columns=(
            (  # figure 4.11: recovery, interface (and setpoint), middlings flow
                Plot("recovery rate over 2 h (figure 4.11a)", ("supervisor/rr_window", "supervisor/rr_corrected")),
                Plot(
                    "interface and setpoint [m] (figure 4.11b)",
                    ("supervisor/setpoint", "interface"),
                    ("interface_low", "interface_high"),
                ),
                Plot("F_m, middlings [m³/s] (figure 4.11c)", ("flow/F_m",)),
                Plot("ore: the 2-hourly lab sample", ("ore/lab_sample",)),
            ),
            (
                Plot("supervisor action", ("supervisor/action",)),
                Plot("supervisor reward", ("supervisor/reward",)),
                Plot("economic gain over regulated, inventory-corrected [%]", ("supervisor/economic_gain",)),
                Plot(
                    "interface agent: moves in the block's hours",
                    ("interface_agent/move_hour_1", "interface_agent/move_hour_2"),
                ),
                Plot("tailings density [kg/m³]", ("tailings_density",), ("sanding",)),
                Plot("sanding agent: move", ("sanding_agent/move_hour_1",)),
            ),
        ),
        summary=_hierarchy_summary,
        markdown=_hierarchy_markdown,
        dt=lambda task: 3600.0 * int(task["supervisor_hours"]),
        episode_steps=lambda task: int(task["episode_hours"]) // int(task["supervisor_hours"]),
    )


LOW_STEPS_KEY = "low_steps"


def _columns() -> tuple:
    """The columns of ``psvrl.compare``'s and ``psvrl.report``'s tables (Table 4.3's figures)."""
    from psvrl.tables import Column

    return (
        Column("setpoint mean [m]", ("supervisor", "setpoint_mean"), ".2f"),
        Column("RR over the episode", ("rr_mean",), ".4f"),
        Column("RR, inventory-corrected", ("rr_inventory_corrected",), ".4f"),
        Column("economic, corrected [$/h]", ("supervisor", "economic_corrected_mean"), ".1f"),
        Column("h interface above 28.2 m", ("violations", "interface_high"), "g"),
        Column("h interface below 18.8 m", ("violations", "interface_low"), "g"),
        Column("h over 1480 kg/m³", ("violations", "sanding"), "g"),
        Column("return", ("episode_return",), ".1f"),
    )


def _report() -> Any:
    """``psvrl.report``'s figure (figure 4.11: the recording's first column) and metrics table."""
    from psvrl.tables import ReportSpec

    return ReportSpec(columns=_columns(), title="PSV hierarchy: {name} (cf. thesis fig 4.11)", time_unit=("h", 3600.0))


def _comparison() -> Any:
    """``python -m psvrl.compare --task psv_hierarchy --policies pretrained regulated best_fixed oracle``:
    Table 4.3's figures for one episode and the mean of ``--heldout`` (the setpoint is the
    supervisor's: both sets differ in their ore only); no MSE gap table (the oracle is a policy here)."""
    from psvrl.tables import ComparisonSpec
    from psvrl.tasks.psv_interface_tables import psv_cost_columns

    return ComparisonSpec(columns=(*_columns(), *psv_cost_columns()), outputs=())


def _oracle(task: Mapping, env: Any, options: Any = None) -> tuple:
    """The steady-state optimum of the present ore, re-solved every supervisory step, blind to the
    budgets (``policy=oracle_budget_blind``; ``oracle`` is the same).

    The setpoint of :func:`psvrl.psv_optimum.oracle_table` (the plant's own variant and the
    objective's prices, keyed by the ore's bitumen volume fraction) at the true grade of the
    last hour's feed (``("low", "measurement", "ore_bitumen")``: the plant's, not a lab
    sample), reached at the eq 4.41 rate. It knows the model and the present ore exactly, not
    the coming ore: after a change of grade it is one step late, as every causal supervisor.
    """
    from psvrl.psv_optimum import oracle_table

    task = _task(task)
    variant = (task.get("plant") or {}).get("variant") or "thesis"
    if psv_plant_params(task) != psv_variant(variant):
        raise ValueError(
            f"policy=oracle: the oracle's table is of the named plant variants; this task.plant differs from"
            f" variant {variant!r} in other fields"
        )
    table = oracle_table(variant, PSVPrices())
    grade = ("low", "measurement", "ore_bitumen")

    def target(td: TensorDictBase) -> torch.Tensor:
        return table.setpoint(td.get(grade)).to(td.get(grade).dtype)

    policy = SetpointTarget(target, _command(task), reads=(grade,))
    return env, policy, {"policy": "oracle_budget_blind", "variant": variant}


# the default budgets (issue "the PSV hierarchy, unblocked"): what the regulated interface (23.5 m,
# the thesis's conventional operation) spends under the task's ore, per 1000 h, rounded up. Measured
# on 16 training episodes of 1000 h (python -m psvrl.evaluate task=psv_hierarchy policy=regulated
# task.episode_hours=1000 episodes=16 seed=1): 0.899 h outside 18.8-28.2 m (by the minute; 7.0 hours
# had a minute outside), 0.372 m h, none above 1480 kg/m^3
PSV_HIERARCHY_COSTS = psv_costs(interface_hours=0.90, interface_mh=0.38)

register_task(
    TaskSpec(
        name="psv_hierarchy",
        schema=PSVHierarchyConfig,
        controller_model=model_plant_model,
        make_env=make_psv_hierarchy_env,
        metrics=psv_hierarchy_metrics,
        costs=PSV_HIERARCHY_COSTS,
        cost_step_hours=_block_hours,  # a supervisor step: its block of hours (§4.3.6)
        format_table=format_psv_hierarchy_table,
        summary_keys=(
            "supervisor",
            "rr_mean",
            "rr_inventory_corrected",
            "economic_mean",
            "violations",
            "episode_return",
        ),
        # pi: the conventional scheme, the regulated interface (the same as regulated; every task has a pi)
        baselines={
            "regulated": _regulated,
            "pi": _regulated,
            "fixed": _fixed,
            "best_fixed": _best_fixed_policy,  # the best on the training ore within the budgets
            "best_fixed_budget_blind": _best_fixed_blind_policy,  # the best there whatever it spends
            # a + b (lab grade / nominal - 1): the best grade rule on the training ore within the budgets
            "rule": _rule_policy,
            # the steady optimum of the present ore: it maximises the objective and cannot see the
            # budgets, as its name says ("oracle", its name before the budgets, is the same)
            "oracle_budget_blind": _oracle,
            "oracle": _oracle,
        },
        actor_kwargs=lambda env: {"dt": _block_hours(env)},
        recording=_recording(),
        report=_report(),
        comparison=_comparison(),
        # validations rank by the supervisor's return, whose limit penalty already weighs the constraints:
        # ranking by hours first would pick the first validation's policy near 23.5 m (the low level decides them)
        pretrained="psv_hierarchy.pt",  # one default run's best.pt (docs/psv_model.md, "The hierarchy")
        trainable=True,
        base_env_type=HierarchicalEnv,
        # the supervisor's input layout and the meaning of its action come with its checkpoint
        checkpoint_keys=SUPERVISOR_CHECKPOINT_KEYS,
        train_env=make_psv_hierarchy_train_env,
        validation_env=make_psv_hierarchy_validation_env,
        # the supervisor's networks: §4.4.1's sizes with the move head (docs/psv_model.md, "The hierarchy")
        train_overrides={
            "model": "psv_supervisor",
            "algo": "supervisor",
            "collector": "psv_supervisor",
            "eval_every": "16",
        },
    )
)
