"""Run an exported psvrl controller against a plant, outside psvrl: ``python run_loop.py [options]``.

``python -m psvrl.export`` writes this file as ``run_loop.py`` beside ``card.json``,
``policy.onnx`` and ``psvrl_reference.py``. It imports numpy, onnxruntime and the standard
library only: the controller (the card's pipeline, the ONNX policy, the action map, the
safety rules) runs in this process, which never imports torch or psvrl (checked at the end).
The plant runs in another process, by default the simulator ``python -m psvrl.plant_server
DIR`` (``--plant`` gives another command that speaks the same JSON lines, e.g. a bridge
to an OPC UA server); at the end of the episode the simulator reports the episode's metrics,
which are written to ``--out`` (atomically), the metrics ``psvrl.evaluate`` writes.

Refused inputs (missing, non-finite: ``UnsafeInput``) hold every command where it is for the
step and are counted under ``refused_steps``; policy outputs that are not finite fall back to
the card's PI for the step (``fallback_steps``). ``--fallback`` runs the card's fallback for
the whole episode instead of the policy (the PI the site falls back to, docs/export.md).

Options: ``--plant CMD`` (the plant's command line, split on spaces), ``--out FILE``,
``--python EXE`` (the interpreter of the default simulator), ``--fallback``, and after ``--``
options of the simulator (``seed=N``, ``task.KEY=VALUE``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from psvrl_reference import Controller, UnsafeInput, fallback_actions

__all__ = ["main", "run"]


def _send(stream, message: dict) -> None:
    stream.write(json.dumps(message) + "\n")
    stream.flush()


def _receive(stream) -> dict:
    line = stream.readline()
    if not line:
        raise RuntimeError("the plant closed the connection (see its messages above)")
    return json.loads(line)


def _pi_commands(controller: Controller, values: dict) -> tuple[dict, dict]:
    actions = fallback_actions(controller.card, values)
    if not actions:
        return controller.action_map.hold(values), {}
    commands = controller.action_map(actions, values)
    return {k: v.tolist() for k, v in commands.items()}, {k: v.tolist() for k, v in actions.items()}


def run(directory: Path, plant: list[str], fallback: bool = False) -> dict:
    """One episode of the controller in ``directory`` against the plant process ``plant``; the result."""
    controller = Controller(directory)
    process = subprocess.Popen(plant, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    refused = fell_back = steps = 0
    held: dict = {}
    try:
        hello = _receive(process.stdout)
        if hello.get("format") != "psvrl-plant-1":
            raise RuntimeError(f"the plant speaks {hello.get('format')!r}, not psvrl-plant-1")
        while True:
            message = _receive(process.stdout)
            if message["type"] == "done":
                break
            if message.get("reset"):
                controller.reset()
            try:
                if fallback:
                    commands, actions = _pi_commands(controller, controller.pipeline(message["values"]))
                else:
                    commands, actions = controller.act(message["values"]), controller.actions
                    fell_back += controller.source != "policy"
            except UnsafeInput as refusal:
                refused += 1
                print(f"step {message['step']}: refused ({refusal}); commands held", file=sys.stderr)
                entries = controller.action_map.entries
                commands = {e["command"]: held.get(e["command"], message["values"].get(e["held"])) for e in entries}
                actions = {}
            held = commands
            steps += 1
            # the action in the policy's units goes along for the simulator's accounting (it counts
            # the requested move, as psvrl.evaluate does); the plant is driven by the commands
            _send(process.stdin, {"type": "command", "values": commands, "action": actions})
    finally:
        process.stdin.close()
        code = process.wait()
    if code != 0:
        raise RuntimeError(f"the plant exited with status {code}")
    loop = {"steps": steps, "refused_steps": refused, "fallback_steps": fell_back,
            "controller": "fallback" if fallback else "policy", "plant_check": message.get("commands")}  # fmt: skip
    return {**message["metrics"], "loop": loop}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    plant_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", help="the plant's command line (default: python -m psvrl.plant_server DIR)")
    parser.add_argument("--python", default=sys.executable, help="the default simulator's interpreter")
    parser.add_argument("--out", help="write the episode's metrics here (JSON)")
    parser.add_argument("--fallback", action="store_true", help="run the card's fallback PI instead of the policy")
    args = parser.parse_args(argv)
    plant = args.plant.split() if args.plant else [args.python, "-m", "psvrl.plant_server", str(HERE), *plant_args]
    result = run(HERE, plant, fallback=args.fallback)
    imported = sorted(m for m in ("torch", "psvrl", "tensordict", "torchrl") if m in sys.modules)
    if imported:
        raise RuntimeError(f"the controller's process imported {imported}")
    result["loop"]["controller_imports"] = "numpy, onnxruntime (no torch, no psvrl)"
    text = json.dumps(result, indent=2) + "\n"
    if args.out:
        out = Path(args.out)
        with tempfile.NamedTemporaryFile("w", dir=out.parent or ".", delete=False, suffix=".tmp") as tmp:
            tmp.write(text)
        os.replace(tmp.name, out)
        print(f"wrote {out}", file=sys.stderr)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
