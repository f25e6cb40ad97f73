"""The collector factory: in-process collection and clear errors for bad settings."""

from __future__ import annotations

import functools

import pytest

from psvrl.collectors import make_collector
from psvrl.config import CollectorConfig, ModelConfig
from psvrl.envs.qt_factory import make_qt_env
from psvrl.modules import make_actor
from psvrl.tasks.qt_servo_schema import QTTaskConfig

TASK = QTTaskConfig(episode_steps=16)


def _actor():
    env = make_qt_env(TASK, num_envs=1)
    return make_actor(ModelConfig(), env.observation_spec["observation"].shape[-1], env.action_spec_unbatched)


def test_single_collector_batches_env_copies_by_time() -> None:
    make_env = functools.partial(make_qt_env, TASK)
    cfg = CollectorConfig(kind="single", num_workers=1, envs_per_worker=4, frames_per_batch=32, total_frames=64)
    collector = make_collector(cfg, make_env, _actor(), seed=3)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert tuple(batches[0].batch_size) == (4, 8)  # 4 copies x 8 steps
    # the second batch crosses the 16-step truncation: every copy ends exactly one episode
    assert int(batches[1]["next", "truncated"].sum()) == 4


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        (CollectorConfig(kind="ray_remote"), "collector.kind='ray_remote'"),
        (CollectorConfig(kind="single", num_workers=2), "num_workers=2"),
        (CollectorConfig(kind="single", envs_per_worker=64, frames_per_batch=100), "multiple"),
        (CollectorConfig(kind="multi_sync", num_workers=0), "must be >= 1"),
    ],
)
def test_bad_collector_settings(cfg: CollectorConfig, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_collector(cfg, functools.partial(make_qt_env, TASK), _actor())


def test_async_frames_carry_the_weight_version_that_sampled_them() -> None:
    make_env = functools.partial(make_qt_env, TASK)
    cfg = CollectorConfig(kind="multi_async", num_workers=2, envs_per_worker=1, frames_per_batch=16, total_frames=96)
    collector = make_collector(cfg, make_env, _actor(), seed=3)
    versions = []
    try:
        for sent, batch in enumerate(collector):
            assert batch["policy_version"].shape == batch.batch_size
            version = batch["policy_version"]
            assert int(version.min()) >= 0 and int(version.max()) <= sent  # never newer than the learner's
            assert bool((version[..., 1:] >= version[..., :-1]).all())  # within a rollout it only grows
            versions.append(int(version.max()))
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert versions[0] == 0 and versions[-1] > 0  # the workers took up the weights they were sent
