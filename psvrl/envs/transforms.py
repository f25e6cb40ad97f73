"""Generic TorchRL transforms of psvrl's envs: rates, controllers in the loop, tracking terms.

Nothing here names a plant's variables; the task factories (:mod:`psvrl.envs.qt_factory`,
:mod:`psvrl.envs.psv_factory`) compose them with key names. Every transform works at batch
size ``()`` and ``(N,)``, and keeps the rows a partial reset does not name.

* :class:`MultiRateHold`: one step of the transformed env is ``steps`` steps of the env below
  it, with the input (the action and every held command) held, and declared per-key
  aggregations of what the inner steps produce (``sum``, ``mean``, ``max``, ``min``,
  ``last``, ``any``). It is TorchRL's :class:`~torchrl.envs.FrameSkipTransform` (action repeat)
  for stateless envs and with more than a reward sum: FrameSkip steps ``parent._step`` again
  from the *same* input tensordict, which for an env that keeps its state in the tensordict
  (every psvrl env) repeats the first step instead of continuing. Where the env below is the
  base env itself and implements :class:`InnerStepper` (``advance`` / ``observe`` on plain
  dicts), the inner steps run on dicts of tensors, without TorchRL's per-step TensorDict
  bookkeeping, and the observation is measured once, at the end of the block.
* :class:`ControllerInLoop`: runs a TensorDict module (a PI on its keys, a frozen policy)
  inside the env, before each step (on the step's input: its out_keys become inputs of the
  env below, e.g. a command, and its declared ``memory`` is carried in the observation) or
  after each step and reset (on the new observation, e.g. an expert's action). The keys it
  supplies leave the action spec; the ones it writes join the observation spec.
* :class:`IncrementalAction`: an action that moves a held command (``u <- clip(u + a s)``),
  the incremental actions of thesis eqs 3.13 and 4.31-4.33; :class:`LimitingAction`: one that
  acts only while a measurement is above its limit and otherwise may only return the command
  to its rest value (the sanding agent's eqs 4.47-4.49 with §4.4.4's activation);
  :class:`AbsErrorReward`: ``-|error|`` as a reward entry of its own (a second agent's).
* :class:`StepChange`: the change of a key over the step (zero at reset);
  :class:`ActionPenalty`: a move penalty on the reward.
* :class:`CoercedAction`: the demultiplexer of coerced learning (thesis eqs 4.52-4.53): for
  its first ``steps`` steps the env applies an expert's action where the agent's lies in a
  band around it and the agent's otherwise, and replaces the reward outside the band by a
  penalty growing with the distance to the expert's action; off after them.
* The tracking terms of a servo task, on the keys its factory names: :class:`TrackingError`,
  :class:`PreviousError`, :class:`ErrorIntegral`, :class:`SquaredErrorReward`,
  :class:`SchedulePreview`. No transform here imports a plant or defaults to a plant's keys
  (``tests/test_imports.py``): the quadruple tank's own observer is in
  :mod:`psvrl.envs.qt_factory`.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Transform

__all__ = [
    "AGGREGATIONS",
    "COERCE_BANDS",
    "COERCE_OUTSIDE",
    "AbsErrorReward",
    "ActionPenalty",
    "Aggregate",
    "CoercedAction",
    "ControllerInLoop",
    "ErrorIntegral",
    "IncrementalAction",
    "InnerStepper",
    "LimitCost",
    "LimitingAction",
    "MultiRateHold",
    "PreviousError",
    "SchedulePreview",
    "SquaredErrorReward",
    "StepChange",
    "ThresholdPenalty",
    "TrackingError",
    "kept_on_partial_reset",
]


def kept_on_partial_reset(tensordict: TensorDictBase | None, key, fresh: torch.Tensor) -> torch.Tensor:
    """``fresh`` for the rows a partial reset names, the present value of ``key`` for the others.

    Where the present value is not in ``tensordict`` (TorchRL's ``reset`` hands a transform
    only the reset signal and the state keys) every row gets ``fresh``; ``EnvBase.reset`` then
    puts the kept rows' observations back itself.
    """
    if tensordict is None or "_reset" not in tensordict or key not in tensordict.keys(True):
        return fresh
    keep = ~tensordict["_reset"].reshape(fresh.shape[:-1]).unsqueeze(-1)
    return torch.where(keep, tensordict[key], fresh)


def reset_rows(tensordict: TensorDictBase | None, batch_size: torch.Size) -> tuple[torch.Tensor, int]:
    """A base env's ``_reset``: the rows it resets (``"_reset"``'s, or all) and how many fresh
    values it draws (1 at batch size ``()``)."""
    mask = torch.ones(batch_size, dtype=torch.bool)
    if tensordict is not None and "_reset" in tensordict.keys():
        mask = tensordict["_reset"].reshape(batch_size)
    return mask, (int(mask.sum()) if batch_size else 1)


def merge_reset_rows(
    tensordict: TensorDictBase | None, fresh: Mapping, mask: torch.Tensor, batch_size: torch.Size
) -> dict:
    """A base env's reset values: each ``fresh[key]`` (``[n, ...]``, one row per reset row) in the
    rows ``mask`` names, the present values of ``tensordict`` in the others (zeros where it has
    none); at batch size ``()`` the one fresh row itself. The partial reset every psvrl env does."""
    if not batch_size:
        return {key: value[0] for key, value in fresh.items()}
    out = {}
    for key, value in fresh.items():
        present = tensordict is not None and key in tensordict.keys(True)
        full = tensordict[key].clone() if present else torch.zeros(*batch_size, *value.shape[1:], dtype=value.dtype)
        full[mask] = value
        out[key] = full
    return out


def _key(key):
    """The canonical form of a nested key (TensorDict's): a string at the root, else a tuple."""
    return unravel_key(key)


def _prefixed(prefix: str, key) -> tuple:
    return (prefix, *key) if isinstance(key, tuple) else (prefix, key)


def _leaf_spec_like(spec):
    """An unbounded spec with ``spec``'s shape, dtype and device."""
    return Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)


# ----------------------------------------------------------------------------- multi-rate
AGGREGATIONS = ("sum", "mean", "max", "min", "last", "any")

