"""Resumable checkpoints: what a killed training run needs to go on where it stopped.

``python -m psvrl.train resume=RUN_DIR`` continues the run in ``RUN_DIR`` from its newest
``RUN_DIR/checkpoints/batch_*.pt``, written every ``checkpoint.every`` collector batches
(atomically; the last ``checkpoint.keep`` kept). Each holds, as tensors and plain
containers only (so it loads with ``weights_only=True``):

* each agent group's actor, critic and optimiser state (``groups.<name>``; a checkpoint
  written before agent groups holds them at the top level and resumes as the group
  ``agent``, psvrl.checkpoint); counters (frames, batches, episodes, best validation
  return, wall time); the validation rows so far; the bytes of ``best.pt`` at that moment;
* the torch global RNG state (policy sampling, minibatch order);
* for the in-process ``single`` collector, the collector's state: its frame and iteration
  counters, the trajectory-id counter, the carried TensorDict (the observation, plant
  state, step counts, error integral and episode reward sums of every env copy in the
  middle of its episode) and every tensor and generator attribute of the base env (its
  setpoint schedule buffer and random generator).

With the ``single`` collector a resumed run is the uninterrupted run continued: same
weights bit for bit, same ``metrics.csv`` rows (tested). Multi-process collectors keep their
envs in worker processes, which a checkpoint does not reach: a resumed run restarts the
workers with fresh episodes (worker seeds moved by ``RESUME_SEED_STRIDE`` per resume, so no
schedule is replayed) and trains on for the frames left. Weights, optimiser, counters and
RNG of the trainer are restored; the episodes that were in flight are lost, so the result
is a correct continuation but not the uninterrupted run's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from psvrl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

__all__ = [
    "CHECKPOINT_DIR",
    "RESUME_FREE_KEYS",
    "RESUME_SEED_STRIDE",
    "checkpoint_paths",
    "collector_state",
    "config_differences",
    "load_resumable",
    "restore_collector_state",
    "resume_config",
    "save_resumable",
]

CHECKPOINT_DIR = "checkpoints"
KIND = "psvrl-resumable-1"
# Keys a resume may change: they do not touch what is computed.
RESUME_FREE_KEYS = ("progress", "out", "resume")
# Settings added after format 1 whose defaults compute what the code before them did: a run
# started before them resumes with them at their defaults (an override of one on resume is
# refused by resume_config, so their values here are the defaults)
ADDED_KEYS = ("algo.terms", "algo.bc", "algo.train_groups")
# Multi-process collectors restart their workers on resume with base seed
# seed + RESUME_SEED_STRIDE * (resume number): far from the first run's seed + 1000 i.
RESUME_SEED_STRIDE = 1_000_000


def checkpoint_paths(run_dir: str | Path) -> list[Path]:
    """The resumable checkpoints of a run, oldest first (by batch number in the name)."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    return sorted(folder.glob("batch_*.pt"), key=lambda p: p.name)


def _flat(config: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(config, dict):
        out: dict[str, Any] = {}
        for key, value in config.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: config}


def config_differences(
    a: dict, b: dict, free: tuple[str, ...] = RESUME_FREE_KEYS, added: tuple[str, ...] = ()
) -> list[str]:
    """``"key: A -> B"`` for each leaf where two plain configs differ (``free`` keys ignored,
    and keys under ``added`` prefixes where ``a`` lacks them)."""
    fa, fb = _flat(a), _flat(b)
    diffs = []
    for key in sorted(set(fa) | set(fb)):
        if key.split(".")[0] in free:
            continue
        if key not in fa and any(key == p or key.startswith(p + ".") for p in added):
            continue
        va, vb = fa.get(key, "<absent>"), fb.get(key, "<absent>")
        if va != vb:
            diffs.append(f"{key}: {va!r} -> {vb!r}")
    return diffs


