"""``python -m psvrl.export POLICY out=DIR``: a trained controller for sites that do not run TorchRL.

Writes, for one agent group of a checkpoint (or ``pretrained``) of any task:

* ``DIR/policy.onnx``: the group's deterministic actor (its mean action, squashed into the
  action's bounds as TorchRL's ``TanhNormal`` does), inputs named after the actor's keys
  (``observation``; ``expert.error``, ... for the PI heads), output ``action``; the
  observation's normalisation is in the card's pipeline, which feeds it.
* ``DIR/card.json``: the controller's card (docs/export.md): its inputs (the measurements it
  reads each control step, with units, scales and limits), the ``pipeline`` that computes the
  ONNX inputs from them (the error, its integral, previous values, the disturbance observer,
  ... as update equations with their constants), the ``action`` map from the ONNX output to
  actuator commands (clamps, move limits), the ``fallback`` (the task's PI), the rate, the task
  and plant it was trained on, the psvrl version, and its metrics (the checkpoint's validation
  record and ``psvrl.evaluate``'s result on the task's evaluation schedule).
* ``DIR/psvrl_reference.py``: the card's semantics in numpy (no torch, no psvrl import:
  :mod:`psvrl.deploy.reference`) and ``DIR/run_loop.py`` (:mod:`psvrl.deploy.loop`): the
  controller in a loop against the plant simulator ``python -m psvrl.plant_server DIR``, in a
  process that imports neither torch nor psvrl.

Before writing, the export replays a short deterministic episode: the numpy pipeline on the
episode's measurements must give the actor's inputs, and onnxruntime the actor's actions;
otherwise it refuses. ``DIR`` must not hold an export already (nothing is overwritten); the
files are written into a fresh sibling directory that is renamed into place.

Options (``key=value`` after POLICY): ``task=NAME`` (for ``pretrained``; a checkpoint names
its task), ``group=NAME`` (the agent group; default: the checkpoint's one acting group),
``out=DIR`` (required), ``seed=N`` (the evaluation's), ``metrics=true|false`` (evaluate
the policy for the card; default true), ``heldout=N`` (also evaluate it on ``N`` random
schedules of the held-out seed, as a run's final evaluation does; a run directory's checkpoint
brings its ``eval.json``'s held-out block anyway) and any ``task.KEY=VALUE`` of the task's config.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
import tempfile
import warnings
from importlib import metadata, resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import CatTensors, ObservationNorm

from psvrl.checkpoint import checkpoint_groups
from psvrl.cli import refusing
from psvrl.controllers.psv_pi import PSVInterfaceExpert
from psvrl.envs.hierarchy import HierarchicalEnv
from psvrl.envs.qt_factory import DisturbanceEstimate
from psvrl.envs.transforms import (
    CoercedAction,
    ControllerInLoop,
    ErrorIntegral,
    IncrementalAction,
    LimitingAction,
    PreviousError,
    StepChange,
    TrackingError,
)
from psvrl.files import metrics_json
from psvrl.groups import task_groups
from psvrl.modules.models import DeterministicActor

__all__ = ["ExportError", "export", "key_name", "main", "name_key"]

CARD_FORMAT = "psvrl-policy-card-1"
SELF_CHECK_STEPS = 48  # control steps of the replay that checks the card before it is written
CHECK_RTOL, CHECK_ATOL = 1e-4, 1e-4  # float32 torch against float64 numpy over those steps

# the units of the keys the shipped tasks' controllers read and write (docs/export.md)
UNITS = {
    "measurement.h": "cm",
    "setpoint.h": "cm",
    "plant.v": "V",
    "plant.h": "cm",
    "measurement.interface": "m (thesis level)",
    "setpoint.interface": "m (thesis level)",
    "plant.F_m": "m^3/s",
    "command.F_m": "m^3/s",
    "plant.F_t": "m^3/s",
    "command.F_t": "m^3/s",
    "measurement.tailings_density": "kg/m^3",
    "measurement.ore_grade": "volume fraction (bitumen, on-line analyser)",
    "setpoint.tailings_density": "kg/m^3",
    "supervisor.recovery_rate": "fraction",
    "supervisor.rr_setpoint": "fraction",
    "supervisor.ore_sample": "mass fraction of bitumen in the ore",
    "supervisor.setpoint": "m (thesis level)",
    "supervisor.interface": "m (thesis level)",
}


class ExportError(ValueError):
    """A policy this exporter cannot write as a card (named with the reason)."""


def key_name(key: Any) -> str:
    """A TensorDict key as the card names it: ``("measurement", "h")`` -> ``"measurement.h"``."""
    return ".".join(key) if isinstance(key, tuple) else str(key)


def name_key(name: str) -> Any:
    """The TensorDict key a card's name stands for (:func:`key_name` undone): ``"measurement.h"``
    -> ``("measurement", "h")``, ``"observation"`` -> ``"observation"``."""
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


def _floats(x: Any) -> list[float]:
    return [float(v) for v in torch.as_tensor(x, dtype=torch.float64).reshape(-1)]


def _plain(value: Any) -> Any:
    """``value`` as JSON: dataclasses as dicts, tensors as lists, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ------------------------------------------------------------------ the actor as an ONNX graph