_FOLD: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "sum": torch.add,
    "mean": torch.add,
    "max": torch.maximum,
    "min": torch.minimum,
    "any": torch.logical_or,
}
# the same folds on Python floats: an inner env whose fast path steps on floats (the batch-()
# PSV plant, PSVPlantEnv.advance) hands MultiRateHold floats for its cheap measurements
_SCALAR_FOLD: dict[str, Callable] = {
    "sum": operator.add,
    "mean": operator.add,
    "max": max,
    "min": min,
    "any": operator.or_,
}


@dataclass(frozen=True)
class Aggregate:
    """How one output key of a :class:`MultiRateHold` block comes from the inner steps.

    Args:
        how: one of :data:`AGGREGATIONS`; ``mean`` is the sum over the steps divided by their
            number; ``last`` the value after the last inner step.
        source: the inner env's key folded (default: the output key itself, which then holds
            the block's aggregate in place of the last inner value).
        include_start: also fold the value of ``source`` at the block's start (the step's
            input): a ``max`` is then the highest value at any instant of the block, its
            start included.
        map: a function of ``source`` applied at every inner step before the fold (and at
            reset), e.g. a level's distance outside a band, whose ``mean`` over an hour of
            minutes is its integral in units x h. It takes and returns a tensor, and a Python
            float where the inner env's fast path measures in floats (the batch-() PSV plant).
    """

    how: str
    source: tuple | str | None = None
    include_start: bool = False
    map: Callable[[torch.Tensor], torch.Tensor] | None = None

    def __post_init__(self) -> None:
        if self.how not in AGGREGATIONS:
            raise ValueError(f"Aggregate: how={self.how!r}; allowed: {list(AGGREGATIONS)}")
        if self.include_start and self.how in ("last", "mean"):
            raise ValueError(f"Aggregate: include_start is not defined for how={self.how!r}")


@runtime_checkable
class InnerStepper(Protocol):
    """The fast path of a base env under :class:`MultiRateHold`: one step on plain dicts.

    ``values`` maps nested keys (TensorDict's form: a string at the root, else a tuple) to
    tensors: every leaf of the step's input, with the held input (action, commands) written
    over it. ``advance`` returns the next step's values except what ``observe`` completes; it
    may keep private entries under string keys that start with ``"_"`` (e.g. a state object)
    and need not write the public state keys. ``sync`` writes such private entries into the
    public keys the env's ``_step`` reads and drops them, so that ``_step`` can continue from
    the values. ``observe`` completes the observation, reward and done of the state ``values``
    holds (after ``advance``). The env's own ``_step(td)`` must equal
    ``observe(advance(leaves of td))``.

    A block of ``n`` steps runs ``advance`` ``n - 1`` times on dicts, ``sync`` once, and then
    the env's own ``_step`` (TorchRL calls it) for the last step, which observes: the
    observation, however costly, is paid once per block.

    Optionally (the batch-() PSV plant's float step): ``series_keys``, the keys ``advance``
    measures as Python floats at every step, and ``advance_steps(values, n)``, which returns
    what ``n`` calls of ``advance`` would, and each of ``series_keys`` at every step as a list
    of ``n`` floats. Where every aggregate's source is among them and no ``step_hook`` is
    given, the block's first ``n - 1`` steps are one such call, folded from the series.
    """

    def advance(self, values: dict) -> dict: ...

    def sync(self, values: dict) -> dict: ...

    def observe(self, values: dict) -> dict: ...


