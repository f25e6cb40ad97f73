"""What produced a run: package versions, the git revision and the command line.

Saved beside the resolved config of every training run (``provenance.json``) so that a
result can be traced to the code that made it and rerun.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

__all__ = ["PACKAGES", "git_revision", "run_provenance"]

PACKAGES = ("psvrl", "torch", "torchrl", "tensordict", "hydra-core", "gymnasium", "numpy")


def git_revision(path: str | Path | None = None) -> dict | None:
    """``{"commit", "dirty"}`` of the git checkout holding ``path`` (default: this package), or None."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where, capture_output=True, text=True, timeout=10, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None  # not a checkout (an installed wheel) or no git
    return {"commit": commit, "dirty": bool(status.strip())}


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def run_provenance() -> dict:
    """Versions of the packages that shape a result, the git revision and the command line."""
    return {
        "versions": {name: _version(name) for name in PACKAGES},
        "python": platform.python_version(),
        "git": git_revision(),
        "argv": list(sys.argv),
    }