def export_onnx(module: DeterministicActor, input_names: list[str], sizes: list[int], path: Path) -> None:
    """``module`` as one ONNX file at ``path`` (a dynamic batch dimension on every input)."""
    examples = tuple(torch.zeros(2, size) for size in sizes)
    batch = torch.export.Dim("batch", min=1)
    quiet = logging.getLogger("torch.onnx")
    level, quiet.level = quiet.level, logging.ERROR
    with warnings.catch_warnings(), contextlib.redirect_stdout(sys.stderr):
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            examples,
            input_names=input_names,
            output_names=["action"],
            dynamic_shapes=(tuple({0: batch} for _ in sizes),),
            dynamo=True,
            verbose=False,
            report=False,
        )
    quiet.setLevel(level)
    program.save(str(path), external_data=False)


# ------------------------------------------------------------------ the observation's pipeline
def _transform_ops(t: Any) -> list[tuple[dict, set, set]]:
    """The update equations of transform ``t`` that a controller computes: ``(op, writes, reads)``
    each; [] for the plant's own transforms (its hold, feed cut, costs, rewards, counters)."""
    n = key_name
    if isinstance(t, TrackingError):
        sign = "measured_minus_setpoint" if t.flip else "setpoint_minus_measured"
        op = {"op": "tracking_error", "out": n(t.out_key), "setpoint": n(t.setpoint_key),
              "measured": n(t.measured_key), "components": t.components, "sign": sign}  # fmt: skip
        return [(op, {op["out"]}, {op["setpoint"], op["measured"]})]
    if isinstance(t, StepChange):
        return [({"op": "step_change", "in": n(i), "out": n(o)}, {n(o)}, {n(i)}) for i, o in zip(t.in_keys, t.out_keys)]
    if isinstance(t, PreviousError):
        i, o = n(t.in_keys[0]), n(t.out_keys[0])
        return [({"op": "previous", "in": i, "out": o}, {o}, {i})]
    if isinstance(t, ErrorIntegral):
        i, o = n(t.in_keys[0]), n(t.out_keys[0])
        return [({"op": "error_integral", "in": i, "out": o, "dt": t.dt, "tau": t.tau, "limit": t.limit}, {o}, {i})]
    if isinstance(t, DisturbanceEstimate):
        c = t.coeffs
        coefficients = {f: _floats(getattr(c, f)) for f in ("two_g", "hole", "area", "pump_gain", "height")} | {
            "pump_of_tank": [int(i) for i in c.pump_of_tank.reshape(-1)]
        }
        if c.height.dim() != 1:
            raise ExportError("the disturbance observer of a batched env: export from a one-copy env")
        levels, voltages = n(("measurement", "h")), n(("plant", "v"))
        op = {"op": "quadruple_tank_observer", "levels": levels, "voltages": voltages, "out": n(t.KEY),
              "dt": t.dt, "substeps": t.substeps, "gain": t.gain, "coefficients": coefficients}  # fmt: skip
        return [(op, {op["out"]}, {levels, voltages})]
    if isinstance(t, ControllerInLoop) and isinstance(t.module, PSVInterfaceExpert):
        level, setpoint = n(("measurement", "interface")), n(("setpoint", "interface"))
        error, previous = n(("expert", "error")), n(("expert", "error_previous"))
        g = t.module.gains
        op = {"op": "weighted_pi_errors", "measured": level, "setpoint": setpoint, "error": error,
              "error_previous": previous, "setpoint_weight": float(g.interface_setpoint_weight)}  # fmt: skip
        if not t.module.feedforward:
            return [(op, {error, previous}, {level, setpoint})]
        # the plant floor's analyser feedforward, folded into e_prev as the expert does (psv_pi.PSVInterfaceExpert)
        grade = n(t.module.GRADE)
        op.update(
            feedforward=grade,
            feedforward_gain=float(g.interface_feedforward) * t.module.per_metre / float(g.interface_kp),
        )
        return [(op, {error, previous}, {level, setpoint, grade})]
    if isinstance(t, CatTensors):
        inputs = [n(k) for k in t.in_keys]
        return [({"op": "concat", "inputs": inputs, "out": n(t.out_keys[0])}, {n(t.out_keys[0])}, set(inputs))]
    if isinstance(t, ObservationNorm):
        if not t.standard_normal:
            raise ExportError("ObservationNorm(standard_normal=False) is not exported")
        ops = []
        for i, o in zip(t.in_keys, t.out_keys):
            op = {"op": "normalize", "in": n(i), "out": n(o), "loc": _floats(t.loc), "scale": _floats(t.scale)}
            ops.append((op, {n(o)}, {n(i)}))
        return ops
    return []


