"""``python -m psvrl.plant_server DIR``: the plant of an exported controller, served over stdin/stdout.

The other half of the outside loop (:mod:`psvrl.deploy.loop`): it builds the task env the export
was made on (the card's task config, ``seed=N`` and ``task.KEY=VALUE`` overrides as for
``psvrl.evaluate``), runs one deterministic episode in which the exported agent group acts by
the commands a client sends, and answers with the episode's metrics, computed as
``psvrl.evaluate`` computes them (:func:`psvrl.rollouts.evaluate_policy`). Every other agent
group of the task acts as in evaluation (its controller; a second agent group needs ``policy=``,
the checkpoint holding it).

The protocol is JSON, one object per line (docs/export.md):

* server: ``{"type": "hello", "format": "psvrl-plant-1", "task", "inputs", "outputs", "steps", "period_s"}``
* server, each control step: ``{"type": "measure", "step": k, "reset": bool, "values": {input: [floats]}}``
* client: ``{"type": "command", "values": {output: [floats]}}`` (or ``{"type": "error", "message"}``)
* server, at the end: ``{"type": "done", "metrics": {...}}``

A command becomes the env's action by the inverse of the card's action map (the move that
brings the value in force to the command), so the env applies the client's command up to float
rounding; its own clamps stay in force. Where the client sends its policy's action too
(``"action"``) and the card's map of it gives the command (to ``COMMAND_TOLERANCE``), that
action is the env's, so the env's accounting (a reward or metric that counts the requested
move, as the quadruple tank's counts a move the pump range then clips) is ``psvrl.evaluate``'s;
``done`` reports how many steps it was and the largest gap seen, and the largest gap between a
command and the value in force at the next step (``max_held_gap``: the plant's own clamps, e.g.
the PSV's feed cut, or a card whose held value is not the command in force). Everything else the server prints goes to stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from psvrl.cli import refusing
from psvrl.deploy.reference import ActionMap
from psvrl.export import name_key
from psvrl.files import metrics_json

__all__ = ["PROTOCOL", "RemoteGroup", "main", "serve"]

PROTOCOL = "psvrl-plant-1"
# a client's requested action drives the env where the card's map of it is the client's command
# to this relative gap (float rounding of the two maps); otherwise the command itself does
COMMAND_TOLERANCE = 1e-6


class RemoteGroup(TensorDictModuleBase):
    """An agent group that acts by a client's commands: the card's inputs out, the commands in,
    the group's action set to the move that gives them (the action map inverted)."""

    def __init__(self, card: dict, action_key: Any, reader: IO[str], writer: IO[str]) -> None:
        super().__init__()
        self.card, self.action_key, self.reader, self.writer = card, action_key, reader, writer
        self.in_keys = [name_key(i["name"]) for i in card["inputs"]]
        self.action_map = ActionMap(card)
        self.out_keys = [action_key]
        self.step, self.checked, self.max_gap, self.held_gap, self.last_command = 0, 0, 0.0, 0.0, None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = {i["name"]: tensordict.get(name_key(i["name"])).reshape(-1).tolist() for i in self.card["inputs"]}
        (entry,) = self.card["action"]
        if self.last_command is not None:  # the value in force now is the last step's command
            now = np.asarray(values[entry["held"]], dtype=np.float64)
            gap = np.abs(now - self.last_command) / (1.0 + np.abs(self.last_command))
            self.held_gap = max(self.held_gap, float(np.max(gap)))
        send(self.writer, {"type": "measure", "step": self.step, "reset": self.step == 0, "values": values})
        self.step += 1
        reply = receive(self.reader)
        if reply.get("type") == "error":
            raise ValueError(f"the controller stopped the episode: {reply.get('message')}")
        if reply.get("type") != "command":
            raise ValueError(f"expected a command, got {reply!r}")
        command = reply["values"].get(entry["command"])
        if command is None:
            raise ValueError(f"the command names {sorted(reply['values'])}; the card's output is {entry['command']!r}")
        held_value = tensordict.get(name_key(entry["held"]))
        target = torch.tensor(command, dtype=torch.float64)
        held = held_value.to(torch.float64).reshape(-1)
        if target.shape != held.shape or not torch.isfinite(target).all():
            raise ValueError(f"command {entry['command']}={command!r}: give {held.numel()} finite value(s)")
        requested = (reply.get("action") or {}).get(entry["action"])
        action = None
        if requested is not None:  # the policy's own action, used where it gives the client's command
            inputs = {name: np.asarray(v, dtype=np.float64) for name, v in values.items()}
            mapped = self.action_map({entry["action"]: requested}, inputs)[entry["command"]]
            gap = float(np.max(np.abs(mapped - target.numpy()) / (1.0 + np.abs(target.numpy()))))
            self.max_gap = max(self.max_gap, gap)
            if gap <= COMMAND_TOLERANCE:
                action, self.checked = torch.tensor(requested, dtype=torch.float64), self.checked + 1
        if action is None and entry["op"] == "increment":
            action = (target - held) / torch.tensor(entry["scale"], dtype=torch.float64)
        elif action is None:  # setpoint_target: the goal is the command itself, reached within the move bound
            low, high = entry["low"][0], entry["high"][0]
            action = 2.0 * (target - low) / (high - low) - 1.0
        dtype, shape = held_value.dtype, held_value.shape
        self.last_command = target.numpy()
        tensordict.set(self.action_key, action.to(dtype).reshape(shape))
        return tensordict


