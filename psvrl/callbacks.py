"""Callbacks of the training loop: side effects that hang on the experiment, never on ``env.step``.

:class:`~psvrl.experiment.Experiment` calls, in this order of a run:

* ``on_batch(experiment, batch, losses, returns)`` after each collected batch has been
  learnt from and its finished episodes written to ``metrics.csv``;
* ``on_validation(experiment, metrics, rollout)`` after each validation (the 16 random
  validation schedules, deterministic policy), with the rollout ``[16, T]`` it ran;
* ``on_end(experiment, result)`` after the final evaluation.

:func:`make_callbacks` builds the ones a ``TrainConfig`` asks for (``recording.every``,
``logger``); an ``Experiment`` built with ``callbacks=[...]`` uses those instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

from psvrl.config import cfg_value

__all__ = ["Callback", "LoggerCallback", "RecordingCallback", "make_callbacks"]

LOGGERS = ("csv", "rerun")


class Callback:
    """Base class: every hook does nothing."""

    def on_batch(
        self, experiment: Any, batch: TensorDictBase, losses: Mapping[str, float], returns: Sequence[float]
    ) -> None:
        """After a batch: ``losses`` the logged loss terms, ``returns`` the episodes it finished."""

    def on_validation(self, experiment: Any, metrics: Mapping[str, Any], rollout: TensorDictBase) -> None:
        """After a validation: its metrics and the ``[N, T]`` rollout of its episodes."""

    def on_end(self, experiment: Any, result: Mapping[str, Any]) -> None:
        """After the final evaluation (``result`` is what ``eval.json`` holds)."""


class RecordingCallback(Callback):
    """Records validation episodes to ``RUN_DIR/recordings/*.rrd`` every ``every`` validations.

    The episodes are the first ``episodes`` of the validation rollout the experiment has just
    run, so recording costs no extra simulation; with ``compare="pi"`` the PI baseline on
    the same validation schedules is simulated once and reused. Only the last ``keep``
    recordings written by this callback are kept (older ones are deleted), so a long run
    holds a bounded number of files.

    Args:
        run_dir: the run directory.
        every: record at validations ``every``, ``2 every``, ... (counting from 1).
        keep: recordings kept (>= 1).
        episodes: validation episodes per recording (>= 1).
        compare: ``""`` or ``"pi"``.
    """

    def __init__(self, run_dir: str | Path, every: int, keep: int = 3, episodes: int = 1, compare: str = "") -> None:
        for name, value in (("every", every), ("keep", keep), ("episodes", episodes)):
            if int(value) < 1:
                raise ValueError(f"recording.{name}={value!r}: allowed is an integer >= 1")
        if compare not in ("", "pi"):
            raise ValueError(f"recording.compare={compare!r}: allowed are '' or 'pi'")
        self.folder = Path(run_dir) / "recordings"
        self.every, self.keep, self.episodes, self.compare = int(every), int(keep), int(episodes), compare
        self.validations = 0
        self.written: list[Path] = []
        self._baseline: TensorDictBase | None = None

    def _pi_rollout(self, experiment: Any, batch: int) -> TensorDictBase:
        from psvrl.policies import make_policy
        from psvrl.rollouts import VALIDATION_SEED, evaluate_policy

        if self._baseline is None:
            # the validation env's own construction and seed, so the schedules and starts match
            env = experiment.make_env(num_envs=batch, seed=VALIDATION_SEED, setpoints="random")
            env, policy, _ = make_policy("pi", experiment.task, env)
            env.set_seed(VALIDATION_SEED)
            _, rollout = evaluate_policy(env, policy)
            self._baseline = rollout[: self.episodes]
        return self._baseline

    def on_validation(self, experiment: Any, metrics: Mapping[str, Any], rollout: TensorDictBase) -> None:
        from psvrl.recording import record_episodes

        self.validations += 1
        if self.validations % self.every:
            return
        if rollout.ndim == 1:
            rollout = rollout.unsqueeze(0)
        episodes = min(self.episodes, rollout.shape[0])
        rollouts = {"policy": rollout[:episodes]}
        labels = {"policy": f"policy @ {experiment.frames} frames"}
        if self.compare == "pi":
            rollouts["pi"] = self._pi_rollout(experiment, rollout.shape[0])[:episodes]
            labels["pi"] = "PI"
        name = f"validation_{self.validations:04d}_frames_{experiment.frames:010d}.rrd"
        path = record_episodes(
            rollouts, experiment.task, self.folder / name, labels=labels,
            recording_name=f"{experiment.run_dir.name}: validation {self.validations} at {experiment.frames} frames",
        )  # fmt: skip
        self.written.append(path)
        while len(self.written) > self.keep:
            self.written.pop(0).unlink(missing_ok=True)


class LoggerCallback(Callback):
    """Feeds a TorchRL :class:`~torchrl.record.loggers.Logger` the training curves.

    Logged against collected frames: ``train/return`` (mean of the episodes a batch
    finished) and ``train/<loss term>`` after each batch, and at each validation
    ``eval/episode_return`` and ``eval/<level>_<mse|iae|vc>``. The logger is shut down at
    the end of the run.
    """

    def __init__(self, logger: Any) -> None:
        self.logger = logger

    def on_batch(
        self, experiment: Any, batch: TensorDictBase, losses: Mapping[str, float], returns: Sequence[float]
    ) -> None:
        step = int(experiment.frames)
        if returns:
            self.logger.log_scalar("train/return", sum(returns) / len(returns), step=step)
        for name, value in losses.items():
            self.logger.log_scalar(f"train/{name}", float(value), step=step)

    def on_validation(self, experiment: Any, metrics: Mapping[str, Any], rollout: TensorDictBase) -> None:
        step = int(experiment.frames)
        self.logger.log_scalar("eval/episode_return", float(metrics["episode_return"]), step=step)
        for level, values in metrics.items():
            if isinstance(values, Mapping):
                for name, value in _numbers(values, level):
                    self.logger.log_scalar(f"eval/{name}", value, step=step)

    def on_end(self, experiment: Any, result: Mapping[str, Any]) -> None:
        self.logger.log_hparams(experiment.config)
        self.logger.shutdown()


def _numbers(values: Mapping[str, Any], prefix: str) -> list[tuple[str, float]]:
    """The numbers of a nested metrics dict as ``(prefix_key_subkey, value)``, e.g. a cost's
    ``costs_overflow_total``; texts (a cost's unit) are left out, flags count as 0 or 1."""
    out = []
    for name, value in values.items():
        key = f"{prefix}_{name}"
        if isinstance(value, Mapping):
            out += _numbers(value, key)
        elif isinstance(value, (int, float)):
            out.append((key, float(value)))
    return out


def make_callbacks(cfg: Any, run_dir: str | Path) -> list[Callback]:
    """The callbacks a ``TrainConfig`` asks for (none by default)."""
    callbacks: list[Callback] = []
    recording = cfg_value(cfg, "recording")
    every = int(cfg_value(recording, "every"))
    if every < 0:
        raise ValueError(f"recording.every={every!r}: allowed is 0 (off) or an integer >= 1")
    if every:
        callbacks.append(
            RecordingCallback(
                run_dir,
                every,
                keep=int(cfg_value(recording, "keep")),
                episodes=int(cfg_value(recording, "episodes")),
                compare=str(cfg_value(recording, "compare")),
            )
        )
    logger = str(cfg_value(cfg, "logger"))
    if logger not in LOGGERS:
        raise ValueError(f"logger={logger!r}; allowed: {', '.join(LOGGERS)} (csv is always written)")
    if logger == "rerun":
        from psvrl.loggers import RerunLogger

        callbacks.append(LoggerCallback(RerunLogger(exp_name=Path(run_dir).name, log_dir=str(run_dir))))
    return callbacks