def _transforms(env: Any) -> list:
    return list(env.transform) if hasattr(env.transform, "__iter__") else [env.transform]


def trace_pipeline(env: Any, needed: list[str]) -> tuple[list[dict], list[str]]:
    """The ops (in the env's order) that compute ``needed`` from raw measurements, and those measurements."""
    want, ops = set(needed), []
    for t in reversed(_transforms(env)):
        for op, writes, reads in reversed(_transform_ops(t)):
            if writes & want:
                ops.append(op)
                want = (want - writes) | reads
    return list(reversed(ops)), sorted(want)


# ------------------------------------------------------------------ the action's map to commands
def _base_plant(env: Any) -> Any:
    base = env.base_env
    while isinstance(base, HierarchicalEnv):
        base = base.low_env.base_env
    return base


def trace_action(env: Any, action_key: Any) -> dict:
    """The card's ``action`` entry of ``action_key``: the inverse transforms from the policy's
    action to the command the plant below receives (the env's inverse order, last to first)."""
    name = key_name(action_key)
    for t in reversed(_transforms(env)):
        if isinstance(t, CoercedAction) and key_name(t.action_key) == name:
            if t.active:
                raise ExportError("the env's coerced-learning phase is active; export from an evaluation env")
            continue
        if isinstance(t, IncrementalAction) and key_name(t.action_key) == name:
            entry = {"op": "increment", "action": "action", "held": key_name(t.held_key),
                     "command": key_name(t.command_key), "action_low": [-1.0], "action_high": [1.0],
                     "scale": [t.scale], "low": [t.low], "high": [t.high]}  # fmt: skip
            if isinstance(t, LimitingAction):
                entry["gate"] = {"measured": key_name(t.measured_key), "limit": key_name(t.limit_key), "rest": t.rest}
            return entry
    base = env.base_env
    if hasattr(base, "command_map") and name == "action":  # an env that applies its own action (a plant, a supervisor)
        return base.command_map()
    raise ExportError(
        f"the action {name!r} reaches the env {type(base).__name__} through no map the exporter knows: give the "
        "env a command_map() (e.g. psvrl.envs.quadruple_tank.QuadrupleTankEnv.command_map)"
    )


def _fallback_card(kwargs: dict) -> dict:
    gains = kwargs.get("loop_gains")
    if gains is None:
        return {"kind": "hold", "note": "the commands in force are held (the task gives this group no PI loops)"}
    dt = float(kwargs.get("dt", 1.0))
    return {
        "kind": "velocity_pi",
        "note": "the task's PI (psvrl.modules.models.LoopGains) in the policy's action units, per control step",
        "kp": [float(k) for k in gains.kp],
        "ki": _floats(gains.integral(dt)),
        "ti_s": [float(t) for t in gains.ti],
        "actuator_of_loop": [int(a) for a in gains.actuator_of_loop],
        "error": key_name(gains.error_key),
        "error_previous": key_name(gains.error_previous_key),
    }


