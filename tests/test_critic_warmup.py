"""The critic's warm-up before the actor moves: by batches (``algo.critic_warmup_batches``) or by
frames (``algo.critic_warmup_frames``, the same length whatever the batch size)."""

from __future__ import annotations

from pathlib import Path

import pytest

from psvrl.experiment import critic_warmup


@pytest.mark.parametrize(
    ("algo", "expected"),
    [
        # batches 1..4 of 128 frames: frames before each 0, 128, 256, 384
        ({"critic_warmup_batches": 2}, [True, True, False, False]),
        ({"critic_warmup_batches": 0}, [False, False, False, False]),
        ({"critic_warmup_batches": 25, "critic_warmup_frames": 200}, [True, True, False, False]),
        ({"critic_warmup_batches": 25, "critic_warmup_frames": 256}, [True, True, False, False]),
        ({"critic_warmup_batches": 25, "critic_warmup_frames": 257}, [True, True, True, False]),
        ({"critic_warmup_batches": 3, "critic_warmup_frames": 0}, [False, False, False, False]),
    ],
)
def test_warmup_batches_or_frames(algo, expected):
    assert [critic_warmup(algo, b, (b - 1) * 128) for b in range(1, 5)] == expected


def test_a_run_warms_its_critic_up_for_the_frames_given(tmp_path: Path, monkeypatch):
    """A CSTR run of 4 batches of 128 frames with ``algo.critic_warmup_frames=200``: the learner is
    told ``critic_only`` for the first two batches only; a negative value is refused by name."""
    from hydra import compose, initialize_config_dir

    from psvrl.config import register_configs
    from psvrl.experiment import Experiment
    from psvrl.groups import GroupLearner
    from tests.conftest import CSTR_EXPERIMENT

    seen: list[bool] = []
    optimise = GroupLearner.optimise

    def recording(self, *args, **kwargs):
        seen.append(bool(kwargs["critic_only"]))
        return optimise(self, *args, **kwargs)

    monkeypatch.setattr(GroupLearner, "optimise", recording)
    register_configs()
    conf = Path(__file__).resolve().parents[1] / "psvrl" / "conf"
    overrides = [*CSTR_EXPERIMENT, "collector.total_frames=512", "algo.critic_warmup_frames=200"]
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
        bad = compose(config_name="config", overrides=[*overrides, "algo.critic_warmup_frames=-1"])
    Experiment(cfg, tmp_path / "run", callbacks=[]).run()
    assert seen == [True, True, False, False]
    with pytest.raises(ValueError, match=r"algo.critic_warmup_frames=-1 is not allowed"):
        Experiment(bad, tmp_path / "bad", callbacks=[]).run()
