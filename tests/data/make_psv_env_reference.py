"""Write ``tests/data/psv_env_reference.pt``: PSV task-env trajectories for the equivalence test.

Each case builds ``make_psv_env(task, num_envs=N, seed=S)``, resets it and steps it through
seeded actions in [-1.2, 1.2] (so the action clip acts), with a partial reset of some copies
halfway; every key the env writes at every step (and the reset outputs) is stored. The test
``tests/envs/test_psv_env_reference.py`` rebuilds each case and checks the trajectories bit
for bit. The file was written by the PSV env as it was before its hour became transforms
(the env whose ``_step`` ran the 60 one-minute plant iterations, the density PI and the
expert's move itself); rerun this only after a deliberate change of the env's behaviour:

    python tests/data/make_psv_env_reference.py tests/data/psv_env_reference.pt
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

from psvrl.envs.psv_factory import make_psv_env

HERE = Path(__file__).resolve().parent
HOURS = 8
PROFILE = "psv_ore_flow_profile.csv"  # ore flow falls to 0.45 m^3/s at 2.5 h: the flow cut acts

# (name, task fields, num_envs, seed, partial-reset mask at HOURS // 2 or None)
CASES = [
    ("constant_n3", {"initial": "random"}, 3, 0, [True, False, True]),
    ("constant_unbatched", {}, 0, 1, None),
    ("noise_minute_n3", {"ore": "noise", "ore_hold": "minute", "initial": "random"}, 3, 2, [False, True, False]),
    ("noise_hour_unbatched", {"ore": "noise", "ore_hold": "hour"}, 0, 3, None),
    ("noise_2h_density_off_n2", {"ore": "noise", "ore_hold": "2h", "density_control": "off"}, 2, 4, [True, False]),
    ("profile_flow_cut_n2", {"ore": PROFILE, "setpoints": "standard", "reward_lambda": 0.5}, 2, 5, [False, True]),
    ("density_off_unbatched", {"density_control": "off", "setpoint_move_max": None}, 0, 6, None),
]


def task_of(fields: dict) -> dict:
    task = {"episode_hours": 40, "setpoint_period_hours": 3, **fields}
    if task.get("ore") == PROFILE:
        task["ore"] = str(HERE / PROFILE)
    return task


def actions(num_envs: int, seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(1000 + seed)
    shape = (num_envs, 1) if num_envs else (1,)
    return [2.4 * torch.rand(*shape, generator=gen) - 1.2 for _ in range(HOURS)]


def run_case(fields: dict, num_envs: int, seed: int, mask) -> dict:
    """``{"reset": td, "steps": [td, ...], "partial_reset": td | None}`` of one case."""
    env = make_psv_env(task_of(fields), num_envs=num_envs, seed=seed)
    td = env.reset()
    out = {"reset": td.clone(), "steps": [], "partial_reset": None}
    for k, a in enumerate(actions(num_envs, seed)):
        if mask is not None and k == HOURS // 2:
            td.set("_reset", torch.tensor(mask).reshape(num_envs, 1))
            td = env.reset(td)
            out["partial_reset"] = td.clone()
        td = env.step(td.set("action", a))
        out["steps"].append(td["next"].clone())
        td = step_mdp(td)
    return out


def main(path: str) -> None:
    torch.set_num_threads(1)
    data = {name: run_case(fields, n, seed, mask) for name, fields, n, seed, mask in CASES}
    cut = max(float(s["measurement", "flow_cut"].max()) for s in data["profile_flow_cut_n2"]["steps"])
    assert cut > 0, "the profile case must exercise the flow cut"
    stored = {}
    for name, d in data.items():
        entry = {"reset": d["reset"].to_dict(), "steps": torch.stack(d["steps"]).to_dict()}
        if d["partial_reset"] is not None:
            entry["partial_reset"] = d["partial_reset"].to_dict()
        stored[name] = entry
    torch.save(stored, path)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(HERE / "psv_env_reference.pt"))