def _input_entries(env: Any, names: list[str], ops: list[dict], td: Any) -> list[dict]:
    """Each raw input with its size, unit, limits (a bounded spec's) and the normaliser's
    ``loc``/``scale`` where it enters a normalised observation directly."""
    scales: dict[str, dict] = {}
    for op in ops:
        if op["op"] == "concat":
            sizes = {}
            offset = 0
            for name in op["inputs"]:
                size = int(td.get(name_key(name)).numel())
                sizes[name] = (offset, offset + size)
                offset += size
            for norm in ops:
                if norm["op"] == "normalize" and norm["in"] == op["out"]:
                    for name, (a, b) in sizes.items():
                        scales.setdefault(name, {"in": op["out"], "loc": norm["loc"][a:b], "scale": norm["scale"][a:b]})
    specs = env.observation_spec
    base = getattr(env, "base_env", env)
    units = {**UNITS, **(base.units() if hasattr(base, "units") else {})}  # a declared servo task's own
    entries = []
    for name in names:
        key = name_key(name)
        if key not in td.keys(True, True):
            raise ExportError(f"the controller reads {name!r}, which the env does not write")
        value = td.get(key)
        entry = {"name": name, "size": int(value.numel()), "unit": units.get(name, "see the task's docs")}
        spec = specs.get(key, None) if key in specs.keys(True, True) else None
        space = getattr(spec, "space", None)
        if space is not None and hasattr(space, "low") and bool((space.high - space.low).abs().max() < 1e30):
            entry["limits"] = [_floats(space.low), _floats(space.high)]
        if name in scales:
            entry["normalised"] = scales[name]
        entries.append(entry)
    return entries


# ------------------------------------------------------------------ the command line
def _parse(argv: list[str]) -> tuple[str, dict, list[str]]:
    if not argv or "=" in argv[0]:
        raise ValueError("usage: python -m psvrl.export POLICY out=DIR [task=NAME] [group=NAME] [seed=N] "
                         "[metrics=true|false] [heldout=N] [task.KEY=VALUE ...] (POLICY: pretrained or a checkpoint file)")  # fmt: skip
    options, overrides = {}, []
    for arg in argv[1:]:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ValueError(f"{arg!r}: give options as key=value (out=DIR, task=NAME, group=NAME, seed=N, metrics=..)")
        if key.startswith("task."):
            overrides.append(arg)
        elif key in ("out", "task", "group", "seed", "metrics", "heldout"):
            options[key] = value
        else:
            raise ValueError(f"unknown option {key!r}; allowed: out, task, group, seed, metrics, heldout, task.KEY")
    if "out" not in options:
        raise ValueError("out=DIR is required: the directory the export is written to (it must not hold one)")
    return argv[0], options, overrides


def _task_of(policy: str, options: dict) -> str:
    from psvrl.checkpoint import load_checkpoint

    if policy == "pretrained":
        return options.get("task", "qt_servo")
    path = Path(policy)
    if not path.is_file():
        raise ValueError(f"POLICY={policy!r}: give pretrained or the path of a checkpoint file")
    name = (load_checkpoint(path).get("task") or {}).get("name")
    if "task" in options and options["task"] != name:
        raise ValueError(f"task={options['task']!r}, but the checkpoint {policy!r} was trained on task {name!r}")
    return name


def _flag(value: str, name: str) -> bool:
    if value.lower() in ("true", "1", "yes"):
        return True
    if value.lower() in ("false", "0", "no"):
        return False
    raise ValueError(f"{name}={value!r}; allowed: true, false")