def resume_config(run_dir: str | Path, cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """The config a resumed run uses: the run's own ``config.yaml``, checked against ``overrides``.

    Args:
        run_dir: the run directory to resume.
        cfg: the config Hydra composed for this invocation (defaults + ``overrides``).
        overrides: the command-line overrides of this invocation (``resume=...`` among them).

    Raises:
        CheckpointError: the directory holds no resumable run, the run has finished, or an
            override would change the run's config (other than ``RESUME_FREE_KEYS``).
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    run_dir = Path(run_dir)
    saved_path = run_dir / "config.yaml"
    if not saved_path.is_file():
        raise CheckpointError(f"resume={str(run_dir)!r}: no config.yaml there; not a training run directory")
    if (run_dir / "eval.json").is_file():
        raise CheckpointError(f"resume={str(run_dir)!r}: the run has finished (eval.json exists); nothing to resume")
    if not checkpoint_paths(run_dir):
        raise CheckpointError(
            f"resume={str(run_dir)!r}: no resumable checkpoint in {CHECKPOINT_DIR}/ (checkpoint.every=0, or the run "
            "was stopped before its first checkpoint); start it anew in another directory"
        )
    saved = OmegaConf.to_container(OmegaConf.load(saved_path), resolve=True)
    current = OmegaConf.to_container(cfg, resolve=True)
    changed = []
    for override in OverridesParser.create().parse_overrides(overrides):
        key = override.key_or_group.lstrip("+~")
        if key.startswith("hydra") or key.split(".")[0] in RESUME_FREE_KEYS:
            continue
        if key == "task":  # the task group's choice (psvrl.train adds the run's own): by name
            before, after = (saved.get("task") or {}).get("name"), cfg.task.name
            if before != after:
                changed.append(f"task: {before!r} -> {after!r}")
            continue
        before, after = OmegaConf.select(OmegaConf.create(saved), key), OmegaConf.select(cfg, key)
        if isinstance(before, DictConfig):
            before = OmegaConf.to_container(before, resolve=True)
        if isinstance(after, DictConfig):
            after = OmegaConf.to_container(after, resolve=True)
        if before != after:
            changed.append(f"{key}: {before!r} -> {after!r}")
    if changed:
        raise CheckpointError(
            f"resume={str(run_dir)!r} uses the run's own config ({saved_path.name}); these overrides would change it: "
            + "; ".join(changed)
            + f". Only {', '.join(RESUME_FREE_KEYS)} may differ on resume"
        )
    merged = OmegaConf.merge(cfg, saved)
    for key in RESUME_FREE_KEYS:
        if key in current:
            merged[key] = current[key]
    return merged


def load_resumable(run_dir: str | Path, config: dict) -> dict[str, Any]:
    """The newest resumable checkpoint of ``run_dir``, checked against the run's ``config``.

    Raises:
        CheckpointError: none there, the newest is corrupt (it is left in place: move it
            away to resume from the one before), or it was written under another config.
    """
    paths = checkpoint_paths(run_dir)
    if not paths:
        raise CheckpointError(f"run {str(run_dir)!r} holds no resumable checkpoint in {CHECKPOINT_DIR}/")
    newest = paths[-1]
    try:
        data = load_checkpoint(newest)
    except CheckpointError as exc:
        hint = f" (the one before it: {paths[-2].name})" if len(paths) > 1 else ""
        raise CheckpointError(
            f"{exc}; it is left as it is: move it out of {CHECKPOINT_DIR}/ to resume from an older checkpoint{hint}"
        ) from None
    if data.get("kind") != KIND:
        raise CheckpointError(f"checkpoint {str(newest)!r} is not a resumable checkpoint ({KIND!r} expected)")
    diffs = config_differences(json.loads(data["config"]), config, added=ADDED_KEYS)
    if diffs:
        raise CheckpointError(
            f"checkpoint {str(newest)!r} was written under another config than {str(Path(run_dir) / 'config.yaml')!r}: "
            + "; ".join(diffs)
        )
    data["path"] = str(newest)
    return data


def save_resumable(run_dir: str | Path, payload: dict[str, Any], batches: int, keep: int) -> Path:
    """Write ``checkpoints/batch_{batches}.pt`` atomically, then delete all but the newest ``keep``."""
    path = save_checkpoint(Path(run_dir) / CHECKPOINT_DIR / f"batch_{batches:08d}.pt", {"kind": KIND, **payload})
    for old in checkpoint_paths(run_dir)[: -max(1, int(keep))]:
        old.unlink(missing_ok=True)
    return path


def file_bytes(path: Path) -> torch.Tensor | None:
    """A file's bytes as a uint8 tensor (``weights_only``-loadable), or None if it is missing."""
    if not path.is_file():
        return None
    return torch.frombuffer(bytearray(path.read_bytes()), dtype=torch.uint8).clone()


def _env_tensors(env: Any) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The base env's tensors and random generators, and those of the objects it holds one level
    down (``"_noise.generator"``: the PSV's ore noise draws from its own generator)."""
    tensors, generators = {}, {}
    for name, value in vars(env).items():
        if isinstance(value, torch.Tensor):
            tensors[name] = value.detach().clone()
        elif isinstance(value, torch.Generator):
            generators[name] = value.get_state()
        elif hasattr(value, "__dict__") and not isinstance(value, (type, torch.nn.Module)):
            for inner, held in vars(value).items():
                if isinstance(held, torch.Generator):
                    generators[f"{name}.{inner}"] = held.get_state()
    return tensors, generators


def _restore_env(base: Any, tensors: dict, generators: dict) -> None:
    for name, value in tensors.items():
        current = getattr(base, name, None)
        if not isinstance(current, torch.Tensor) or current.shape != value.shape:
            raise CheckpointError(f"the env's {name!r} does not match the checkpoint's (another task or batch size?)")
        with torch.no_grad():
            if torch._debug_has_internal_overlap(current) == 0:
                current.copy_(value)  # in place: keeps the buffer's memory layout (time-major schedule)
            elif not torch.equal(current, value):  # one value broadcast over the copies (the PSV's constant ore)
                setattr(base, name, value.clone())
    for name, value in generators.items():
        holder = base
        for part in name.split(".")[:-1]:
            holder = getattr(holder, part)
        getattr(holder, name.split(".")[-1]).set_state(value)


def _env_state(env: Any) -> dict[str, Any]:
    """A transformed env's state outside the tensordict: its base env's tensors and generators,
    its transforms' buffers (coerced learning's hour count, CoercedAction.steps_taken), what the
    base env keeps besides (``resume_state()``, e.g. the PSV's ore-noise clock) and, for a
    supervisor's env, the same of the env below it (``low_env``), recursively."""
    base = env.base_env
    tensors, generators = _env_tensors(base)
    state: dict[str, Any] = {
        "env_tensors": tensors,
        "env_generators": generators,
        "env_transforms": {k: v.detach().clone() for k, v in env.transform.state_dict().items()},
    }
    if hasattr(base, "resume_state"):
        state["env_extra"] = base.resume_state()
    low = getattr(base, "low_env", None)
    if low is not None and hasattr(low, "base_env"):
        state["env_low"] = _env_state(low)
    return state


def _restore_env_state(env: Any, state: dict[str, Any]) -> None:
    base = env.base_env
    _restore_env(base, state["env_tensors"], state["env_generators"])
    if "env_transforms" in state:  # checkpoints before it start the transforms' counts anew
        env.transform.load_state_dict(state["env_transforms"])
    if "env_extra" in state and hasattr(base, "load_resume_state"):
        base.load_resume_state(state["env_extra"])
    if state.get("env_low") is not None:
        _restore_env_state(base.low_env, state["env_low"])


def collector_state(collector: Any) -> dict[str, Any] | None:
    """The in-process collector's rollout state at a batch boundary; None for multi-process ones."""
    from torchrl.collectors import Collector

    if not isinstance(collector, Collector):
        return None
    state = {
        "frames": int(collector._frames),
        "iter": int(collector._iter),
        "carrier": collector._carrier.to_dict(),
        **_env_state(collector.env),
    }
    if collector.track_traj_ids:
        state["traj_pool"] = collector._traj_pool.state_dict()["traj_id"]
    return state


def restore_collector_state(collector: Any, state: dict[str, Any]) -> None:
    """Put a fresh in-process collector back into the state :func:`collector_state` saved."""
    # load_state_dict draws fresh trajectory ids for its carrier: the pool is set after it
    collector.load_state_dict({"frames": state["frames"], "iter": state["iter"]}, strict=False)
    if "traj_pool" in state:
        collector._traj_pool.load_state_dict({"traj_id": state["traj_pool"]})
    _restore_env_state(collector.env, state)
    carrier = TensorDict(state["carrier"], batch_size=collector.env.batch_size)
    if collector._carrier_has_no_device:
        carrier.clear_device_()
    collector._carrier = carrier
