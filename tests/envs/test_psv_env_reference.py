"""The PSV task env against trajectories stored before its hour became transforms.

``tests/data/psv_env_reference.pt`` was written by ``tests/data/make_psv_env_reference.py``
with the env whose own ``_step`` ran the 60 one-minute iterations, the sanding PI, the flow
cut and the expert's move (with one fix first: its partial reset had zeroed the other copies'
setpoint schedules). The env of today composes the same hour from a 1-minute plant env and
transforms (``docs/psv_model.md``, "The task env: an hour of transforms"); every key the old
env wrote, at every step, at reset and at the partial reset, must be equal to within
float32 round-off: the same tensor operations in the same order (constant ore, white noise held a minute, an
hour and 2 h, a profile whose ore flow makes the flow cut act, the sanding PI on and off, a
move penalty, batch sizes () and (N,)). Keys the new env adds (the 1-minute clock, the
holdups, the hour's froth volume) are not in the file.

The file was written on one machine, and float32 results differ in their last bits between
CPUs (vectorised kernels, fused multiply-adds): integer and boolean keys must be equal, float
keys within :data:`TOLERANCE`. How the number was chosen: each of the trajectory's
``HOURS * 60`` one-minute plant iterations rounds its state once in float32 (relative
round-off ``eps = 2**-23``), and the round-off of consecutive minutes adds up at most linearly,
so a value may move by ``eps * HOURS * 60`` (5.7e-5) of its key's largest magnitude over the
case. Measured: on the machine that wrote the file every key is equal to the last bit; on
another x86-64 CPU (AMD EPYC) the worst key (the density error) moved by 3.1e-6 of its
largest magnitude, 18 times inside the bound, while a changed equation, a lost term or a
partial reset that touches the wrong copy moves values by percent.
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

# float32 round-off over the case's one-minute iterations, of each key's largest magnitude
TOLERANCE = torch.finfo(torch.float32).eps * ref.HOURS * 60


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
        if not value.dtype.is_floating_point:
            assert torch.equal(got, value), f"{where} {key}: {got} != {value}"
            continue
        assert torch.equal(got.isnan(), value.isnan()), f"{where} {key}: NaN in other places"
        diff = float((got.double() - value.double()).nan_to_num().abs().max())
        scale = float(value.double().nan_to_num().abs().max())
        if diff > TOLERANCE * scale:
            raise AssertionError(
                f"{where} {key}: differs by up to {diff:.3g}, more than {TOLERANCE:.2g} of its largest magnitude {scale:.3g}"
            )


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


def test_the_tolerance_fails_a_change_well_below_a_percent():
    """A value moved by 1e-4 of its key's largest magnitude (a change far smaller than a lost
    term or a wrong equation makes) is refused."""
    name, fields, num_envs, seed, mask = ref.CASES[1]  # constant_unbatched
    got = ref.run_case(fields, num_envs, seed, mask)
    steps = torch.stack(got["steps"])
    _assert_same(STORED[name]["steps"], steps, name)  # as stored
    moved = steps.clone()
    moved["reward"][3] += 1e-4 * moved["reward"].abs().max()
    with pytest.raises(AssertionError, match=r"\('reward',\): differs by up to"):
        _assert_same(STORED[name]["steps"], moved, name)


def test_the_same_case_twice_in_one_process_is_equal_to_the_last_bit():
    """On one machine the env is deterministic under its seed: bit for bit, not within a tolerance."""
    _, fields, num_envs, seed, mask = ref.CASES[0]  # constant_n3, with a partial reset
    first, second = ref.run_case(fields, num_envs, seed, mask), ref.run_case(fields, num_envs, seed, mask)
    assert (torch.stack(first["steps"]) == torch.stack(second["steps"])).all()
    assert (first["partial_reset"] == second["partial_reset"]).all()