def export(policy: str, options: dict, overrides: list[str]) -> Path:
    """Export ``policy``; returns the directory written (see the module's docstring)."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from psvrl.config import register_configs
    from psvrl.evaluate import evaluate
    from psvrl.policies import checkpoint_task_overrides, group_actor_from_checkpoint, load_task_checkpoint
    from psvrl.rollouts import deterministic_rollout
    from psvrl.tasks import get_task

    out = Path(options["out"])
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(
            f"out={str(out)!r} exists and is not an empty directory; give a new one (nothing is overwritten)"
        )
    seed = options.get("seed", "0")
    if not seed.lstrip("-").isdigit():
        raise ValueError(f"seed={seed!r} must be an integer")
    with_metrics = _flag(options.get("metrics", "true"), "metrics")
    heldout = options.get("heldout", "0")
    if not heldout.isdigit():
        raise ValueError(f"heldout={heldout!r} must be an integer >= 0 (held-out random schedules to evaluate)")
    task_name = _task_of(policy, options)
    register_configs()
    with initialize_config_module("psvrl.conf", version_base="1.3"):
        cfg = compose("evaluate", overrides=[f"task={task_name}", f"policy={policy}", f"seed={seed}", *overrides])
    task = OmegaConf.to_container(cfg.task, resolve=True)
    task.update(checkpoint_task_overrides(policy, task_name, task))
    spec = get_task(task_name)
    checkpoint = load_task_checkpoint(policy, task_name)
    env = spec.make_env(task, num_envs=0, seed=int(seed), setpoints=task["setpoints"])
    groups = {g.name: g for g in task_groups(task_name, env)}
    stored = sorted(checkpoint_groups(checkpoint))
    acting = [name for name in stored if name in groups and groups[name].controller is None]
    group_name = options.get("group") or (acting[0] if len(acting) == 1 else None)
    if group_name is None or group_name not in acting:
        raise ValueError(
            f"group={options.get('group')!r}: the checkpoint's agent groups on this task are {acting}; name one"
        )
    group = groups[group_name]
    actor = group_actor_from_checkpoint(checkpoint, group_name, env)
    deterministic = DeterministicActor(actor).eval()
    kwargs = (group.actor_kwargs or spec.actor_kwargs)(env)
    fallback = _fallback_card(kwargs)
    action = trace_action(env, group.action_key)
    needed = [key_name(k) for k in deterministic.in_keys]
    extra = [action["held"], *(v for k, v in (action.get("gate") or {}).items() if k != "rest")]
    if fallback["kind"] == "velocity_pi":
        extra += [fallback["error"], fallback["error_previous"]]
    ops, raw = trace_pipeline(env, needed + extra)
    from psvrl.policies import policy_from_checkpoint

    replay = deterministic_rollout(env, policy_from_checkpoint(checkpoint, env), SELF_CHECK_STEPS)
    inputs = _input_entries(env, raw, ops, replay[0])
    sizes = [int(replay[0].get(k).numel()) for k in deterministic.in_keys]
    n_actions = actor_size(env, group)
    low, high = deterministic.low.expand(n_actions), deterministic.high.expand(n_actions)
    card = {
        "format": CARD_FORMAT,
        "psvrl_version": _version(),
        "task": {"name": task_name, "config": _plain(task)},
        "plant": _plain(_base_plant(env).plant),
        "policy": {
            "source": policy if policy == "pretrained" else Path(policy).name,
            "group": group_name,
            "model": _plain(checkpoint.get("model")),
            "frames": checkpoint.get("frames"),
        },
        "rate": {"period_s": spec.step_hours(env) * 3600.0, "note": "one control step: read the inputs, act"},
        "inputs": inputs,
        "pipeline": ops,
        "onnx": {
            "file": "policy.onnx",
            "inputs": [
                {"name": key_name(k), "value": key_name(k), "size": s} for k, s in zip(deterministic.in_keys, sizes)
            ],
            "output": {
                "name": "action",
                "size": int(low.numel()),
                "low": _floats(low),
                "high": _floats(high),
                "distribution": "TanhNormal mean, squashed" if deterministic.squashed else "Gaussian mean",
            },
        },
        "action": [action],
        "outputs": [_output_entry(action)],
        "fallback": fallback,
        "metrics": {"validation": _plain(checkpoint.get("validation"))},
    }
    card["metrics"].update(_run_heldout(policy))
    made = [p for p in (out.parent, *out.parent.parents) if not p.exists()]  # removed again on a failure
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(dir=out.parent, prefix=".export-") as tmp:
            staging = Path(tmp) / "export"
            staging.mkdir()
            export_onnx(deterministic, [i["name"] for i in card["onnx"]["inputs"]], sizes, staging / "policy.onnx")
            _copy_reference(staging)
            (staging / "card.json").write_text(json.dumps(card, indent=2) + "\n")
            _self_check(card, staging, replay, deterministic)
            if with_metrics:
                result = evaluate(cfg)
                card["metrics"]["evaluate"] = json.loads(
                    metrics_json({k: v for k, v in result.items() if k not in ("policy", "frames")})
                )
                card["metrics"]["evaluate_command"] = (
                    f"python -m psvrl.evaluate task={task_name} policy={card['policy']['source']} seed={seed} "
                    + " ".join(overrides)
                ).strip()
            if int(heldout) > 0:
                card["metrics"][f"heldout_random_{heldout}"] = _heldout(spec, task, checkpoint, int(heldout))
            (staging / "card.json").write_text(json.dumps(card, indent=2) + "\n")
            if out.exists():
                out.rmdir()  # empty (checked above)
            os.replace(staging, out)
    except BaseException:
        for directory in made:  # the folders this export made, innermost first, if still empty
            if directory.exists() and not any(directory.iterdir()):
                directory.rmdir()
        raise
    return out


def _run_heldout(policy: str) -> dict:
    """The held-out block of the run's ``eval.json`` beside the checkpoint (a run directory's
    ``best.pt``): what the run's own final evaluation measured on the held-out seed; {} elsewhere."""
    path = None if policy == "pretrained" else Path(policy).with_name("eval.json")
    try:
        run = json.loads(path.read_text()) if path is not None and path.is_file() else {}
    except (OSError, json.JSONDecodeError):
        return {}
    blocks = {k: v for k, v in run.items() if k.startswith("heldout_random_")}
    return {**blocks, "heldout_source": "the run's eval.json"} if blocks else {}


