"""The PSV task env against trajectories stored before its hour became transforms, bit for bit.

``tests/data/psv_env_reference.pt`` was written by ``tests/data/make_psv_env_reference.py``
with the env whose own ``_step`` ran the 60 one-minute iterations, the sanding PI, the flow
cut and the expert's move (with one fix first: its partial reset had zeroed the other copies'
setpoint schedules). The env of today composes the same hour from a 1-minute plant env and
transforms (``docs/psv_model.md``, "The task env: an hour of transforms"); every key the old
env wrote, at every step, at reset and at the partial reset, must be equal to the last bit:
the same tensor operations in the same order (constant ore, white noise held a minute, an
hour and 2 h, a profile whose ore flow makes the flow cut act, the sanding PI on and off, a
move penalty, batch sizes () and (N,)). Keys the new env adds (the 1-minute clock, the
holdups, the hour's froth volume) are not in the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

DATA = Path(__file__).resolve().parents[1] / "data"
sys.path.insert(0, str(DATA))
import make_psv_env_reference as ref

STORED = torch.load(DATA / "psv_env_reference.pt", weights_only=False)


def _leaves(d: dict, prefix=()) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


def _assert_same(stored: dict, td, where: str) -> None:
    for key, value in _leaves(stored).items():
        got = td.get(key)
        assert got.dtype == value.dtype and got.shape == value.shape, f"{where} {key}"
        if not torch.equal(got, value):
            diff = (got.double() - value.double()).abs().max()
            raise AssertionError(f"{where} {key}: differs by up to {float(diff):.3g}")


@pytest.mark.parametrize("case", ref.CASES, ids=[c[0] for c in ref.CASES])
def test_same_trajectories_as_stored(case):
    name, fields, num_envs, seed, mask = case
    got = ref.run_case(fields, num_envs, seed, mask)
    stored = STORED[name]
    _assert_same(stored["reset"], got["reset"], f"{name} reset")
    steps = torch.stack(got["steps"])
    _assert_same(stored["steps"], steps, f"{name} steps")
    if mask is not None:
        _assert_same(stored["partial_reset"], got["partial_reset"], f"{name} partial reset")