class MultiRateHold(Transform):
    """One env step = ``steps`` steps of the env below, the input held, outputs aggregated.

    The input of the step (the action and every state-spec entry of the env below, after the
    inverse transforms outside this one: e.g. a command a controller or an incremental action
    wrote) is applied at each of the ``steps`` inner steps. Each inner step continues from the
    previous one's output. Keys named in ``aggregate`` are folded over the inner steps
    (:class:`Aggregate`); every other output is the last inner step's. The done flags are
    ``any`` over the block: an inner env must not end an episode inside a block, since its
    rows go on stepping to the block's end (psvrl's plant envs never terminate).

    ``step_hook(k, values)``, if given, is called before inner step ``k`` (``0 <= k < steps``)
    with that step's input (a dict of nested keys on the fast path, a tensordict otherwise)
    and may edit the held input in it (a per-step override, a disturbance entered at the
    inner rate).

    Place it first in the Compose (next to the base env) to take the fast path of
    :class:`InnerStepper`: the first ``steps - 1`` inner steps run on dicts before TorchRL
    calls the base env's ``_step``, which runs the last one (and so observes once); the
    step's input is put back as it was before the other transforms see it. Anywhere else
    (e.g. a supervisor's block of low-level steps over a transformed env) each inner step
    after the first is the parent's ``_step``.

    Args:
        steps: inner steps per step (>= 1).
        aggregate: ``{output key: how}`` with ``how`` a string of :data:`AGGREGATIONS` or an
            :class:`Aggregate`. An output key that is not the inner env's is added to the
            observation spec (like its source) and set from its source at reset.
        step_hook: see above.

    Example:
        >>> env = TransformedEnv(plant_env, MultiRateHold(60, {("measurement", "inflow"): "sum"}))
    """

    def __init__(
        self,
        steps: int,
        aggregate: Mapping | None = None,
        step_hook: Callable[[int, MutableMapping], None] | None = None,
    ) -> None:
        if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
            raise ValueError(f"MultiRateHold: steps={steps!r} must be an integer >= 1")
        super().__init__(in_keys=[], out_keys=[])
        self.steps = steps
        self.step_hook = step_hook
        self.aggregations: dict[tuple, tuple[str, tuple, bool]] = {}
        self._maps: dict[tuple, Callable] = {}  # out key -> Aggregate.map, where given
        for out_key, how in (aggregate or {}).items():
            agg = how if isinstance(how, Aggregate) else Aggregate(str(how))
            source = _key(out_key if agg.source is None else agg.source)
            self.aggregations[_key(out_key)] = (agg.how, source, agg.include_start)
            if agg.map is not None:
                if _key(out_key) == source:
                    raise ValueError(f"MultiRateHold: {out_key!r} maps its own source; give the map another output key")
                self._maps[_key(out_key)] = agg.map
        # (out key, fold or None for "last", its float form, source, map or None), read once per inner step
        self._folds = [
            (k, _FOLD.get(how), _SCALAR_FOLD.get(how), source, self._maps.get(k))
            for k, (how, source, _) in self.aggregations.items()
        ]
        self._series_sources = {source for _, _, _, source, _ in self._folds}
        self._held_keys: list | None = None

    # -- keys
    def _held(self) -> list:
        if self._held_keys is None:
            parent = self.parent
            keys = list(parent.full_action_spec.keys(True, True)) + list(parent.full_state_spec.keys(True, True))
            self._held_keys = [_key(k) for k in keys]
        return self._held_keys

    def _fast_base(self):
        parent = self.parent
        base = parent.base_env
        if len(parent.transform) == 0 and isinstance(base, InnerStepper):
            return base
        return None

    # -- step
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = self._fast_base() if self.steps > 1 else None
        if base is None:
            if self.step_hook is not None:
                self.step_hook(0, tensordict)
            return tensordict
        # the fast path: inner steps 0 .. steps - 2 here, the last one by TorchRL's base._step
        start = dict(tensordict.items(True, True))
        held = {k: start[k] for k in self._held() if k in start}
        values = dict(start)
        acc: dict = {}
        hook, advance = self.step_hook, base.advance
        series_keys = getattr(base, "series_keys", ())
        if hook is None and series_keys and self._series_sources <= set(series_keys):
            # the base's block on floats: steps - 1 plant steps in one loop, folded from their series
            values.update(held)
            values, series = base.advance_steps(values, self.steps - 1)
            self._fold_series(acc, series, start)
        else:
            for k in range(self.steps - 1):
                values.update(held)
                if hook is not None:
                    hook(k, values)
                values = advance(values)
                if k == 0:
                    self._first(acc, values, start)
                else:
                    self._fold(acc, values)
        values = base.sync(values)
        values.update(held)
        if hook is not None:
            hook(self.steps - 1, values)
        changed = [k for k, v in values.items() if start.get(k) is not v]
        for k in changed:
            tensordict.set(k, values[k])
        # read back (and undone) in _step; a plain attribute write keeps nn.Module's __setattr__ out
        self.__dict__["_pending"] = (start, acc, changed)
        return tensordict

    def _first(self, acc: dict, values, start) -> None:
        for out_key, (how, source, include_start) in self.aggregations.items():
            fn = self._maps.get(out_key)
            value = values[source] if fn is None else fn(values[source])
            if include_start:
                first = start[source] if fn is None else fn(start[source])
                if isinstance(value, torch.Tensor):
                    value = _FOLD[how](first, value)
                else:  # an inner step measured in floats: the start (a one-element tensor) as a float
                    value = _SCALAR_FOLD[how](first.item(), value)
            acc[out_key] = value

    def _as_tensors(self, acc: dict, like) -> None:
        """Accumulators folded on floats (a fast path's inner steps) as tensors shaped like their sources in ``like``."""
        for out_key, value in acc.items():
            if not isinstance(value, torch.Tensor):
                acc[out_key] = torch.full_like(like.get(self.aggregations[out_key][1]), value)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        pending = self.__dict__.pop("_pending", None)
        done_keys = [_key(k) for k in self.parent.done_keys]
        done = {k: next_tensordict.get(k) for k in done_keys}
        if pending is not None:  # the fast path: fold the last inner step, put the input back
            start, acc, changed = pending
            self._as_tensors(acc, next_tensordict)
            self._fold(acc, next_tensordict)
            for k in changed:
                if k in start:
                    tensordict.set(k, start[k])
                else:
                    del tensordict[k]
        else:
            acc = {}
            self._first(acc, next_tensordict, tensordict)
            if self.steps > 1:
                held = {k: tensordict.get(k) for k in self._held() if k in tensordict.keys(True)}
                next_tensordict = self._parent_block(held, next_tensordict, acc, done)
        for out_key, (how, _, _) in self.aggregations.items():
            value = acc[out_key]
            next_tensordict.set(out_key, value / self.steps if how == "mean" else value)
        for key, value in done.items():
            next_tensordict.set(key, value)
        return next_tensordict

    def _fold(self, acc: dict, values) -> None:
        for out_key, fold, scalar_fold, source, fn in self._folds:
            value = values[source] if fn is None else fn(values[source])
            if fold is not None:
                value = (fold if isinstance(value, torch.Tensor) else scalar_fold)(acc[out_key], value)
            acc[out_key] = value

    def _fold_series(self, acc: dict, series: dict, start: dict) -> None:
        """:meth:`_first` and :meth:`_fold` over a block's inner steps at once, from the floats
        each source took at every step (:class:`InnerStepper`'s ``advance_steps``): the same folds in
        the same order (a running ``+``, ``max``, ``min`` from the first step on, the start
        first where ``include_start``), so the same floats."""
        for out_key, (how, source, include_start) in self.aggregations.items():
            values = series[source]
            fn = self._maps.get(out_key)
            if fn is not None:
                values = [fn(v) for v in values]
            if how == "last":
                acc[out_key] = values[-1]
                continue
            fold = _SCALAR_FOLD[how]
            if include_start:
                first = start[source] if fn is None else fn(start[source])
                acc[out_key] = functools.reduce(fold, values, first.item())
            else:
                acc[out_key] = functools.reduce(fold, values)

    @staticmethod
    def _fold_done(done: dict, values) -> None:
        for key, flag in done.items():
            done[key] = flag | values[key]

    def _parent_block(self, held: dict, next_tensordict: TensorDictBase, acc: dict, done: dict) -> TensorDictBase:
        parent = self.parent
        for k in range(1, self.steps):
            step_input = next_tensordict.clone(False)
            for key, value in held.items():
                step_input.set(key, value)
            if self.step_hook is not None:
                self.step_hook(k, step_input)
            next_tensordict = parent._step(step_input)
            self._fold(acc, next_tensordict)
            self._fold_done(done, next_tensordict)
        return next_tensordict

    # -- reset and specs
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for out_key, (_, source, _) in self.aggregations.items():
            if out_key != source:
                fn = self._maps.get(out_key)
                fresh = tensordict_reset.get(source).clone() if fn is None else fn(tensordict_reset.get(source))
                tensordict_reset.set(out_key, kept_on_partial_reset(tensordict, out_key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for out_key, (how, source, _) in self.aggregations.items():
            if out_key != source and out_key not in observation_spec.keys(True, True):
                spec = observation_spec[source]
                observation_spec[out_key] = spec.clone() if how in ("max", "min", "last") else _leaf_spec_like(spec)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("MultiRateHold steps its parent env: use it inside a TransformedEnv")


# ----------------------------------------------------------------------------- controllers
class ControllerInLoop(Transform):
    """Runs a TensorDict module inside the env, on the env's own keys, at every step.

    ``when="before_step"``: the module runs on the step's input (after the inverse transforms
    outside this one), so what it writes is what the env below receives, e.g. a flow command
    computed from the present measurement. Its out_keys that are actions of the env below
    leave the action spec (the controller supplies them). ``memory`` names out_keys that are
    the controller's state (e.g. its previous error): they are copied into the step's output,
    so they travel with the observation to the next step, and ``init`` (a module run on the
    reset output) sets them at reset, for the reset rows only.

    ``when="after_step"``: the module runs on each step's output and on each reset's, e.g. an
    expert's action for the coming step; its out_keys join the observation spec. ``previous``
    names keys of the step's input the module may read as ``("previous", *key)`` (at reset,
    the reset values themselves); they are removed again after the module has run.

    The module runs without autograd (a frozen policy or a controller is not trained through
    the env). New observation keys get unbounded specs with the shapes and dtypes a dry run
    of the module on the spec's zeros gives, unless ``specs`` gives them.

    Args:
        module: a :class:`~tensordict.nn.TensorDictModuleBase` with ``in_keys``/``out_keys``.
        when: ``"before_step"`` or ``"after_step"``.
        memory: out_keys carried to the next step (``before_step`` only).
        init: writes the ``memory`` keys on a reset output (``before_step`` with memory).
        previous: keys of the step's input offered as ``("previous", *key)`` (``after_step``).
        specs: ``{key: spec}`` for new observation keys.
    """

    def __init__(
        self,
        module: TensorDictModuleBase,
        *,
        when: str = "before_step",
        memory: Sequence = (),
        init: TensorDictModuleBase | None = None,
        previous: Sequence = (),
        specs: Mapping | None = None,
    ) -> None:
        if when not in ("before_step", "after_step"):
            raise ValueError(f"ControllerInLoop: when={when!r}; allowed: 'before_step', 'after_step'")
        out_keys = [_key(k) for k in module.out_keys]
        memory = [_key(k) for k in memory]
        if not set(memory) <= set(out_keys):
            raise ValueError(f"ControllerInLoop: memory {memory} must be among the module's out_keys {out_keys}")
        if memory and when != "before_step":
            raise ValueError("ControllerInLoop: memory is for before_step controllers (after_step ones see the output)")
        if bool(memory) != (init is not None):
            raise ValueError("ControllerInLoop: memory and init go together (init sets the memory at reset)")
        if previous and when != "after_step":
            raise ValueError("ControllerInLoop: previous is for after_step controllers")
        super().__init__(in_keys=[], out_keys=[])
        self.module, self.init_module, self.when = module, init, when
        self.memory = memory
        self.controller_out_keys = out_keys
        self.previous = [_key(k) for k in previous]
        self.specs = {_key(k): v for k, v in (specs or {}).items()}

    def _run(self, tensordict: TensorDictBase, module: TensorDictModuleBase) -> TensorDictBase:
        with torch.no_grad():
            return module(tensordict)

    def _with_previous(self, current: TensorDictBase, source: TensorDictBase | dict) -> TensorDictBase:
        if not self.previous:
            return self._run(current, self.module)
        values = {key: source.get(key) for key in self.previous}
        # kept for refresh(): the previous values this output was computed with
        self.__dict__["_last_previous"] = values
        for key, value in values.items():
            current.set(_prefixed("previous", key), value)
        out = self._run(current, self.module)
        del out["previous"]
        return out

    def refresh(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Re-run an ``after_step`` module on ``tensordict`` (an output of this env whose inputs
        were changed from outside, e.g. a supervisor's new setpoint) with the previous values
        of the step that produced it (:func:`psvrl.envs.hierarchy.refresh_observation`)."""
        if self.when != "after_step":
            raise RuntimeError("ControllerInLoop.refresh is for after_step controllers")
        last = self.__dict__.get("_last_previous")
        if self.previous and last is None:
            raise RuntimeError("ControllerInLoop.refresh: the env has not been reset or stepped yet")
        return self._with_previous(tensordict, last or {})

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.when == "before_step":
            tensordict = self._run(tensordict, self.module)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.when == "before_step":
            for key in self.memory:
                next_tensordict.set(key, tensordict.get(key))
            return next_tensordict
        return self._with_previous(next_tensordict, tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.when == "after_step":
            kept = self.__dict__.get("_last_previous")
            out = self._with_previous(tensordict_reset, tensordict_reset)
            if kept is not None and tensordict is not None and "_reset" in tensordict.keys():
                # a partial reset: the rows that go on keep the previous values they had
                fresh = self.__dict__["_last_previous"]
                mask = tensordict["_reset"]
                self.__dict__["_last_previous"] = {
                    key: torch.where(mask.reshape(value.shape[:-1]).unsqueeze(-1), value, kept[key])
                    for key, value in fresh.items()
                }
            return out
        if self.memory:
            fresh = self._run(tensordict_reset.select(*self.init_module.in_keys, strict=False), self.init_module)
            for key in self.memory:
                tensordict_reset.set(key, kept_on_partial_reset(tensordict, key, fresh.get(key)))
        return tensordict_reset

    # -- specs
    def _observed_keys(self) -> list:
        return self.memory if self.when == "before_step" else self.controller_out_keys

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        missing = [k for k in self._observed_keys() if k not in observation_spec.keys(True, True)]
        if not missing:
            return observation_spec
        dry = None
        for key in missing:
            if key in self.specs:
                observation_spec[key] = self.specs[key].clone()
                continue
            if dry is None:
                dry = self._dry_run(observation_spec)
            value = dry.get(key)
            observation_spec[key] = Unbounded(shape=value.shape, dtype=value.dtype, device=value.device)
        return observation_spec

    def _dry_run(self, observation_spec: Composite) -> TensorDictBase:
        """The module on zeros of every spec entry (inputs and observations) it may read."""
        parent = self.parent
        td = observation_spec.zero()
        td.update(parent.full_action_spec.zero())
        td.update(parent.full_state_spec.zero())
        module = self.init_module if self.when == "before_step" and self.memory else self.module
        if self.previous:
            for key in self.previous:
                td.set(_prefixed("previous", key), td.get(key))
        return self._run(td, module)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if self.when != "before_step":
            return input_spec
        actions = input_spec["full_action_spec"]
        supplied = [k for k in self.controller_out_keys if k in actions.keys(True, True)]
        if supplied:
            actions = actions.clone()
            for key in supplied:
                del actions[key]
            _drop_empty(actions)
            input_spec["full_action_spec"] = actions
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._run(tensordict, self.module)


def _drop_empty(spec: Composite) -> None:
    for key in list(spec.keys()):
        sub = spec[key]
        if isinstance(sub, Composite):
            _drop_empty(sub)
            if not list(sub.keys()):
                del spec[key]


class IncrementalAction(Transform):
    """An action that moves a held command: ``command = clip(held + clip(a, -1, 1) scale, low, high)``.

    The agent acts on ``action_key`` (normalised to [-1, 1]); the env below receives
    ``command_key`` (its action), computed from the held value ``held_key`` (an observation of
    the env below: the command now in force). ``command_key`` leaves the action spec and
    ``action_key`` joins it. Thesis eqs 4.31-4.33 (the PSV's dF_m) and 4.47-4.49 (dF_t).

    Args:
        action_key, command_key, held_key: the keys.
        scale: the command's change at ``|a| = 1``.
        low, high: the command's bounds.
    """

    def __init__(self, action_key, command_key, held_key, *, scale: float, low: float, high: float) -> None:
        if not scale > 0 or not low < high:
            raise ValueError(f"IncrementalAction: need scale > 0 and low < high, got {scale!r}, {low!r}, {high!r}")
        super().__init__(in_keys=[], out_keys=[])
        self.action_key, self.command_key, self.held_key = _key(action_key), _key(command_key), _key(held_key)
        self.scale, self.low, self.high = float(scale), float(low), float(high)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        move = tensordict.get(self.action_key).clamp(-1.0, 1.0)
        command = (tensordict.get(self.held_key) + move * self.scale).clamp(self.low, self.high)
        tensordict.set(self.command_key, command)
        return tensordict

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        actions = input_spec["full_action_spec"].clone()
        command = actions[self.command_key]
        del actions[self.command_key]
        _drop_empty(actions)
        actions[self.action_key] = Bounded(-1.0, 1.0, shape=command.shape, dtype=command.dtype, device=command.device)
        input_spec["full_action_spec"] = actions
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class LimitingAction(IncrementalAction):
    """An incremental action that acts only while ``measured > limit``; otherwise the command returns.

    The gate is read from the step's input (the state the agent decided on). Where it is open,
    ``command = clip(held + clip(a, -1, 1) scale, low, high)`` (:class:`IncrementalAction`);
    where it is shut, the command may only move toward ``rest`` and not past it:
    ``command = clip(held + clip(a, -1, 1) scale, min(held, rest), max(held, rest))``, so an
    agent that has raised it can bring it back, and a command at rest stays there whatever the
    action. ``active_key`` (bool) is written into every step's output and every reset: whether
    the gate is open for the coming step (so the agent sees it, and a rollout shows, step by
    step, where its moves applied).

    Args:
        action_key, command_key, held_key, scale, low, high: as :class:`IncrementalAction`.
        measured_key, limit_key: observation keys; the gate is open where measured > limit.
        rest: the command's value while the gate is shut and the agent has let it return.
        active_key: where the gate is written.
    """

    def __init__(
        self, action_key, command_key, held_key, *, scale: float, low: float, high: float,
        measured_key, limit_key, rest: float, active_key,
    ) -> None:  # fmt: skip
        super().__init__(action_key, command_key, held_key, scale=scale, low=low, high=high)
        if not low <= rest <= high:
            raise ValueError(f"LimitingAction: rest={rest!r} must lie in [{low!r}, {high!r}]")
        self.measured_key, self.limit_key = _key(measured_key), _key(limit_key)
        self.rest, self.active_key = float(rest), _key(active_key)

    def gate(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Where the action applies: ``measured > limit`` (bool, shaped like the measurement)."""
        return tensordict.get(self.measured_key) > tensordict.get(self.limit_key)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        held = tensordict.get(self.held_key)
        moved = held + tensordict.get(self.action_key).clamp(-1.0, 1.0) * self.scale
        rest = torch.full_like(held, self.rest)
        returning = torch.minimum(torch.maximum(moved, torch.minimum(held, rest)), torch.maximum(held, rest))
        command = torch.where(self.gate(tensordict), moved.clamp(self.low, self.high), returning)
        tensordict.set(self.command_key, command)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.active_key, self.gate(next_tensordict))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(self.active_key, self.gate(tensordict_reset))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        measured = observation_spec[self.measured_key]
        observation_spec[self.active_key] = Categorical(
            2, shape=measured.shape, dtype=torch.bool, device=measured.device
        )
        return observation_spec


class ThresholdPenalty(Transform):
    """``reward_key <- reward_key - weight max(measured - threshold, 0)``: a penalty for passing a limit.

    An addition to a tracking reward where the limit, not the setpoint, is what must hold
    (the PSV sanding agent's ``task.sanding.threshold_penalty``, docs/psv_model.md).
    """

    def __init__(self, measured_key, threshold: float, weight: float, reward_key) -> None:
        if not weight >= 0:
            raise ValueError(f"ThresholdPenalty: weight={weight!r} must be >= 0")
        super().__init__(in_keys=[], out_keys=[])
        self.measured_key, self.reward_key = _key(measured_key), _key(reward_key)
        self.threshold, self.weight = float(threshold), float(weight)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        excess = (next_tensordict.get(self.measured_key) - self.threshold).clamp_min(0.0).sum(-1, keepdim=True)
        next_tensordict.set(self.reward_key, next_tensordict.get(self.reward_key) - self.weight * excess)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class AbsErrorReward(Transform):
    """``reward_key = -|error_key|`` (summed over the last dimension), a reward entry of its own.

    The reward of an agent group other than the root one (e.g. ``("sanding", "reward")``, eq
    4.51): it joins the reward spec beside the env's ``"reward"``, which it leaves as it is.
    """

    def __init__(self, error_key, reward_key) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.error_key, self.reward_key = _key(error_key), _key(reward_key)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.reward_key, -next_tensordict.get(self.error_key).abs().sum(-1, keepdim=True))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        like = reward_spec[next(iter(reward_spec.keys(True, True)))]  # the env's own reward: shape, dtype
        reward_spec[self.reward_key] = Unbounded(shape=like.shape, dtype=like.dtype, device=like.device)
        return reward_spec


class ActionPenalty(Transform):
    """``reward <- reward - weight |clip(a, -1, 1)|`` (summed over the action's last dimension)."""

    def __init__(self, weight: float, action_key="action") -> None:
        if not weight >= 0:
            raise ValueError(f"ActionPenalty: weight={weight!r} must be >= 0")
        super().__init__(in_keys=["reward"], out_keys=["reward"])
        self.weight, self.action_key = float(weight), _key(action_key)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        move = tensordict.get(self.action_key).clamp(-1.0, 1.0).abs().sum(-1, keepdim=True)
        next_tensordict.set("reward", next_tensordict.get("reward") - self.weight * move)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


COERCE_BANDS = ("expert", "range")  # the band's half-width: a fraction of |a_expert| or of the range A
COERCE_OUTSIDE = ("agent", "clip")  # the action applied outside the band


class CoercedAction(Transform):
    """Coerced learning's demultiplexer (thesis §4.3.5, eqs 4.52-4.53), for a first phase of steps.

    While active, with ``a`` the agent's action (clipped to ``[low, high]``), ``c`` the
    expert's (read from the step's input at ``expert_key``, e.g. an expert module's
    ``("expert", "action")`` in the observation) and the band's half-width ``b``:

    * inside the band, ``|a - c| < b``: the env applies ``c`` (eq 4.52's first case) and the
      reward is the env's own (eq 4.53's first case, eq 4.37 for the PSV);
    * outside: the env applies ``a`` (``outside="agent"``, eq 4.52 as printed) or ``a``
      clipped into ``[c - b, c + b]`` (``outside="clip"``: "the action ... is limited subject
      to a defined bound of the expert demonstrator's action", §4.3.5), and the reward is
      eq 4.53's second case, ``cc / (A - |c - a|)``, with ``A = high - low`` the whole action
      range (``|c - a| <= A``; it is clamped to ``(1 - 1e-2) A`` so the penalty stays finite,
      at ``100 cc / A``). ``cc < 0`` makes it a penalty that grows with the distance.

    ``band="expert"`` reads eq 4.52's ``0.95 c < a < 1.05 c`` as ``|a - c| < 0.05 |c|``
    (``b = fraction |c|``, which is the printed interval for ``c > 0`` and its mirror for
    ``c < 0``, where the printed one is empty); ``band="range"`` takes ``b = fraction A``.

    What the env writes under ``"action"`` is replaced only in the input of the transforms
    below (TorchRL's inverse transforms work on a copy), so the collected step keeps the
    agent's own sample and its log-probability: the policy gradient scores the agent's action
    with the reward the demultiplexer gave, and the next state is the one the applied action
    led to. ``(namespace, "in_band")`` (bool) and ``(namespace, "active")`` (bool) are written
    into every step's output (False at reset), so a rollout shows when the expert acted.

    The phase is counted by the transform itself, in its env's steps (every copy of a batched
    env steps together): active for the first ``steps`` steps of this env instance, then
    off for good. So it works in every collector kind (each worker's env counts its own
    steps, at the rate it collects) without a message from the learner; the run's phase 1 is
    ``steps`` steps of every env copy. ``steps=0``: never active (the same keys and specs,
    e.g. in evaluation envs). The count lives in a buffer (``steps_taken``) of the transform.

    Args:
        steps: env steps of the first phase (>= 0).
        fraction: the band's relative half-width (eq 4.52: 0.05).
        cc: eq 4.53's coerced-learning factor (< 0 for a penalty; the thesis gives no value).
        band: ``"expert"`` or ``"range"`` (above).
        outside: ``"agent"`` or ``"clip"`` (above).
        action_key, expert_key: the agent's and the expert's actions.
        low, high: the action's bounds (A = high - low).
        namespace: where ``in_band`` and ``active`` go.
    """

    def __init__(
        self,
        steps: int,
        *,
        fraction: float = 0.05,
        cc: float = -2.0,
        band: str = "expert",
        outside: str = "agent",
        action_key="action",
        expert_key=("expert", "action"),
        low: float = -1.0,
        high: float = 1.0,
        namespace: str = "coerce",
    ) -> None:
        for name, value, ok in (
            ("steps", steps, isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0),
            ("fraction", fraction, fraction > 0),
            ("cc", cc, math.isfinite(cc)),
            ("band", band, band in COERCE_BANDS),
            ("outside", outside, outside in COERCE_OUTSIDE),
            ("low/high", (low, high), low < high),
        ):
            if not ok:
                raise ValueError(
                    f"CoercedAction: {name}={value!r} is not allowed (band: {list(COERCE_BANDS)}, "
                    f"outside: {list(COERCE_OUTSIDE)}, steps >= 0, fraction > 0, cc finite, low < high)"
                )
        super().__init__(in_keys=[], out_keys=[])
        self.steps, self.fraction, self.cc = int(steps), float(fraction), float(cc)
        self.band, self.outside = band, outside
        self.action_key, self.expert_key = _key(action_key), _key(expert_key)
        self.low, self.high = float(low), float(high)
        self.in_band_key, self.active_key = (namespace, "in_band"), (namespace, "active")
        self.register_buffer("steps_taken", torch.zeros((), dtype=torch.long))

    @property
    def active(self) -> bool:
        """Whether the coming step is in the first phase."""
        return int(self.steps_taken) < self.steps

    def half_width(self, expert: torch.Tensor) -> torch.Tensor:
        """The band's half-width ``b`` for the expert's action ``expert``."""
        if self.band == "expert":
            return self.fraction * expert.abs()
        return torch.full_like(expert, self.fraction * (self.high - self.low))

    def demultiplex(self, agent: torch.Tensor, expert: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(applied action, in band ``[..., 1]`` bool, eq 4.53's penalty ``[..., 1]``) of one active step."""
        agent = agent.clamp(self.low, self.high)
        distance = (agent - expert).abs()
        b = self.half_width(expert)
        in_band = (distance < b).all(-1, keepdim=True)
        if self.outside == "agent":
            free = agent
        else:
            free = torch.maximum(torch.minimum(agent, expert + b), expert - b)
        applied = torch.where(in_band, expert, free)
        span = self.high - self.low
        gap = distance.sum(-1, keepdim=True).clamp_max((1.0 - 1e-2) * span)
        return applied, in_band, self.cc / (span - gap)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.active:
            return tensordict
        agent, expert = tensordict.get(self.action_key), tensordict.get(self.expert_key)
        applied, in_band, penalty = self.demultiplex(agent, expert)
        tensordict.set(self.action_key, applied)  # the input of the transforms below only
        self.__dict__["_pending"] = (in_band, penalty)  # read in _step (a plain write: no nn.Module hook)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        pending = self.__dict__.pop("_pending", None)
        reward = next_tensordict.get("reward")
        if pending is None:
            in_band = torch.zeros(reward.shape, dtype=torch.bool, device=reward.device)
            active = torch.zeros_like(in_band)
        else:
            in_band, penalty = pending
            next_tensordict.set("reward", torch.where(in_band, reward, penalty.to(reward.dtype)))
            active = torch.ones_like(in_band)
        self.steps_taken += 1
        next_tensordict.set(self.in_band_key, in_band)
        next_tensordict.set(self.active_key, active)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict_reset.batch_size, 1)
        for key in (self.in_band_key, self.active_key):
            tensordict_reset.set(key, torch.zeros(shape, dtype=torch.bool, device=tensordict_reset.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        for key in (self.in_band_key, self.active_key):
            observation_spec[key] = Unbounded(shape=shape, dtype=torch.bool, device=observation_spec.device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class StepChange(Transform):
    """``out = in(t + 1) - in(t)`` for each pair of keys: the change over the step; zero at reset."""

    def __init__(self, in_keys: Sequence, out_keys: Sequence) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            next_tensordict.set(out_key, next_tensordict.get(in_key) - tensordict.get(in_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            fresh = torch.zeros_like(tensordict_reset.get(in_key))
            tensordict_reset.set(out_key, kept_on_partial_reset(tensordict, out_key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            observation_spec[out_key] = _leaf_spec_like(observation_spec[in_key])
        return observation_spec


# ----------------------------------------------------------------------------- tracking terms
class TrackingError(Transform):
    """Writes ``out_key = setpoint - measured[..., :components]`` (or its negative).

    The keys are the task's (the quadruple tank: ``("setpoint", "h") - ("measurement",
    "h")[..., :2]``, cm, :mod:`psvrl.envs.qt_factory`); ``components`` takes the first entries of
    a measurement longer than the setpoint (``None``: the whole measurement).
    ``measured_minus_setpoint=True`` gives eq 4.35's sign (``I - I_SP``).
    """

    def __init__(
        self,
        setpoint_key,
        measured_key,
        out_key=("setpoint", "error"),
        components: int | None = None,
        measured_minus_setpoint: bool = False,
    ) -> None:
        super().__init__(in_keys=[setpoint_key, measured_key], out_keys=[out_key])
        self.setpoint_key, self.measured_key, self.out_key = _key(setpoint_key), _key(measured_key), _key(out_key)
        self.components, self.flip = components, bool(measured_minus_setpoint)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        measured = next_tensordict[self.measured_key]
        if self.components is not None:
            measured = measured[..., : self.components]
        setpoint = next_tensordict[self.setpoint_key]
        error = measured - setpoint if self.flip else setpoint - measured
        next_tensordict.set(self.out_key, error)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        setpoint = observation_spec[self.setpoint_key]
        observation_spec[self.out_key] = Unbounded(shape=setpoint.shape, dtype=setpoint.dtype, device=setpoint.device)
        return observation_spec


class LimitCost(Transform):
    """A task's cost vector ``out_key`` (``"cost"``, ``[..., 1]``): the hours of a step in which
    any entry of ``in_key`` is at or beyond ``limit`` (``above=True``: ``>= limit``; else ``<=``),
    ``step_hours`` for such a step and 0 otherwise (a constrained MDP's cost, never folded into the
    reward; docs/design.md, "Costs and budgets"). 0 at reset.

    Example: the quadruple tank's overflow, a level at its tank's brim, where the plant clips it
    (``LimitCost(("plant", "h"), tank_height, step_hours=5 / 3600)``).
    """

    def __init__(self, in_key, limit: float, *, step_hours: float, above: bool = True, out_key="cost") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if not (math.isfinite(float(limit)) and float(step_hours) > 0):
            raise ValueError(f"LimitCost: limit={limit!r} must be finite and step_hours={step_hours!r} > 0")
        self.in_key, self.out_key = _key(in_key), _key(out_key)
        self.limit, self.step_hours, self.above = float(limit), float(step_hours), bool(above)

    def _cost(self, values: torch.Tensor) -> torch.Tensor:
        beyond = values >= self.limit if self.above else values <= self.limit
        return beyond.any(-1, keepdim=True).to(values.dtype) * self.step_hours

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, self._cost(next_tensordict[self.in_key]))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        values = tensordict_reset[self.in_key]
        tensordict_reset.set(
            self.out_key, torch.zeros((*values.shape[:-1], 1), dtype=values.dtype, device=values.device)
        )
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_key]
        observation_spec[self.out_key] = Unbounded(shape=(*spec.shape[:-1], 1), dtype=spec.dtype, device=spec.device)
        return observation_spec


class PreviousError(Transform):
    """``("setpoint", "error_previous")``: the tracking error one step earlier (its units).

    Equal to the present error at reset (so a velocity-form PI is not kicked by the jump from
    zero), kept across partial resets for the rows that go on. It is the state of the
    velocity-form PI (``psvrl/controllers/pi.py``) that ``model.head=residual_pi`` builds
    into the actor.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[("setpoint", "error")], out_keys=[("setpoint", "error_previous")])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # TrackingError writes a new tensor every step and nothing edits it in place: no copy needed
        next_tensordict.set(("setpoint", "error_previous"), tensordict["setpoint", "error"])
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = tensordict_reset["setpoint", "error"]
        key = ("setpoint", "error_previous")
        tensordict_reset.set(key, kept_on_partial_reset(tensordict, key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        error = observation_spec["setpoint", "error"]
        observation_spec["setpoint", "error_previous"] = Unbounded(shape=error.shape, device=error.device)
        return observation_spec


class ErrorIntegral(Transform):
    """Clamped running integral of the tracking error, ``("setpoint", "error_integral")``.

    ``I_{k+1} = clip(I_k + e_{k+1} dt / tau, -limit, limit)``, zero at reset. It gives a
    static policy what a PI's integrator gives the PI: a state that keeps moving until the
    error is zero, so the steady state needs no exact inverse of the plant. The clamp is the
    anti-windup. Units: the error's (an error of 1 held for ``tau`` time units of ``dt`` adds 1).
    """

    def __init__(self, dt: float, tau: float = 100.0, limit: float = 5.0) -> None:
        super().__init__(in_keys=[("setpoint", "error")], out_keys=[("setpoint", "error_integral")])
        self.dt, self.tau, self.limit = float(dt), float(tau), float(limit)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        previous = tensordict.get(("setpoint", "error_integral"))
        error = next_tensordict["setpoint", "error"]
        next_tensordict.set(
            ("setpoint", "error_integral"), (previous + error * self.dt / self.tau).clamp(-self.limit, self.limit)
        )
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = torch.zeros_like(tensordict_reset["setpoint", "error"])
        key = ("setpoint", "error_integral")
        tensordict_reset.set(key, kept_on_partial_reset(tensordict, key, fresh))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        error = observation_spec["setpoint", "error"]
        observation_spec["setpoint", "error_integral"] = Bounded(
            -self.limit, self.limit, shape=error.shape, device=error.device
        )
        return observation_spec


class SquaredErrorReward(Transform):
    """Replaces an absolute-error reward by its power: ``-(sum |e|^power + lambda sum |du|)``.

    ``e = setpoint(t) - measured(t + 1)[..., :components]`` and ``du`` the action clipped to
    ``du_max``: with the quadruple tank's keys (``("setpoint", "h")``, ``("plant", "h")``, 2
    components) exactly the terms of its eq 3.18 reward, so with ``power=1`` this transform gives
    that env's reward bit for bit (tested). Squaring weighs the large errors of a setpoint
    transient over the small persistent ones, which is what the thesis's own figure of merit
    (Tables 3.3-3.4, MSE) measures; see docs/design.md.
    """

    def __init__(
        self,
        reward_lambda: float,
        du_max: float,
        *,
        setpoint_key,
        measured_key,
        components: int | None = None,
        power: float = 2.0,
        action_key="action",
    ) -> None:
        super().__init__(in_keys=["reward"], out_keys=["reward"])
        self.reward_lambda, self.du_max, self.power = float(reward_lambda), float(du_max), float(power)
        self.setpoint_key, self.measured_key, self.action_key = _key(setpoint_key), _key(measured_key), _key(action_key)
        self.components = components

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        measured = next_tensordict[self.measured_key]
        if self.components is not None:
            measured = measured[..., : self.components]
        error = tensordict[self.setpoint_key] - measured
        move = tensordict[self.action_key].clamp(-self.du_max, self.du_max)
        tracking = error.abs().pow(self.power).sum(-1, keepdim=True)
        effort = move.abs().sum(-1, keepdim=True)
        next_tensordict.set("reward", -(tracking + self.reward_lambda * effort))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class SchedulePreview(Transform):
    """Privileged critic input: the setpoints ``steps`` ahead and the time left.

    Writes ``("critic", "preview")`` = ``[(h_sp(t + k) - loc) / scale for k in steps]`` (two
    values per offset, normalised like the levels of the actor's observation) followed by
    ``1 - t / episode_steps``. The actor never sees it; it only lets the critic know when the
    schedule will jump and when the episode is truncated, which a baseline V(s) may depend
    on without biasing the policy gradient (asymmetric actor-critic, Pinto et al. 2018).
    The plant env is only read (its ``_setpoint_at(time_step)`` and ``episode_steps``), never
    changed; ``width`` is the number of setpoints (the quadruple tank's offsets and width:
    :data:`psvrl.envs.qt_factory.PREVIEW_STEPS`, 2).
    """

    def __init__(self, loc: float, scale: float, steps: tuple[int, ...], width: int) -> None:
        super().__init__(in_keys=["time_step"], out_keys=[("critic", "preview")])
        self.loc, self.scale = float(loc), float(scale)
        self.offsets = tuple(int(k) for k in steps)
        self.width = int(width)

    def _preview(self, out: TensorDictBase) -> TensorDictBase:
        base = self.parent.base_env
        t = out["time_step"]  # index of the coming step, [..., 1]
        ahead = [base._setpoint_at(t + k) for k in self.offsets]
        ahead = [a.reshape(*t.shape[:-1], self.width) for a in ahead]
        left = 1.0 - t.to(ahead[0].dtype) / float(base.episode_steps)
        out.set(("critic", "preview"), torch.cat([(a - self.loc) / self.scale for a in ahead] + [left], dim=-1))
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._preview(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._preview(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        t = observation_spec["time_step"]
        observation_spec["critic", "preview"] = Unbounded(
            shape=(*t.shape[:-1], self.width * len(self.offsets) + 1), device=t.device
        )
        return observation_spec