def _heldout(spec: Any, task: dict, checkpoint: dict, episodes: int) -> dict:
    """``episodes`` random schedules of the held-out seed, as a run's final evaluation measures them."""
    from psvrl.policies import policy_from_checkpoint
    from psvrl.rollouts import HELDOUT_SEED, evaluate_policy

    env = spec.make_env(task, num_envs=episodes, seed=HELDOUT_SEED, setpoints="random")
    metrics, _ = evaluate_policy(
        env, policy_from_checkpoint(checkpoint, env), metrics=spec.metrics, progress="held-out"
    )
    return json.loads(metrics_json(metrics))


def actor_size(env: Any, group: Any) -> int:
    return int(env.full_action_spec_unbatched[group.action_key].shape[-1])


def _output_entry(action: dict) -> dict:
    a_max = max(abs(x) for x in action.get("action_low", [-1.0]) + action.get("action_high", [1.0]))
    moves = [s * a_max for s in action["scale"]]
    unit = action.get("unit", UNITS.get(action["command"], "see the task's docs"))
    return {"name": action["command"], "unit": unit,
            "low": action["low"], "high": action["high"], "max_move_per_step": moves,
            "held_value": action["held"]}  # fmt: skip


def _version() -> str:
    try:
        return metadata.version("psvrl")
    except metadata.PackageNotFoundError:
        return "unknown"


def _copy_reference(directory: Path) -> None:
    deploy = resources.files("psvrl") / "deploy"
    (directory / "psvrl_reference.py").write_text((deploy / "reference.py").read_text())
    (directory / "run_loop.py").write_text((deploy / "loop.py").read_text())


def _self_check(card: dict, directory: Path, replay: Any, actor: DeterministicActor) -> None:
    """The card's pipeline and the ONNX graph against the replayed episode (raises ExportError)."""
    sys.path.insert(0, str(directory))
    try:
        import importlib

        reference = importlib.import_module("psvrl_reference")
        importlib.reload(reference)
        controller = reference.Controller(directory)
    finally:
        sys.path.remove(str(directory))
    for t in range(replay.shape[0]):
        step = replay[t]
        measurements = {i["name"]: _floats(step.get(name_key(i["name"]))) for i in card["inputs"]}
        values = controller.pipeline(measurements)
        for item, key in zip(card["onnx"]["inputs"], actor.in_keys):
            expected = step.get(key).double().numpy().reshape(-1)
            if not np.allclose(values[item["value"]], expected, rtol=CHECK_RTOL, atol=CHECK_ATOL):
                raise ExportError(
                    f"step {t}: the card's pipeline gives {item['name']}={values[item['value']].tolist()}, the env "
                    f"{expected.tolist()}: this env's observation is not exported faithfully (docs/export.md)"
                )
        onnx_action = controller.policy_output(values)
        with torch.no_grad():
            torch_action = actor(*(step.get(k).unsqueeze(0) for k in actor.in_keys))[0].double().numpy()
        if not np.allclose(onnx_action, torch_action, rtol=0.0, atol=1e-5):
            raise ExportError(f"step {t}: onnxruntime's action {onnx_action} differs from torch's {torch_action}")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    out = refusing(lambda: export(*_parse(argv)))
    print(f"wrote {out}/policy.onnx, card.json, psvrl_reference.py, run_loop.py")


if __name__ == "__main__":
    main()
