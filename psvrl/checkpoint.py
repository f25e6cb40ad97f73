"""Checkpoints: plain state dicts and config, written atomically, loaded with ``weights_only=True``."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint"]

FORMAT = "psvrl-checkpoint-1"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt or of another format."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save({"format": FORMAT, **payload}, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (tensors and plain types only)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r}: no such file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(path)!r} is not a psvrl checkpoint (format {FORMAT!r} expected)")
    return data


POLICY_KEYS = ("actor", "model", "task", "obs_dim", "frames", "batches", "validation")


def export_policy(src: str | Path, dst: str | Path) -> Path:
    """Copy only what acting needs (actor weights, model and task config) into ``dst``.

    This is how the shipped ``psvrl/pretrained/*.pt`` files are made: no optimiser or critic
    state, so the file stays small.
    """
    data = load_checkpoint(src)
    return save_checkpoint(dst, {k: data[k] for k in POLICY_KEYS if k in data})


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
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
