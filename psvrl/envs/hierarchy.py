"""A supervisor over low-level controllers: one env step = a block of low-level steps.

:class:`HierarchicalEnv` composes any low-level env (a TorchRL env whose own step is the
low-level control step, e.g. the PSV's hour, :func:`psvrl.envs.psv_factory.make_psv_env`)
with the policies that act in it (an RL actor, frozen, a PI controller, a loaded
checkpoint's policy: any TensorDict module on the low env's keys) and a supervisor's
command (:class:`SetpointMove`: the supervisor's action moves a setpoint of the low env).
One step of it is ``steps`` low-level steps with the command held (the PSV: 2 h of the
1 h interface and sanding loops, each of 60 one-minute plant iterations, §4.3.5-4.3.6).

Multi-rate observation and reward (what the supervisor sees of the block under it):

* ``("low", ...)``: the low env's whole observation after the block's last step (the state
  the block continues from; the next block's low-level policies read it).
* ``aggregate``: ``{out_key: how}`` folded over the block's low-level outputs
  (:class:`~psvrl.envs.transforms.Aggregate`: sum, mean, max, min, last, any; a source key of
  the low env's observation), e.g. the block's bitumen in and out for the windowed recovery.
* the supervisor's reward: ``reward(observation, action)``, a callable of the block's
  aggregates and the command (the PSV's eq 4.44 or the economic objective).
* done, terminated, truncated: the low env's, over the block (``any``); a block never
  straddles a low-level episode end (the low env's episode must be a whole number of blocks).

When the command moves a setpoint at the block's start, the low env's observation (computed
at the end of the previous block, with the old setpoint) is refreshed before the low-level
policies read it: :func:`refresh_observation` re-runs the low env's transforms that derive an
observation from a changed key (flat observations and their normalisation, tracking errors,
an expert in the loop), so the low-level policies act on exactly what they would see had the
new setpoint been in a schedule all along (``tests/envs/test_hierarchy.py`` checks it). The
low env holds the setpoint it is given (the PSV: ``PSVPlantEnv(schedule="held")``).

The low-level policies run without autograd (frozen while the supervisor learns; trained
group by group, the thesis's sequential training). ``trace=True`` adds every low-level step
of the block to the step's output (``"low_steps"``, ``[*B, steps]``: the low env's step
tensordicts, its input and ``"next"``), so that an evaluation scores the low level hour by
hour as the low-level task does (:func:`low_steps`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatTensors, EnvBase, ObservationNorm, StepCounter, TransformedEnv
from torchrl.envs.utils import make_composite_from_td

from psvrl.envs.transforms import _FOLD, Aggregate, ControllerInLoop, TrackingError, _key, _leaf_spec_like

__all__ = ["HierarchicalEnv", "SetpointMove", "low_steps", "refresh_observation"]

LOW = "low"
LOW_STEPS = "low_steps"
_FLAGS = ("reward", "done", "terminated", "truncated")  # of a step's output, not of the low state


class SetpointMove:
    """The supervisor's command: its action moves a setpoint of the low env (eq 4.41).

    ``mode="move"`` (eqs 4.40-4.41): ``setpoint <- clip(setpoint + scale * clip(action, -1, 1),
    low, high)``, the PSV's ``ΔI_SP`` within ±1.2 m, the setpoint kept in 18.8-28.2 m (§4.3.6).
    ``mode="target"``: the action names a setpoint in the range (``-1`` the low end, ``+1`` the
    high end) and the setpoint moves toward it by at most ``scale`` per step, so eq 4.41's bound
    still holds while the policy's mean is the setpoint itself.

    Args:
        target: the low env's setpoint key (e.g. ``("setpoint", "interface")``).
        scale: the largest move per step (the move at ``|action| = 1`` in ``move`` mode).
        low, high: the setpoint's range.
        action_key: the supervisor's action.
        dim: the action's size (one setpoint per entry of ``target``'s last dim).
        mode: ``"move"`` or ``"target"``.
        held_key: where the supervisor's own observation reads the setpoint in force (what a
            controller outside psvrl moves from, :meth:`command_map`); None: not said.
    """

    MODES = ("move", "target")

    def __init__(
        self, target, scale: float, low: float, high: float, action_key="action", dim: int = 1, mode: str = "move",
        held_key=None,
    ) -> None:  # fmt: skip
        if not (scale > 0 and low < high):
            raise ValueError(f"SetpointMove: scale={scale!r} must be > 0 and low={low!r} < high={high!r}")
        if mode not in self.MODES:
            raise ValueError(f"SetpointMove: mode={mode!r}; allowed: {list(self.MODES)}")
        self.target, self.action_key = _key(target), _key(action_key)
        self.scale, self.low, self.high, self.dim, self.mode = float(scale), float(low), float(high), int(dim), mode
        self.held_key = None if held_key is None else _key(held_key)

    def command_map(self) -> dict:
        """How the action becomes the setpoint, for a controller outside psvrl (a :mod:`psvrl.export`
        card's ``increment`` in ``move`` mode, ``setpoint_target`` in ``target`` mode)."""
        if self.held_key is None:
            raise ValueError(
                "SetpointMove: its held_key (the setpoint in force, as the supervisor reads it) is not set"
            )
        dotted = [".".join(k) if isinstance(k, tuple) else str(k) for k in (self.held_key, self.target)]
        common = {"action": "action", "held": dotted[0], "command": dotted[1], "low": [self.low], "high": [self.high]}
        if self.mode == "move":
            return {"op": "increment", **common, "action_low": [-1.0], "action_high": [1.0], "scale": [self.scale]}
        return {"op": "setpoint_target", **common, "scale": [self.scale]}

    def action_spec(self, batch_size: torch.Size, device, dtype) -> Composite:
        return Composite(
            {self.action_key: Bounded(-1.0, 1.0, shape=(*batch_size, self.dim), dtype=dtype, device=device)},
            shape=batch_size,
        )

    def moved(self, setpoint: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The setpoint after ``action``."""
        action = action.to(setpoint.dtype).clamp(-1.0, 1.0)
        if self.mode == "move":
            step = self.scale * action
        else:
            goal = self.low + (action + 1.0) / 2.0 * (self.high - self.low)
            step = (goal - setpoint).clamp(-self.scale, self.scale)
        return (setpoint + step).clamp(self.low, self.high)

    def action_toward(self, goal: torch.Tensor, setpoint: torch.Tensor) -> torch.Tensor:
        """The action that moves ``setpoint`` toward ``goal`` as fast as the bound allows (a baseline's)."""
        if self.mode == "move":
            return ((goal - setpoint) / self.scale).clamp(-1.0, 1.0)
        return (2.0 * (goal - self.low) / (self.high - self.low) - 1.0).clamp(-1.0, 1.0)

    def __call__(self, tensordict: TensorDictBase, low: TensorDictBase) -> list:
        """Write the moved setpoint into ``low`` (the low env's tensordict); the keys changed."""
        low.set(self.target, self.moved(low.get(self.target), tensordict.get(self.action_key)))
        return [self.target]


def _transforms(env: EnvBase) -> list:
    """The transforms of ``env`` in Compose order (TorchRL flattens nested TransformedEnvs)."""
    if not isinstance(env, TransformedEnv):
        return []
    return list(env.transform) if hasattr(env.transform, "__iter__") else [env.transform]


def _reads(transform) -> set | None:
    """The keys a refreshable transform derives its output from, or None if it is not one."""
    if isinstance(transform, ControllerInLoop):
        if transform.when != "after_step":
            return None  # runs on the step's input: it sees the new setpoint when the step runs
        return {_key(k) for k in transform.module.in_keys if not (isinstance(k, tuple) and k[0] == "previous")}
    if isinstance(transform, (CatTensors, ObservationNorm, TrackingError)):
        return {_key(k) for k in transform.in_keys}
    return None


def _writes(transform) -> set:
    if isinstance(transform, ControllerInLoop):
        return set(transform.controller_out_keys)
    return {_key(k) for k in transform.out_keys}


def refresh_observation(env: EnvBase, tensordict: TensorDictBase, changed: Sequence) -> TensorDictBase:
    """Re-derive ``env``'s observation in ``tensordict`` after the keys ``changed`` were set from outside.

    Runs, in Compose order, each transform of ``env`` that computes an observation from its
    input (:class:`~torchrl.envs.CatTensors`, :class:`~torchrl.envs.ObservationNorm`,
    :class:`~psvrl.envs.transforms.TrackingError`, an ``after_step``
    :class:`~psvrl.envs.transforms.ControllerInLoop` with the previous step's values it last
    used) and reads a changed key; what it writes counts as changed for the transforms after
    it. Transforms that only act on the step's input, or carry the past (a previous error, a
    step change), are left alone: a setpoint set now does not change them.
    """
    changed = {_key(k) for k in changed}
    for transform in _transforms(env):
        reads = _reads(transform)
        if reads is None or not reads & changed:
            continue
        if isinstance(transform, ControllerInLoop):
            tensordict = transform.refresh(tensordict)
        else:
            tensordict = transform._call(tensordict)
        changed |= _writes(transform)
    return tensordict


class HierarchicalEnv(EnvBase):
    """A supervisor's env: each step is ``steps`` steps of ``low_env`` under ``low_policy``.

    Description:
        The supervisor's action is applied by ``command`` (it writes into the low env's
        tensordict, e.g. a setpoint, :class:`SetpointMove`); the low env's observation is
        refreshed (:func:`refresh_observation`), and then ``steps`` times the low-level
        policy acts and the low env steps. Nesting is configuration: the low env may itself
        be a hierarchy, the low-level policy any TensorDict module.

    Observation Space:
        ``("low", ...)``: the low env's observation spec (its state after the block);
        the ``aggregate`` keys over the block (their source's spec, unbounded for sums and
        means); ``extra_observation``: keys computed from them by ``observe(td)`` with their
        specs.

    Action Space:
        ``command.action_spec`` (the PSV: ``"action"`` in [-1, 1], the normalised ΔI_SP).

    Rewards:
        ``reward(next_td, action_td)`` -> ``[*B, 1]``, from the block's aggregates.

    Starting State:
        The low env's reset; the aggregates at reset are their sources' reset values
        (``sum``: zero).

    Episode End:
        When the low env's episode ends (its done, terminated, truncated at the block's end).

    Arguments:
        low_env: the low-level env (batch size ``()`` or ``(N,)``; this env has the same).
        low_policy: a TensorDict module on the low env's keys writing its actions (frozen).
        command: the supervisor's command (:class:`SetpointMove` or an object with
            ``action_spec(batch_size, device, dtype)`` and ``__call__(td, low_td) -> changed keys``).
        steps: low-level steps per supervisor step (>= 1; 2 for the PSV's 2 h, §4.3.6).
        aggregate: ``{out_key: how or Aggregate}`` over the block's low-level outputs.
        observe: ``observe(td, input_td) -> td`` computing ``extra_observation`` keys from the
            block's aggregates, the low env's observation and the step's input (at reset
            ``input_td`` is None) (None: none).
        extra_observation: ``{key: spec template}`` (shape ``[*B, d]`` is made from the last
            dim of the template's shape) of what ``observe`` writes.
        reward: ``reward(next_td, action_td) -> [*B, 1]``.
        trace: add the block's low-level steps to each step's output (``"low_steps"``).
    """

    batch_locked = True

    def __init__(
        self,
        low_env: EnvBase,
        low_policy: TensorDictModuleBase | Callable | None,
        command: Any,
        *,
        steps: int,
        aggregate: Mapping | None = None,
        observe: Callable[[TensorDictBase, TensorDictBase | None], TensorDictBase] | None = None,
        extra_observation: Mapping | None = None,
        reward: Callable[[TensorDictBase, TensorDictBase], torch.Tensor],
        trace: bool = False,
    ) -> None:
        if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
            raise ValueError(f"HierarchicalEnv: steps={steps!r} must be an integer >= 1")
        for t in _transforms(low_env):
            if isinstance(t, StepCounter) and t.max_steps is not None and t.max_steps % steps:
                raise ValueError(
                    f"HierarchicalEnv: the low env's episodes of {t.max_steps} steps are not a whole number of"
                    f" blocks of steps={steps} (a block must not straddle an episode end)"
                )
        super().__init__(device=low_env.device, batch_size=low_env.batch_size)
        self.low_env, self.low_policy, self.command = low_env, low_policy, command
        self.steps = steps
        self.aggregations: dict = {}
        for out_key, how in (aggregate or {}).items():
            agg = how if isinstance(how, Aggregate) else Aggregate(str(how))
            if agg.map is not None:
                raise ValueError(
                    f"HierarchicalEnv: {out_key!r}: Aggregate.map is not supported here (aggregate a mapped key of the low env)"
                )
            source = _key(out_key if agg.source is None else agg.source)
            self.aggregations[_key(out_key)] = (agg.how, source, agg.include_start)
        self.observe_fn, self.reward_fn = observe, reward
        self.extra_observation = {_key(k): v for k, v in (extra_observation or {}).items()}
        self.trace = bool(trace)
        self._low_actions = {_key(k) for k in low_env.full_action_spec.keys(True, True)}
        # a step's rewards and flags (every agent group's), not part of the low state
        self._flags = tuple(
            dict.fromkeys([*_FLAGS, *(_key(k) for k in low_env.reward_keys), *(_key(k) for k in low_env.done_keys)])
        )
        self._make_specs()

    @property
    def episode_steps(self) -> int:
        """Supervisor steps of an episode: the low env's ``episode_steps`` over ``steps``."""
        return int(getattr(self.low_env, "base_env", self.low_env).episode_steps) // self.steps

    # ---------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        low = self.low_env
        shape, dev = self.batch_size, self.device
        low_obs = low.observation_spec.clone()
        dtype = low.reward_spec.dtype
        obs = Composite({LOW: low_obs}, shape=shape)
        for out_key, (how, source, _) in self.aggregations.items():
            spec = low_obs[source]
            obs[out_key] = spec.clone() if how in ("max", "min", "last") else _leaf_spec_like(spec)
        for key, template in self.extra_observation.items():
            obs[key] = Unbounded(shape=(*shape, template.shape[-1]), dtype=template.dtype, device=dev)
        if self.trace:  # the low env's step tensordicts of a block, unbounded specs of their shapes
            fake = low.fake_tensordict().exclude(*self._flags)
            block = fake.unsqueeze(len(shape)).expand(*shape, self.steps).clone()
            obs[LOW_STEPS] = make_composite_from_td(block)
        self.observation_spec = obs
        self.action_spec = self.command.action_spec(shape, dev, dtype)
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=dtype, device=dev)
        bool_spec = Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=bool_spec, terminated=bool_spec.clone(), truncated=bool_spec.clone(), shape=shape
        )

    # ---------------------------------------------------------------- helpers
    def _done(self, low_next: TensorDictBase) -> dict:
        done = low_next.get("done")
        return {
            "done": done,
            "terminated": low_next.get("terminated", torch.zeros_like(done)),
            "truncated": low_next.get("truncated", torch.zeros_like(done)),
        }

    def _act(self, low: TensorDictBase) -> TensorDictBase:
        if self.low_policy is None:
            return low
        before = set(low.keys(True, True))
        with torch.no_grad():
            low = self.low_policy(low)
        # what the policy writes besides the low env's actions (a distribution's loc, a log-prob) stays out
        extra = [k for k in low.keys(True, True) if k not in before and _key(k) not in self._low_actions]
        return low.exclude(*extra) if extra else low

    def _finish(self, out: TensorDictBase, tensordict: TensorDictBase | None) -> TensorDictBase:
        if self.observe_fn is not None:
            out = self.observe_fn(out, tensordict)
        return out

    # ---------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        low_in = None
        if tensordict is not None and "_reset" in tensordict.keys():
            low_in = TensorDict({"_reset": tensordict.get("_reset")}, batch_size=self.batch_size, device=self.device)
        low = self.low_env.reset(low_in)
        out = TensorDict({LOW: low.exclude(*self._flags)}, batch_size=self.batch_size, device=self.device)
        for out_key, (how, source, _) in self.aggregations.items():
            value = low.get(source)
            out.set(out_key, torch.zeros_like(value) if how == "sum" else value.clone())
        for key, value in self._done(low).items():
            out.set(key, torch.zeros_like(value))
        if self.trace:
            out.set(LOW_STEPS, self.observation_spec[LOW_STEPS].zero())
        return self._finish(out, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        low = tensordict.get(LOW).clone(False)
        changed = self.command(tensordict, low)
        low = refresh_observation(self.low_env, low, changed)
        acc: dict = {}
        done = None
        trace = []
        for k in range(self.steps):
            low = self._act(low)
            stepped = self.low_env.step(low)
            if self.trace:
                trace.append(stepped.clone(False).exclude(*self._flags))
            nxt = stepped.get("next")
            for out_key, (how, source, include_start) in self.aggregations.items():
                value = nxt.get(source)
                if k == 0:
                    acc[out_key] = _FOLD[how](low.get(source), value) if include_start else value
                elif how == "last":
                    acc[out_key] = value
                else:
                    acc[out_key] = _FOLD[how](acc[out_key], value)
            flags = self._done(nxt)
            done = flags if done is None else {key: done[key] | flags[key] for key in flags}
            low = nxt.clone(False)  # what the next step writes (its action, "next") stays out of the trace
        out = TensorDict({LOW: low.exclude(*self._flags)}, batch_size=self.batch_size, device=self.device)
        for out_key, (how, _, _) in self.aggregations.items():
            value = acc[out_key]
            out.set(out_key, value / self.steps if how == "mean" else value)
        for key, value in done.items():
            out.set(key, value)
        if self.trace:
            out.set(LOW_STEPS, torch.stack(trace, dim=len(self.batch_size)))
        out = self._finish(out, tensordict)
        out.set("reward", self.reward_fn(out, tensordict))
        return out

    def command_map(self) -> dict:
        """The supervisor's action as a controller outside psvrl applies it (its command's :meth:`SetpointMove.command_map`)."""
        return self.command.command_map()

    def _set_seed(self, seed: int | None) -> None:
        self.low_env.set_seed(seed)


def low_steps(rollout: TensorDictBase) -> TensorDictBase:
    """The low-level steps of a rollout of a ``trace=True`` hierarchical env, ``[*B, T * steps]``."""
    block = rollout.get(("next", LOW_STEPS), None)
    if block is None:
        raise ValueError(
            "low_steps: the rollout has no ('next', 'low_steps'): build the HierarchicalEnv with trace=True"
        )
    return block.reshape(*block.shape[:-2], block.shape[-2] * block.shape[-1])
