"""The reference controller of an exported psvrl policy: its observation and action pipeline in numpy.

``python -m psvrl.export`` writes this file beside ``policy.onnx`` and ``card.json``; it imports
numpy and the standard library only (no torch, no psvrl), and onnxruntime where it runs the
policy itself (:class:`Controller`). It is the card's semantics in code: each entry of the card's
``pipeline`` is one update equation (:data:`OPS`), each entry of ``action`` one map from the
policy's output to an actuator command, and ``fallback`` the task's PI (docs/export.md).

At every control step the site hands :meth:`Controller.act` the card's ``inputs`` (each by
name, a list of floats of its size, in the card's units); it returns the actuator commands
(``outputs``), clamped to their limits and moved at most their move limits from the value in
force. Non-finite or missing inputs are refused (:class:`UnsafeInput`, naming the input);
a non-finite policy output falls back to the card's ``fallback`` for that step.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

CARD_FORMAT = "psvrl-policy-card-1"
__all__ = ["CARD_FORMAT", "OPS", "ActionMap", "Controller", "Pipeline", "UnsafeInput", "load_card"]


class UnsafeInput(ValueError):
    """An input the controller refuses: missing, of the wrong size, or not finite."""


def load_card(path: str | Path) -> dict:
    """The card at ``path`` (a ``card.json`` or the export directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "card.json"
    card = json.loads(path.read_text())
    if card.get("format") != CARD_FORMAT:
        raise ValueError(f"{path}: format {card.get('format')!r}, this reference reads {CARD_FORMAT!r}")
    return card


def _vec(value) -> np.ndarray:
    return np.asarray(value, dtype=np.float64).reshape(-1)


# ------------------------------------------------------------------ the observation's update equations
# Each op: (values, previous) -> None, writing its outputs into ``values``; ``previous`` is the
# last step's values (None at the first step of an episode, the reset).


def _tracking_error(op: dict, values: dict, previous: dict | None) -> None:
    """e = s - m[:components] (``sign=setpoint_minus_measured``) or m[:components] - s."""
    measured = values[op["measured"]]
    if op.get("components") is not None:
        measured = measured[: int(op["components"])]
    setpoint = values[op["setpoint"]]
    values[op["out"]] = measured - setpoint if op["sign"] == "measured_minus_setpoint" else setpoint - measured


def _step_change(op: dict, values: dict, previous: dict | None) -> None:
    """d(t) = x(t) - x(t - 1); 0 at reset."""
    x = values[op["in"]]
    values[op["out"]] = np.zeros_like(x) if previous is None else x - previous[op["in"]]


def _previous(op: dict, values: dict, previous: dict | None) -> None:
    """p(t) = x(t - 1); x(t) at reset."""
    values[op["out"]] = values[op["in"]].copy() if previous is None else previous[op["in"]].copy()


def _error_integral(op: dict, values: dict, previous: dict | None) -> None:
    """I(t) = clip(I(t - 1) + e(t) dt / tau, -limit, limit); 0 at reset."""
    e = values[op["in"]]
    if previous is None:
        values[op["out"]] = np.zeros_like(e)
        return
    limit = float(op["limit"])
    values[op["out"]] = np.clip(previous[op["out"]] + e * float(op["dt"]) / float(op["tau"]), -limit, limit)


def _weighted_pi_errors(op: dict, values: dict, previous: dict | None) -> None:
    """A setpoint-weighted velocity PI's errors: e(t) = s(t) - m(t) and
    e_prev(t) = (1 - beta) s(t) + beta s(t - 1) - m(t - 1) (at reset s(t - 1) = s(t), m(t - 1) = m(t)),
    so that e - e_prev is the change of the proportional error beta s - m; with ``feedforward``
    (a measured disturbance d), minus ``feedforward_gain`` (d(t) - d(t - 1)) (the PSV plant floor's
    grade feedforward, carried by the PI's proportional term)."""
    m, s = values[op["measured"]], values[op["setpoint"]]
    m_prev, s_prev = (m, s) if previous is None else (previous[op["measured"]], previous[op["setpoint"]])
    beta = float(op["setpoint_weight"])
    values[op["error"]] = s - m
    values[op["error_previous"]] = (1.0 - beta) * s + beta * s_prev - m_prev
    if "feedforward" in op:  # a measured disturbance's feedforward, folded in: e_prev -= gain (d(t) - d(t - 1))
        d = values[op["feedforward"]]
        d_prev = d if previous is None else previous[op["feedforward"]]
        values[op["error_previous"]] = values[op["error_previous"]] - float(op["feedforward_gain"]) * (d - d_prev)


def quadruple_tank_derivatives(h: np.ndarray, v: np.ndarray, c: Mapping) -> np.ndarray:
    """dh/dt (cm/s) of the quadruple tank, thesis eqs 3.8-3.11, from the card's coefficients."""
    outflow = np.asarray(c["hole"]) * np.sqrt(np.asarray(c["two_g"]) * np.maximum(h, 0.0))
    inflow = np.asarray(c["pump_gain"]) * v[np.asarray(c["pump_of_tank"], dtype=int)]
    inflow = inflow.copy()
    inflow[:2] += outflow[2:4]  # tank 3 drains into tank 1, tank 4 into tank 2
    return (inflow - outflow) / np.asarray(c["area"])


def _quadruple_tank_observer(op: dict, values: dict, previous: dict | None) -> None:
    """The offset-free estimator: p = clip(F(h(t - 1), v(t)) + w) with F the model's Euler step
    (``substeps`` steps of dt / substeps, w added before the last clip), w <- w + gain (h(t) - p); 0 at reset."""
    h = values[op["levels"]]
    if previous is None:
        values[op["out"]] = np.zeros_like(h)
        return
    c, w = op["coefficients"], previous[op["out"]]
    p, substeps = previous[op["levels"]], int(op["substeps"])
    h_dt = float(op["dt"]) / substeps
    for i in range(substeps):
        p = p + quadruple_tank_derivatives(p, values[op["voltages"]], c) * h_dt
        if i == substeps - 1:
            p = p + w
        p = np.clip(p, 0.0, np.asarray(c["height"]))
    values[op["out"]] = w + float(op["gain"]) * (h - p)


def _concat(op: dict, values: dict, previous: dict | None) -> None:
    """The named vectors one after the other."""
    values[op["out"]] = np.concatenate([values[name] for name in op["inputs"]])


def _normalize(op: dict, values: dict, previous: dict | None) -> None:
    """(x - loc) / scale, entry by entry."""
    values[op["out"]] = (values[op["in"]] - _vec(op["loc"])) / _vec(op["scale"])


OPS = {
    "tracking_error": _tracking_error,
    "step_change": _step_change,
    "previous": _previous,
    "error_integral": _error_integral,
    "weighted_pi_errors": _weighted_pi_errors,
    "quadruple_tank_observer": _quadruple_tank_observer,
    "concat": _concat,
    "normalize": _normalize,
}


class Pipeline:
    """The card's ``pipeline``: measurements in, every named value (inputs and computed) out."""

    def __init__(self, card: Mapping) -> None:
        unknown = [op["op"] for op in card["pipeline"] if op["op"] not in OPS]
        if unknown:
            raise ValueError(f"the card's pipeline has op(s) {unknown} this reference does not know: {sorted(OPS)}")
        self.card, self.previous = card, None
        self.sizes = {item["name"]: int(item["size"]) for item in card["inputs"]}

    def reset(self) -> None:
        """Start an episode: the next call applies every op's reset rule."""
        self.previous = None

    def check(self, measurements: Mapping) -> dict:
        """The card's inputs of ``measurements`` as float vectors; :class:`UnsafeInput` for a
        missing one, one of the wrong size, or one with a non-finite entry."""
        values = {}
        for name, size in self.sizes.items():
            if name not in measurements:
                raise UnsafeInput(f"input {name!r} is missing; the card's inputs: {sorted(self.sizes)}")
            try:
                x = _vec(measurements[name])
            except (TypeError, ValueError) as error:
                raise UnsafeInput(f"input {name!r}={measurements[name]!r} is not a vector of numbers") from error
            if x.size != size:
                raise UnsafeInput(f"input {name!r} has {x.size} value(s); the card says {size}")
            if not np.isfinite(x).all():
                raise UnsafeInput(
                    f"input {name!r}={x.tolist()} is not finite; refused (hold the actuators, docs/export.md)"
                )
            values[name] = x
        return values

    def __call__(self, measurements: Mapping) -> dict:
        values = self.check(measurements)
        for op in self.card["pipeline"]:
            OPS[op["op"]](op, values, self.previous)
        self.previous = values
        return values


# ------------------------------------------------------------------ the policy's output to actuator commands
class ActionMap:
    """The card's ``action``: each entry maps the policy's output ``action`` (or the fallback's) to a command.

    ``increment``: ``command = clip(held + clip(a, a_low, a_high) scale, low, high)``;
    with a ``gate`` (``measured > limit``) shut, the command may only move toward ``rest``.
    ``setpoint_target``: ``goal = low + (clip(a, -1, 1) + 1) / 2 (high - low)``,
    ``command = clip(held + clip(goal - held, -scale, scale), low, high)``.
    """

    def __init__(self, card: Mapping) -> None:
        self.entries = list(card["action"])
        for entry in self.entries:
            if entry["op"] not in ("increment", "setpoint_target"):
                raise ValueError(f"the card's action op {entry['op']!r} is not known: 'increment', 'setpoint_target'")

    def hold(self, values: Mapping) -> dict:
        """Every command where it is: the value in force (``held``) of each entry."""
        return {e["command"]: values[e["held"]].tolist() for e in self.entries}

    def __call__(self, actions: Mapping, values: Mapping) -> dict:
        commands = {}
        for e in self.entries:
            a, held = _vec(actions[e["action"]]), values[e["held"]]
            low, high, scale = _vec(e["low"]), _vec(e["high"]), _vec(e["scale"])
            if e["op"] == "increment":
                moved = held + np.clip(a, _vec(e["action_low"]), _vec(e["action_high"])) * scale
                command = np.clip(moved, low, high)
                gate = e.get("gate")
                if gate is not None:
                    rest = np.full_like(held, float(gate["rest"]))
                    returning = np.minimum(np.maximum(moved, np.minimum(held, rest)), np.maximum(held, rest))
                    command = np.where(values[gate["measured"]] > values[gate["limit"]], command, returning)
            else:
                goal = low + (np.clip(a, -1.0, 1.0) + 1.0) / 2.0 * (high - low)
                command = np.clip(held + np.clip(goal - held, -scale, scale), low, high)
            commands[e["command"]] = command
        return commands


def fallback_actions(card: Mapping, values: Mapping) -> dict:
    """The card's ``fallback`` in the policy's action units: the task's velocity-form PI,
    ``a[actuator_of_loop[i]] = kp[i] (e_i - e_prev_i) + ki[i] e_i`` clipped to the action's bounds,
    or ``hold`` (every action that leaves the command where it is)."""
    out = card["onnx"]["output"]
    fb = card["fallback"]
    if fb["kind"] == "hold":
        return {}
    e, e_prev = values[fb["error"]], values[fb["error_previous"]]
    action = np.zeros(int(out["size"]))
    for i, actuator in enumerate(fb["actuator_of_loop"]):
        action[int(actuator)] += float(fb["kp"][i]) * (e[i] - e_prev[i]) + float(fb["ki"][i]) * e[i]
    return {out["name"]: np.clip(action, _vec(out["low"]), _vec(out["high"]))}


class Controller:
    """An exported policy as a controller: measurements in, actuator commands out.

    Args:
        directory: the export directory (``card.json``, ``policy.onnx``).
        session: an object with onnxruntime's ``run(output_names, feeds)``; None opens
            ``policy.onnx`` with onnxruntime on the CPU.

    Attributes:
        source: what made the last commands: ``"policy"``, ``"fallback"`` (the policy's output was
            not finite) or ``"fallback_hold"``.
        actions: the last step's action in the policy's units (``{"action": [...]}``; empty where held).
    """

    def __init__(self, directory: str | Path, session=None) -> None:
        self.directory = Path(directory)
        self.card = load_card(self.directory)
        self.pipeline, self.action_map = Pipeline(self.card), ActionMap(self.card)
        if session is None:
            import onnxruntime

            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads = options.inter_op_num_threads = 1
            session = onnxruntime.InferenceSession(
                str(self.directory / self.card["onnx"]["file"]), options, providers=["CPUExecutionProvider"]
            )
        self.session, self.source, self.actions = session, None, {}

    def reset(self) -> None:
        """A new episode: the recurrences (integrals, previous values, the observer) start again."""
        self.pipeline.reset()

    def policy_output(self, values: Mapping) -> np.ndarray:
        """The ONNX policy's action for the pipeline's ``values`` (float32 in, as exported)."""
        feeds = {
            item["name"]: values[item["value"]].astype(np.float32)[None, :] for item in self.card["onnx"]["inputs"]
        }
        return self.session.run([self.card["onnx"]["output"]["name"]], feeds)[0][0].astype(np.float64)

    def act(self, measurements: Mapping) -> dict:
        """The commands for this step: ``{output name: list of floats}``. Raises :class:`UnsafeInput`."""
        values = self.pipeline(measurements)
        output = self.card["onnx"]["output"]
        action = self.policy_output(values)
        if np.isfinite(action).all():
            actions, self.source = {output["name"]: action}, "policy"
        else:
            actions = fallback_actions(self.card, values)
            self.source = "fallback" if actions else "fallback_hold"
        self.actions = {name: a.tolist() for name, a in actions.items()}
        if not actions:  # hold: every command where it is
            return self.action_map.hold(values)
        return {name: command.tolist() for name, command in self.action_map(actions, values).items()}