def send(writer: IO[str], message: dict) -> None:
    writer.write(json.dumps(message) + "\n")
    writer.flush()


def receive(reader: IO[str]) -> dict:
    line = reader.readline()
    if not line:
        raise ValueError("the controller closed the connection before the episode ended")
    return json.loads(line)


def serve(directory: str, overrides: list[str], reader: IO[str], writer: IO[str]) -> dict:
    """Run the episode of the card in ``directory`` against the client on ``reader``/``writer``; its metrics."""
    from psvrl.checkpoint import checkpoint_groups
    from psvrl.groups import compose_policy, task_groups
    from psvrl.policies import group_actor_from_checkpoint, load_task_checkpoint
    from psvrl.rollouts import evaluate_policy
    from psvrl.tasks import get_task

    card_path = Path(directory) / "card.json"
    if not card_path.is_file():
        raise ValueError(f"{directory!r} holds no card.json; give the directory python -m psvrl.export wrote")
    card = json.loads(card_path.read_text())
    task = dict(card["task"]["config"])
    seed, policy = 0, None
    for arg in overrides:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ValueError(f"{arg!r}: give seed=N, policy=PATH or task.KEY=VALUE")
        if key == "seed":
            seed = int(value)
        elif key == "policy":
            policy = value
        elif key.startswith("task.") and key.count(".") == 1:
            task[key[5:]] = json.loads(value) if value[:1] in "[{0123456789-" or value in ("true", "false") else value
        else:
            raise ValueError(f"unknown option {key!r}; allowed: seed, policy, task.KEY")
    spec = get_task(card["task"]["name"])
    env = spec.make_env(task, num_envs=0, seed=seed, setpoints=task["setpoints"])
    exported = card["policy"]["group"]
    modules = []
    for group in task_groups(spec.name, env):
        if group.name == exported:
            modules.append(RemoteGroup(card, group.action_key, reader, writer))
        elif group.controller is not None:
            modules.append(group.controller(env))
        else:
            source = policy or (card["policy"]["source"] if card["policy"]["source"] == "pretrained" else None)
            if source is None:
                raise ValueError(f"agent group {group.name!r} acts too: give policy=PATH, the checkpoint holding it")
            checkpoint = load_task_checkpoint(source, spec.name)
            if group.name not in checkpoint_groups(checkpoint):
                raise ValueError(f"policy={source!r} holds no agent group {group.name!r}")
            modules.append(group_actor_from_checkpoint(checkpoint, group.name, env))
    steps = env.base_env.episode_steps
    send(writer, {"type": "hello", "format": PROTOCOL, "task": spec.name, "steps": int(steps),
                  "inputs": [i["name"] for i in card["inputs"]], "outputs": [o["name"] for o in card["outputs"]],
                  "period_s": card["rate"]["period_s"]})  # fmt: skip
    metrics, _ = evaluate_policy(env, compose_policy(modules), metrics=spec.metrics)
    layout = {"observation": task["observation"]} if "observation" in task else {}
    result = {**metrics, "schedule": task["setpoints"], **layout}
    remote = next(m for m in modules if isinstance(m, RemoteGroup))
    check = {"steps": remote.step, "requested_action_used": remote.checked, "max_command_gap": remote.max_gap,
             "max_held_gap": remote.held_gap}  # fmt: skip
    send(writer, {"type": "done", "metrics": json.loads(metrics_json(result)), "commands": check})
    return result


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or "=" in argv[0]:
        print("usage: python -m psvrl.plant_server DIR [seed=N] [policy=PATH] [task.KEY=VALUE ...]", file=sys.stderr)
        sys.exit(2)
    protocol = sys.stdout
    sys.stdout = sys.stderr  # the protocol owns stdout: anything else printed goes to stderr
    refusing(lambda: serve(argv[0], argv[1:], sys.stdin, protocol))


if __name__ == "__main__":
    main()
