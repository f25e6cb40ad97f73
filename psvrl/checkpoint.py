"""Checkpoints: plain state dicts and config, written atomically, loaded with ``weights_only=True``.

Layout: every agent group (psvrl.groups) has its entry ``groups.<name>`` with its
``actor``, ``critic``, ``obs_dim`` and, if it trains, ``optimizer``; beside them the
``model`` and ``task`` configs and the counters (``frames``, ``batches``, ...). A
single-agent run has the one group ``agent``. Checkpoints written before groups existed
hold ``actor``, ``critic``, ``optimizer`` and ``obs_dim`` at the top level:
:func:`checkpoint_groups` reads both layouts as groups.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from psvrl.files import atomic_path

__all__ = [
    "DEFAULT_GROUP",
    "CheckpointError",
    "checkpoint_groups",
    "group_entry",
    "load_checkpoint",
    "load_weights",
    "save_checkpoint",
]

FORMAT = "psvrl-checkpoint-1"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt or of another format."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (temporary file in the same folder, then rename).

    Through a file object, so that the archive's root folder is torch's fixed ``archive`` rather
    than the temporary file's random name: the same payload gives the same bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        torch.save({"format": FORMAT, **payload}, handle)
    return path


def load_checkpoint(path: str | Path, *, policy: bool = True) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (tensors and plain types only).

    ``policy``: the file is a policy's checkpoint (a run's, or an export): its ``model`` and
    ``task`` entries must be there and its network weights finite; ``False`` for other files of
    the format (DAgger's cached labels), whose archive is still checked."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r}: no such file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} is not a file")
    remedy = "give a best.pt / last.pt of a psvrl training run, or a file made by python -m psvrl.checkpoint export"
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"checkpoint {str(path)!r} is empty (0 bytes): not a psvrl checkpoint; {remedy}")
    with path.open("rb") as handle:
        magic = handle.read(4)
    if magic != b"PK\x03\x04":  # torch.save writes a zip archive
        raise CheckpointError(
            f"checkpoint {str(path)!r} is not a torch checkpoint (a {size}-byte file that is not a torch.save "
            f"archive; a truncated copy or another file type?); {remedy}"
        )
    try:  # the archive's CRCs: torch.load reads a changed record without noticing (NaN or wild weights)
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is damaged: its archive cannot be read ({exc}); {remedy}"
        ) from None
    if bad is not None:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is damaged: its record {bad!r} fails its CRC check (the file changed after "
            f"it was written); {remedy}"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # weights_only refused an object: such a file can run code when loaded, and is never loaded here
        raise CheckpointError(
            f"checkpoint {str(path)!r} holds Python objects other than tensors and plain containers, so it is "
            f"not a psvrl checkpoint and is not loaded (loading such a file can run code); {remedy}"
        ) from None
    except Exception as exc:  # noqa: BLE001 - a damaged archive
        raise CheckpointError(
            f"checkpoint {str(path)!r} is damaged and cannot be read ({type(exc).__name__}); {remedy}"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is a torch file but not a psvrl checkpoint (format {FORMAT!r} expected); {remedy}"
        )
    if not policy:
        return data
    missing = [key for key in ("model", "task") if not isinstance(data.get(key), dict)]
    if missing or ("groups" not in data and "actor" not in data):
        what = ", ".join(repr(k) for k in missing) or "'groups'"
        raise CheckpointError(f"checkpoint {str(path)!r} has no {what} entry: an incomplete psvrl checkpoint; {remedy}")
    _check_finite_weights(data, path)
    return data


def _check_finite_weights(data: dict[str, Any], path: Path) -> None:
    """Every network weight (each group's actor, critic and cost critic) finite, or an error naming the first
    tensor that is not; the multipliers' state may hold NaN by design (no cost seen yet)."""
    legacy = "groups" not in data  # a checkpoint from before groups: its actor and critic at the top level
    groups = {DEFAULT_GROUP: {k: data[k] for k in ("actor", "critic") if k in data}} if legacy else data["groups"]
    for name, entry in groups.items():
        if not isinstance(entry, dict):
            raise CheckpointError(f"checkpoint {str(path)!r}: its agent group {name!r} is not an entry of weights")
        nets = {part: entry.get(part) for part in ("actor", "critic")}
        nets["constraint.cost_critic"] = (entry.get("constraint") or {}).get("cost_critic")
        for part, state in nets.items():
            for key, tensor in (state or {}).items():
                if torch.is_tensor(tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    bad = int((~torch.isfinite(tensor)).sum())
                    raise CheckpointError(
                        f"checkpoint {str(path)!r}: {'' if legacy else f'groups.{name}.'}{part}.{key} holds {bad} of "
                        f"{tensor.numel()} "
                        "values that are NaN or infinite: damaged weights, not loaded"
                    )


def load_weights(module: torch.nn.Module, state: dict[str, Any], where: str) -> None:
    """``module.load_state_dict(state)``, a mismatch of keys or shapes a :class:`CheckpointError`
    naming ``where`` and the first tensor that does not fit (the checkpoint is of another model)."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        detail = lines[1] if len(lines) > 1 else (lines[0] if lines else type(exc).__name__)
        raise CheckpointError(f"{where}: its weights do not fit the model it names ({detail})") from None


# the group of a single-agent run, and the group a checkpoint from before groups holds
DEFAULT_GROUP = "agent"
_LEGACY_GROUP_KEYS = ("actor", "critic", "optimizer", "obs_dim")


def checkpoint_groups(checkpoint: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{group name: {"actor": ..., "critic": ..., "optimizer": ..., "obs_dim": ...}}`` of a
    checkpoint; one written before agent groups (top-level ``actor``) is the group ``agent``."""
    if "groups" in checkpoint:
        return checkpoint["groups"]
    if "actor" in checkpoint:
        return {DEFAULT_GROUP: {k: checkpoint[k] for k in _LEGACY_GROUP_KEYS if k in checkpoint}}
    raise CheckpointError("the checkpoint holds no actor (neither 'groups' nor a top-level 'actor')")


def group_entry(checkpoint: dict[str, Any], name: str | None = None) -> dict[str, Any]:
    """One group's entry; ``name`` None: the checkpoint's only group (an error if it holds several)."""
    groups = checkpoint_groups(checkpoint)
    if name is None:
        if len(groups) != 1:
            raise CheckpointError(f"the checkpoint holds the agent groups {sorted(groups)}: name the one to load")
        return next(iter(groups.values()))
    if name not in groups:
        raise CheckpointError(f"the checkpoint holds no agent group {name!r}; it has {sorted(groups)}")
    return groups[name]


POLICY_KEYS = ("model", "task", "obs_dim", "frames", "batches", "validation")


def export_policy(src: str | Path, dst: str | Path) -> Path:
    """Copy only what acting needs (each group's actor, model and task config) into ``dst``.

    This is how the shipped ``psvrl/pretrained/*.pt`` files are made: no optimiser or critic
    state, so the file stays small. A checkpoint from before groups is exported as it was
    (top-level ``actor``).
    """
    from psvrl.files import check_output_path

    try:
        check_output_path(dst, what="export destination")  # before the source is read; no folder is created
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    data = load_checkpoint(src)
    out = {k: data[k] for k in POLICY_KEYS if k in data}
    if "groups" in data:
        out["groups"] = {
            name: {k: entry[k] for k in ("actor", "obs_dim") if k in entry} for name, entry in data["groups"].items()
        }
    else:
        out["actor"] = data["actor"]
    return save_checkpoint(dst, out)


def main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m psvrl.checkpoint", description="Export the policy part of a checkpoint."
    )
    parser.add_argument("command", choices=["export"])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    args = parser.parse_args(argv)
    try:
        out = export_policy(args.src, args.dst)
    except CheckpointError as exc:
        parser.exit(2, f"error: {exc}\n")
    except Exception:  # noqa: BLE001 (not refused: a bug, said as one)
        from psvrl.errors import bug

        bug()
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
