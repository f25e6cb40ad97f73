"""Validations in a second process, overlapped with training (``eval_background=true``).

A training run validates its policy every ``eval_every`` batches on 16 fixed random schedules
(the same every time: the validation env is re-seeded with ``VALIDATION_SEED``); on the
default quadruple-tank run those validations were 62 % of the run's time, all on the
trainer's critical path. Nothing in training reads a validation's result back: it only picks
``best.pt`` and fills ``validation.json``. So the trainer can hand each validation's weights to
a second process and go on, and take the results up in order later: the same numbers, as long
as the second process runs the same policy, env and seed in the same float operations (the
same torch thread count; ``tests/test_validation.py`` checks validation.json, eval.json and
best.pt against a run that validates in the trainer).

:class:`BackgroundValidator` is that process (spawned: no CUDA or thread state is forked): it
builds the task's validation env once, receives the validation policy once (pickled) and then
one weight set per validation, and answers each with the metrics of
:func:`psvrl.rollouts.evaluate_policy`. The trainer (``psvrl.experiment.Experiment``) keeps each
pending validation's checkpoint payload, so that ``best.pt`` is written from the weights that
were validated, and waits for the pending ones before a resumable checkpoint, at the end, and
when two are already waiting (bounded memory; the trainer then waits on the validator).
"""

from __future__ import annotations

import contextlib
import logging
import pickle
import traceback
from collections import deque
from typing import Any

import torch

log = logging.getLogger(__name__)

__all__ = ["BackgroundValidator", "ValidationWorkerError"]


class ValidationWorkerError(RuntimeError):
    """The validation process failed; the message carries its traceback."""


def _worker(conn: Any, task: dict, policy_bytes: bytes, threads: int, seed: int) -> None:
    """The validation process: build the env once, then answer each weight set until ``None``."""
    try:
        torch.set_num_threads(threads)
        from psvrl.rollouts import evaluate_policy
        from psvrl.tasks import get_task

        policy = pickle.loads(policy_bytes)
        policy.eval()
        spec = get_task(task["name"])
        make = spec.validation_env or spec.make_env  # as psvrl.experiment.make_task_env(task, "validate")
        env = make(task, num_envs=16, seed=seed, setpoints="random")
        while True:
            try:
                state = conn.recv()
            except EOFError:  # the trainer is gone (killed): nothing to answer
                break
            if state is None:
                break
            policy.load_state_dict(state)
            env.set_seed(seed)  # the same schedules every time
            with torch.no_grad():
                metrics, _ = evaluate_policy(env, policy, metrics=spec.metrics)
            conn.send(("metrics", metrics))
    except Exception:  # noqa: BLE001 (any failure is reported to the trainer, which raises it)
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


class BackgroundValidator:
    """A second process that validates weight sets in order (module docstring).

    Args:
        task: the run's task config (plain dict).
        policy: the validation policy (pickled once; its weights are sent with each request).
        threads: torch threads in the process (the trainer's, so that the numbers are its).
        seed: the validation env's seed.
        max_pending: validations waiting at most; :meth:`submit` first takes up the oldest.
    """

    def __init__(self, task: dict, policy: torch.nn.Module, *, threads: int, seed: int, max_pending: int = 2) -> None:
        policy_bytes = pickle.dumps(policy)  # a policy that cannot be pickled raises here: validate in the trainer
        ctx = torch.multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_worker, args=(child, dict(task), policy_bytes, int(threads), int(seed)), daemon=True
        )
        self._process.start()
        child.close()
        self._policy = policy
        self._pending: deque = deque()  # the contexts of the validations sent, in order
        self.max_pending = int(max_pending)

    def _receive(self) -> dict:
        """The next result (blocking); the worker's failure raised with its traceback."""
        try:
            kind, value = self._conn.recv()
        except EOFError as exc:
            raise ValidationWorkerError(
                f"the validation process ended (exit code {self._process.exitcode}) before answering"
            ) from exc
        if kind == "error":
            raise ValidationWorkerError(f"the validation process failed:\n{value}")
        return value

    def submit(self, context: Any) -> list[tuple[Any, dict]]:
        """Send the policy's present weights for a validation, ``context`` kept with it until its
        result; returns the results taken up to keep at most ``max_pending`` waiting (oldest first)."""
        done = self.take(block=True, limit=len(self._pending) - self.max_pending + 1)
        try:
            self._conn.send({k: v.detach().clone() for k, v in self._policy.state_dict().items()})
        except (BrokenPipeError, OSError):  # the process is gone: raise what it said, if anything
            self._receive()
            raise ValidationWorkerError("the validation process is gone") from None
        self._pending.append(context)
        return done

    def take(self, *, block: bool, limit: int | None = None) -> list[tuple[Any, dict]]:
        """The finished validations as ``(context, metrics)``, oldest first: those ready (``block``
        False) or every pending one (``block`` True; ``limit``: at most that many)."""
        out = []
        while self._pending and (limit is None or len(out) < limit) and (block or self._conn.poll()):
            metrics = self._receive()
            out.append((self._pending.popleft(), metrics))
        return out

    @property
    def pending(self) -> int:
        return len(self._pending)

    def close(self) -> None:
        """Stop the process (after its pending validations; call :meth:`take` first to keep them)."""
        if self._process.is_alive():
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(timeout=30)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=5)
        self._conn.close()
